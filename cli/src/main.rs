//! `osis`: the command-line face of the SDK.

mod alloc;
mod bench;
mod evaluate;
mod picture;
mod segment;
mod sim;
mod train;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use osis::{ModelConfig, Weights};

#[global_allocator]
static ALLOCATOR: alloc::Counting = alloc::Counting;

#[derive(Parser)]
#[command(name = "osis", version, about = "Open-set LiDAR instance segmentation")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a randomly initialised weights file for a preset (deterministic by seed).
    Init {
        #[arg(long, default_value = "default")]
        preset: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Print a weights file's config, metadata and tensor count.
    Info { weights: PathBuf },
    /// Segment the last of one or more sweeps (KITTI .bin or nuScenes .pcd.bin), using the
    /// earlier ones as history.
    Segment(segment::Args),
    /// Generate a Sim4D split (synthetic open-set LiDAR benchmark) in the SemanticKITTI layout.
    Sim(sim::Args),
    /// A BEV picture of one sweep of a dataset: ground truth, and a prediction beside it.
    Picture(sim::PictureArgs),
    /// Train a model on a dataset split, on the same network code as inference.
    Train(train::Args),
    /// Run a method over every sequence of a dataset and write SemanticKITTI predictions.
    Predict(evaluate::PredictArgs),
    /// Score predictions: PQ/RQ/SQ for known things and stuff, UQ/RQ/SQ for unknown instances.
    Eval(evaluate::EvalArgs),
    /// Pick a detection threshold τ per known-thing class on validation splits, and write the
    /// weights with them in the config.
    Tune(evaluate::TuneArgs),
    /// Time every stage on a 120k-point sweep with a full history; prints a table and JSON lines.
    Bench(bench::Args),
}

fn run(cli: Cli) -> osis::Result<()> {
    match cli.command {
        Command::Init { preset, seed, out } => {
            let cfg = ModelConfig::preset(&preset)?;
            let w = Weights::random(&cfg, seed)?;
            w.save(&out)?;
            let params: usize = w.tensors.values().map(|t| t.elem_count()).sum();
            println!(
                "wrote {} ({preset} preset, seed {seed}, {} tensors, {params} parameters, input {}×{}×{})",
                out.display(),
                w.tensors.len(),
                cfg.input_channels(),
                cfg.grid_h(),
                cfg.grid_w()
            );
            Ok(())
        }
        Command::Info { weights } => {
            let w = Weights::from_file(&weights)?;
            let params: usize = w.tensors.values().map(|t| t.elem_count()).sum();
            println!(
                "{}: {} tensors, {params} parameters",
                weights.display(),
                w.tensors.len()
            );
            let mut keys: Vec<_> = w.metadata.keys().collect();
            keys.sort();
            for k in keys {
                if k != osis::weights::KEY_CONFIG {
                    println!("  {k} = {}", w.metadata[k]);
                }
            }
            println!(
                "config:\n{}",
                serde_json::to_string_pretty(&w.config).expect("config serialises")
            );
            Ok(())
        }
        Command::Segment(args) => segment::run(args),
        Command::Sim(args) => sim::run(args),
        Command::Train(args) => train::run(args),
        Command::Picture(args) => sim::picture(args),
        Command::Predict(args) => evaluate::run_predict(args),
        Command::Eval(args) => evaluate::run_eval(args),
        Command::Tune(args) => evaluate::run_tune(args),
        Command::Bench(args) => bench::run(args),
    }
}

fn main() -> ExitCode {
    // Die quietly on a closed pipe (`osis segment ... | head`), as command-line tools do.
    // SAFETY: restoring the default disposition of SIGPIPE before any thread is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("osis: {e}");
            ExitCode::FAILURE
        }
    }
}
