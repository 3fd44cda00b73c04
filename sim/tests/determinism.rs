//! Same seed, same bytes; different seeds or splits, different data; bad specs refused.

use std::path::{Path, PathBuf};

use osis_sim::sensor::Sensor;
use osis_sim::{generate, SplitSpec};

fn spec(split: &str, seed: u64) -> SplitSpec {
    SplitSpec {
        split: split.into(),
        seed,
        sequences: 2,
        sweeps: 3,
        sensor: Sensor::preset("vlp32").unwrap(),
        clutter: 0.0,
    }
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("osis-sim-{}-{name}", std::process::id()))
}

fn files(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_same_bytes() {
    let (a, b, c) = (tmp("a"), tmp("b"), tmp("c"));
    generate(&spec("val", 5), &a).unwrap();
    generate(&spec("val", 5), &b).unwrap();
    generate(&spec("val", 6), &c).unwrap();
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert_eq!(fa.len(), 1 + 1 + 2 * (1 + 3 * 3)); // classes.json, README, per sequence poses + 3×(bin, label, boxes)
    assert!(fa == fb, "same spec, different bytes");
    let bin = |f: &[(PathBuf, Vec<u8>)]| {
        f.iter()
            .find(|(p, _)| p.ends_with("00/velodyne/000000.bin"))
            .unwrap()
            .1
            .clone()
    };
    assert_ne!(bin(&fa), bin(&fc));
    let ds = osis::dataset::Dataset::open(&a).unwrap();
    assert_eq!(ds.sequences, ["00", "01"]);
    let f = ds.frame("00", 2).unwrap();
    assert_eq!(f.labels.unwrap().len(), f.points.len());
    assert!(
        f.points.len() > 20_000,
        "a 32-beam sweep has tens of thousands of points"
    );
}

#[test]
fn bad_specs_are_refused() {
    let e = generate(&spec("holdout", 1), &tmp("x"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown split `holdout`"), "{e}");
    let mut s = spec("train", 1);
    s.sweeps = 0;
    assert!(generate(&s, &tmp("y")).is_err());
}

#[test]
fn clutter_adds_unlabelled_objects_to_train_splits_only() {
    let (plain, a, b) = (tmp("plain"), tmp("clutter-a"), tmp("clutter-b"));
    let mut s = spec("train", 9);
    generate(&s, &plain).unwrap();
    s.clutter = 20.0;
    generate(&s, &a).unwrap();
    generate(&s, &b).unwrap();
    assert!(files(&a) == files(&b), "same clutter spec, different bytes");
    let count = |root: &Path| {
        let ds = osis::dataset::Dataset::open(root).unwrap();
        let (mut points, mut with_instance) = (0, 0);
        for seq in &ds.sequences {
            for t in 0..3 {
                for &l in ds.frame(seq, t).unwrap().labels.unwrap().iter() {
                    let (label, instance) = osis::io::unpack_label(l);
                    if label == osis_sim::catalog::CLUTTER as u32 {
                        points += 1;
                        with_instance += (instance != 0) as usize;
                    }
                }
            }
        }
        (points, with_instance)
    };
    assert_eq!(count(&plain), (0, 0));
    let (points, with_instance) = count(&a);
    assert!(points > 1000, "only {points} clutter points");
    assert_eq!(with_instance, 0, "clutter carries no instance ids");
    // The clutter has a stream of its own: the ego path and everything else drawn stay.
    let read = |root: &Path, f: &str| std::fs::read(root.join("sequences/01").join(f)).unwrap();
    assert_eq!(read(&plain, "poses.txt"), read(&a, "poses.txt"));
    let readme = std::fs::read_to_string(a.join("README.md")).unwrap();
    assert!(readme.contains("--clutter 20 --out DIR"), "{readme}");

    s.split = "val".into();
    let e = generate(&s, &tmp("v")).unwrap_err().to_string();
    assert!(e.contains("train splits only"), "{e}");
    for bad in [-1.0, f64::NAN] {
        s.clutter = bad;
        let e = generate(&s, &tmp("n")).unwrap_err().to_string();
        assert!(e.contains("clutter must be"), "{e}");
    }
    for d in [plain, a, b] {
        std::fs::remove_dir_all(d).unwrap();
    }
}
