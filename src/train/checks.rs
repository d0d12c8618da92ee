//! Validation of the numbers a run is made of — the options of `train`, and the model and training
//! configurations a `config.json` holds — so that zero, negative, NaN or absurdly large values are refused
//! with an error naming the option, before anything is allocated or written.

use super::{TrainConfig, TrainOptions};
use crate::error::{check_count, check_real, Error, Result};
use crate::model::ModelConfig;

/// Largest batch a run may ask for.
pub const MAX_BATCH: u64 = 4096;
/// Largest number of optimisation steps (and of steps between checkpoints).
pub const MAX_STEPS: u64 = 1_000_000_000_000;

impl TrainOptions {
    /// The numeric options (`--steps`, `--batch-size`, `--save-every`).
    pub fn validate(&self) -> Result<()> {
        if let Some(s) = self.steps {
            check_count("--steps", s, MAX_STEPS)?;
        }
        if let Some(b) = self.batch_size {
            check_count("--batch-size", b as u64, MAX_BATCH)?;
        }
        if let Some(s) = self.save_every {
            check_count("--save-every", s, MAX_STEPS)?;
        }
        if let Some(lr) = self.lr {
            check_real("--lr", lr, 0.0, true, 10.0)?;
        }
        if let Some(p) = self.dropout {
            check_real("--dropout", p as f64, 0.0, false, 0.999)?;
        }
        Ok(())
    }
}

impl TrainConfig {
    /// Every field is usable (a preset, or a `config.json` read from disk); errors name the field.
    pub fn validate(&self) -> Result<()> {
        let f = |name: &str| format!("train.{name}");
        check_count(&f("batch_size"), self.batch_size as u64, MAX_BATCH)?;
        if self.crop_frames < 2 {
            return Err(Error::invalid(format!("train.crop_frames must be at least 2, not {}", self.crop_frames)));
        }
        check_count(&f("crop_frames"), self.crop_frames as u64, 100_000)?;
        check_count(&f("steps"), self.steps, MAX_STEPS)?;
        check_real(&f("lr"), self.lr, 0.0, true, 10.0)?;
        check_real(&f("lr_decay"), self.lr_decay, 0.0, true, 10.0)?;
        check_count(&f("lr_decay_every"), self.lr_decay_every, MAX_STEPS)?;
        check_real(&f("weight_decay"), self.weight_decay, 0.0, false, 1e3)?;
        check_real(&f("lambda_geo"), self.lambda_geo, 0.0, false, 1e6)?;
        check_count(&f("diffusion_steps"), self.diffusion_steps as u64, 100_000)?;
        check_count(&f("save_every"), self.save_every, MAX_STEPS)?;
        check_count(&f("log_every"), self.log_every, MAX_STEPS)?;
        if !(0.0..1.0).contains(&self.ema_decay) {
            return Err(Error::invalid(format!("train.ema_decay must be at least 0 and below 1, not {}", self.ema_decay)));
        }
        Ok(())
    }
}

impl ModelConfig {
    /// The sizes are usable and not absurd (a `config.json` read from disk may hold anything); errors name
    /// the field.
    pub fn validate(&self) -> Result<()> {
        let f = |name: &str| format!("model.{name}");
        check_count(&f("latent_dim"), self.latent_dim as u64, 8192)?;
        check_count(&f("ff_size"), self.ff_size as u64, 65_536)?;
        check_count(&f("num_layers"), self.num_layers as u64, 256)?;
        check_count(&f("num_heads"), self.num_heads as u64, 256)?;
        if !self.latent_dim.is_multiple_of(self.num_heads) || !self.latent_dim.is_multiple_of(2) || self.latent_dim < 4 {
            return Err(Error::invalid(format!("model.latent_dim {} must be even, at least 4 and divisible by model.num_heads {}", self.latent_dim, self.num_heads)));
        }
        check_real(&f("dropout"), self.dropout as f64, 0.0, false, 0.999)?;
        if self.feature_len != crate::motion::FEATURE_LEN {
            return Err(Error::invalid(format!("model.feature_len is {}: the feature layout has {}", self.feature_len, crate::motion::FEATURE_LEN)));
        }
        check_count(&f("text_dim"), self.text_dim as u64, 65_536)?;
        check_count(&f("temporal_window"), self.temporal_window as u64, 100_000)?;
        check_count(&f("d_max"), self.d_max as u64, 10_000)?;
        if !(6..=1024).contains(&self.num_relations) {
            return Err(Error::invalid(format!("model.num_relations must be between 6 (the relation codes 0..5) and 1024, not {}", self.num_relations)));
        }
        if let Some(n) = self.x0_skip_schedule {
            check_count(&f("x0_skip_schedule"), n as u64, 100_000)?;
        }
        // a refined schedule only ever makes the steps finer
        check_real(&f("timestep_scale"), self.timestep_scale, 0.0, true, 1.0)?;
        Ok(())
    }
}
