//! `osis train`.

use std::path::PathBuf;

use osis_train::{train, TrainOptions};

#[derive(clap::Args)]
pub struct Args {
    /// Training split (SemanticKITTI layout, e.g. from `osis sim --split train`).
    #[arg(long)]
    data: PathBuf,
    #[arg(long, default_value = "default")]
    preset: String,
    /// The trained weights; OUT.csv (every loss term per step), OUT.png (loss curves) and
    /// OUT.ckpt.safetensors (the latest checkpoint) are written beside it.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 2000)]
    iterations: usize,
    #[arg(long, default_value_t = 2)]
    batch: usize,
    /// Adam learning rate, ×0.1 after half of the iterations.
    #[arg(long, default_value_t = 2e-3)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 100)]
    checkpoint_every: usize,
    /// Continue from a checkpoint (weights and step; Adam's moments restart).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Points per sample for the embedding losses.
    #[arg(long, default_value_t = 3000)]
    max_points: usize,
    /// Share of those points kept for points whose target is "unknown" (U), in [0, 0.5]; 0:
    /// they are drawn with the stuff points.
    #[arg(long, default_value_t = 0.0)]
    unknown_share: f64,
    /// Share of the U points drawn first among the hard ones, in [0, 1]: U targets within one
    /// feature pixel of a stuff point or 1 m of a known box (where points go to road or to a
    /// known thing instead of U). Only known labels decide which they are.
    #[arg(long, default_value_t = 0.0)]
    hard_unknown_share: f64,
    /// Repeat-factor sampling (LVIS): sweeps showing a known-thing class present in a share f of
    /// the sweeps are drawn max(1, sqrt(T / f)) times as often; 0 draws uniformly.
    #[arg(long, default_value_t = 0.0)]
    repeat_threshold: f64,
    /// Detection BCE of the positives averaged per class, then over classes, so that a rare
    /// class weighs as much as a common one.
    #[arg(long)]
    balanced_positives: bool,
    /// Train only the tensors whose names start with this prefix (e.g. det_head, the detection
    /// head); the others, batch-norm statistics included, are written as they were loaded
    #[arg(long)]
    train_only: Option<String>,
    /// Disable augmentation (rotation, flip, scaling, point dropout).
    #[arg(long)]
    no_augment: bool,
}

/// A share option's value, if it lies in [0, max].
fn share(flag: &str, v: f64, max: f64) -> osis::Result<f64> {
    if (0.0..=max).contains(&v) {
        Ok(v)
    } else {
        Err(osis::Error::InvalidArgument(format!(
            "{flag} must be in [0, {max}], got {v}"
        )))
    }
}

pub fn run(a: Args) -> osis::Result<()> {
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let o = TrainOptions {
        data: a.data,
        preset: a.preset,
        out: a.out.clone(),
        iterations: a.iterations,
        batch: a.batch.max(1),
        lr: a.lr,
        seed: a.seed,
        checkpoint_every: a.checkpoint_every,
        resume: a.resume,
        max_points: a.max_points,
        unknown_share: share("--unknown-share", a.unknown_share, 0.5)?,
        hard_unknown_share: share("--hard-unknown-share", a.hard_unknown_share, 1.0)?,
        repeat_threshold: share("--repeat-threshold", a.repeat_threshold, 1.0)?,
        balanced_positives: a.balanced_positives,
        train_only: a.train_only,
        augment: !a.no_augment,
        only: None,
        quiet: false,
        command,
    };
    let r = train(&o)?;
    println!(
        "trained {} steps in {:.0} s ({:.2} s/step): mean total loss {:.3} over the first 10 % → {:.3} over the last 10 %; wrote {}",
        r.steps,
        r.seconds,
        r.seconds / r.steps.max(1) as f64,
        r.first_mean,
        r.last_mean,
        a.out.display()
    );
    Ok(())
}
