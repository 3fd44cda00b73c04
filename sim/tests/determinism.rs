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
