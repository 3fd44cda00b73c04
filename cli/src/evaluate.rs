//! `osis predict` and `osis eval`.

use std::path::PathBuf;
use std::sync::Arc;

use osis::config::{Absorption, AbsorptionParts, GroundGate};
use osis::dataset::Dataset;
use osis::Model;
use osis_eval::{evaluate, predict, Method, Overrides};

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
    /// Override DBSCAN's radius over eq. (2) (methods that use the model).
    #[arg(long)]
    dbscan_eps: Option<f32>,
    /// Override DBSCAN's minimum neighbourhood of a core point (methods that use the model).
    #[arg(long)]
    dbscan_min_points: Option<usize>,
    /// Override how many of the nearest thing anchors each point is scored against (methods
    /// that use the model).
    #[arg(long)]
    k_nearest: Option<usize>,
    /// Override the rotated-box IoU above which NMS drops the lower-scored of two anchors
    /// (methods that use the model).
    #[arg(long)]
    nms_iou: Option<f32>,
    /// Override the box gate: a point competes only with those of its nearest thing anchors
    /// whose BEV box, grown by this margin (m), holds it; `off` for none, as in the paper
    /// (methods that use the model).
    #[arg(long, value_parser = parse_or_off)]
    box_margin: Option<OrOff>,
    #[command(flatten)]
    ground: GroundArgs,
    #[command(flatten)]
    absorb: AbsorbArgs,
}

/// The fragment absorption's options, shared by `predict` and `tune`.
#[derive(clap::Args)]
struct AbsorbArgs {
    /// Override the fragment absorption: a known-thing instance joins an unknown instance
    /// that has at least this many times its points and that it touches (--absorb-contact of
    /// its points within --absorb-gap); `off` for none, as in the paper (methods that use the
    /// model).
    #[arg(long, value_parser = parse_or_off)]
    absorb_ratio: Option<OrOff>,
    /// Override the fragment absorption's gap (m, 3D): how close to the unknown instance a
    /// point of the thing must come to touch it (default: the model's; needed where the
    /// model has none).
    #[arg(long)]
    absorb_gap: Option<f32>,
    /// Override the fragment absorption's contact: the share of the thing's points (0–1)
    /// that must touch the unknown instance (default: the model's, or 0).
    #[arg(long)]
    absorb_contact: Option<f32>,
}

impl AbsorbArgs {
    /// The absorption these options set over `model`'s, if they set one (Some(None): off).
    fn absorption(&self, model: Option<&Model>) -> osis::Result<Option<Option<Absorption>>> {
        let (ratio, gap, contact) = (self.absorb_ratio, self.absorb_gap, self.absorb_contact);
        if ratio.is_none() && gap.is_none() && contact.is_none() {
            return Ok(None);
        }
        let own = model.and_then(|m| m.config().inference.absorption);
        Absorption::over(own, ratio.map(|r| r.0), gap, contact)
            .map(Some)
            .map_err(|why| {
                osis::Error::InvalidArgument(
                    match why {
                        AbsorptionParts::PartsWhileOff => {
                            "--absorb-gap or --absorb-contact with --absorb-ratio off"
                        }
                        AbsorptionParts::NoRatio => {
                            "the model has no fragment absorption: give --absorb-ratio"
                        }
                        AbsorptionParts::NoGap => {
                            "the model has no fragment absorption: give --absorb-gap"
                        }
                    }
                    .into(),
                )
            })
    }
}

/// The ground gate's options, shared by `predict` and `tune`.
#[derive(clap::Args)]
struct GroundArgs {
    /// Override the ground gate: a point the association puts on a ground class but that lies
    /// more than this height (m) above the floor of such points (their second-lowest) in its
    /// 2 m ground cell competes
    /// again without the ground classes; `off` for none, as in the paper (methods that use the
    /// model).
    #[arg(long, value_parser = parse_or_off)]
    ground_height: Option<OrOff>,
    /// The ground gate's stuff classes, comma-separated (default: the model's gate's; needed
    /// where the model has none).
    #[arg(long, value_delimiter = ',')]
    ground_classes: Option<Vec<String>>,
    /// Override the ground gate's thing clearance: a point the association puts on a thing
    /// but that lies less than this height (m) above the ground gate's floor of its 2 m
    /// ground cell (in a cell without one, the lowest of the 8 around) competes again without
    /// the things; `off` for none (methods that use the model).
    #[arg(long, value_parser = parse_or_off)]
    thing_clearance: Option<OrOff>,
    /// Override the ground gate's unknown clearance: a point the association puts on U but
    /// that lies less than this height (m) above the ground gate's floor of its 2 m ground
    /// cell competes again without U and the things; `off` for none (methods that use the
    /// model).
    #[arg(long, value_parser = parse_or_off)]
    unknown_clearance: Option<OrOff>,
    /// Override the ground removal: unknown points less than this height (m) above the floor
    /// (the second-lowest point) of their 2 m square are not clustered, and only join a cluster as border points;
    /// `off` for none, as in the paper (methods that use the model).
    #[arg(long, value_parser = parse_or_off)]
    ground_removal: Option<OrOff>,
    /// Override the noise attach: an unknown point that DBSCAN leaves as noise joins the
    /// cluster of its nearest clustered point (3D) within this radius (m); `off` for none, as
    /// in the paper (methods that use the model).
    #[arg(long, value_parser = parse_or_off)]
    noise_attach: Option<OrOff>,
}

impl GroundArgs {
    /// The ground gate these options set over `model`'s, if they set one (Some(None): off).
    fn gate(&self, model: Option<&Model>) -> osis::Result<Option<Option<GroundGate>>> {
        let own = model.and_then(|m| m.config().inference.ground_gate.clone());
        let bad = |m: &str| Err(osis::Error::InvalidArgument(m.into()));
        let none = "the model has no ground gate: give --ground-height and --ground-classes";
        let clearances = (self.thing_clearance, self.unknown_clearance);
        match (self.ground_height, &self.ground_classes, clearances) {
            (None, None, (None, None)) => Ok(None),
            (Some(OrOff(None)), None, (None, None)) => Ok(Some(None)),
            (Some(OrOff(None)), _, _) => {
                bad("--ground-classes or a clearance with --ground-height off")
            }
            (h, classes, (thing, unknown)) => {
                let max_height = match (h, &own) {
                    (Some(OrOff(Some(h))), _) => h,
                    (_, Some(g)) => g.max_height,
                    _ => return bad(none),
                };
                // A clearance given, or the model's.
                let clearance = |given: Option<OrOff>, of: fn(&GroundGate) -> Option<f32>| {
                    given.map_or_else(|| own.as_ref().and_then(of), |OrOff(c)| c)
                };
                let thing_clearance = clearance(thing, |g| g.thing_clearance);
                let unknown_clearance = clearance(unknown, |g| g.unknown_clearance);
                let classes = match (classes, own) {
                    (Some(c), _) => c.clone(),
                    (None, Some(g)) => g.classes,
                    (None, None) => return bad(none),
                };
                Ok(Some(Some(GroundGate {
                    classes,
                    max_height,
                    thing_clearance,
                    unknown_clearance,
                })))
            }
        }
    }
}

/// A length (m) or ratio on the command line, or `off` (its range is checked with the rest of
/// the inference settings).
#[derive(Clone, Copy, Debug)]
struct OrOff(Option<f32>);

fn parse_or_off(s: &str) -> Result<OrOff, String> {
    if s == "off" {
        return Ok(OrOff(None));
    }
    s.parse::<f32>()
        .map(|m| OrOff(Some(m)))
        .map_err(|_| format!("expected a number or `off`, got {s:?}"))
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
    let overrides = Overrides {
        score_threshold: args.score_threshold,
        class_score_thresholds: None,
        dbscan_eps: args.dbscan_eps,
        dbscan_min_points: args.dbscan_min_points,
        k_nearest: args.k_nearest,
        nms_iou_threshold: args.nms_iou,
        thing_box_margin: args.box_margin.map(|m| m.0),
        ground_gate: args.ground.gate(model.as_deref())?,
        ground_removal: args.ground.ground_removal.map(|m| m.0),
        noise_attach: args.ground.noise_attach.map(|m| m.0),
        absorption: args.absorb.absorption(model.as_deref())?,
    };
    let r = predict(&ds, model, &method, &overrides, &args.out)?;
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

#[derive(clap::Args)]
pub struct TuneArgs {
    /// The weights to tune (left as they are).
    #[arg(long)]
    weights: PathBuf,
    /// Validation splits (repeat the option for several); their PQ is pooled.
    #[arg(long = "dataset", required = true)]
    datasets: Vec<PathBuf>,
    /// The tuned weights: the same tensors, the picked per-class τ in the config, and the
    /// table behind them in the metadata (`osis.tuning`).
    #[arg(long)]
    out: PathBuf,
    /// The τ values tried, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0.1,0.2,0.3,0.5,0.7,0.8,0.9,0.95,0.98,0.99,0.995,0.999,0.9995"
    )]
    grid: Vec<f32>,
    /// As for `osis eval`.
    #[arg(long, default_value_t = 50)]
    min_points: u64,
    /// As for `osis eval`.
    #[arg(long)]
    range: Option<f32>,
    /// Score each point against this many of its nearest thing anchors, while tuning and in
    /// the tuned weights' config (default: the weights' own k).
    #[arg(long)]
    k_nearest: Option<usize>,
    /// The box gate (as for `osis predict`), while tuning and in the tuned weights' config
    /// (default: the weights' own).
    #[arg(long, value_parser = parse_or_off)]
    box_margin: Option<OrOff>,
    /// The ground gate (as for `osis predict`), while tuning and in the tuned weights' config
    /// (default: the weights' own).
    #[command(flatten)]
    ground: GroundArgs,
    /// The fragment absorption (as for `osis predict`), while tuning and in the tuned weights'
    /// config (default: the weights' own).
    #[command(flatten)]
    absorb: AbsorbArgs,
    /// Then refine the per-class picks jointly: move one class's τ at a time over the grid
    /// while the sum over the splits of UQ + known-thing PQ + stuff PQ rises (a false
    /// detection on an unknown object costs UQ, which a class's own PQ does not see). One
    /// prediction run over every split per τ tried.
    #[arg(long)]
    joint: bool,
}

pub fn run_tune(args: TuneArgs) -> osis::Result<()> {
    let mut weights = osis::Weights::from_file(&args.weights)?;
    let model = Arc::new(Model::load(&args.weights)?);
    let datasets = args
        .datasets
        .iter()
        .map(Dataset::open)
        .collect::<osis::Result<Vec<_>>>()?;
    let work = std::env::temp_dir().join(format!("osis-tune-{}", std::process::id()));
    let fixed = Overrides {
        k_nearest: args.k_nearest,
        thing_box_margin: args.box_margin.map(|m| m.0),
        ground_gate: args.ground.gate(Some(&model))?,
        ground_removal: args.ground.ground_removal.map(|m| m.0),
        noise_attach: args.ground.noise_attach.map(|m| m.0),
        absorption: args.absorb.absorption(Some(&model))?,
        ..Overrides::default()
    };
    let report = osis_eval::tune::tune_thresholds(
        model,
        &datasets,
        &args.grid,
        args.min_points,
        args.range,
        &fixed,
        &work,
        args.joint,
        |step, kept| {
            let taus: Vec<String> = step.thresholds.iter().map(|t| t.to_string()).collect();
            eprintln!(
                "joint: τ = {} → {:.1}{}",
                taus.join(", "),
                step.sum,
                if kept { " (kept)" } else { "" }
            );
        },
    );
    // The predictions are scratch; they go whatever the outcome.
    let _ = std::fs::remove_dir_all(&work);
    let report = report?;
    println!(
        "known-thing PQ (%) at each τ, pooled over {} split(s):",
        datasets.len()
    );
    print!("{:>8}", "τ");
    for c in &report.classes {
        print!(" {c:>12}");
    }
    println!();
    for (tau, row) in report.grid.iter().zip(&report.pq) {
        print!("{tau:>8}");
        for v in row {
            print!(" {v:>12.1}");
        }
        println!();
    }
    // The best PQ of each class (where the joint refinement starts).
    let by_pq = report
        .joint
        .as_ref()
        .map_or(&report.picked, |path| &path[0].thresholds);
    for ((c, t), n) in report.classes.iter().zip(by_pq).zip(&report.instances) {
        println!("{c}: τ = {t} ({n} instances)");
    }
    if let Some(path) = &report.joint {
        println!("joint refinement (UQ + known-thing PQ + stuff PQ, summed over the splits):");
        for (i, step) in path.iter().enumerate() {
            let taus: Vec<String> = step.thresholds.iter().map(|t| t.to_string()).collect();
            let splits: Vec<String> = step.splits.iter().map(|v| format!("{v:.1}")).collect();
            println!(
                "  {} τ = {}: {:.1} ({})",
                if i == 0 { "start" } else { "moved" },
                taus.join(", "),
                step.sum,
                splits.join(" + ")
            );
        }
        for (c, t) in report.classes.iter().zip(&report.picked) {
            println!("{c}: τ = {t} (joint)");
        }
    }
    println!("k nearest thing anchors per point: {}", report.k_nearest);
    match report.thing_box_margin {
        Some(m) => println!("box gate: anchors' boxes grown by {m} m"),
        None => println!("box gate: off"),
    }
    match &report.ground_gate {
        Some(g) => {
            let from = |c: Option<f32>| {
                c.map_or("down to the ground".into(), |c| {
                    format!("from {c} m above it")
                })
            };
            println!(
                "ground gate: {} up to {} m above the ground; things {}; U {}",
                g.classes.join(", "),
                g.max_height,
                from(g.thing_clearance),
                from(g.unknown_clearance)
            )
        }
        None => println!("ground gate: off"),
    }
    match report.ground_removal {
        Some(h) => println!("ground removal: unknown points less than {h} m above the ground"),
        None => println!("ground removal: off"),
    }
    match report.noise_attach {
        Some(r) => println!("noise attach: within {r} m of a clustered point"),
        None => println!("noise attach: off"),
    }
    match report.absorption {
        Some(a) => println!(
            "fragment absorption: a thing joins an unknown instance with {}× its points that {} of its points come within {} m of",
            a.min_ratio, a.min_contact, a.max_gap
        ),
        None => println!("fragment absorption: off"),
    }
    weights.config.inference = fixed.apply(weights.config.inference.clone());
    weights.config.inference.class_score_thresholds = report.picked.clone();
    weights.config.validate()?;
    let record = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "datasets": datasets.iter().map(|d| {
            serde_json::json!({ "path": d.root.display().to_string(), "spec": d.spec() })
        }).collect::<Vec<_>>(),
        "min_points": args.min_points,
        "range": args.range,
        "report": report,
    });
    weights
        .metadata
        .insert("osis.tuning".into(), record.to_string());
    weights.save(&args.out)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
