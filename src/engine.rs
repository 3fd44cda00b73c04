//! The pipeline in data-flow order: history → BEV → network → decode → associate → cluster →
//! fragments → result. A [`Model`] is loaded once and shared (Send + Sync); each sensor stream
//! has its own [`Session`] with its sweep history.

use std::path::Path;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

use crate::associate::{associate, Assignment, Association, BoxGate, GroundCheck, ThingSet};
use crate::attach::NoiseAttach;
use crate::bev;
use crate::cluster::{Dbscan, NOISE};
use crate::config::{ClassKind, InferenceConfig, ModelConfig};
use crate::decode::{self, Anchor, Prototype};
use crate::error::{Error, Result};
use crate::fragments;
use crate::ground::{Floor, GroundGrid};
use crate::lanes::{prefetch, PREFETCH_AHEAD};
use crate::network::{Network, Workspace};
use crate::result::{
    centroid_and_height, fit_box, Box3, Instance, Segmentation, Timings, CLASS_IGNORED,
    CLASS_UNKNOWN,
};
use crate::sweep::{History, PushReport, Sweep};
use crate::weights::Weights;

/// A loaded, validated model with batch-norm folded: immutable, shareable across threads.
#[derive(Debug)]
pub struct Model {
    config: ModelConfig,
    network: Network,
    metadata: std::collections::HashMap<String, String>,
}

impl Model {
    /// Load a weights file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_weights(&Weights::from_file(path)?)
    }

    /// Load from a safetensors buffer in memory.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        Self::from_weights(&Weights::from_bytes(bytes)?)
    }

    pub fn from_weights(w: &Weights) -> Result<Self> {
        Ok(Self {
            config: w.config.clone(),
            network: w.network()?.fold()?,
            metadata: w.metadata.clone(),
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The convolutions one forward pass runs (shape and input size), in order.
    pub fn conv_calls(&self) -> Result<Vec<crate::network::conv::ConvCall>> {
        let zeros = vec![0.0; bev::input_len(&self.config)];
        let (out, calls) = crate::network::conv::record(|| self.forward(&zeros));
        out?;
        Ok(calls)
    }

    /// The weights file's metadata (format version, config, training record, ...).
    pub fn metadata(&self) -> &std::collections::HashMap<String, String> {
        &self.metadata
    }

    /// Name of a known class index, `"unknown"` or `"ignored"`; `None` for other ids.
    pub fn class_name(&self, class_id: i32) -> Option<&str> {
        match class_id {
            CLASS_UNKNOWN => Some("unknown"),
            CLASS_IGNORED => Some("ignored"),
            i if i >= 0 => self.config.classes.get(i as usize).map(|c| c.name.as_str()),
            _ => None,
        }
    }

    /// Run the network on a BEV input of shape (T·Z, H, W) (see [`crate::bev`]).
    pub fn forward(&self, input: &[f32]) -> Result<NetworkOutputs> {
        let mut ws = Workspace::default();
        self.forward_into(input, &mut ws)?;
        Ok(NetworkOutputs {
            detection: ws.detection,
            point: ws.point,
            thing: ws.thing,
            stuff: ws.stuff,
            unknown: ws.unknown,
        })
    }

    /// [`Self::forward`] into `ws`, whose buffers are reused: a stream allocates them once.
    pub fn forward_into(&self, input: &[f32], ws: &mut Workspace) -> Result<()> {
        let c = &self.config;
        if input.len() != bev::input_len(c) {
            return Err(Error::InvalidArgument(format!(
                "network input has {} values, this model takes {} × {} × {} = {}",
                input.len(),
                c.input_channels(),
                c.grid_h(),
                c.grid_w(),
                bev::input_len(c)
            )));
        }
        self.run_planes(input, c.grid_h() * c.grid_w(), ws)
    }

    /// [`Self::forward_into`] of a stream's [`bev::Bev`], as it lays its planes out.
    fn forward_bev(&self, bev: &bev::Bev, ws: &mut Workspace) -> Result<()> {
        self.run_planes(bev.input(), bev.plane(), ws)
    }

    /// The network on an input of this model's size whose planes lie `plane` floats apart.
    fn run_planes(&self, input: &[f32], plane: usize, ws: &mut Workspace) -> Result<()> {
        let c = &self.config;
        let dims = (1, c.input_channels(), c.grid_h(), c.grid_w());
        Ok(self.network.run(input, dims, plane, ws)?)
    }
}

/// The network's outputs for one input, flattened row-major.
#[derive(Clone, Debug)]
pub struct NetworkOutputs {
    /// (7·things, h, w): α, dx, dy, log w, log l, sin 2θ, cos 2θ per thing class.
    pub detection: Vec<f32>,
    /// (F·Z, h, w): the point branch, channel `z·F + f`.
    pub point: Vec<f32>,
    /// (F + 1, h, w): thing prototypes μ then log σ².
    pub thing: Vec<f32>,
    /// (S, F + 1): stuff prototypes.
    pub stuff: Vec<f32>,
    /// The learned unknown score U.
    pub unknown: f32,
}

/// What `segment` computes per point, kept from frame to frame so that a steady stream does not
/// reallocate it.
#[derive(Debug, Default)]
struct Frame {
    /// Newest-sweep points inside the region, and their index in the pushed sweep.
    pts: Vec<[f32; 3]>,
    idx: Vec<u32>,
    /// How many entries of each chunk of [`CHUNK`] a filter on the pool kept (the newest sweep's
    /// points inside the region, then the unknown points).
    kept: Vec<usize>,
    /// φ of every point (N × F).
    emb: Vec<f32>,
    assoc: Vec<Association>,
    /// The ground gate's mark of each point (see [`GroundCheck::marks`]).
    ground_marks: Vec<AtomicU64>,
    /// The ground under the region's points, for the ground removal.
    floor: Floor,
    /// Indices (into `pts`) of the unknown points (those DBSCAN clusters, then those the
    /// ground removal lets only join a cluster) and their eq. (2) features.
    unknown: Vec<u32>,
    /// The filter that finds them, a chunk of `pts` at a time on the pool: at each chunk's
    /// start, its unknown points to cluster (`scan[0]`) and the ground removal's (`scan[1]`);
    /// and how many of the latter each chunk kept (`kept` counts the former). Never cut, so
    /// that a frame does not fill again what the last one cut off (closed up in place and cut,
    /// the step took 0.78 ms against 0.64, both in one process, frame by frame in turn).
    scan: [Vec<u32>; 2],
    kept_ground: Vec<usize>,
    features: Vec<f32>,
    /// The unknown points' places, in the order of `unknown`: copied beside their features,
    /// so that the noise attach reads them in turn rather than gathers them from `pts` (its
    /// grid's gather of a Sim4D sweep's 20k clustered points took 0.5 ms from `pts`, 0.2 from
    /// here).
    unknown_xyz: Vec<[f32; 3]>,
}

/// The unknown points grouped by DBSCAN cluster, kept from frame to frame.
#[derive(Debug, Default)]
struct Clusters {
    /// Per cluster, where its members start in `members`; one extra entry closes the last.
    start: Vec<usize>,
    /// Positions (in the unknown points' order) of the clustered points, cluster after
    /// cluster.
    members: Vec<u32>,
    /// The clusters that became instances, in their order.
    kept: Vec<usize>,
}

impl Clusters {
    /// Each kept cluster's members as indices into the region's points, ascending: `unknown`
    /// maps positions to them, ascending in its first `clustered` entries and in the rest.
    fn region_members(&self, unknown: &[u32], clustered: usize) -> Vec<Vec<u32>> {
        (self.kept.iter())
            .map(|&c| {
                let m = &self.members[self.start[c]..self.start[c + 1]];
                // Positions ascend within a cluster: its DBSCAN points, then its ground ones,
                // each ascending in the region too; the two runs are merged.
                let (a, b) = m.split_at(m.partition_point(|&k| (k as usize) < clustered));
                let region = |k: &u32| unknown[*k as usize];
                let (mut a, mut b) = (
                    a.iter().map(region).peekable(),
                    b.iter().map(region).peekable(),
                );
                let mut out = Vec::with_capacity(m.len());
                while let Some(&x) = a.peek() {
                    match b.next_if(|&y| y < x) {
                        Some(y) => out.push(y),
                        None => {
                            out.push(x);
                            a.next();
                        }
                    }
                }
                out.extend(b);
                out
            })
            .collect()
    }
}

/// Entries per chunk of the filters that run on the pool.
const CHUNK: usize = 16 * 1024;

/// Close up a buffer filtered in chunks of `chunk` entries: chunk c's first `kept[c]` entries
/// move down behind the previous chunks' kept ones, and the rest is cut off.
fn close_up<T: Copy>(v: &mut Vec<T>, chunk: usize, kept: &[usize]) {
    let mut len = 0;
    for (c, &k) in kept.iter().enumerate() {
        v.copy_within(c * chunk..c * chunk + k, len);
        len += k;
    }
    v.truncate(len);
}

/// Append to `out` the first `kept[c]` entries of each chunk c (of `chunk` entries) of `src`,
/// in order.
fn append_kept<T: Copy>(src: &[T], chunk: usize, kept: &[usize], out: &mut Vec<T>) {
    for (c, &k) in kept.iter().enumerate() {
        out.extend_from_slice(&src[c * chunk..][..k]);
    }
}

/// One sensor stream: its last T sweeps and its inference parameters. Use from one thread at a
/// time; open one session per LiDAR on a shared [`Model`].
#[derive(Debug)]
pub struct Session {
    model: Arc<Model>,
    inference: InferenceConfig,
    history: History,
    /// The BEV input, reused from frame to frame.
    bev: bev::Bev,
    /// Return each point's embedding φ with the segmentation (evaluation, ablations).
    keep_embeddings: bool,
    /// DBSCAN's working memory, reused from frame to frame.
    dbscan: Dbscan,
    /// DBSCAN's clusters as member lists, reused from frame to frame.
    clusters: Clusters,
    /// The noise attach's grid, reused from frame to frame.
    attach: NoiseAttach,
    /// The per-point buffers of `segment`, reused from frame to frame.
    frame: Frame,
    /// The network's maps and outputs, reused from frame to frame.
    ws: Workspace,
    /// A pool of this session's own, or None: the process-wide rayon pool, shared by every
    /// session that has none (so parallel sessions never oversubscribe the cores).
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl Session {
    /// A session with the model's inference defaults.
    pub fn new(model: Arc<Model>) -> Self {
        let inference = model.config.inference.clone();
        Self {
            history: History::new(model.config.sweeps),
            bev: bev::Bev::default(),
            keep_embeddings: false,
            dbscan: Dbscan::default(),
            clusters: Clusters::default(),
            attach: NoiseAttach::default(),
            frame: Frame::default(),
            // The point and thing maps as (h, w, C), for their samplers, written so by their
            // 1×1 convs (see `FusedConv::run_into_hwc`).
            ws: {
                let mut ws = Workspace::default();
                ws.hwc = true;
                ws
            },
            pool: None,
            inference,
            model,
        }
    }

    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    pub fn inference(&self) -> &InferenceConfig {
        &self.inference
    }

    /// Replace the inference parameters (τ, NMS, k, β, DBSCAN); checked first, unchanged on error.
    pub fn set_inference(&mut self, inference: InferenceConfig) -> Result<()> {
        inference.validate_for(&self.model.config.classes)?;
        self.inference = inference;
        Ok(())
    }

    /// Also return every point's embedding φ in [`Segmentation::embeddings`].
    pub fn set_keep_embeddings(&mut self, on: bool) {
        self.keep_embeddings = on;
    }

    /// Run `segment` on `threads` threads of this session's own (0: the process-wide pool,
    /// whose size is the number of cores, or `RAYON_NUM_THREADS`). Unchanged on error.
    pub fn set_threads(&mut self, threads: usize) -> Result<()> {
        self.pool = match threads {
            0 => None,
            n => Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .thread_name(|i| format!("osis-{i}"))
                    .build()
                    .map_err(|e| Error::Internal(format!("cannot start {n} threads: {e}")))?,
            )),
        };
        Ok(())
    }

    /// The BEV input of the last `segment` (T·Z × H × W; empty before the first), a copy with
    /// its planes closed up.
    pub fn input(&self) -> Vec<f32> {
        self.bev.compact()
    }

    /// Threads `segment` runs on.
    pub fn threads(&self) -> usize {
        self.pool
            .as_ref()
            .map_or_else(rayon::current_num_threads, |p| p.current_num_threads())
    }

    /// Forget all sweeps (e.g. after a jump in time).
    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// Number of sweeps held (at most T).
    pub fn num_sweeps(&self) -> usize {
        self.history.len()
    }

    /// Add a sweep: `points` holds `stride` floats per point, x, y, z first, in the sensor frame;
    /// `sensor_to_world` is a row-major rigid 4×4 (None = identity). Points with NaN/Inf are
    /// dropped and counted. On error nothing changes.
    pub fn push_sweep(
        &mut self,
        points: &[f32],
        stride: usize,
        timestamp_ns: i64,
        sensor_to_world: Option<&[f64; 16]>,
    ) -> Result<PushReport> {
        let sweep = Sweep::new(points, stride, timestamp_ns, sensor_to_world)?;
        self.history.push(sweep)
    }

    /// Segment the newest sweep using the whole history.
    pub fn segment(&mut self) -> Result<Segmentation> {
        // The whole frame runs on a worker of the pool (the session's own, or the shared one,
        // which `rayon::scope` enters from outside): each parallel step then starts on the
        // thread already running, instead of waking the workers from the caller's thread, and
        // callers segmenting side by side wait rather than run serial steps beside the workers.
        match self.pool.clone() {
            Some(pool) => pool.install(|| self.segment_here()),
            None => rayon::scope(|_| self.segment_here()),
        }
    }

    fn segment_here(&mut self) -> Result<Segmentation> {
        let t_start = Instant::now();
        let model = Arc::clone(&self.model);
        let cfg = &model.config;
        let inf = &self.inference;
        let newest = self.history.newest().ok_or(Error::NoSweep)?;

        // 1. History → BEV input.
        let frames = self.history.to_newest_frame();
        let sweeps: Vec<(&[[f32; 3]], _)> = frames
            .iter()
            .map(|(s, pose)| (s.points.as_slice(), *pose))
            .collect();
        self.bev.fill(cfg, &sweeps);
        let t_vox = Instant::now();

        // 2. Network.
        model.forward_bev(&self.bev, &mut self.ws)?;
        let raw = &self.ws;
        let t_net = Instant::now();

        // 3. Decode: anchors → NMS → thing prototypes; stuff prototypes; point embeddings.
        let f = cfg.embedding_dim;
        let candidates = decode::anchors(
            cfg,
            &raw.detection,
            &inf.thresholds(cfg.num_things()),
            inf.max_anchors,
        );
        let num_anchors = candidates.len();
        let anchors = decode::nms(candidates, inf.nms_iou_threshold);
        // The thing and point maps come as (h, w, C) (the session's workspace asks for it).
        debug_assert!(raw.hwc);
        let thing_protos = decode::thing_prototypes(cfg, &raw.thing, &anchors);
        let stuff_protos: Vec<Prototype> = raw
            .stuff
            .chunks_exact(f + 1)
            .map(|v| Prototype {
                mu: v[..f].to_vec(),
                log_var: v[f],
            })
            .collect();
        // Points of the newest sweep inside the region: the ones that get a label.
        let fr = &mut self.frame;
        // Kept in chunks on the pool, each written without a branch (every point is stored, and
        // the count moves past it when it is inside), then the chunks closed up in order.
        let n = newest.points.len();
        fr.pts.resize(n, [0.0; 3]);
        fr.idx.resize(n, 0);
        let roi = cfg.roi;
        fr.kept.clear();
        fr.kept.par_extend(
            fr.pts
                .par_chunks_mut(CHUNK)
                .zip(fr.idx.par_chunks_mut(CHUNK))
                .zip(newest.points.par_chunks(CHUNK))
                .zip(newest.input_index.par_chunks(CHUNK))
                .map(|(((pts, idx), src), src_idx)| {
                    let mut kept = 0;
                    for (p, i) in src.iter().zip(src_idx) {
                        pts[kept] = *p;
                        idx[kept] = *i;
                        kept += usize::from(roi.contains(*p));
                    }
                    kept
                }),
        );
        close_up(&mut fr.pts, CHUNK, &fr.kept);
        close_up(&mut fr.idx, CHUNK, &fr.kept);
        decode::point_embeddings(cfg, &raw.point, &fr.pts, &mut fr.emb);
        let t_dec = Instant::now();

        // 4. Closed-set association.
        let centers: Vec<[f32; 2]> = anchors.iter().map(|a| a.center).collect();
        let things = ThingSet {
            centers: &centers,
            prototypes: &thing_protos,
            gate: inf.thing_box_margin.map(|margin| BoxGate {
                anchors: &anchors,
                margin,
            }),
        };
        // The ground gate's classes, by stuff prototype.
        let ground: Vec<bool> = match &inf.ground_gate {
            Some(gate) => cfg
                .classes
                .iter()
                .filter(|c| c.kind == ClassKind::Stuff)
                .map(|c| gate.classes.contains(&c.name))
                .collect(),
            None => Vec::new(),
        };
        if inf.ground_gate.is_some() && fr.ground_marks.len() < fr.pts.len() {
            fr.ground_marks
                .resize_with(fr.pts.len(), || AtomicU64::new(0));
        }
        // The ground gate's and the ground removal's squares.
        let grid = GroundGrid::of(&cfg.roi);
        let check = inf.ground_gate.as_ref().map(|gate| GroundCheck {
            ground: &ground,
            max_height: gate.max_height,
            thing_clearance: gate.thing_clearance,
            unknown_clearance: gate.unknown_clearance,
            grid,
            marks: &fr.ground_marks,
        });
        // The ground removal's floor (for step 5) needs only the region's points: measured
        // beside the association, it fills the moments the association leaves a thread idle
        // (the serial steps of its look-up and of the ground gate). Frame by frame in turn
        // over 60 bench frames, in one process, twice: the association and the floor took
        // 3.92 and 4.00 ms against 4.15 and 4.28 one after the other, and decode, association
        // and cluster stages together 13.53 and 13.73 against 13.71 and 14.07.
        let (pts, emb) = (&fr.pts, &fr.emb);
        let (assoc, floor) = (&mut fr.assoc, &mut fr.floor);
        rayon::join(
            || {
                associate(
                    pts,
                    emb,
                    f,
                    &things,
                    &stuff_protos,
                    raw.unknown,
                    inf.k_nearest,
                    check.as_ref(),
                    assoc,
                )
            },
            || {
                if inf.ground_removal.is_some() {
                    floor.measure(&grid, pts);
                }
            },
        );
        let t_assoc = Instant::now();

        // 5. Open-set: DBSCAN of the unknown points over eq. (2), then the result.
        // The unknown points, found in chunks on the pool as the region's points were; with
        // the ground removal, those close above the ground in a list of their own.
        let n = fr.pts.len();
        fr.scan[0].resize(n, 0);
        fr.scan[1].resize(n, 0);
        let (floor, pts) = (&fr.floor, &fr.pts);
        let [scan_u, scan_g] = &mut fr.scan;
        scan_u
            .par_chunks_mut(CHUNK)
            .zip(scan_g.par_chunks_mut(CHUNK))
            .zip(fr.assoc.par_chunks(CHUNK))
            .zip(pts.par_chunks(CHUNK))
            .enumerate()
            .map(|(c, (((out, ground), assoc), pts))| {
                let (mut kept, mut low) = (0, 0);
                match inf.ground_removal {
                    None => {
                        for (i, a) in assoc.iter().enumerate() {
                            out[kept] = (c * CHUNK + i) as u32;
                            kept += usize::from(a.assignment == Assignment::Unknown);
                        }
                    }
                    Some(h) => {
                        for (i, (a, p)) in assoc.iter().zip(pts).enumerate() {
                            let unknown = a.assignment == Assignment::Unknown;
                            // Only an unknown point's floor is looked up (they come in runs).
                            let near = unknown && floor.near(&grid, p, h);
                            out[kept] = (c * CHUNK + i) as u32;
                            ground[low] = (c * CHUNK + i) as u32;
                            kept += usize::from(unknown & !near);
                            low += usize::from(unknown & near);
                        }
                    }
                }
                (kept, low)
            })
            .unzip_into_vecs(&mut fr.kept, &mut fr.kept_ground);
        fr.unknown.clear();
        append_kept(&fr.scan[0], CHUNK, &fr.kept, &mut fr.unknown);
        // DBSCAN clusters the first `clustered`; the ground ones only join a cluster.
        let clustered = fr.unknown.len();
        append_kept(&fr.scan[1], CHUNK, &fr.kept_ground, &mut fr.unknown);
        let (sb, se) = (inf.beta.sqrt(), (1.0 - inf.beta).sqrt());
        // Every value is written below: the buffer is only sized, with room to spare when it
        // grows (sized exactly, it grew again in the next frame with a few more points).
        let len = fr.unknown.len() * (3 + f);
        if fr.features.capacity() < len {
            fr.features.clear();
            fr.features.reserve(len + len / 2);
        }
        fr.features.resize(len, 0.0);
        const ROWS: usize = 1024;
        let (pts, emb) = (&fr.pts, &fr.emb);
        fr.unknown_xyz.resize(fr.unknown.len(), [0.0; 3]);
        fr.features
            .par_chunks_mut(ROWS * (3 + f))
            .zip(fr.unknown_xyz.par_chunks_mut(ROWS))
            .zip(fr.unknown.par_chunks(ROWS))
            .for_each(|((rows, places), unknown)| {
                let rows = rows.chunks_exact_mut(3 + f).zip(places);
                for (k, ((dst, place), &i)) in rows.zip(unknown).enumerate() {
                    if let Some(&j) = unknown.get(k + PREFETCH_AHEAD) {
                        let j = j as usize;
                        prefetch(&emb[j * f..(j + 1) * f]);
                        prefetch(&pts[j..j + 1]);
                    }
                    let i = i as usize;
                    *place = pts[i];
                    let (xyz, phi) = dst.split_at_mut(3);
                    for (d, v) in xyz.iter_mut().zip(place.iter()) {
                        *d = v * sb;
                    }
                    for (d, v) in phi.iter_mut().zip(&emb[i * f..(i + 1) * f]) {
                        *d = v * se;
                    }
                }
            });
        // The thing instances need no clusters: they are put together on one thread while
        // DBSCAN runs (which leaves threads idle in its serial steps).
        let fr = &*fr;
        let dbscan = &mut self.dbscan;
        let (labels, (mut seg, mut members)) = rayon::join(
            || {
                let (objects, ground) = fr.features.split_at(clustered * (3 + f));
                dbscan.run_with_borders(
                    objects,
                    ground,
                    3 + f,
                    inf.dbscan_eps,
                    inf.dbscan_min_points,
                )
            },
            || assemble_things(cfg, newest.num_input, &fr.pts, &fr.idx, &anchors, &fr.assoc),
        );
        let labels = labels?;
        if let Some(radius) = inf.noise_attach {
            let xyz = &fr.unknown_xyz;
            self.attach.run(labels, |k| xyz[k], radius);
        }
        add_unknown_instances(
            &mut seg,
            &fr.unknown_xyz,
            &fr.idx,
            &fr.assoc,
            &fr.unknown,
            labels,
            inf.min_unknown_points,
            &mut self.clusters,
        );
        // Without both thing and unknown instances none joins, and the members are not listed.
        if let Some(rule) = inf.absorption.as_ref().filter(|_| fragments::mixed(&seg)) {
            // The members as the stages found them: listed again from the region's labels,
            // the absorption took 0.633–0.643 ms at the median of 45 frames against
            // 0.454–0.469 (two runs, both ways in one process, frame by frame in turn).
            members.extend(self.clusters.region_members(&fr.unknown, clustered));
            fragments::absorb_listed(&mut seg, &fr.pts, &fr.idx, members, rule);
        }
        let t_end = Instant::now();

        let embeddings = self.keep_embeddings.then(|| {
            let mut all = vec![0.0; newest.num_input * f];
            for (k, &i) in fr.idx.iter().enumerate() {
                all[i as usize * f..(i as usize + 1) * f]
                    .copy_from_slice(&fr.emb[k * f..(k + 1) * f]);
            }
            all
        });
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok(Segmentation {
            embeddings,
            timings: Timings {
                voxelize_ms: ms(t_start, t_vox),
                network_ms: ms(t_vox, t_net),
                decode_ms: ms(t_net, t_dec),
                associate_ms: ms(t_dec, t_assoc),
                cluster_ms: ms(t_assoc, t_end),
                total_ms: ms(t_start, t_end),
            },
            num_anchors,
            num_prototypes: anchors.len(),
            ..seg
        })
    }
}

/// Per-point classes from the association, and the thing instances (in anchor order, ids
/// from 1) with their points' instance ids; [`add_unknown_instances`] adds the unknown ones.
/// With them, the members of each instance (indices into `pts`, ascending).
fn assemble_things(
    cfg: &ModelConfig,
    num_input: usize,
    pts: &[[f32; 3]],
    input_index: &[u32],
    anchors: &[Anchor],
    assoc: &[Association],
) -> (Segmentation, Vec<Vec<u32>>) {
    let mut class_ids = vec![CLASS_IGNORED; num_input];
    let mut instance_ids = vec![0u32; num_input];
    let num_things = cfg.num_things();
    let mut thing_members: Vec<Vec<u32>> = vec![Vec::new(); anchors.len()];
    for (i, a) in assoc.iter().enumerate() {
        let o = input_index[i] as usize;
        match a.assignment {
            Assignment::Thing(t) => {
                class_ids[o] = anchors[t as usize].class as i32;
                thing_members[t as usize].push(i as u32);
            }
            Assignment::Stuff(s) => class_ids[o] = (num_things + s as usize) as i32,
            Assignment::Unknown => class_ids[o] = CLASS_UNKNOWN,
        }
    }
    let mut instances = Vec::new();
    for (t, members) in thing_members.iter().enumerate() {
        if members.is_empty() {
            continue;
        }
        let id = instances.len() as u32 + 1;
        let a = &anchors[t];
        let (centroid, zmin, zmax) = centroid_and_height(pts, members);
        instances.push(Instance {
            id,
            class_id: a.class as i32,
            is_unknown: false,
            num_points: members.len() as u32,
            score: a.score,
            centroid,
            bbox: Box3 {
                center: [a.center[0], a.center[1], 0.5 * (zmin + zmax)],
                size: [a.length, a.width, zmax - zmin],
                yaw: a.yaw,
            },
        });
        for &i in members {
            instance_ids[input_index[i as usize] as usize] = id;
        }
    }
    thing_members.retain(|m| !m.is_empty());
    let seg = Segmentation {
        class_ids,
        instance_ids,
        instances,
        timings: Timings::default(),
        num_anchors: 0,
        num_prototypes: 0,
        embeddings: None,
    };
    (seg, thing_members)
}

/// Add the unknown clusters of at least `min_unknown_points` points to `seg` as instances,
/// numbered on from its last; `labels` are DBSCAN's for the points `unknown` (indices into the
/// region's points, whose `input_index` and `assoc` these are), and `xyz` their places. The
/// clusters are measured side by side on the pool, then numbered in label order. (Measured on
/// `xyz`, which the unknown points' features step writes in turn, rather than on the region's
/// points gathered: 0.92 → 0.83 ms at the median of 45 frames on a slow spell, both versions in
/// one process, frame by frame in turn.)
#[allow(clippy::too_many_arguments)]
fn add_unknown_instances(
    seg: &mut Segmentation,
    xyz: &[[f32; 3]],
    input_index: &[u32],
    assoc: &[Association],
    unknown: &[u32],
    labels: &[i32],
    min_unknown_points: usize,
    clusters: &mut Clusters,
) {
    // Members by cluster: a counting sort of the labelled points, in their order, run by run
    // of equal labels (14 long on average on a Sim4D frame). Point by point, each count and
    // each slot waited on the one before it in memory: with the slots filled point by point,
    // the sort of a frame's 46k labels took 0.23–0.25 ms against 0.14 run by run (the
    // means of 22 frames each way in four runs, both in one process, frame by frame in turn).
    let n_clusters = labels.iter().copied().max().map_or(0, |m| (m + 1) as usize);
    let Clusters {
        start,
        members,
        kept,
    } = clusters;
    start.clear();
    start.resize(n_clusters + 1, 0);
    let runs = || labels.chunk_by(|a, b| a == b);
    for run in runs().filter(|run| run[0] != NOISE) {
        start[run[0] as usize + 1] += run.len();
    }
    for c in 0..n_clusters {
        start[c + 1] += start[c];
    }
    members.resize(start[n_clusters], 0);
    let mut k = 0;
    for run in runs() {
        if run[0] != NOISE {
            // start[l] is the next free slot of cluster l until the fill is done.
            let at = &mut start[run[0] as usize];
            for (m, k) in members[*at..*at + run.len()].iter_mut().zip(k..) {
                *m = k;
            }
            *at += run.len();
        }
        k += run.len() as u32;
    }
    // Each start moved to its cluster's end, which is where the next one starts.
    start.rotate_right(1);
    start[0] = 0;
    let (start, members) = (&*start, &*members);
    let found: Vec<(usize, Instance)> = (0..n_clusters)
        .into_par_iter()
        .filter_map(|c| {
            let members = &members[start[c]..start[c + 1]];
            if members.len() < min_unknown_points.max(1) {
                return None;
            }
            let spread = centroid_and_height(xyz, members);
            // Cluster members are points assigned Unknown, which all carry their U probability.
            let score = members
                .iter()
                .map(|&k| {
                    assoc[unknown[k as usize] as usize]
                        .unknown_prob
                        .expect("an unknown point has its U probability")
                })
                .sum::<f32>()
                / members.len() as f32;
            let instance = Instance {
                id: 0,
                class_id: CLASS_UNKNOWN,
                is_unknown: true,
                num_points: members.len() as u32,
                score,
                centroid: spread.0,
                bbox: fit_box(xyz, members, spread),
            };
            Some((c, instance))
        })
        .collect();
    kept.clear();
    for (c, mut instance) in found {
        kept.push(c);
        instance.id = seg.instances.len() as u32 + 1;
        for &k in &members[start[c]..start[c + 1]] {
            seg.instance_ids[input_index[unknown[k as usize] as usize] as usize] = instance.id;
        }
        seg.instances.push(instance);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kept_clusters_list_their_region_points_in_order() {
        // The unknown points: DBSCAN's first (region points 2, 5, 9, 12, 20), then the ground
        // ones (region points 1, 6, 10, 30). Cluster 0 holds positions 0, 2, 3, 5, 7 (region 2,
        // 9, 12, 1, 10), cluster 1 positions 1, 4, 6, 8 (region 5, 20, 6, 30), cluster 2 none
        // of the ground ones; only clusters 0 and 2 were kept.
        let unknown = [2, 5, 9, 12, 20, 1, 6, 10, 30];
        let clusters = Clusters {
            start: vec![0, 5, 9, 10],
            members: vec![0, 2, 3, 5, 7, 1, 4, 6, 8, 4],
            kept: vec![0, 2],
        };
        assert_eq!(
            clusters.region_members(&unknown, 5),
            [vec![1, 2, 9, 10, 12], vec![20]]
        );
        let clusters = Clusters {
            kept: vec![1],
            ..clusters
        };
        assert_eq!(clusters.region_members(&unknown, 5), [vec![5, 6, 20, 30]]);
    }
}
