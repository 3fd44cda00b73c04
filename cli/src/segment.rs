//! `osis segment`: run the pipeline on sweeps from disk, print the instances, write a
//! SemanticKITTI `.label` file and a BEV picture.

use std::path::PathBuf;
use std::sync::Arc;

use osis::{io, Error, Model, Session, CLASS_IGNORED, CLASS_UNKNOWN};

use crate::picture;

#[derive(clap::Args)]
pub struct Args {
    /// Weights file (safetensors).
    #[arg(long)]
    weights: PathBuf,
    /// KITTI poses file, one line per sweep (sensor to world); omitted = all identity.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// Time between sweeps, for the timestamps (ms).
    #[arg(long, default_value_t = 100)]
    period_ms: i64,
    /// Write the newest sweep's labels here (uint32: label id | instance << 16).
    #[arg(long)]
    out_label: Option<PathBuf>,
    /// Write a BEV PNG of the newest sweep, coloured by instance.
    #[arg(long)]
    out_png: Option<PathBuf>,
    /// Sweeps in time order; the last one is segmented.
    #[arg(required = true)]
    sweeps: Vec<PathBuf>,
}

pub fn run(args: Args) -> osis::Result<()> {
    let model = Arc::new(Model::load(&args.weights)?);
    let cfg = model.config().clone();
    let poses = match &args.poses {
        Some(p) => {
            let poses = io::read_poses(p)?;
            if poses.len() != args.sweeps.len() {
                return Err(Error::InvalidArgument(format!(
                    "{} poses in {} for {} sweeps: give one pose per sweep",
                    poses.len(),
                    p.display(),
                    args.sweeps.len()
                )));
            }
            Some(poses)
        }
        None => None,
    };
    let mut session = Session::new(model.clone());
    let mut newest = None;
    for (i, path) in args.sweeps.iter().enumerate() {
        let cloud = io::read_sweep(path)?;
        let pose = poses.as_ref().map(|p| &p[i]);
        let report = session.push_sweep(
            &cloud.data,
            cloud.stride,
            i as i64 * args.period_ms * 1_000_000,
            pose,
        )?;
        if report.dropped_non_finite > 0 {
            eprintln!(
                "{}: dropped {} non-finite points",
                path.display(),
                report.dropped_non_finite
            );
        }
        newest = Some(cloud);
    }
    let cloud = newest.expect("at least one sweep (clap requires it)");
    let seg = session.segment()?;

    let count = |pred: &dyn Fn(i32) -> bool| seg.class_ids.iter().filter(|&&c| pred(c)).count();
    println!(
        "{}: {} points ({} ignored, {} unknown), {} anchors → {} prototypes, {} instances",
        args.sweeps.last().expect("non-empty").display(),
        seg.num_points(),
        count(&|c| c == CLASS_IGNORED),
        count(&|c| c == CLASS_UNKNOWN),
        seg.num_anchors,
        seg.num_prototypes,
        seg.instances.len()
    );
    println!(
        "{:>5} {:<12} {:>7} {:>6} {:>24} {:>20}",
        "id", "class", "points", "score", "centroid (m)", "box l×w×h (m)"
    );
    for inst in &seg.instances {
        let c = inst.centroid;
        let s = inst.bbox.size;
        println!(
            "{:>5} {:<12} {:>7} {:>6.3} {:>24} {:>20}",
            inst.id,
            model.class_name(inst.class_id).unwrap_or("?"),
            inst.num_points,
            inst.score,
            format!("({:.1}, {:.1}, {:.1})", c[0], c[1], c[2]),
            format!("{:.1}×{:.1}×{:.1}", s[0], s[1], s[2]),
        );
    }
    let t = seg.timings;
    println!(
        "timings (ms): voxelize {:.1}, network {:.1}, decode {:.1}, associate {:.1}, cluster {:.1}, total {:.1}",
        t.voxelize_ms, t.network_ms, t.decode_ms, t.associate_ms, t.cluster_ms, t.total_ms
    );

    if let Some(path) = &args.out_label {
        let labels = seg
            .class_ids
            .iter()
            .zip(&seg.instance_ids)
            .map(|(&c, &inst)| {
                let semantic = match c {
                    CLASS_UNKNOWN => cfg.unknown_label_id,
                    CLASS_IGNORED => 0,
                    k => cfg.classes[k as usize].label_id,
                };
                io::pack_label(semantic, inst)
            })
            .collect::<osis::Result<Vec<u32>>>()?;
        io::write_labels(path, &labels)?;
        println!("wrote {}", path.display());
    }
    if let Some(path) = &args.out_png {
        picture::write_bev(
            path,
            &cfg,
            cloud.xyz(),
            |i| picture::segmentation_colour(&cfg, &seg, i),
            |i| seg.instance_ids[i] != 0,
        )?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
