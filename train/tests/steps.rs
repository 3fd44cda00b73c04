//! A few dozen steps on one sweep reduce the loss substantially; checkpoints resume.

use std::path::PathBuf;

use osis_sim::sensor::Sensor;
use osis_sim::{generate, SplitSpec};
use osis_train::{train, TrainOptions};

fn data(name: &str) -> PathBuf {
    let root = std::env::temp_dir().join(format!("osis-train-{}-{name}", std::process::id()));
    let spec = SplitSpec {
        split: "train".into(),
        seed: 3,
        sequences: 1,
        sweeps: 3,
        sensor: Sensor::preset("vlp32").unwrap(),
        clutter: 0.0,
    };
    generate(&spec, &root).unwrap();
    root
}

fn options(data: PathBuf, out: PathBuf, iterations: usize) -> TrainOptions {
    TrainOptions {
        data,
        preset: "tiny".into(),
        out,
        iterations,
        batch: 1,
        lr: 5e-3,
        seed: 1,
        checkpoint_every: 5,
        resume: None,
        unknown_share: 0.0,
        hard_unknown_share: 0.0,
        repeat_threshold: 0.0,
        balanced_positives: false,
        train_only: None,
        max_points: 1500,
        augment: false,
        only: Some(("00".into(), 2)),
        quiet: true,
        command: "test".into(),
    }
}

#[test]
fn a_few_dozen_steps_on_one_sweep_cut_the_loss() {
    let root = data("fit");
    let out = root.join("tiny.safetensors");
    let r = train(&options(root.clone(), out.clone(), 40)).unwrap();
    assert_eq!(r.steps, 40);
    assert!(
        r.last_mean < 0.5 * r.first_mean,
        "loss {} → {}",
        r.first_mean,
        r.last_mean
    );
    // The result is a valid weights file with its training record; the log and plot exist.
    let w = osis::Weights::from_file(&out).unwrap();
    assert_eq!(w.metadata["osis.train.step"], "40");
    let record: serde_json::Value = serde_json::from_str(&w.metadata["osis.training"]).unwrap();
    assert_eq!(record["iterations"], 40);
    let csv = std::fs::read_to_string(out.with_extension("csv")).unwrap();
    assert_eq!(csv.lines().count(), 41);
    assert_eq!(
        &std::fs::read(out.with_extension("png")).unwrap()[..4],
        b"\x89PNG"
    );
    osis::Model::load(&out).unwrap();
}

#[test]
fn resume_continues_from_the_checkpoint() {
    let root = data("resume");
    let out = root.join("r.safetensors");
    train(&options(root.clone(), out.clone(), 10)).unwrap();
    let mut o = options(root, out.clone(), 15);
    o.resume = Some(out.clone());
    let r = train(&o).unwrap();
    assert_eq!(r.steps, 5, "steps 10..15 only");
    let w = osis::Weights::from_file(&out).unwrap();
    assert_eq!(w.metadata["osis.train.step"], "15");
    let csv = std::fs::read_to_string(out.with_extension("csv")).unwrap();
    let steps: Vec<usize> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(steps, (0..15).collect::<Vec<_>>());
}

#[test]
fn rare_class_options_train_and_are_recorded() {
    let root = data("rare");
    let out = root.join("b.safetensors");
    let mut o = options(root, out.clone(), 4);
    o.only = None;
    o.repeat_threshold = 1.0;
    o.balanced_positives = true;
    let r = train(&o).unwrap();
    assert_eq!(r.steps, 4);
    assert!(r.last.total().is_finite() && r.last.det_cls > 0.0);
    let w = osis::Weights::from_file(&out).unwrap();
    let record: serde_json::Value = serde_json::from_str(&w.metadata["osis.training"]).unwrap();
    assert_eq!(record["repeat_threshold"], 1.0);
    assert_eq!(record["balanced_positives"], true);
}

#[test]
fn train_only_leaves_every_other_tensor_as_loaded() {
    let root = data("only");
    let first = root.join("a.safetensors");
    train(&options(root.clone(), first.clone(), 2)).unwrap();
    let out = root.join("b.safetensors");
    let mut o = options(root.clone(), out.clone(), 5);
    o.resume = Some(first.clone());
    o.train_only = Some("det_head".into());
    train(&o).unwrap();
    let (a, b) = (
        osis::Weights::from_file(&first).unwrap(),
        osis::Weights::from_file(&out).unwrap(),
    );
    let same = |name: &str| {
        let (x, y) = (&a.tensors[name], &b.tensors[name]);
        let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        flat(x) == flat(y)
    };
    let mut changed = 0;
    for name in a.tensors.keys() {
        if name.starts_with("det_head") {
            changed += usize::from(!same(name));
        } else {
            // Batch-norm statistics too, which training mode moves.
            assert!(same(name), "{name} changed");
        }
    }
    assert!(changed > 0, "no detection-head tensor moved");
    let record: serde_json::Value = serde_json::from_str(&b.metadata["osis.training"]).unwrap();
    assert_eq!(record["train_only"], "det_head");
    // A prefix that names nothing is refused.
    o.train_only = Some("head".into());
    let err = train(&o).unwrap_err().to_string();
    assert!(err.contains("--train-only \"head\""), "{err}");
}
