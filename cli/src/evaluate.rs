//! `osis predict` and `osis eval`.

use std::path::PathBuf;
use std::sync::Arc;

use osis::dataset::Dataset;
use osis::Model;
use osis_eval::{evaluate, predict, Method};

#[derive(clap::Args)]
pub struct PredictArgs {
    /// Dataset root (SemanticKITTI layout with classes.json).
    #[arg(long)]
    dataset: PathBuf,
    /// Weights file (not needed by --method euclid).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Where predictions go: OUT/sequences/NN/predictions/NNNNNN.label.
    #[arg(long)]
    out: PathBuf,
    /// osis (the full method), bottomup (DBSCAN on xyz only for unknown points), euclid
    /// (ground removal + Euclidean clustering, no model), or the oracle study (ground truth
    /// removes known points): oracle-points, oracle-embedding, oracle-both.
    #[arg(long, default_value = "osis")]
    method: String,
    /// Override β of eq. (2) (osis and oracle-both).
    #[arg(long)]
    beta: Option<f32>,
    /// Override the detection score threshold τ (methods that use the model).
    #[arg(long)]
    score_threshold: Option<f32>,
}

#[derive(clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    dataset: PathBuf,
    /// Root of the predictions (as written by `osis predict --out`).
    #[arg(long)]
    predictions: PathBuf,
    /// Unmatched segments smaller than this count neither as FN nor FP (official default 50).
    #[arg(long, default_value_t = 50)]
    min_points: u64,
    /// Treat points outside |x|, |y| < RANGE (m, sensor frame) as void.
    #[arg(long)]
    range: Option<f32>,
    /// Name of the method in the table.
    #[arg(long, default_value = "")]
    method: String,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
}

pub fn run_predict(args: PredictArgs) -> osis::Result<()> {
    let ds = Dataset::open(&args.dataset)?;
    let method = Method::parse(&args.method, args.beta)?;
    let model = match &args.weights {
        Some(w) => Some(Arc::new(Model::load(w)?)),
        None => None,
    };
    let r = predict(&ds, model, &method, args.score_threshold, &args.out)?;
    println!(
        "{}: {} sweeps in {} sequences predicted in {:.1} s → {}",
        args.method,
        r.sweeps,
        ds.sequences.len(),
        r.seconds,
        args.out.display()
    );
    Ok(())
}

pub fn run_eval(args: EvalArgs) -> osis::Result<()> {
    let ds = Dataset::open(&args.dataset)?;
    let s = evaluate(&ds, &args.predictions, args.min_points, args.range)?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&s).expect("a summary serialises")
        );
    } else {
        print!("{}", s.table(&args.method));
    }
    Ok(())
}
