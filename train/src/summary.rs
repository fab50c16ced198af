//! What a training run reports: per stage, the losses, validation losses and codebook usage.

use std::fmt;
use std::path::PathBuf;

/// Code usage of one part's quantizer on the validation windows.
#[derive(Clone, Debug, PartialEq)]
pub struct Usage {
    pub part: &'static str,
    pub used: usize,
    pub dead: usize,
    pub perplexity: f64,
}

/// One stage of one invocation.
#[derive(Clone, Debug, PartialEq)]
pub struct StageSummary {
    pub stage: u8,
    /// Step the invocation started from (0, or the resumed step).
    pub start_step: usize,
    /// Step reached.
    pub end_step: usize,
    pub steps_per_epoch: usize,
    /// Training loss of every step run here, in order.
    pub losses: Vec<f32>,
    /// `(step, validation loss)` after each epoch and at the end.
    pub val_losses: Vec<(usize, f64)>,
    /// Stage 1: codebook usage at the last validation.
    pub usage: Vec<Usage>,
    pub seconds: f64,
}

/// What [`run`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    pub stages: Vec<StageSummary>,
    pub train_windows: usize,
    pub val_windows: usize,
    pub out: PathBuf,
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "training summary ({} training windows, {} validation windows) -> {}",
            self.train_windows,
            self.val_windows,
            self.out.display()
        )?;
        for s in &self.stages {
            let first = s.losses.first().copied().unwrap_or(f32::NAN);
            let last = s.losses.last().copied().unwrap_or(f32::NAN);
            write!(
                f,
                "  stage {}: steps {}..{} ({} per epoch) in {:.1} s, loss {first:.4} -> {last:.4}",
                s.stage, s.start_step, s.end_step, s.steps_per_epoch, s.seconds
            )?;
            if let Some((_, v)) = s.val_losses.last() {
                write!(f, ", validation {v:.4}")?;
            }
            writeln!(f)?;
            for u in &s.usage {
                writeln!(
                    f,
                    "    {:<5} codes used {:>4}, dead {:>4}, perplexity {:.1}",
                    u.part, u.used, u.dead, u.perplexity
                )?;
            }
        }
        Ok(())
    }
}
