//! The `osis` command as a user runs it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn osis(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_osis"))
        .args(args)
        .output()
        .expect("osis runs")
}

fn ok(args: &[&str]) -> String {
    let out = osis(args);
    assert!(
        out.status.success(),
        "osis {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("osis-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn real(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/real")
        .join(name)
        .to_string_lossy()
        .into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn init_is_deterministic_by_seed_and_info_reads_it_back() {
    let (a, b, c) = (
        tmp("a.safetensors"),
        tmp("b.safetensors"),
        tmp("c.safetensors"),
    );
    for (p, seed) in [(&a, "7"), (&b, "7"), (&c, "8")] {
        ok(&["init", "--preset", "tiny", "--seed", seed, "--out", s(p)]);
    }
    let (a, b, c) = (
        std::fs::read(a).unwrap(),
        std::fs::read(b).unwrap(),
        std::fs::read(c).unwrap(),
    );
    assert!(a == b && a != c);
    let info = ok(&["info", s(&tmp("a.safetensors"))]);
    assert!(info.contains("osis.format_version = 1"), "{info}");
    assert!(info.contains("\"name\": \"tiny\""), "{info}");
    let out = osis(&[
        "init",
        "--preset",
        "huge",
        "--out",
        s(&tmp("x.safetensors")),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown preset `huge`"));
}

#[test]
fn segment_a_real_sweep_writes_labels_and_a_picture() {
    let w = tmp("default.safetensors");
    ok(&["init", "--preset", "default", "--seed", "0", "--out", s(&w)]);
    let (label, png) = (tmp("kitti.label"), tmp("kitti.png"));
    let kitti = real("kitti_000008.bin");
    let out = ok(&[
        "segment",
        "--weights",
        s(&w),
        "--out-label",
        s(&label),
        "--out-png",
        s(&png),
        &kitti,
    ]);
    assert!(out.contains("17238 points"), "{out}");
    assert!(out.contains("timings (ms)"), "{out}");
    let labels = osis::io::read_labels(&label, Some(17_238)).unwrap();
    // Every label is a known class id, the unknown id, or 0 for ignored points.
    let cfg = osis::ModelConfig::default_preset();
    let mut allowed: Vec<u32> = cfg.classes.iter().map(|c| c.label_id).collect();
    allowed.extend([cfg.unknown_label_id, 0]);
    assert!(labels
        .iter()
        .all(|&l| allowed.contains(&osis::io::unpack_label(l).0)));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");

    // Two sweeps with a poses file; then a poses file of the wrong length.
    let nus = real("nuscenes_lidar_top_1532402927647951.pcd.bin");
    let poses = tmp("poses.txt");
    std::fs::write(
        &poses,
        "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.8 0 1 0 0 0 0 1 0\n",
    )
    .unwrap();
    let out = ok(&[
        "segment",
        "--weights",
        s(&w),
        "--poses",
        s(&poses),
        &nus,
        &nus,
    ]);
    assert!(out.contains("34688 points"), "{out}");
    let bad = osis(&["segment", "--weights", s(&w), "--poses", s(&poses), &nus]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("2 poses"));
}

#[test]
fn bench_prints_a_table_and_a_json_line() {
    let out = ok(&[
        "bench",
        "--preset",
        "tiny",
        "--points",
        "20000",
        "--iterations",
        "2",
    ]);
    assert!(out.contains("voxelize"), "{out}");
    let line = out
        .lines()
        .find(|l| l.starts_with('{'))
        .expect("a JSON line");
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    for key in [
        "preset",
        "points",
        "sweeps",
        "threads",
        "voxelize_ms",
        "network_ms",
        "decode_ms",
        "associate_ms",
        "cluster_ms",
        "total_ms",
        "peak_rss_mb",
    ] {
        assert!(!v[key].is_null(), "missing {key} in {line}");
    }
    assert_eq!(v["preset"], "tiny");
    assert_eq!(v["sweeps"], 2);
    assert!(v["points"].as_u64().unwrap() > 15_000);
}

#[test]
fn tune_writes_per_class_thresholds_from_the_grid() {
    let data = tmp("tune-val");
    ok(&[
        "sim",
        "--split",
        "val",
        "--seed",
        "5",
        "--sequences",
        "1",
        "--sweeps",
        "3",
        "--sensor",
        "vlp32",
        "--out",
        s(&data),
    ]);
    let (w, tuned) = (tmp("tune.safetensors"), tmp("tuned.safetensors"));
    ok(&["init", "--preset", "tiny", "--seed", "3", "--out", s(&w)]);
    let tune = |grid: &str, more: &[&str]| {
        let mut a = vec![
            "tune",
            "--weights",
            s(&w),
            "--dataset",
            s(&data),
            "--out",
            s(&tuned),
            "--grid",
            grid,
        ];
        a.extend_from_slice(more);
        osis(&a)
    };
    let run = tune("0,1", &[]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let out = String::from_utf8(run.stdout).unwrap();
    assert!(
        out.contains("vehicle") && out.contains("motorbike"),
        "{out}"
    );
    let t = osis::Weights::from_file(&tuned).unwrap();
    let picked = &t.config.inference.class_score_thresholds;
    assert_eq!(picked.len(), t.config.num_things());
    let record: serde_json::Value = serde_json::from_str(&t.metadata["osis.tuning"]).unwrap();
    // A class with instances takes a τ of the grid; one without keeps the model's τ.
    let instances = record["report"]["instances"].as_array().unwrap();
    assert!(
        instances.iter().any(|n| n.as_u64() > Some(0)),
        "{instances:?}"
    );
    for (&v, n) in picked.iter().zip(instances) {
        let default = t.config.inference.score_threshold;
        match n.as_u64() {
            Some(0) => assert_eq!(v, default),
            _ => assert!(v == 0.0 || v == 1.0, "{picked:?}"),
        }
    }
    assert_eq!(record["report"]["grid"].as_array().unwrap().len(), 2);
    // At τ = 1 nothing is detected: no class has a PQ there.
    assert!(record["report"]["pq"][1]
        .as_array()
        .unwrap()
        .iter()
        .all(|v| v.as_f64() == Some(0.0)));
    // The same tensors: only the config and metadata changed.
    let before = osis::Weights::from_file(&w).unwrap();
    assert_eq!(before.tensors.len(), t.tensors.len());
    assert!(record["report"]["joint"].is_null());
    let bad = tune("0.5,2", &[]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("τ grid"));

    // The joint refinement starts from the per-class picks, keeps only moves that raise the
    // sum, and ends on the τ it writes.
    let run = tune("0,0.5,1", &["--joint"]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let out = String::from_utf8(run.stdout).unwrap();
    assert!(out.contains("joint refinement"), "{out}");
    let t = osis::Weights::from_file(&tuned).unwrap();
    let record: serde_json::Value = serde_json::from_str(&t.metadata["osis.tuning"]).unwrap();
    let path = record["report"]["joint"].as_array().unwrap();
    let taus = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    let sums: Vec<f64> = path.iter().map(|p| p["sum"].as_f64().unwrap()).collect();
    assert!(sums.windows(2).all(|w| w[1] > w[0]), "{sums:?}");
    for p in path {
        let splits = p["splits"].as_array().unwrap();
        assert_eq!(splits.len(), 1);
        assert!((splits[0].as_f64().unwrap() - p["sum"].as_f64().unwrap()).abs() < 1e-9);
    }
    let first = taus(&path[0]["thresholds"]);
    let last = taus(&path[path.len() - 1]["thresholds"]);
    assert_eq!(t.config.inference.class_score_thresholds, last);
    // Where the PQ pass picked, the start is; what the joint pass moved stays on the grid.
    let pq = record["report"]["pq"].as_array().unwrap();
    for (c, (&a, &b)) in first.iter().zip(&last).enumerate() {
        if instances[c].as_u64() == Some(0) {
            assert_eq!(a, b);
            continue;
        }
        let best = (0..3)
            .map(|g| pq[g][c].as_f64().unwrap())
            .fold(f64::MIN, f64::max);
        let at = [0.0, 0.5, 1.0].iter().position(|&g| g == a).unwrap();
        assert_eq!(pq[at][c].as_f64().unwrap(), best, "{first:?}");
        assert!([0.0, 0.5, 1.0].contains(&b), "{last:?}");
    }

    // The fragment absorption goes into the tuned config and the record; on a model without
    // one of its own a ratio needs a gap, and a gap needs a ratio that is not off.
    let run = tune(
        "0,1",
        &[
            "--absorb-ratio",
            "0.05",
            "--absorb-gap",
            "0.3",
            "--absorb-contact",
            "0.1",
        ],
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let t = osis::Weights::from_file(&tuned).unwrap();
    let want = osis::config::Absorption {
        min_ratio: 0.05,
        min_contact: 0.1,
        max_gap: 0.3,
    };
    assert_eq!(t.config.inference.absorption, Some(want));
    let record: serde_json::Value = serde_json::from_str(&t.metadata["osis.tuning"]).unwrap();
    assert_eq!(
        record["report"]["absorption"],
        serde_json::json!({ "min_ratio": 0.05, "min_contact": 0.1, "max_gap": 0.3 })
    );
    for (args, says) in [
        (&["--absorb-ratio", "0.05"][..], "give --absorb-gap"),
        (
            &["--absorb-ratio", "off", "--absorb-gap", "0.3"][..],
            "with --absorb-ratio off",
        ),
        (
            &["--absorb-ratio", "0.05", "--absorb-gap", "0"][..],
            "max_gap",
        ),
    ] {
        let bad = tune("0,1", args);
        assert!(!bad.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&bad.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }

    // The noise attach too; a radius of 0 is refused by name.
    let run = tune("0,1", &["--noise-attach", "0.15"]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let t = osis::Weights::from_file(&tuned).unwrap();
    assert_eq!(t.config.inference.noise_attach, Some(0.15));
    let record: serde_json::Value = serde_json::from_str(&t.metadata["osis.tuning"]).unwrap();
    assert_eq!(record["report"]["noise_attach"], serde_json::json!(0.15));
    let bad = tune("0,1", &["--noise-attach", "0"]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("noise_attach"), "{err}");
}
