//! The whole pipeline through the public Rust API: sweeps in, per-point classes and instances
//! out, on synthetic and real LiDAR data, and bad input refused without losing state.

use std::sync::Arc;

use osis::sweep::{History, Pose, Sweep};
use osis::{bev, io, Error, Model, ModelConfig, Session, Weights, CLASS_IGNORED, CLASS_UNKNOWN};

fn model(cfg: &ModelConfig, seed: u64) -> Arc<Model> {
    Arc::new(Model::from_weights(&Weights::random(cfg, seed).unwrap()).unwrap())
}

/// A ring of ground points and a box-shaped object, with a NaN point and a far point.
fn sweep_points() -> Vec<f32> {
    let mut v = Vec::new();
    for r in 1..14 {
        for a in 0..90 {
            let t = a as f32 / 90.0 * std::f32::consts::TAU;
            v.extend([r as f32 * t.cos(), r as f32 * t.sin(), -1.73, 0.3]);
        }
    }
    for i in 0..6 {
        for j in 0..6 {
            v.extend([5.0 + 0.1 * i as f32, 2.0 + 0.1 * j as f32, -1.0, 0.9]);
        }
    }
    v.extend([f32::NAN, 0.0, 0.0, 0.0]);
    v.extend([500.0, 0.0, 0.0, 0.0]);
    v
}

fn yaw_pose(yaw: f64, x: f64) -> [f64; 16] {
    let (s, c) = yaw.sin_cos();
    [
        c, -s, 0.0, x, s, c, 0.0, 0.0, 0.0, 0.0, 1.0, 1.73, 0.0, 0.0, 0.0, 1.0,
    ]
}

#[test]
fn segment_labels_every_input_point_consistently() {
    let cfg = ModelConfig::tiny();
    let mut s = Session::new(model(&cfg, 11));
    let pts = sweep_points();
    let n = pts.len() / 4;
    for t in 0..3 {
        let r = s
            .push_sweep(&pts, 4, t * 100, Some(&yaw_pose(0.05 * t as f64, t as f64)))
            .unwrap();
        assert_eq!((r.kept, r.dropped_non_finite), (n - 1, 1));
    }
    assert_eq!(s.num_sweeps(), cfg.sweeps);
    let seg = s.segment().unwrap();
    assert_eq!(seg.num_points(), n);
    assert_eq!(seg.instance_ids.len(), n);
    // The NaN point and the point 500 m away are ignored; everything else is labelled.
    assert_eq!(seg.class_ids[n - 2], CLASS_IGNORED);
    assert_eq!(seg.class_ids[n - 1], CLASS_IGNORED);
    let num_classes = cfg.classes.len() as i32;
    for (&c, &i) in seg.class_ids[..n - 2].iter().zip(&seg.instance_ids) {
        assert!(
            c == CLASS_UNKNOWN || (0..num_classes).contains(&c),
            "class {c}"
        );
        if c >= cfg.num_things() as i32 {
            assert_eq!(i, 0, "stuff points carry no instance");
        }
    }
    // The instance list agrees with the per-point ids.
    let mut ids = std::collections::HashSet::new();
    for inst in &seg.instances {
        assert!(ids.insert(inst.id), "duplicate id {}", inst.id);
        let members: Vec<usize> = (0..n).filter(|&p| seg.instance_ids[p] == inst.id).collect();
        assert_eq!(members.len(), inst.num_points as usize);
        assert!(members.iter().all(|&p| seg.class_ids[p] == inst.class_id));
        assert_eq!(inst.is_unknown, inst.class_id == CLASS_UNKNOWN);
        assert!(inst.num_points as usize >= 1);
    }
    assert!(seg.instance_ids.iter().all(|&i| i == 0 || ids.contains(&i)));
    let t = seg.timings;
    let parts = t.voxelize_ms + t.network_ms + t.decode_ms + t.associate_ms + t.cluster_ms;
    assert!(parts <= t.total_ms + 1e-6 && t.total_ms > 0.0);
    // Same inputs, same answer.
    let again = s.segment().unwrap();
    assert_eq!(
        (again.class_ids, again.instance_ids),
        (seg.class_ids, seg.instance_ids)
    );
}

#[test]
fn bad_input_is_refused_and_the_session_keeps_working() {
    let cfg = ModelConfig::tiny();
    let mut s = Session::new(model(&cfg, 2));
    assert!(matches!(s.segment(), Err(Error::NoSweep)));
    let pts = sweep_points();
    s.push_sweep(&pts, 4, 1000, None).unwrap();
    let before = s.segment().unwrap();

    let bad_sweep = |r: osis::Result<osis::PushReport>| match r {
        Err(Error::BadSweep(m)) => m,
        other => panic!("expected BadSweep, got {other:?}"),
    };
    assert!(bad_sweep(s.push_sweep(&pts, 2, 2000, None)).contains("at least 3"));
    assert!(bad_sweep(s.push_sweep(&[], 4, 2000, None)).contains("no points"));
    assert!(bad_sweep(s.push_sweep(&pts, 4, 1000, None)).contains("strictly increase"));
    let mut shear = yaw_pose(0.0, 0.0);
    shear[4] = 0.3;
    assert!(bad_sweep(s.push_sweep(&pts, 4, 2000, Some(&shear))).contains("orthonormal"));
    let mut inf = yaw_pose(0.0, 0.0);
    inf[3] = f64::INFINITY;
    assert!(bad_sweep(s.push_sweep(&pts, 4, 2000, Some(&inf))).contains("not finite"));

    let mut bad = s.inference().clone();
    bad.beta = 1.5;
    assert!(s
        .set_inference(bad)
        .unwrap_err()
        .to_string()
        .contains("beta"));

    // Nothing changed: one sweep, same answer.
    assert_eq!(s.num_sweeps(), 1);
    let after = s.segment().unwrap();
    assert_eq!(after.class_ids, before.class_ids);
    s.push_sweep(&pts, 4, 2000, None).unwrap();
    assert_eq!(s.num_sweeps(), 2);
}

#[test]
fn ego_motion_compensation_aligns_a_static_scene_in_the_bev() {
    // The same static world, observed from two poses: after compensation both sweeps must
    // voxelize to the same BEV channels.
    let cfg = ModelConfig::tiny();
    let world: Vec<[f32; 3]> = (0..400)
        .map(|i| {
            let t = i as f32 * 0.37;
            [
                8.0 * t.cos() + 1.0,
                6.0 * (0.7 * t).sin(),
                0.8 + 0.5 * (1.3 * t).sin(),
            ]
        })
        .collect();
    let poses = [yaw_pose(0.3, -2.0), yaw_pose(0.35, -1.2)];
    let mut h = History::new(2);
    for (t, p) in poses.iter().enumerate() {
        let to_sensor = Pose::from_row_major(p).unwrap().inverse();
        let local: Vec<f32> = world.iter().flat_map(|w| to_sensor.apply(*w)).collect();
        h.push(Sweep::new(&local, 3, t as i64, Some(p)).unwrap())
            .unwrap();
    }
    let frames = h.to_newest_frame();
    let sweeps: Vec<(&[[f32; 3]], Pose)> = frames
        .iter()
        .map(|(s, p)| (s.points.as_slice(), *p))
        .collect();
    let mut grid = vec![0.0; bev::input_len(&cfg)];
    bev::voxelize(&cfg, &sweeps, &mut grid);
    let block = grid.len() / cfg.sweeps;
    let (a, b) = grid.split_at(block);
    let total: f32 = a.iter().sum();
    assert!(total > 300.0, "most points inside the region ({total})");
    let diff: f32 = a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum();
    assert!(diff < 1e-3 * total, "sweeps disagree by {diff} of {total}");
}

#[test]
fn one_model_serves_sessions_on_several_threads() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 4);
    let pts = sweep_points();
    let reference = {
        let mut s = Session::new(m.clone());
        s.push_sweep(&pts, 4, 0, None).unwrap();
        s.segment().unwrap()
    };
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..3)
            .map(|_| {
                let m = m.clone();
                let pts = &pts;
                scope.spawn(move || {
                    let mut s = Session::new(m);
                    s.push_sweep(pts, 4, 0, None).unwrap();
                    s.segment().unwrap()
                })
            })
            .collect();
        for h in handles {
            let seg = h.join().unwrap();
            assert_eq!(seg.class_ids, reference.class_ids);
            assert_eq!(seg.instance_ids, reference.instance_ids);
        }
    });
}

/// The shipped `default` model.
fn shipped_model() -> Arc<Model> {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/osis-default.safetensors");
    Arc::new(Model::load(path).unwrap())
}

/// The real sweeps shipped beside the repository (KITTI HDL-64E and nuScenes 32-beam).
fn real(name: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/real")
        .join(name)
}

#[test]
fn real_kitti_and_nuscenes_sweeps_run_through_the_default_model() {
    let cfg = ModelConfig::default_preset();
    let m = model(&cfg, 0);
    for (file, stride, points) in [
        ("kitti_000008.bin", 4, 17_238),
        ("nuscenes_lidar_top_1532402927647951.pcd.bin", 5, 34_688),
    ] {
        let cloud = io::read_sweep(real(file)).unwrap();
        assert_eq!((cloud.stride, cloud.len()), (stride, points), "{file}");
        let mut s = Session::new(m.clone());
        s.push_sweep(&cloud.data, cloud.stride, 0, None).unwrap();
        let seg = s.segment().unwrap();
        assert_eq!(seg.num_points(), points);
        // Point by point (the sweep spans several chunks of the region filter).
        let inside: Vec<bool> = cloud.xyz().map(|p| cfg.roi.contains(p)).collect();
        let labelled: Vec<bool> = seg.class_ids.iter().map(|&c| c != CLASS_IGNORED).collect();
        assert!(
            inside == labelled,
            "{file}: the points inside the region, and only they, are labelled"
        );
        let inside = inside.iter().filter(|&&b| b).count();
        assert!(inside > points / 2, "{file}: {inside} of {points} inside");
    }
}

#[test]
fn paper_network_takes_the_paper_input() {
    // 160 × 1024 × 1024 in, the 1/4-scale maps out.
    let cfg = ModelConfig::paper();
    let w = Weights::random(&cfg, 0).unwrap();
    let net = w.network().unwrap().fold().unwrap();
    let x = candle_core::Tensor::zeros(
        (1, 160, 1024, 1024),
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let out = net.forward_t(&x, false).unwrap();
    assert_eq!(out.detection.dims(), [1, 21, 256, 256]);
    assert_eq!(out.embedding.point.dims(), [1, 16 * 32, 256, 256]);
    assert_eq!(out.embedding.thing.dims(), [1, 17, 256, 256]);
    assert_eq!(out.embedding.stuff.dims(), [1, 1, 17]);
}

#[test]
fn folding_batch_norm_changes_nothing_but_speed() {
    let cfg = ModelConfig::tiny();
    let mut w = Weights::random(&cfg, 9).unwrap();
    // Non-trivial batch-norm statistics, so that folding has something to fold.
    for (name, t) in w.tensors.iter_mut() {
        if name.ends_with("running_mean") {
            *t = (t.ones_like().unwrap() * 0.3).unwrap();
        } else if name.ends_with("running_var") {
            *t = (t.ones_like().unwrap() * 2.5).unwrap();
        } else if name.ends_with("bn.bias") {
            *t = (t.ones_like().unwrap() * -0.2).unwrap();
        }
    }
    let net = w.network().unwrap();
    let folded = net.fold().unwrap();
    let x = candle_core::Tensor::rand(
        0f32,
        1f32,
        (1, cfg.input_channels(), cfg.grid_h(), cfg.grid_w()),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let a = net.forward_t(&x, false).unwrap();
    let b = folded.forward_t(&x, false).unwrap();
    for (p, q) in [
        (&a.detection, &b.detection),
        (&a.embedding.point, &b.embedding.point),
        (&a.embedding.thing, &b.embedding.thing),
    ] {
        let d = (p - q)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let m = p
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d <= 1e-4 * m.max(1.0), "folded differs by {d} (scale {m})");
    }
}

#[test]
fn fragment_absorption_moves_things_into_the_unknown_instance_they_touch() {
    let m = shipped_model();
    let cloud = io::read_sweep(real("kitti_000008.bin")).unwrap();
    let segment = |absorption| {
        let mut s = Session::new(m.clone());
        let mut inf = m.config().inference.clone();
        inf.absorption = absorption;
        s.set_inference(inf).unwrap();
        s.push_sweep(&cloud.data, cloud.stride, 0, None).unwrap();
        s.segment().unwrap()
    };
    let base = segment(None);
    let things: Vec<_> = base.instances.iter().filter(|i| !i.is_unknown).collect();
    let largest = base
        .instances
        .iter()
        .filter(|i| i.is_unknown)
        .max_by_key(|i| (i.num_points, std::cmp::Reverse(i.id)))
        .expect("the sweep has unknown instances");
    assert!(!things.is_empty(), "the sweep has known things");
    // A gap wider than the region and no ratio: every thing joins the largest unknown instance.
    let all = segment(Some(osis::config::Absorption {
        min_ratio: 0.0,
        min_contact: 0.0,
        max_gap: 1000.0,
    }));
    assert!(all.instances.iter().all(|i| i.is_unknown));
    assert_eq!(
        all.instances.len(),
        base.instances.len() - things.len(),
        "the unknown instances stay"
    );
    let joined: u32 = things.iter().map(|i| i.num_points).sum();
    let grown = all
        .instances
        .iter()
        .max_by_key(|i| i.num_points)
        .expect("unknown instances");
    assert_eq!(grown.num_points, largest.num_points + joined);
    assert_eq!(
        grown.score, largest.score,
        "the score is the clustered points'"
    );
    let num_things = m.config().num_things() as i32;
    for (p, (&b, &a)) in base.class_ids.iter().zip(&all.class_ids).enumerate() {
        if (0..num_things).contains(&b) {
            assert_eq!(a, CLASS_UNKNOWN, "point {p}");
            assert_eq!(all.instance_ids[p], grown.id, "point {p}");
        } else {
            assert_eq!(a, b, "point {p}: only thing points change");
        }
    }
    // The ids agree with the list, numbered from 1.
    for (k, inst) in all.instances.iter().enumerate() {
        assert_eq!(inst.id, k as u32 + 1);
        let n = all.instance_ids.iter().filter(|&&i| i == inst.id).count();
        assert_eq!(n, inst.num_points as usize);
    }
    // A ratio no instance meets: nothing changes.
    let none = segment(Some(osis::config::Absorption {
        min_ratio: 1e6,
        min_contact: 0.0,
        max_gap: 1000.0,
    }));
    assert_eq!(
        (none.class_ids, none.instance_ids, none.instances),
        (base.class_ids, base.instance_ids, base.instances)
    );
}

#[test]
fn noise_attach_gives_noise_near_a_cluster_that_cluster() {
    let m = shipped_model();
    let cloud = io::read_sweep(real("kitti_000008.bin")).unwrap();
    let radius = 0.15f32;
    // Every cluster an instance and no absorption, so that the instances are DBSCAN's
    // clusters, numbered alike in both runs.
    let segment = |attach| {
        let mut s = Session::new(m.clone());
        let mut inf = m.config().inference.clone();
        inf.noise_attach = attach;
        inf.absorption = None;
        inf.min_unknown_points = 1;
        s.set_inference(inf).unwrap();
        s.push_sweep(&cloud.data, cloud.stride, 0, None).unwrap();
        s.segment().unwrap()
    };
    let (base, with) = (segment(None), segment(Some(radius)));
    assert_eq!(base.class_ids, with.class_ids, "only instances change");
    let at = |i: usize| &cloud.data[i * cloud.stride..i * cloud.stride + 3];
    let d2 = |a: &[f32], b: &[f32]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f32>();
    let unknown: Vec<usize> = (0..base.class_ids.len())
        .filter(|&i| base.class_ids[i] == CLASS_UNKNOWN)
        .collect();
    let clustered: Vec<usize> = unknown
        .iter()
        .copied()
        .filter(|&i| base.instance_ids[i] != 0)
        .collect();
    let mut attached = 0;
    for &i in &unknown {
        let (b, a) = (base.instance_ids[i], with.instance_ids[i]);
        if b != 0 {
            assert_eq!(a, b, "point {i}: a clustered point keeps its cluster");
            continue;
        }
        // The nearest point clustered before, and the nearest of the cluster it joined.
        let nearest = clustered
            .iter()
            .map(|&j| d2(at(i), at(j)))
            .fold(f32::INFINITY, f32::min);
        if a == 0 {
            assert!(
                nearest > radius * radius,
                "point {i} stayed noise beside a cluster"
            );
            continue;
        }
        attached += 1;
        let to_own = clustered
            .iter()
            .filter(|&&j| base.instance_ids[j] == a)
            .map(|&j| d2(at(i), at(j)))
            .fold(f32::INFINITY, f32::min);
        assert!(nearest <= radius * radius, "point {i} joined from afar");
        assert_eq!(
            to_own, nearest,
            "point {i} joined another cluster than its nearest"
        );
    }
    assert!(attached > 0, "the sweep has noise beside its clusters");
    let sizes = |s: &osis::Segmentation| s.instances.iter().map(|i| i.num_points).sum::<u32>();
    assert_eq!(sizes(&with), sizes(&base) + attached);
}
