//! `osis bench`: median time of every stage of `segment` on a 120k-point sweep with a full
//! T-sweep history, per preset, as a table and one JSON line per preset.

use std::path::PathBuf;
use std::sync::Arc;

use osis::{Model, ModelConfig, Session, Timings, Weights};

use crate::scene::Scene;

#[derive(clap::Args)]
pub struct Args {
    /// Preset to time: default, paper, tiny, or all (default and paper).
    #[arg(long, default_value = "all")]
    preset: String,
    /// Time this weights file instead of random weights of the preset.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Points per sweep.
    #[arg(long, default_value_t = 120_000)]
    points: usize,
    /// Timed iterations (after one warm-up); default 10, or 3 for the paper preset.
    #[arg(long)]
    iterations: Option<usize>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Peak resident memory of this process (VmHWM), in MiB.
fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

struct Row {
    preset: String,
    points: usize,
    sweeps: usize,
    iterations: usize,
    median: Timings,
    peak_rss_mb: f64,
}

fn bench_model(model: Arc<Model>, points: usize, iterations: usize) -> osis::Result<Row> {
    let cfg = model.config().clone();
    let scene = Scene::new(1);
    let mut session = Session::new(model);
    let mut t = 0;
    let push = |session: &mut Session, t: &mut usize| -> osis::Result<usize> {
        let s = scene.sweep(*t, points);
        *t += 1;
        session.push_sweep(&s.points, 4, s.timestamp_ns, Some(&s.pose))?;
        Ok(s.points.len() / 4)
    };
    for _ in 0..cfg.sweeps {
        push(&mut session, &mut t)?;
    }
    session.segment()?; // warm-up
    let mut all = Vec::with_capacity(iterations);
    let mut n_points = 0;
    for _ in 0..iterations {
        n_points = push(&mut session, &mut t)?;
        all.push(session.segment()?.timings);
    }
    let m = |f: fn(&Timings) -> f64| median(all.iter().map(f).collect());
    Ok(Row {
        preset: cfg.name.clone(),
        points: n_points,
        sweeps: session.num_sweeps(),
        iterations,
        median: Timings {
            voxelize_ms: m(|t| t.voxelize_ms),
            network_ms: m(|t| t.network_ms),
            decode_ms: m(|t| t.decode_ms),
            associate_ms: m(|t| t.associate_ms),
            cluster_ms: m(|t| t.cluster_ms),
            total_ms: m(|t| t.total_ms),
        },
        peak_rss_mb: peak_rss_mb(),
    })
}

pub fn run(args: Args) -> osis::Result<()> {
    let models: Vec<Arc<Model>> = match &args.weights {
        Some(path) => vec![Arc::new(Model::load(path)?)],
        None => {
            let names: Vec<&str> = if args.preset == "all" {
                vec!["default", "paper"]
            } else {
                vec![args.preset.as_str()]
            };
            names
                .into_iter()
                .map(|n| {
                    let cfg = ModelConfig::preset(n)?;
                    Ok(Arc::new(Model::from_weights(&Weights::random(&cfg, 0)?)?))
                })
                .collect::<osis::Result<_>>()?
        }
    };
    let threads = rayon::current_num_threads();
    let mut rows = Vec::new();
    for model in models {
        let iterations = args
            .iterations
            .unwrap_or(if model.config().name == "paper" {
                3
            } else {
                10
            })
            .max(1);
        rows.push(bench_model(model, args.points, iterations)?);
    }
    println!(
        "{:<8} {:>7} {:>6} {:>5} | {:>9} {:>9} {:>9} {:>9} {:>9} | {:>9} {:>8}",
        "preset",
        "points",
        "sweeps",
        "iters",
        "voxelize",
        "network",
        "decode",
        "associate",
        "cluster",
        "total",
        "peak MB"
    );
    for r in &rows {
        let t = r.median;
        println!(
            "{:<8} {:>7} {:>6} {:>5} | {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} | {:>9.2} {:>8.0}",
            r.preset,
            r.points,
            r.sweeps,
            r.iterations,
            t.voxelize_ms,
            t.network_ms,
            t.decode_ms,
            t.associate_ms,
            t.cluster_ms,
            t.total_ms,
            r.peak_rss_mb
        );
    }
    println!("(median milliseconds per stage; {threads} threads; peak MB is the process's peak RSS so far)");
    for r in &rows {
        let t = r.median;
        println!(
            "{}",
            serde_json::json!({
                "preset": r.preset, "points": r.points, "sweeps": r.sweeps, "threads": threads,
                "iterations": r.iterations,
                "voxelize_ms": t.voxelize_ms, "network_ms": t.network_ms, "decode_ms": t.decode_ms,
                "associate_ms": t.associate_ms, "cluster_ms": t.cluster_ms, "total_ms": t.total_ms,
                "peak_rss_mb": r.peak_rss_mb,
            })
        );
    }
    Ok(())
}
