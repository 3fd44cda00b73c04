//! `osis bench`: median time of every stage of `segment` on a 120k-point sweep with a full
//! T-sweep history, per preset, as a table and one JSON line per preset.

use std::path::PathBuf;
use std::sync::Arc;

use osis::{Model, ModelConfig, Session, Timings, Weights};

use osis_sim::sensor::{self, Sensor};
use osis_sim::world::{SplitKind, World};
use osis_sim::SWEEP_PERIOD;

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
    /// Threads of the session's own (0: the process-wide pool, one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Also run this many sessions at once, one OS thread each, on one model (each with
    /// `--threads`), and report their combined frames per second.
    #[arg(long, default_value_t = 1)]
    sessions: usize,
    /// Time every convolution shape the network runs, ours against candle's reference conv
    /// (a table and one JSON line per shape), instead of the pipeline.
    #[arg(long)]
    convs: bool,
    /// Also write the last BEV input and the network's outputs for it to this directory
    /// (input.f32, detection.f32, point.f32, thing.f32, stuff.f32, unknown.f32: raw
    /// little-endian f32), for an independent implementation to compare with.
    #[arg(long)]
    dump: Option<PathBuf>,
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
    /// Median count and MiB of blocks ≥ 1 MiB that one `segment` allocates; the timed frames
    /// that allocated any (a reused buffer growing to a frame larger than those before), and
    /// their MiB in all.
    large_allocs: f64,
    large_alloc_mb: f64,
    frames_allocating: usize,
    large_alloc_mb_total: f64,
    /// Frames per second of one session, and of `sessions` sessions together.
    fps: f64,
    parallel_fps: Option<(usize, f64)>,
    points: usize,
    sweeps: usize,
    iterations: usize,
    median: Timings,
    peak_rss_mb: f64,
}

/// Sweeps of a Sim4D street (val-like: known things and unknown objects), with the azimuth
/// resolution scaled so that a sweep has about `points` returns.
struct Drive {
    world: World,
    sensor: Sensor,
}

impl Drive {
    fn new(points: usize) -> Self {
        let world = World::generate(
            &mut osis::rng::SplitMix64::new(1),
            SplitKind::Eval,
            10.0,
            None,
        );
        let sensor = Sensor::preset("hdl64").expect("a preset");
        let mut drive = Self { world, sensor };
        let probe = drive.sweep(0).0.len() / 4;
        drive.sensor.azimuth_steps = (drive.sensor.azimuth_steps * points).div_ceil(probe.max(1));
        drive
    }

    fn sweep(&self, t: usize) -> (Vec<f32>, [f64; 16], i64) {
        let time = t as f64 * SWEEP_PERIOD;
        let pose = self.world.ego_pose(time);
        let prims = self.world.primitives(time);
        let pts = sensor::cast(&self.sensor, &self.world, &prims, &pose, t as u64)
            .iter()
            .flat_map(|r| [r.xyz[0], r.xyz[1], r.xyz[2], r.intensity])
            .collect();
        (pts, pose, (time * 1e9) as i64)
    }
}

/// `args.sessions` sessions on one model, one OS thread each, every one segmenting its own copy
/// of the drive: frames per second of all of them together (sweeps made beforehand).
fn parallel_sessions(
    model: &Arc<Model>,
    drive: &Drive,
    args: &Args,
    iterations: usize,
) -> osis::Result<(usize, f64)> {
    let frames = model.config().sweeps + iterations;
    let sweeps: Vec<_> = (0..frames).map(|t| drive.sweep(t)).collect();
    let start = std::sync::Barrier::new(args.sessions);
    let t0 = std::time::Instant::now();
    std::thread::scope(|scope| -> osis::Result<()> {
        let handles: Vec<_> = (0..args.sessions)
            .map(|_| {
                scope.spawn(|| -> osis::Result<()> {
                    let mut session = Session::new(model.clone());
                    session.set_threads(args.threads)?;
                    start.wait();
                    for (pts, pose, ts) in &sweeps {
                        session.push_sweep(pts, 4, *ts, Some(pose))?;
                        session.segment()?;
                    }
                    Ok(())
                })
            })
            .collect();
        for h in handles {
            h.join().expect("a session thread panicked")?;
        }
        Ok(())
    })?;
    Ok((
        args.sessions,
        (args.sessions * frames) as f64 / t0.elapsed().as_secs_f64(),
    ))
}

fn bench_model(model: Arc<Model>, args: &Args, iterations: usize) -> osis::Result<Row> {
    let cfg = model.config().clone();
    let drive = Drive::new(args.points);
    let mut session = Session::new(model.clone());
    session.set_threads(args.threads)?;
    let mut t = 0;
    let push = |session: &mut Session, t: &mut usize| -> osis::Result<usize> {
        let (pts, pose, ts) = drive.sweep(*t);
        *t += 1;
        session.push_sweep(&pts, 4, ts, Some(&pose))?;
        Ok(pts.len() / 4)
    };
    for _ in 0..cfg.sweeps {
        push(&mut session, &mut t)?;
    }
    session.segment()?; // warm-up
    let mut all = Vec::with_capacity(iterations);
    let mut allocs = Vec::with_capacity(iterations);
    let mut n_points = 0;
    let mut segment_s = 0.0;
    for _ in 0..iterations {
        n_points = push(&mut session, &mut t)?;
        let (c0, b0) = crate::alloc::large_allocations();
        let t0 = std::time::Instant::now();
        all.push(session.segment()?.timings);
        segment_s += t0.elapsed().as_secs_f64();
        let (c1, b1) = crate::alloc::large_allocations();
        allocs.push(((c1 - c0) as f64, (b1 - b0) as f64 / (1 << 20) as f64));
    }
    let fps = iterations as f64 / segment_s;
    let parallel_fps = (args.sessions > 1)
        .then(|| parallel_sessions(&model, &drive, args, iterations))
        .transpose()?;
    if let Some(dir) = &args.dump {
        dump(dir, &model, &session.input())?;
    }
    let m = |f: fn(&Timings) -> f64| median(all.iter().map(f).collect());
    Ok(Row {
        preset: cfg.name.clone(),
        large_allocs: median(allocs.iter().map(|a| a.0).collect()),
        large_alloc_mb: median(allocs.iter().map(|a| a.1).collect()),
        frames_allocating: allocs.iter().filter(|a| a.0 > 0.0).count(),
        large_alloc_mb_total: allocs.iter().map(|a| a.1).sum(),
        fps,
        parallel_fps,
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
    // Each model is built just before it is timed, so that a preset's peak RSS does not
    // include the models timed after it.
    let load = |name: &str| -> osis::Result<Arc<Model>> {
        Ok(Arc::new(match &args.weights {
            Some(path) => Model::load(path)?,
            None => Model::from_weights(&Weights::random(&ModelConfig::preset(name)?, 0)?)?,
        }))
    };
    let names: Vec<&str> = match (&args.weights, args.preset.as_str()) {
        (Some(_), _) => vec!["weights"],
        (None, "all") => vec!["default", "paper"],
        (None, one) => vec![one],
    };
    let threads = match args.threads {
        0 => rayon::current_num_threads(),
        n => n,
    };
    let mut rows = Vec::new();
    for name in names {
        let model = load(name)?;
        let iterations = args
            .iterations
            .unwrap_or(if model.config().name == "paper" {
                3
            } else {
                10
            })
            .max(1);
        if args.convs {
            bench_convs(&model, iterations, args.threads)?;
        } else {
            rows.push(bench_model(model, &args, iterations)?);
        }
    }
    if args.convs {
        return Ok(());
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
        print!(
            "{}: {:.0} blocks ≥ 1 MiB ({:.1} MiB) allocated per frame (the median; {} of {} \
             frames grew a buffer, {:.1} MiB in all); {:.1} frames/s",
            r.preset,
            r.large_allocs,
            r.large_alloc_mb,
            r.frames_allocating,
            r.iterations,
            r.large_alloc_mb_total,
            r.fps
        );
        match r.parallel_fps {
            Some((n, fps)) => println!("; {n} sessions at once: {fps:.1} frames/s together"),
            None => println!(),
        }
    }
    for r in &rows {
        let t = r.median;
        println!(
            "{}",
            serde_json::json!({
                "preset": r.preset, "points": r.points, "sweeps": r.sweeps, "threads": threads,
                "iterations": r.iterations,
                "voxelize_ms": t.voxelize_ms, "network_ms": t.network_ms, "decode_ms": t.decode_ms,
                "associate_ms": t.associate_ms, "cluster_ms": t.cluster_ms, "total_ms": t.total_ms,
                "peak_rss_mb": r.peak_rss_mb, "large_allocs_per_frame": r.large_allocs,
                "large_alloc_mb_per_frame": r.large_alloc_mb,
                "frames_allocating": r.frames_allocating,
                "large_alloc_mb_total": r.large_alloc_mb_total, "fps": r.fps,
                "sessions": r.parallel_fps.map_or(1, |p| p.0),
                "parallel_fps": r.parallel_fps.map(|p| p.1),
            })
        );
    }
    Ok(())
}

fn write_f32(path: &std::path::Path, v: &[f32]) -> osis::Result<()> {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, bytes).map_err(|source| osis::Error::Io {
        path: path.into(),
        source,
    })
}

/// The BEV input and the network's outputs for it.
fn dump(dir: &std::path::Path, model: &Model, input: &[f32]) -> osis::Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| osis::Error::Io {
        path: dir.into(),
        source,
    })?;
    let out = model.forward(input)?;
    write_f32(&dir.join("input.f32"), input)?;
    write_f32(&dir.join("detection.f32"), &out.detection)?;
    write_f32(&dir.join("point.f32"), &out.point)?;
    write_f32(&dir.join("thing.f32"), &out.thing)?;
    write_f32(&dir.join("stuff.f32"), &out.stuff)?;
    write_f32(&dir.join("unknown.f32"), &[out.unknown])?;
    Ok(())
}

/// Median milliseconds of `iterations` runs of `f` after one warm-up.
fn time_ms(iterations: usize, mut f: impl FnMut() -> osis::Result<()>) -> osis::Result<f64> {
    f()?;
    let mut v = Vec::with_capacity(iterations);
    for _ in 0..iterations {
        let t = std::time::Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(v))
}

/// Every distinct convolution of the network: ours (fused bias + ReLU) against candle's conv
/// followed by the same bias and ReLU.
fn bench_convs(model: &Model, iterations: usize, threads: usize) -> osis::Result<()> {
    use candle_core::{Device, Tensor};
    use osis::network::conv::FusedConv;
    let run = || -> osis::Result<()> {
        let mut calls = model.conv_calls()?;
        calls.dedup();
        let mut seen = std::collections::HashSet::new();
        calls.retain(|c| {
            seen.insert((
                c.shape.cin,
                c.shape.cout,
                c.shape.kernel,
                c.shape.stride,
                c.h,
                c.w,
            ))
        });
        let preset = &model.config().name;
        println!(
            "{:<8} {:>5} {:>5} {:>2} {:>2} {:>11} | {:>7} | {:>9} {:>7} | {:>9} {:>7} | {:>6}",
            "preset",
            "cin",
            "cout",
            "k",
            "s",
            "input",
            "GFLOP",
            "ours ms",
            "GFLOP/s",
            "candle ms",
            "GFLOP/s",
            "ratio"
        );
        let mut rng = osis::rng::SplitMix64::new(7);
        let mut rand =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect() };
        let dev = Device::Cpu;
        for c in calls {
            let s = c.shape;
            let t = |e: candle_core::Error| osis::Error::from(e);
            let x =
                Tensor::from_vec(rand(s.cin * c.h * c.w), (1, s.cin, c.h, c.w), &dev).map_err(t)?;
            let w = Tensor::from_vec(
                rand(s.cout * s.cin * s.kernel * s.kernel),
                (s.cout, s.cin, s.kernel, s.kernel),
                &dev,
            )
            .map_err(t)?;
            let b = Tensor::from_vec(rand(s.cout), s.cout, &dev).map_err(t)?;
            let fused = FusedConv::new(s, &w, Some(&b))
                .map_err(t)?
                .expect("the network's shapes are covered");
            // As the network runs it: into an output buffer reused from call to call (a new
            // 128 MB output of `paper`'s 128 → 512 cost a fifth of the call in page faults).
            let input = x
                .flatten_all()
                .and_then(|v| v.to_vec1::<f32>())
                .map_err(t)?;
            let mut out = Vec::new();
            let ours = time_ms(iterations, || {
                fused
                    .run_into(&input, (1, s.cin, c.h, c.w), None, true, &mut out)
                    .map_err(t)?;
                Ok(())
            })?;
            let b4 = b.reshape((1, s.cout, 1, 1)).map_err(t)?;
            let reference = time_ms(iterations.min(5), || {
                x.conv2d(&w, s.pad, s.stride, 1, 1)
                    .and_then(|y| y.broadcast_add(&b4))
                    .and_then(|y| y.relu())
                    .map_err(t)?;
                Ok(())
            })?;
            let (ho, wo) = s.out_hw(c.h, c.w).map_err(t)?;
            let gflop = s.flops(ho, wo) * 1e-9;
            println!(
                "{:<8} {:>5} {:>5} {:>2} {:>2} {:>11} | {:>7.3} | {:>9.2} {:>7.1} | {:>9.2} {:>7.1} | {:>6.2}",
                preset,
                s.cin,
                s.cout,
                s.kernel,
                s.stride,
                format!("{}×{}", c.h, c.w),
                gflop,
                ours,
                gflop / ours * 1e3,
                reference,
                gflop / reference * 1e3,
                ours / reference
            );
            println!(
                "{}",
                serde_json::json!({
                    "conv": {"preset": preset, "cin": s.cin, "cout": s.cout, "kernel": s.kernel,
                    "stride": s.stride, "pad": s.pad, "h": c.h, "w": c.w},
                    "gflop": gflop, "ours_ms": ours, "candle_ms": reference,
                })
            );
        }
        Ok(())
    };
    match threads {
        0 => run(),
        n => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .map_err(|e| osis::Error::Internal(e.to_string()))?
            .install(run),
    }
}
