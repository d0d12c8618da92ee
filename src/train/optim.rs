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
}

impl AdamW {
    pub fn new(lr: f64, weight_decay: f64) -> Self {
        AdamW { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay, t: 0, state: HashMap::new() }
    }

    /// One update of every named variable that has a gradient.
    pub fn step(&mut self, vars: &[(String, Var)], grads: &candle_core::backprop::GradStore) -> Result<()> {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (name, var) in vars {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let (m, v) = match self.state.get(name) {
                Some(s) => s.clone(),
                None => (var.zeros_like()?, var.zeros_like()?),
            };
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
        out
    }

    pub fn restore(&mut self, tensors: HashMap<String, Tensor>, t: u64) {
        self.t = t;
        self.state.clear();
        for (k, m) in &tensors {
            if let Some(name) = k.strip_prefix("m.") {
                if let Some(v) = tensors.get(&format!("v.{name}")) {
                    self.state.insert(name.to_string(), (m.clone(), v.clone()));
                }
            }
        }
    }
}
