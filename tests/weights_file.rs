//! The weights file through the public API: round trip, a third-party reading of it, and the
//! precise errors for the broken files users will meet.

use std::collections::HashMap;

use osis::weights::{tensor_specs, KEY_CONFIG, KEY_FORMAT_VERSION};
use osis::{Error, Model, ModelConfig, Weights};

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("osis-weights-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn message(r: osis::Result<Model>) -> String {
    match r {
        Err(Error::BadWeights(m)) => m,
        Err(other) => panic!("expected BadWeights, got {other}"),
        Ok(_) => panic!("expected an error"),
    }
}

#[test]
fn paper_weights_are_readable_by_a_third_party_reader() {
    let cfg = ModelConfig::paper();
    let bytes = Weights::random(&cfg, 3).unwrap().to_bytes().unwrap();
    // The safetensors crate (the reference implementation), not our reader.
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = header.metadata().as_ref().unwrap();
    assert_eq!(meta[KEY_FORMAT_VERSION], "1");
    let json: serde_json::Value = serde_json::from_str(&meta[KEY_CONFIG]).unwrap();
    assert_eq!(json["voxel_size"], 0.15625);
    assert_eq!(json["sweeps"], 5);
    assert_eq!(json["z_bins"], 32);
    let specs = tensor_specs(&cfg).unwrap();
    assert_eq!(st.len(), specs.len());
    let stem = st.tensor("backbone.stem.conv.weight").unwrap();
    assert_eq!(stem.shape(), [32, 160, 3, 3]);
    assert_eq!(stem.dtype(), safetensors::Dtype::F32);
}

/// Rewrite a valid file with one tensor replaced / removed, or the metadata changed.
fn rewrite(
    cfg: &ModelConfig,
    edit_tensors: impl FnOnce(&mut HashMap<String, candle_core::Tensor>),
    edit_meta: impl FnOnce(&mut HashMap<String, String>),
) -> Vec<u8> {
    let mut w = Weights::random(cfg, 1).unwrap();
    edit_tensors(&mut w.tensors);
    edit_meta(&mut w.metadata);
    // Written by the safetensors crate: our writer always stores a valid config and version.
    let data: Vec<(String, Vec<u8>, Vec<usize>)> = w
        .tensors
        .iter()
        .map(|(name, t)| {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            (name.clone(), bytes, t.dims().to_vec())
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = data
        .iter()
        .map(|(name, bytes, shape)| {
            let view =
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                    .unwrap();
            (name.clone(), view)
        })
        .collect();
    safetensors::serialize(views, Some(w.metadata)).unwrap()
}

#[test]
fn a_tensor_of_the_wrong_shape_is_named_with_both_shapes() {
    let cfg = ModelConfig::tiny();
    let bytes = rewrite(
        &cfg,
        |t| {
            let bad = candle_core::Tensor::zeros(
                (7, 8, 1, 1),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )
            .unwrap();
            t.insert("det_head.out.weight".into(), bad);
        },
        |_| {},
    );
    let m = message(Model::from_bytes(&bytes));
    assert!(
        m.contains("tensor `det_head.out.weight` has shape [7, 8, 1, 1], expected [21, 8, 1, 1]"),
        "{m}"
    );
    assert!(m.contains("3 thing classes"), "{m}");
}

#[test]
fn missing_extra_and_mistyped_tensors_are_named() {
    let cfg = ModelConfig::tiny();
    let m = message(Model::from_bytes(&rewrite(
        &cfg,
        |t| {
            t.remove("emb_head.unknown_score");
        },
        |_| {},
    )));
    assert!(
        m.contains("missing tensor `emb_head.unknown_score` (expected shape [1])"),
        "{m}"
    );
    let m = message(Model::from_bytes(&rewrite(
        &cfg,
        |t| {
            let x = t["emb_head.unknown_score"].clone();
            t.insert("extra.thing".into(), x);
        },
        |_| {},
    )));
    assert!(m.contains("unexpected tensor `extra.thing`"), "{m}");

    // A file written by the reference safetensors writer, with one tensor stored as F16.
    let w = Weights::random(&cfg, 1).unwrap();
    let mut tensors = w.tensors.clone();
    let half = tensors["emb_head.thing.bias"]
        .to_dtype(candle_core::DType::F16)
        .unwrap();
    tensors.insert("emb_head.thing.bias".into(), half);
    let bytes = safetensors::serialize(&tensors, Some(w.metadata.clone())).unwrap();
    let m = message(Model::from_bytes(&bytes));
    assert!(
        m.contains("tensor `emb_head.thing.bias` has dtype F16, expected F32"),
        "{m}"
    );
    // ... and the same file in F32 loads: our reader is not tied to our writer.
    let bytes = safetensors::serialize(&w.tensors, Some(w.metadata.clone())).unwrap();
    Model::from_bytes(&bytes).unwrap();
}

#[test]
fn another_format_version_or_no_config_is_refused() {
    let cfg = ModelConfig::tiny();
    let m = message(Model::from_bytes(&rewrite(
        &cfg,
        |_| {},
        |md| {
            md.insert(KEY_FORMAT_VERSION.into(), "2".into());
        },
    )));
    assert!(
        m.contains("format version `2` is not supported (this build reads version 1)"),
        "{m}"
    );
    let m = message(Model::from_bytes(&rewrite(
        &cfg,
        |_| {},
        |md| {
            md.remove(KEY_FORMAT_VERSION);
        },
    )));
    assert!(m.contains("not an OSIS weights file"), "{m}");
    let m = message(Model::from_bytes(&rewrite(
        &cfg,
        |_| {},
        |md| {
            md.insert(KEY_CONFIG.into(), "{\"name\": 3}".into());
        },
    )));
    assert!(m.contains("config JSON does not parse"), "{m}");
}

#[test]
fn truncated_corrupt_and_missing_files_are_clear_errors() {
    let cfg = ModelConfig::tiny();
    let good = Weights::random(&cfg, 1).unwrap().to_bytes().unwrap();
    let path = tmp("truncated.safetensors");
    std::fs::write(&path, &good[..good.len() - 100]).unwrap();
    let m = message(Model::load(&path));
    assert!(m.contains("truncated.safetensors"), "{m}");
    assert!(
        m.contains("not a valid safetensors file (truncated or corrupt)"),
        "{m}"
    );

    let m = message(Model::from_bytes(b"abc"));
    assert!(m.contains("3 bytes is too short"), "{m}");
    let mut garbage = good.clone();
    garbage[8..40].fill(b'#');
    let m = message(Model::from_bytes(&garbage));
    assert!(m.contains("truncated or corrupt"), "{m}");

    match Model::load(tmp("does-not-exist.safetensors")) {
        Err(Error::Io { path, .. }) => assert!(path.ends_with("does-not-exist.safetensors")),
        other => panic!("expected an I/O error, got {other:?}"),
    }
}

#[test]
fn saved_file_loads_back_identically() {
    let cfg = ModelConfig::tiny();
    let w = Weights::random(&cfg, 5).unwrap();
    let path = tmp("round.safetensors");
    w.save(&path).unwrap();
    let r = Weights::from_file(&path).unwrap();
    assert_eq!(r.config, cfg);
    assert_eq!(r.metadata["osis.init_seed"], "5");
    for (name, t) in &w.tensors {
        let a = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = r.tensors[name]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, b, "{name}");
    }
    assert_eq!(std::fs::read(&path).unwrap(), w.to_bytes().unwrap());
}

#[test]
fn an_edited_config_is_what_the_file_stores() {
    let mut w = Weights::random(&ModelConfig::tiny(), 1).unwrap();
    w.config.inference.class_score_thresholds = vec![0.9, 0.6, 0.2];
    w.config.inference.beta = 0.25;
    let path = tmp("edited.safetensors");
    w.save(&path).unwrap();
    let back = Weights::from_file(&path).unwrap();
    assert_eq!(back.config, w.config);
    assert_eq!(
        ModelConfig::from_json(&back.metadata[KEY_CONFIG]).unwrap(),
        w.config
    );
    let model = Model::load(&path).unwrap();
    let session = osis::Session::new(std::sync::Arc::new(model));
    assert_eq!(session.inference().thresholds(3), vec![0.9, 0.6, 0.2]);
}
