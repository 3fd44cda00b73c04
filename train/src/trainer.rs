//! The training loop: batches of augmented samples through `Network::forward_t(x, true)`, the
//! paper's total loss L = ℓ_det + ℓ_emb (λ = 1), AdamW (no weight decay) with the learning rate
//! ×0.1 at half of the iterations, a progress line with rate and ETA, a CSV of every loss term,
//! a loss-curve PNG, periodic checkpoints and `--resume`.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, ParamsAdamW, VarBuilder, VarMap};
use osis::config::ModelConfig;
use osis::dataset::Dataset;
use osis::interp::{axis_weights_clamped, grid_coord};
use osis::network::{Network, NetworkOutput};
use osis::rng::SplitMix64;
use osis::{Error, Result, Weights};
use rayon::prelude::*;

use crate::losses;
use crate::sample::{self, Augment, PointTarget, Sample};

/// Loss terms of one step.
#[derive(Clone, Copy, Debug, Default)]
pub struct Terms {
    pub det_cls: f64,
    pub det_iou: f64,
    pub det_rot: f64,
    pub emb_ce: f64,
    pub emb_disc: f64,
}

impl Terms {
    pub fn total(&self) -> f64 {
        self.det_cls + self.det_iou + self.det_rot + self.emb_ce + self.emb_disc
    }
    pub const NAMES: [&'static str; 5] = ["det_cls", "det_iou", "det_rot", "emb_ce", "emb_disc"];
    fn values(&self) -> [f64; 5] {
        [
            self.det_cls,
            self.det_iou,
            self.det_rot,
            self.emb_ce,
            self.emb_disc,
        ]
    }
}

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub data: PathBuf,
    pub preset: String,
    pub out: PathBuf,
    pub iterations: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    pub checkpoint_every: usize,
    pub resume: Option<PathBuf>,
    /// Points per sample for the embedding losses.
    pub max_points: usize,
    /// Share of that budget kept for points whose target is U (unknown objects and other
    /// background are a few per cent of a sweep); 0: they share the rest with stuff.
    pub unknown_share: f64,
    /// Share of the U points drawn first among the hard ones ([`crate::sample::Sample::hard`]).
    pub hard_unknown_share: f64,
    /// Repeat-factor sampling threshold ([`sample::repeat_factors`]); 0 draws sweeps uniformly.
    pub repeat_threshold: f64,
    /// Average the positives' BCE per class, then over classes, instead of over all positives.
    pub balanced_positives: bool,
    /// Train only the tensors whose names start with this (e.g. `det_head`); the others,
    /// batch-norm statistics included, are written as they were loaded.
    pub train_only: Option<String>,
    pub augment: bool,
    /// Only use these (sequence, sweep) samples (tests: one sweep).
    pub only: Option<(String, usize)>,
    pub quiet: bool,
    /// The command line, recorded in the weights' metadata.
    pub command: String,
}

const F32: DType = DType::F32;

fn t(e: candle_core::Error) -> Error {
    Error::from(e)
}

fn gather(flat: &Tensor, idx: Vec<u32>) -> Result<Tensor> {
    let n = idx.len();
    flat.index_select(&Tensor::from_vec(idx, n, &Device::Cpu).map_err(t)?, 0)
        .map_err(t)
}

/// Sum over 2–8 interpolation corners: Σ w_k · rows[idx_k].
fn interpolate(rows: &Tensor, corners: &[(Vec<u32>, Vec<f32>)]) -> Result<Tensor> {
    let mut acc: Option<Tensor> = None;
    for (idx, w) in corners {
        let n = idx.len();
        let part = gather(rows, idx.clone())?
            .broadcast_mul(&Tensor::from_vec(w.clone(), (n, 1), &Device::Cpu).map_err(t)?)
            .map_err(t)?;
        acc = Some(match acc {
            Some(a) => (a + part).map_err(t)?,
            None => part,
        });
    }
    Ok(acc.expect("at least one corner"))
}

/// Bilinear corners of metric BEV positions on the feature grid.
fn bilinear(cfg: &ModelConfig, xy: &[[f32; 2]]) -> Vec<(Vec<u32>, Vec<f32>)> {
    let (h, w) = cfg.feature_hw();
    let cell = cfg.feature_cell();
    let mut out = vec![(Vec::new(), Vec::new()); 4];
    for p in xy {
        let xs = axis_weights_clamped(grid_coord(p[0], cfg.roi.x[0], cell), w);
        let ys = axis_weights_clamped(grid_coord(p[1], cfg.roi.y[0], cell), h);
        for (k, ((yi, wy), (xi, wx))) in ys
            .iter()
            .flat_map(|y| xs.iter().map(move |x| (*y, *x)))
            .enumerate()
        {
            out[k].0.push((yi * w + xi) as u32);
            out[k].1.push(wy * wx);
        }
    }
    out
}

/// Trilinear corners of points on the (Z, h, w) point-branch grid, rows indexed z·h·w + y·w + x.
fn trilinear(cfg: &ModelConfig, pts: &[[f32; 3]]) -> Vec<(Vec<u32>, Vec<f32>)> {
    let (h, w) = cfg.feature_hw();
    let z = cfg.z_bins;
    let cell = cfg.feature_cell();
    let mut out = vec![(Vec::new(), Vec::new()); 8];
    for p in pts {
        let xs = axis_weights_clamped(grid_coord(p[0], cfg.roi.x[0], cell), w);
        let ys = axis_weights_clamped(grid_coord(p[1], cfg.roi.y[0], cell), h);
        let zs = axis_weights_clamped(grid_coord(p[2], cfg.roi.z[0], cfg.z_step()), z);
        let mut k = 0;
        for (zi, wz) in zs {
            for (yi, wy) in ys {
                for (xi, wx) in xs {
                    out[k].0.push(((zi * h + yi) * w + xi) as u32);
                    out[k].1.push(wz * wy * wx);
                    k += 1;
                }
            }
        }
    }
    out
}

/// The loss terms of sample `b` of a batch's network output.
/// How many points of a sample the embedding losses see, and which.
#[derive(Clone, Copy, Debug)]
pub struct PointBudget {
    pub max_points: usize,
    /// Share kept for U targets (see [`TrainOptions::unknown_share`]).
    pub unknown_share: f64,
    /// Share of those drawn first among the hard U targets.
    pub hard_unknown_share: f64,
}

pub fn sample_loss(
    cfg: &ModelConfig,
    out: &NetworkOutput,
    b: usize,
    s: &Sample,
    budget: &PointBudget,
    balanced_positives: bool,
    rng: &mut SplitMix64,
) -> Result<(Tensor, Terms)> {
    let (h, w) = cfg.feature_hw();
    let hw = h * w;
    let f = cfg.embedding_dim;
    let nt = cfg.num_things();
    let dev = Device::Cpu;
    let zero = Tensor::zeros((), F32, &dev).map_err(t)?;
    // Detection.
    let det = out.detection.get(b).map_err(t)?.flatten_all().map_err(t)?;
    let at = |class: usize, j: usize, pix: usize| ((class * 7 + j) * hw + pix) as u32;
    let pos_logits = gather(
        &det,
        s.positives
            .iter()
            .map(|p| at(p.class, 0, p.pixel))
            .collect(),
    )?;
    let neg_idx: Vec<u32> = (0..nt)
        .flat_map(|c| {
            s.negatives[c]
                .iter()
                .enumerate()
                .filter(|(_, n)| **n)
                .map(move |(pix, _)| at(c, 0, pix))
        })
        .collect();
    let k = (3 * s.positives.len()).max(64);
    let neg_logits = gather(&det, neg_idx)?;
    // The positives are sorted by class.
    let groups: Vec<usize> = if balanced_positives {
        (0..nt)
            .map(|c| s.positives.iter().filter(|p| p.class == c).count())
            .collect()
    } else {
        vec![s.positives.len()]
    };
    let det_cls = losses::bce_ohnm(&pos_logits, &groups, &neg_logits, k).map_err(t)?;
    let (det_iou, det_rot) = if s.positives.is_empty() {
        (zero.clone(), zero.clone())
    } else {
        let p = s.positives.len();
        let col = |j: usize| {
            gather(
                &det,
                s.positives
                    .iter()
                    .map(|q| at(q.class, j, q.pixel))
                    .collect(),
            )
        };
        let cols: Vec<Tensor> = (1..7).map(col).collect::<Result<_>>()?;
        let pred4 = Tensor::stack(&cols[..4], 1).map_err(t)?;
        let rot = Tensor::stack(&cols[4..], 1).map_err(t)?;
        let tg: Vec<f32> = s.positives.iter().flat_map(|q| q.target).collect();
        let tg = Tensor::from_vec(tg, (p, 6), &dev).map_err(t)?;
        let yaw = Tensor::from_vec(
            s.positives.iter().map(|q| q.yaw).collect::<Vec<_>>(),
            p,
            &dev,
        )
        .map_err(t)?;
        (
            losses::iou_loss(&pred4, &tg.narrow(1, 0, 4).map_err(t)?, &yaw).map_err(t)?,
            losses::smooth_l1(&rot, &tg.narrow(1, 4, 2).map_err(t)?).map_err(t)?,
        )
    };
    // Embedding: a subsample of points, every thing point first (up to half the budget).
    let mut things: Vec<usize> = (0..s.points.len())
        .filter(|&i| matches!(s.targets[i], PointTarget::Thing(_)))
        .collect();
    let mut others: Vec<usize> = (0..s.points.len())
        .filter(|&i| !matches!(s.targets[i], PointTarget::Thing(_)))
        .collect();
    for v in [&mut things, &mut others] {
        for i in (1..v.len()).rev() {
            v.swap(i, rng.below(i + 1));
        }
    }
    let max_points = budget.max_points;
    things.truncate(max_points / 2);
    if budget.unknown_share > 0.0 {
        // Unknown-target points first, up to their share (the hard ones first, up to theirs);
        // stuff fills what is left.
        let reserved =
            ((max_points as f64 * budget.unknown_share) as usize).min(max_points - things.len());
        let (unknown, stuff): (Vec<usize>, Vec<usize>) = others
            .into_iter()
            .partition(|&i| s.targets[i] == PointTarget::Unknown);
        let (hard, easy): (Vec<usize>, Vec<usize>) = unknown.into_iter().partition(|&i| s.hard[i]);
        let first = ((reserved as f64 * budget.hard_unknown_share) as usize).min(hard.len());
        let unknown: Vec<usize> = hard[..first]
            .iter()
            .chain(easy.iter().chain(&hard[first..]).take(reserved - first))
            .copied()
            .collect();
        let rest = max_points - things.len() - unknown.len();
        others = unknown
            .into_iter()
            .chain(stuff.into_iter().take(rest))
            .collect();
    } else {
        others.truncate(max_points - things.len());
    }
    let chosen: Vec<usize> = things.into_iter().chain(others).collect();
    let (emb_ce, emb_disc) = if chosen.is_empty() {
        (zero.clone(), zero.clone())
    } else {
        let pts: Vec<[f32; 3]> = chosen.iter().map(|&i| s.points[i]).collect();
        let point = out.embedding.point.get(b).map_err(t)?; // (F·Z, h, w), channel z·F + f
        let rows = point
            .reshape((cfg.z_bins, f, hw))
            .and_then(|x| x.transpose(1, 2))
            .and_then(|x| x.contiguous())
            .and_then(|x| x.reshape((cfg.z_bins * hw, f)))
            .map_err(t)?;
        let phi = interpolate(&rows, &trilinear(cfg, &pts))?;
        let thing_rows = out
            .embedding
            .thing
            .get(b)
            .and_then(|x| x.reshape((f + 1, hw)))
            .and_then(|x| x.t())
            .and_then(|x| x.contiguous())
            .map_err(t)?;
        let stuff = out.embedding.stuff.get(b).map_err(t)?; // (S, F+1)
        let protos = if s.objects.is_empty() {
            stuff
        } else {
            let centers: Vec<[f32; 2]> = s.objects.iter().map(|o| o.center).collect();
            Tensor::cat(
                &[interpolate(&thing_rows, &bilinear(cfg, &centers))?, stuff],
                0,
            )
            .map_err(t)?
        };
        let kk = s.objects.len();
        let mu = protos.narrow(1, 0, f).map_err(t)?;
        let lv = protos
            .narrow(1, f, 1)
            .and_then(|x| x.squeeze(1))
            .map_err(t)?;
        let scores =
            losses::association_scores(&phi, &mu, &lv, &out.embedding.unknown).map_err(t)?;
        let unknown_col = protos.dim(0).map_err(t)?;
        let targets: Vec<u32> = chosen
            .iter()
            .map(|&i| match s.targets[i] {
                PointTarget::Thing(o) => o as u32,
                PointTarget::Stuff(k) => (kk + k) as u32,
                PointTarget::Unknown => unknown_col as u32,
            })
            .collect();
        let n = targets.len();
        let ce = losses::prototype_ce(&scores, &Tensor::from_vec(targets, n, &dev).map_err(t)?)
            .map_err(t)?;
        let mut groups = vec![Vec::new(); kk];
        for (row, &i) in chosen.iter().enumerate() {
            if let PointTarget::Thing(o) = s.targets[i] {
                groups[o].push(row as u32);
            }
        }
        (
            ce,
            losses::discriminative(&phi, &groups, 0.5, 1.5, 0.001).map_err(t)?,
        )
    };
    let scalar = |x: &Tensor| -> Result<f64> {
        x.to_dtype(DType::F64)
            .and_then(|v| v.to_scalar::<f64>())
            .map_err(t)
    };
    let terms = Terms {
        det_cls: scalar(&det_cls)?,
        det_iou: scalar(&det_iou)?,
        det_rot: scalar(&det_rot)?,
        emb_ce: scalar(&emb_ce)?,
        emb_disc: scalar(&emb_disc)?,
    };
    let total = (((((det_cls + det_iou).map_err(t)? + det_rot).map_err(t)? + emb_ce)
        .map_err(t)?)
        + emb_disc)
        .map_err(t)?;
    Ok((total, terms))
}

/// Copy `weights` into the variables of `varmap` (names and shapes already validated).
fn assign(varmap: &VarMap, weights: &Weights) -> Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    for (name, var) in data.iter() {
        let w = weights
            .tensors
            .get(name)
            .ok_or_else(|| Error::BadWeights(format!("missing tensor `{name}`")))?;
        var.set(w).map_err(t)?;
    }
    Ok(())
}

/// The varmap's tensors as weights; with `frozen` = (prefix, loaded weights), the tensors whose
/// names do not start with the prefix are the loaded ones (training mode moved their batch-norm
/// statistics).
fn snapshot(
    varmap: &VarMap,
    cfg: &ModelConfig,
    meta: Vec<(&str, String)>,
    frozen: Option<(&str, &Weights)>,
) -> Weights {
    let tensors = varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(k, v)| {
            let kept = frozen
                .filter(|(prefix, _)| !k.starts_with(prefix))
                .and_then(|(_, w)| w.tensors.get(k));
            let t = kept.unwrap_or_else(|| v.as_tensor());
            (k.clone(), t.copy().expect("copy"))
        })
        .collect();
    Weights::with_metadata(
        cfg.clone(),
        tensors,
        meta.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
    )
}

/// What a run did.
#[derive(Debug, Default)]
pub struct TrainReport {
    pub steps: usize,
    pub seconds: f64,
    pub first: Terms,
    pub last: Terms,
    /// Mean total loss over the first and the last 10 % of the steps.
    pub first_mean: f64,
    pub last_mean: f64,
}

pub fn train(o: &TrainOptions) -> Result<TrainReport> {
    let ds = Dataset::open(&o.data)?;
    let (init, start_step) = match &o.resume {
        Some(p) => {
            let w = Weights::from_file(p)?;
            let step = w
                .metadata
                .get("osis.train.step")
                .and_then(|s| s.parse().ok())
                .unwrap_or(0);
            (w, step)
        }
        None => {
            // Start from `osis init`'s weights with the heads' output convolutions scaled
            // down, so that the first embeddings and prototypes are small (a stable start for
            // the prototype cross-entropy, as detectors do for their last layers).
            let mut w = Weights::random(&ModelConfig::preset(&o.preset)?, o.seed)?;
            for name in [
                "det_head.out.weight",
                "emb_head.point.weight",
                "emb_head.thing.weight",
                "emb_head.stuff.weight",
            ] {
                let scaled = (&w.tensors[name] * 0.1).map_err(t)?;
                w.tensors.insert(name.to_string(), scaled);
            }
            (w, 0)
        }
    };
    // What came before a resumed run (its own record, kept whole), and what the data is (the
    // first lines of a Sim4D split's README name its seed and size).
    let resumed_from: Option<serde_json::Value> = init
        .metadata
        .get("osis.training")
        .and_then(|t| serde_json::from_str(t).ok())
        .filter(|_| o.resume.is_some());
    let data_spec = ds.spec();
    let cfg = init.config.clone();
    let varmap = VarMap::new();
    let net =
        Network::load(VarBuilder::from_varmap(&varmap, F32, &Device::Cpu), &cfg).map_err(t)?;
    assign(&varmap, &init)?;
    let params = ParamsAdamW {
        lr: o.lr,
        weight_decay: 0.0,
        ..Default::default()
    };
    let vars = match &o.train_only {
        None => varmap.all_vars(),
        Some(prefix) => {
            let data = varmap.data().lock().expect("varmap lock");
            let vars: Vec<_> = data
                .iter()
                .filter(|(k, _)| k.starts_with(prefix.as_str()))
                .map(|(_, v)| v.clone())
                .collect();
            if vars.is_empty() {
                let mut tops: Vec<&str> = data.keys().filter_map(|k| k.split('.').next()).collect();
                tops.sort_unstable();
                tops.dedup();
                return Err(Error::InvalidArgument(format!(
                    "--train-only {prefix:?}: no tensor's name starts with it (the network's \
                     are under {})",
                    tops.join(", ")
                )));
            }
            vars
        }
    };
    let mut opt = candle_nn::AdamW::new(vars, params).map_err(t)?;
    let mut items: Vec<(String, usize)> = Vec::new();
    for seq in &ds.sequences {
        for i in 0..ds.num_frames(seq)? {
            items.push((seq.clone(), i));
        }
    }
    if let Some(one) = &o.only {
        items.retain(|x| x == one);
    }
    if items.is_empty() {
        return Err(Error::InvalidArgument("no training samples".into()));
    }
    // With repeat factors, sweeps are drawn in proportion to them (cumulative sums, searched);
    // without, uniformly (the same draws as runs before the option existed).
    let cumulative: Option<Vec<f64>> = if o.repeat_threshold > 0.0 {
        let presence = items
            .iter()
            .map(|(s, i)| sample::thing_presence(&cfg, &ds, s, *i))
            .collect::<Result<Vec<_>>>()?;
        let factors = sample::repeat_factors(&presence, o.repeat_threshold);
        Some(
            factors
                .iter()
                .scan(0.0, |acc, f| {
                    *acc += f;
                    Some(*acc)
                })
                .collect(),
        )
    } else {
        None
    };
    let draw = |rng: &mut SplitMix64| -> usize {
        match &cumulative {
            Some(c) => {
                let u = rng.unit() * c[c.len() - 1];
                c.partition_point(|&x| x <= u).min(items.len() - 1)
            }
            None => rng.below(items.len()),
        }
    };
    if start_step >= o.iterations {
        return Err(Error::InvalidArgument(format!(
            "the checkpoint is at step {start_step}: --iterations {} leaves nothing to train (it counts from step 0)",
            o.iterations
        )));
    }
    let log_path = o.out.with_extension("csv");
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| Error::Io {
            path: log_path.clone(),
            source: e,
        })?;
    // A new log gets the header (also when a resumed run writes to a new OUT).
    let empty = log.metadata().map(|m| m.len() == 0).unwrap_or(true);
    if empty {
        writeln!(log, "step,lr,total,{},seconds", Terms::NAMES.join(",")).map_err(|e| {
            Error::Io {
                path: log_path.clone(),
                source: e,
            }
        })?;
    }
    let started = Instant::now();
    let mut report = TrainReport::default();
    let mut history: Vec<Terms> = Vec::new();
    let budget = PointBudget {
        max_points: o.max_points,
        unknown_share: o.unknown_share,
        hard_unknown_share: o.hard_unknown_share,
    };
    for step in start_step..o.iterations {
        let decay = if step >= o.iterations / 2 { 0.1 } else { 1.0 };
        opt.set_learning_rate(o.lr * decay);
        let mut rng = SplitMix64::derive(o.seed, &format!("step/{step}"));
        let picks: Vec<(String, usize, u64)> = (0..o.batch)
            .map(|_| {
                let (s, i) = items[draw(&mut rng)].clone();
                (s, i, rng.next_u64())
            })
            .collect();
        let samples: Vec<Sample> = picks
            .par_iter()
            .map(|(s, i, seed)| {
                let mut r = SplitMix64::new(*seed);
                let aug = if o.augment {
                    Augment::random(&mut r)
                } else {
                    Augment::none()
                };
                sample::build(&cfg, &ds, s, *i, aug, &mut r)
            })
            .collect::<Result<_>>()?;
        let input: Vec<f32> = samples
            .iter()
            .flat_map(|s| s.input.iter().copied())
            .collect();
        let x = Tensor::from_vec(
            input,
            (o.batch, cfg.input_channels(), cfg.grid_h(), cfg.grid_w()),
            &Device::Cpu,
        )
        .map_err(t)?;
        let out = net.forward_t(&x, true).map_err(t)?;
        let mut total: Option<Tensor> = None;
        let mut terms = Terms::default();
        for (b, s) in samples.iter().enumerate() {
            let (l, tm) = sample_loss(&cfg, &out, b, s, &budget, o.balanced_positives, &mut rng)?;
            total = Some(match total {
                Some(a) => (a + l).map_err(t)?,
                None => l,
            });
            for (acc, v) in [
                &mut terms.det_cls,
                &mut terms.det_iou,
                &mut terms.det_rot,
                &mut terms.emb_ce,
                &mut terms.emb_disc,
            ]
            .into_iter()
            .zip(tm.values())
            {
                *acc += v / o.batch as f64;
            }
        }
        let loss = (total.expect("batch ≥ 1") / o.batch as f64).map_err(t)?;
        if !terms.total().is_finite() {
            return Err(Error::Internal(format!(
                "loss is not finite at step {step}: {terms:?}"
            )));
        }
        opt.backward_step(&loss).map_err(t)?;
        let secs = started.elapsed().as_secs_f64();
        writeln!(
            log,
            "{step},{},{:.6},{},{secs:.1}",
            o.lr * decay,
            terms.total(),
            terms.values().map(|v| format!("{v:.6}")).join(",")
        )
        .map_err(|e| Error::Io {
            path: log_path.clone(),
            source: e,
        })?;
        history.push(terms);
        if step == start_step {
            report.first = terms;
        }
        report.last = terms;
        report.steps += 1;
        if !o.quiet {
            let done = step + 1 - start_step;
            let rate = done as f64 / secs;
            let eta = (o.iterations - step - 1) as f64 / rate;
            let bar = (30 * (step + 1) / o.iterations).min(30);
            eprint!(
                "\r[{}{}] {}/{} {:.2} it/s ETA {:.0} min  loss {:.3} (cls {:.3} iou {:.3} rot {:.3} ce {:.3} disc {:.3})  ",
                "#".repeat(bar), ".".repeat(30 - bar), step + 1, o.iterations, rate, eta / 60.0, terms.total(),
                terms.det_cls, terms.det_iou, terms.det_rot, terms.emb_ce, terms.emb_disc
            );
        }
        let last = step + 1 == o.iterations;
        if last || (o.checkpoint_every > 0 && (step + 1) % o.checkpoint_every == 0) {
            let meta = vec![
                ("osis.train.step", (step + 1).to_string()),
                ("osis.training", serde_json::json!({
                    "command": o.command, "data": o.data.display().to_string(), "samples": items.len(),
                    "iterations": o.iterations, "batch": o.batch, "lr": o.lr, "seed": o.seed,
                    "steps_done": step + 1, "seconds_this_run": secs,
                    "unknown_share": o.unknown_share, "hard_unknown_share": o.hard_unknown_share,
                    "repeat_threshold": o.repeat_threshold, "balanced_positives": o.balanced_positives,
                    "train_only": o.train_only, "data_spec": data_spec,
                    "resumed_from": resumed_from,
                    "final_losses": Terms::NAMES.iter().zip(terms.values()).map(|(k, v)| (k.to_string(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
                }).to_string()),
            ];
            let path = if last {
                o.out.clone()
            } else {
                o.out.with_extension("ckpt.safetensors")
            };
            let frozen = o.train_only.as_deref().map(|prefix| (prefix, &init));
            snapshot(&varmap, &cfg, meta, frozen).save(&path)?;
        }
    }
    if !o.quiet {
        eprintln!();
    }
    report.seconds = started.elapsed().as_secs_f64();
    let n = (history.len() / 10).max(1);
    report.first_mean = history[..n].iter().map(|t| t.total()).sum::<f64>() / n as f64;
    report.last_mean = history[history.len() - n..]
        .iter()
        .map(|t| t.total())
        .sum::<f64>()
        / n as f64;
    crate::plot::loss_curve(&log_path, &o.out.with_extension("png"))?;
    Ok(report)
}
