//! `osis sim`: generate a Sim4D split.

use std::path::PathBuf;

use osis::dataset::Dataset;
use osis::{Error, ModelConfig};
use osis_sim::sensor::Sensor;
use osis_sim::{generate, SplitSpec};

use crate::picture;

#[derive(clap::Args)]
pub struct Args {
    /// train, val, test or rare.
    #[arg(long)]
    split: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 4)]
    sequences: usize,
    /// Sweeps per sequence (10 Hz).
    #[arg(long, default_value_t = 50)]
    sweeps: usize,
    /// LiDAR: hdl64 (64 beams), vlp32 (32 beams) or os128 (128 beams).
    #[arg(long, default_value = "hdl64")]
    sensor: String,
    /// Train splits only: unlabelled random objects (assemblies of boxes, cylinders and
    /// ellipsoids up to 5.5 m) per 100 m of street, besides the unknown objects. 0 for none.
    #[arg(long, default_value_t = 0.0)]
    clutter: f64,
    #[arg(long)]
    out: PathBuf,
    /// Also write OUT/bev.png: the first sweep coloured by group and instance.
    #[arg(long)]
    picture: bool,
}

pub fn run(args: Args) -> osis::Result<()> {
    let sensor = Sensor::preset(&args.sensor).ok_or_else(|| {
        Error::InvalidArgument(format!(
            "unknown sensor `{}`; sensors: {}",
            args.sensor,
            Sensor::PRESETS.join(", ")
        ))
    })?;
    let spec = SplitSpec {
        split: args.split.clone(),
        seed: args.seed,
        sequences: args.sequences,
        sweeps: args.sweeps,
        sensor,
        clutter: args.clutter,
    };
    let r = generate(&spec, &args.out)?;
    println!(
        "wrote {} split to {}: {} sweeps, {} points ({:.0} per sweep) in {:.1} s ({:.1} sweeps/s)",
        args.split,
        args.out.display(),
        r.sweeps,
        r.points,
        r.points as f64 / r.sweeps as f64,
        r.seconds,
        r.sweeps as f64 / r.seconds
    );
    if args.picture {
        let ds = Dataset::open(&args.out)?;
        let frame = ds.frame(&ds.sequences[0], 0)?;
        let labels = frame.labels.expect("the simulator writes labels");
        let cfg = ModelConfig::default_preset();
        let path = args.out.join("bev.png");
        picture::write_bev(
            &path,
            &cfg,
            frame.points.xyz(),
            |i| Some(picture::ground_truth_colour(&ds.classes, labels[i])),
            |i| osis::io::unpack_label(labels[i]).1 != 0,
        )?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct PictureArgs {
    #[arg(long)]
    dataset: PathBuf,
    #[arg(long, default_value = "00")]
    sequence: String,
    #[arg(long, default_value_t = 0)]
    sweep: usize,
    /// Predictions root (from `osis predict`): drawn to the right of the ground truth.
    #[arg(long)]
    predictions: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
}

/// `osis picture`: a BEV picture of one sweep's ground truth (and, beside it, a prediction),
/// coloured by group and instance.
pub fn picture(a: PictureArgs) -> osis::Result<()> {
    let ds = Dataset::open(&a.dataset)?;
    let frame = ds.frame(&a.sequence, a.sweep)?;
    let gt = frame
        .labels
        .clone()
        .ok_or_else(|| Error::InvalidArgument("the sweep has no labels".into()))?;
    let cfg = ModelConfig::default_preset();
    let mut panels = vec![gt];
    if let Some(p) = &a.predictions {
        let path = p
            .join("sequences")
            .join(&a.sequence)
            .join("predictions")
            .join(format!("{:06}.label", a.sweep));
        panels.push(osis::io::read_labels(&path, Some(frame.points.len()))?);
    }
    // Predicted "unknown" has no entry of its own in the class table: draw it as the unknown group.
    let mut table = ds.classes.clone();
    table.labels.push(osis::dataset::LabelInfo {
        id: table.unknown_label_id,
        name: "unknown".into(),
        group: osis::dataset::Group::Unknown,
    });
    let tmp: Vec<PathBuf> = (0..panels.len())
        .map(|k| a.out.with_extension(format!("part{k}.png")))
        .collect();
    for (labels, path) in panels.iter().zip(&tmp) {
        picture::write_bev(
            path,
            &cfg,
            frame.points.xyz(),
            |i| Some(picture::ground_truth_colour(&table, labels[i])),
            |i| osis::io::unpack_label(labels[i]).1 != 0,
        )?;
    }
    picture::side_by_side(&tmp, &a.out)?;
    for p in tmp {
        let _ = std::fs::remove_file(p);
    }
    println!("wrote {}", a.out.display());
    Ok(())
}
