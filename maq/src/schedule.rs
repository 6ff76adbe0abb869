//! Schedules: the router temperature (paper §3.4) and the learning rate.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Cosine annealing of the router softmax temperature from `start` to `end` over `steps` training steps,
/// constant at `end` afterwards and at inference: high τ explores (spread gates), low τ specializes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TemperatureSchedule {
    pub start: f64,
    pub end: f64,
    pub steps: usize,
}

impl Default for TemperatureSchedule {
    fn default() -> Self {
        Self { start: 2.0, end: 0.5, steps: 10_000 }
    }
}

impl TemperatureSchedule {
    pub fn constant(tau: f64) -> Self {
        Self { start: tau, end: tau, steps: 0 }
    }

    pub fn validate(&self) -> Result<()> {
        if !(self.start > 0.0 && self.end > 0.0 && self.start.is_finite() && self.end.is_finite()) {
            return Err(Error::Config(format!(
                "router temperature must be positive and finite, got start {} end {}",
                self.start, self.end
            )));
        }
        Ok(())
    }

    /// τ at training step `step`.
    pub fn at(&self, step: usize) -> f64 {
        if step >= self.steps {
            return self.end;
        }
        let progress = step as f64 / self.steps as f64;
        self.end + 0.5 * (self.start - self.end) * (1.0 + (std::f64::consts::PI * progress).cos())
    }

    /// τ used at inference: the end of the schedule.
    pub fn inference(&self) -> f64 {
        self.end
    }
}

/// Learning-rate multiplier over training steps (the base rate of each parameter group is scaled by it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrSchedule {
    #[default]
    Constant,
    /// Linear warm-up over `warmup_steps`, then cosine decay to `min_factor` at `total_steps`.
    Cosine { warmup_steps: usize, total_steps: usize, min_factor: f64 },
    /// Multiply by `gamma` every `step_size` steps (OpenVLA-OFT: ×0.1 once at 100k).
    StepDecay { step_size: usize, gamma: f64 },
}

impl LrSchedule {
    pub fn validate(&self) -> Result<()> {
        match *self {
            LrSchedule::Constant => Ok(()),
            LrSchedule::Cosine { warmup_steps, total_steps, min_factor } => {
                if total_steps == 0 || warmup_steps > total_steps || !(0.0..=1.0).contains(&min_factor) {
                    return Err(Error::Config(format!(
                        "cosine lr schedule needs 0 <= warmup ({warmup_steps}) <= total ({total_steps}), total > 0 and min_factor in [0, 1] (got {min_factor})"
                    )));
                }
                Ok(())
            }
            LrSchedule::StepDecay { step_size, gamma } => {
                if step_size == 0 || !(gamma > 0.0) {
                    return Err(Error::Config(format!(
                        "step-decay lr schedule needs step_size > 0 and gamma > 0 (got {step_size}, {gamma})"
                    )));
                }
                Ok(())
            }
        }
    }

    /// The multiplier at `step` (0-based).
    pub fn factor(&self, step: usize) -> f64 {
        match *self {
            LrSchedule::Constant => 1.0,
            LrSchedule::Cosine { warmup_steps, total_steps, min_factor } => {
                if step < warmup_steps {
                    (step + 1) as f64 / warmup_steps as f64
                } else if step >= total_steps {
                    min_factor
                } else {
                    let span = (total_steps - warmup_steps).max(1) as f64;
                    let progress = (step - warmup_steps) as f64 / span;
                    min_factor + 0.5 * (1.0 - min_factor) * (1.0 + (std::f64::consts::PI * progress).cos())
                }
            }
            LrSchedule::StepDecay { step_size, gamma } => gamma.powi((step / step_size) as i32),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temperature_hits_endpoints_and_is_monotone() {
        let s = TemperatureSchedule { start: 2.0, end: 0.5, steps: 100 };
        assert_eq!(s.at(0), 2.0);
        assert_eq!(s.at(100), 0.5);
        assert_eq!(s.at(1000), 0.5);
        assert!((s.at(50) - 1.25).abs() < 1e-12, "midpoint is the mean");
        assert!((1..=100).all(|i| s.at(i) <= s.at(i - 1)));
        assert_eq!(s.inference(), 0.5);
        assert!(TemperatureSchedule { start: 0.0, end: 1.0, steps: 1 }.validate().is_err());
    }

    #[test]
    fn lr_schedules() {
        let c = LrSchedule::Cosine { warmup_steps: 10, total_steps: 110, min_factor: 0.1 };
        c.validate().unwrap();
        assert!((c.factor(0) - 0.1).abs() < 1e-12);
        assert_eq!(c.factor(9), 1.0);
        assert_eq!(c.factor(10), 1.0);
        assert!((c.factor(60) - 0.55).abs() < 1e-12);
        assert_eq!(c.factor(110), 0.1);
        let s = LrSchedule::StepDecay { step_size: 100, gamma: 0.1 };
        assert_eq!(s.factor(99), 1.0);
        assert!((s.factor(100) - 0.1).abs() < 1e-12);
        assert!(LrSchedule::StepDecay { step_size: 0, gamma: 0.1 }.validate().is_err());
        assert_eq!(LrSchedule::Constant.factor(12345), 1.0);
    }
}
