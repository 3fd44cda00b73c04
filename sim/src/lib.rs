//! Sim4D: an open benchmark with the structure of the paper's TOR4D/Rare4D, regenerated from a
//! seed. Driving sequences seen by a ray-cast spinning LiDAR, with known classes, unknown objects
//! that are present but unlabelled in `train` and annotated in `val`/`test`, and a `rare` split of
//! object types that never appear anywhere else. Written in the SemanticKITTI layout
//! ([`osis::dataset`]).

pub mod catalog;
pub mod geometry;
pub mod sensor;
pub mod world;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use osis::dataset::{ClassTable, Group, LabelInfo, ObjectBox};
use osis::rng::SplitMix64;
use osis::sweep::Pose;
use osis::{io, Error, Result};
use rayon::prelude::*;

use catalog::Role;
use sensor::Sensor;
use world::{SplitKind, World};

/// Seconds between sweeps (a 10 Hz LiDAR).
pub const SWEEP_PERIOD: f64 = 0.1;

/// What to generate.
#[derive(Clone, Debug)]
pub struct SplitSpec {
    /// train, val, test or rare.
    pub split: String,
    pub seed: u64,
    pub sequences: usize,
    pub sweeps: usize,
    pub sensor: Sensor,
    /// Unlabelled random objects ([`catalog::CLUTTER`]) per 100 m of street, `train` only; 0 for
    /// none. The rest of the world is the same with or without them (they may occlude it).
    pub clutter: f64,
}

/// What was generated.
#[derive(Clone, Debug, Default)]
pub struct SplitReport {
    pub sweeps: usize,
    pub points: usize,
    /// Points per label id over the split.
    pub points_by_label: BTreeMap<u16, usize>,
    /// Annotated instances (distinct per sequence) per label id.
    pub instances_by_label: BTreeMap<u16, usize>,
    pub seconds: f64,
}

fn split_kind(split: &str) -> Result<SplitKind> {
    match split {
        "train" => Ok(SplitKind::Train),
        "val" | "test" => Ok(SplitKind::Eval),
        "rare" => Ok(SplitKind::Rare),
        other => Err(Error::InvalidArgument(format!(
            "unknown split `{other}`; splits are train, val, test, rare"
        ))),
    }
}

/// The class table of a split: unknown object types are annotated (group `unknown`) everywhere
/// but in `train`, where they are present without instance labels (group `background`).
pub fn class_table(kind: SplitKind) -> ClassTable {
    let labels = catalog::LABELS
        .iter()
        .map(|l| LabelInfo {
            id: l.id as u32,
            name: l.name.to_string(),
            group: match l.role {
                Role::Thing => Group::Thing,
                Role::Stuff => Group::Stuff,
                Role::Unknown if kind == SplitKind::Train => Group::Background,
                Role::Unknown | Role::Rare => Group::Unknown,
                Role::Background => Group::Background,
                Role::Void => Group::Void,
            },
        })
        .collect();
    ClassTable {
        unknown_label_id: catalog::PREDICTED_UNKNOWN as u32,
        labels,
    }
}

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| Error::Io {
        path: p.to_path_buf(),
        source: e,
    })
}

/// One sequence: generate its world, cast every sweep, write its files.
fn sequence(spec: &SplitSpec, kind: SplitKind, index: usize, root: &Path) -> Result<SplitReport> {
    let mut rng = SplitMix64::derive(spec.seed, &format!("{}/{index}", spec.split));
    let duration = spec.sweeps as f64 * SWEEP_PERIOD;
    let mut clutter = (spec.clutter > 0.0).then(|| world::Clutter {
        per_100m: spec.clutter,
        rng: SplitMix64::derive(spec.seed, &format!("{}/{index}/clutter", spec.split)),
    });
    let world = World::generate(&mut rng, kind, duration, clutter.as_mut());
    let dir = root.join("sequences").join(format!("{index:02}"));
    for sub in ["velodyne", "labels", "boxes"] {
        mkdir(&dir.join(sub))?;
    }
    let mut report = SplitReport::default();
    let mut poses = Vec::with_capacity(spec.sweeps);
    let mut seen: BTreeMap<u16, u16> = BTreeMap::new(); // instance → label
    for t in 0..spec.sweeps {
        let time = t as f64 * SWEEP_PERIOD;
        let prims = world.primitives(time);
        let pose = world.ego_pose(time);
        let returns = sensor::cast(&spec.sensor, &world, &prims, &pose, rng.next_u64());
        let mut cloud = Vec::with_capacity(returns.len() * 4);
        let mut labels = Vec::with_capacity(returns.len());
        let mut hit_instances: BTreeMap<u16, usize> = BTreeMap::new();
        for r in &returns {
            cloud.extend_from_slice(&[r.xyz[0], r.xyz[1], r.xyz[2], r.intensity]);
            labels.push(r.label as u32 | ((r.instance as u32) << 16));
            *report.points_by_label.entry(r.label).or_default() += 1;
            if r.instance != 0 {
                *hit_instances.entry(r.instance).or_default() += 1;
            }
        }
        let to_sensor = Pose::from_row_major(&pose)?.inverse();
        let ego_yaw = pose[4].atan2(pose[0]);
        let boxes: Vec<ObjectBox> = world
            .agents
            .iter()
            .filter(|a| a.annotated && hit_instances.contains_key(&a.instance))
            .map(|a| {
                let (x, y, yaw) = a.pose(time);
                let [l, w, h] = a.look.dims;
                seen.insert(a.instance, a.look.label);
                ObjectBox {
                    instance_id: a.instance as u32,
                    label_id: a.look.label as u32,
                    center: to_sensor.apply([x as f32, y as f32, (h / 2.0) as f32]),
                    size: [l as f32, w as f32, h as f32],
                    yaw: (yaw - ego_yaw) as f32,
                }
            })
            .collect();
        io::write_raw_f32(
            dir.join("velodyne").join(format!("{t:06}.bin")),
            &io::PointCloud {
                data: cloud,
                stride: 4,
            },
        )?;
        io::write_labels(dir.join("labels").join(format!("{t:06}.label")), &labels)?;
        osis::dataset::write_boxes(dir.join("boxes").join(format!("{t:06}.txt")), &boxes)?;
        poses.push(pose);
        report.sweeps += 1;
        report.points += returns.len();
    }
    io::write_poses(dir.join("poses.txt"), &poses)?;
    for label in seen.values() {
        *report.instances_by_label.entry(*label).or_default() += 1;
    }
    Ok(report)
}

/// Generate a split into `root`, sequences in parallel. Same spec, same bytes.
pub fn generate(spec: &SplitSpec, root: &Path) -> Result<SplitReport> {
    let kind = split_kind(&spec.split)?;
    if spec.sequences == 0 || spec.sweeps == 0 {
        return Err(Error::InvalidArgument(
            "a split needs at least one sequence of one sweep".into(),
        ));
    }
    if !(spec.clutter.is_finite() && spec.clutter >= 0.0) {
        return Err(Error::InvalidArgument(format!(
            "clutter must be a number of objects per 100 m, 0 or more; got {}",
            spec.clutter
        )));
    }
    if spec.clutter > 0.0 && kind != SplitKind::Train {
        return Err(Error::InvalidArgument(format!(
            "clutter is for train splits only (the `{}` split keeps the benchmark's contents)",
            spec.split
        )));
    }
    if spec.sequences > 100 {
        return Err(Error::InvalidArgument(
            "at most 100 sequences (two-digit sequence folders)".into(),
        ));
    }
    let start = Instant::now();
    mkdir(root)?;
    let table = class_table(kind);
    table.save(root.join("classes.json"))?;
    let parts: Vec<SplitReport> = (0..spec.sequences)
        .into_par_iter()
        .map(|i| sequence(spec, kind, i, root))
        .collect::<Result<_>>()?;
    let mut total = SplitReport::default();
    for p in parts {
        total.sweeps += p.sweeps;
        total.points += p.points;
        for (k, v) in p.points_by_label {
            *total.points_by_label.entry(k).or_default() += v;
        }
        for (k, v) in p.instances_by_label {
            *total.instances_by_label.entry(k).or_default() += v;
        }
    }
    total.seconds = start.elapsed().as_secs_f64();
    write_readme(spec, &table, &total, root)?;
    Ok(total)
}

fn write_readme(spec: &SplitSpec, table: &ClassTable, r: &SplitReport, root: &Path) -> Result<()> {
    let mut s = format!(
        "# Sim4D `{}` split (seed {}, sensor {})\n\n\
         {} sequences × {} sweeps at 10 Hz, {} points ({:.0} per sweep). Regenerate with\n\
         `osis sim --split {} --seed {} --sequences {} --sweeps {} --sensor {}{} --out DIR`: the same\n\
         command writes the same bytes.\n\n",
        spec.split, spec.seed, spec.sensor.name, spec.sequences, spec.sweeps, r.points,
        r.points as f64 / r.sweeps.max(1) as f64, spec.split, spec.seed, spec.sequences, spec.sweeps, spec.sensor.name,
        if spec.clutter > 0.0 { format!(" --clutter {}", spec.clutter) } else { String::new() }
    );
    s.push_str(
        "## Layout (SemanticKITTI)\n\n\
         - `sequences/NN/velodyne/NNNNNN.bin`: float32 x, y, z, intensity per point, in the sensor frame\n  \
           (x forward, y left, z up; the sensor is 1.73 m above flat ground, so the road is near z = −1.73).\n\
         - `sequences/NN/labels/NNNNNN.label`: uint32 per point, `label_id | instance_id << 16`. Instance ids\n  \
           are unique within a sequence and stable over time; 0 means no instance.\n\
         - `sequences/NN/boxes/NNNNNN.txt`: one annotated object with points in the sweep per line:\n  \
           `instance_id label_id cx cy cz length width height yaw` (sensor frame, metres, radians).\n\
         - `sequences/NN/poses.txt`: per sweep, the top 3×4 of the row-major sensor-to-world matrix (KITTI).\n\
         - `classes.json`: every label id with its name and group — `thing`, `stuff`, `unknown` (annotated\n  \
           objects of no known class), `background` (labelled, not an instance) or `void` (ignored) — and\n  \
           `unknown_label_id`, the id predictions use for \"unknown\".\n\n\
         In `train`, unknown object types are present with their type label but without instance ids\n\
         (group `background`); in `val` and `test` they are annotated (group `unknown`). Rare types\n\
         (horse, deer, forklift, tractor, wheelchair, fallen tree, debris pile) appear only in `rare`.\n\
         Sweeps are instantaneous (no rolling shutter). Noise: 2 cm range noise along the ray, 1.5 %\n\
         dropouts, rare spurious returns (label 0, void); intensity = reflectivity × |cos incidence|.\n\n",
    );
    if spec.clutter > 0.0 {
        s.push_str(&format!(
            "This split has {} clutter objects per 100 m of street on top of its unknown objects: random\n\
             assemblies of boxes, cylinders and ellipsoids up to 5.5 m long and 3 m high, label `clutter`, no\n\
             instance ids. No other split has them.\n\n",
            spec.clutter
        ));
    }
    s.push_str(
        "## Contents\n\n| id | name | group | points | instances |\n|---|---|---|---|---|\n",
    );
    for l in &table.labels {
        let pts = r.points_by_label.get(&(l.id as u16)).copied().unwrap_or(0);
        let inst = r
            .instances_by_label
            .get(&(l.id as u16))
            .copied()
            .unwrap_or(0);
        let group = serde_json_group(l.group);
        s.push_str(&format!(
            "| {} | {} | {group} | {pts} | {inst} |\n",
            l.id, l.name
        ));
    }
    let p = root.join("README.md");
    std::fs::write(&p, s).map_err(|e| Error::Io { path: p, source: e })
}

fn serde_json_group(g: Group) -> &'static str {
    match g {
        Group::Thing => "thing",
        Group::Stuff => "stuff",
        Group::Unknown => "unknown",
        Group::Background => "background",
        Group::Void => "void",
    }
}
