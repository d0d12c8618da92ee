//! AdamW with its state exposed, so checkpoints can save and restore it exactly (candle's keeps it private).

use candle_core::{Result, Tensor, Var};
use std::collections::HashMap;

pub struct AdamW {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Steps taken.
    pub t: u64,
    /// Per variable (by name): first and second moments.
    pub state: HashMap<String, (Tensor, Tensor)>,
    /// Variables whose moments started after the first step (turned on by a resume), by name: the step
    /// they started at. Their bias correction counts their own steps, as a fresh Adam would.
    pub late: HashMap<String, u64>,
    /// The step [`AdamW::restore`] resumed at.
    pub resumed_at: Option<u64>,
}

impl AdamW {
    pub fn new(lr: f64, weight_decay: f64) -> Self {
        AdamW { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay, t: 0, state: HashMap::new(), late: HashMap::new(), resumed_at: None }
    }

    /// One update of every named variable that has a gradient.
    pub fn step(&mut self, vars: &[(String, Var)], grads: &candle_core::backprop::GradStore) -> Result<()> {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        for (name, var) in vars {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let (m, v) = match self.state.get(name) {
                Some(s) => s.clone(),
                None => {
                    // moments the restored file did not have start at the resumed step
                    if let Some(r) = self.resumed_at.filter(|&r| r > 0) {
                        self.late.insert(name.clone(), r);
                    }
                    (var.zeros_like()?, var.zeros_like()?)
                }
            };
            let t = self.t - self.late.get(name).copied().unwrap_or(0);
            let c1 = 1.0 - b1.powi(t as i32);
            let c2 = 1.0 - b2.powi(t as i32);
            let m = ((m * b1)? + (g * (1.0 - b1))?)?.detach();
            let v = ((v * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.eps)?)?;
            let mut theta = var.as_tensor().clone();
            if self.weight_decay != 0.0 {
                theta = (theta * (1.0 - self.lr * self.weight_decay))?;
            }
            var.set(&(theta - (update * self.lr)?)?.detach())?;
            self.state.insert(name.clone(), (m, v));
        }
        Ok(())
    }

    /// Moments as named tensors (`m.<name>`, `v.<name>`).
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (k, (m, v)) in &self.state {
            out.insert(format!("m.{k}"), m.clone());
            out.insert(format!("v.{k}"), v.clone());
        }
        for (k, start) in &self.late {
            if let Ok(t) = Tensor::new(&[*start as u32], &candle_core::Device::Cpu) {
                out.insert(format!("t0.{k}"), t);
            }
        }
        out
    }

    /// Restore the moments and start steps saved by [`AdamW::tensors`] (or by the fast path's optimizer) from
    /// the file `what`, at step `t`.
    pub fn restore(&mut self, tensors: HashMap<String, Tensor>, t: u64, what: &std::path::Path) -> crate::error::Result<()> {
        self.t = t;
        self.resumed_at = Some(t);
        self.state.clear();
        self.late.clear();
        for (k, m) in &tensors {
            if let Some(name) = k.strip_prefix("m.") {
                if let Some(v) = tensors.get(&format!("v.{name}")) {
                    self.state.insert(name.to_string(), (m.clone(), v.clone()));
                }
            }
            if let Some(name) = k.strip_prefix("t0.") {
                let start = m.to_vec1::<u32>().ok().filter(|v| v.len() == 1).map(|v| v[0]);
                let start = start.ok_or_else(|| crate::error::Error::file(what, format!("{k} is not one u32 step")))?;
                self.late.insert(name.to_string(), start as u64);
            }
        }
        Ok(())
    }
}
