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
