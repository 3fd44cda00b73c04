//! The weights file: safetensors whose `__metadata__` carries `osis.format_version` and the model
//! config as JSON. Every tensor is checked against what the network built from that config asks
//! for, so a wrong file fails at load time with a message that names the tensor.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::safetensors::Load;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use safetensors::SafeTensors;

use crate::config::{ModelConfig, DET_OUTPUTS};
use crate::error::{Error, Result};
use crate::network::Network;
use crate::rng::SplitMix64;

/// Metadata key of the weights format version.
pub const KEY_FORMAT_VERSION: &str = "osis.format_version";
/// Metadata key of the model config (JSON).
pub const KEY_CONFIG: &str = "osis.config";
/// The format version this build writes and reads.
pub const FORMAT_VERSION: &str = "1";

/// Prior probability of an anchor at initialisation; the α bias starts at logit(π) so that a
/// fresh network proposes few anchors (as in RetinaNet / PIXOR).
const ANCHOR_PRIOR: f64 = 0.01;

/// Every tensor the network for `cfg` needs, by name, with its shape (sorted by name).
/// Derived by building the network itself, so it can never disagree with the network code.
pub fn tensor_specs(cfg: &ModelConfig) -> Result<BTreeMap<String, Vec<usize>>> {
    let varmap = VarMap::new();
    Network::load(
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        cfg,
    )?;
    let data = varmap.data().lock().expect("varmap lock");
    Ok(data
        .iter()
        .map(|(name, var)| (name.clone(), var.dims().to_vec()))
        .collect())
}

/// A validated weights file: its config, its tensors and all of its metadata.
#[derive(Clone, Debug)]
pub struct Weights {
    pub config: ModelConfig,
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

impl Weights {
    /// Read and validate a weights file (memory-mapped while it is parsed).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the map is read-only and dropped before returning; every tensor is copied out.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&mmap)
            .map_err(|e| Error::BadWeights(format!("{}: {}", path.display(), strip(e))))
    }

    /// Read and validate weights from an in-memory safetensors buffer.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let bad = |m: String| Error::BadWeights(m);
        if bytes.len() < 8 {
            return Err(bad(format!(
                "{} bytes is too short to be a safetensors file",
                bytes.len()
            )));
        }
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            bad(format!(
                "not a valid safetensors file (truncated or corrupt): {e}"
            ))
        })?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("unreadable safetensors header: {e}")))?;
        let metadata = header.metadata().clone().unwrap_or_default();
        let version = metadata.get(KEY_FORMAT_VERSION).ok_or_else(|| {
            bad(format!(
                "no `{KEY_FORMAT_VERSION}` in the file's metadata: not an OSIS weights file"
            ))
        })?;
        if version != FORMAT_VERSION {
            return Err(bad(format!(
                "format version `{version}` is not supported (this build reads version {FORMAT_VERSION})"
            )));
        }
        let json = metadata
            .get(KEY_CONFIG)
            .ok_or_else(|| bad(format!("no `{KEY_CONFIG}` (model config) in the metadata")))?;
        let config = ModelConfig::from_json(json).map_err(|e| bad(strip(e)))?;
        let specs = tensor_specs(&config)?;

        for name in st.names() {
            if !specs.contains_key(name) {
                return Err(bad(format!(
                    "unexpected tensor `{name}`: the network of this config has no such tensor"
                )));
            }
        }
        let mut tensors = HashMap::with_capacity(specs.len());
        for (name, shape) in &specs {
            let view = st.tensor(name).map_err(|_| {
                bad(format!(
                    "missing tensor `{name}` (expected shape {shape:?})"
                ))
            })?;
            if view.dtype() != safetensors::Dtype::F32 {
                return Err(bad(format!(
                    "tensor `{name}` has dtype {:?}, expected F32",
                    view.dtype()
                )));
            }
            if view.shape() != shape.as_slice() {
                return Err(bad(format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?} for this config{}",
                    view.shape(),
                    shape_hint(name, &config)
                )));
            }
            tensors.insert(name.clone(), view.load(&Device::Cpu)?);
        }
        Ok(Self {
            config,
            tensors,
            metadata,
        })
    }

    /// Randomly initialised weights for `config`, the same bytes for the same seed on every machine.
    pub fn random(config: &ModelConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let specs = tensor_specs(config)?;
        let mut rng = SplitMix64::new(seed);
        let mut tensors = HashMap::with_capacity(specs.len());
        for (name, shape) in &specs {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = if name.ends_with("running_var") || name.ends_with("bn.weight") {
                vec![1.0; n]
            } else if name == "det_head.out.bias" {
                let prior = -((1.0 - ANCHOR_PRIOR) / ANCHOR_PRIOR).ln() as f32;
                (0..n)
                    .map(|i| if i % DET_OUTPUTS == 0 { prior } else { 0.0 })
                    .collect()
            } else if name.ends_with("bias") || name.ends_with("running_mean") {
                vec![0.0; n]
            } else if name == "emb_head.unknown_score" {
                vec![-(config.embedding_dim as f32); n]
            } else {
                // Kaiming-normal over the fan-in.
                let fan_in: usize = shape[1..].iter().product();
                let std = (2.0 / fan_in as f64).sqrt();
                (0..n).map(|_| (rng.normal() * std) as f32).collect()
            };
            tensors.insert(
                name.clone(),
                Tensor::from_vec(data, shape.as_slice(), &Device::Cpu)?,
            );
        }
        let mut metadata = HashMap::new();
        metadata.insert("osis.init_seed".to_string(), seed.to_string());
        Ok(Self::with_metadata(config.clone(), tensors, metadata))
    }

    /// Assemble weights from tensors (e.g. a trainer's VarMap); the format keys are filled in.
    pub fn with_metadata(
        config: ModelConfig,
        tensors: HashMap<String, Tensor>,
        mut metadata: HashMap<String, String>,
    ) -> Self {
        metadata.insert(KEY_FORMAT_VERSION.into(), FORMAT_VERSION.into());
        metadata.insert(KEY_CONFIG.into(), config.to_json());
        Self {
            config,
            tensors,
            metadata,
        }
    }

    /// Serialise to safetensors bytes. Written here rather than by the safetensors crate so that
    /// the header is in a fixed (sorted) order: the same weights always give the same bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let named: BTreeMap<&String, &Tensor> = self.tensors.iter().collect();
        let mut header = serde_json::Map::new();
        // `config` is the model's config, whatever the metadata map holds under its key.
        let config = self.config.to_json();
        let mut meta: BTreeMap<&str, &str> = self
            .metadata
            .iter()
            .map(|(k, v)| (k.as_str(), v.as_str()))
            .collect();
        meta.insert(KEY_CONFIG, &config);
        meta.insert(KEY_FORMAT_VERSION, FORMAT_VERSION);
        header.insert("__metadata__".into(), serde_json::json!(meta));
        let mut data = Vec::new();
        for (name, t) in &named {
            let values = t.flatten_all()?.to_vec1::<f32>()?;
            let start = data.len();
            data.extend(values.iter().flat_map(|v| v.to_le_bytes()));
            header.insert(
                (*name).clone(),
                serde_json::json!({"dtype": "F32", "shape": t.dims(), "data_offsets": [start, data.len()]}),
            );
        }
        let mut json = serde_json::to_vec(&serde_json::Value::Object(header))
            .map_err(|e| Error::Internal(format!("weights header: {e}")))?;
        // The format pads the header with spaces to a multiple of 8 bytes.
        json.resize(json.len().div_ceil(8) * 8, b' ');
        let mut out = Vec::with_capacity(8 + json.len() + data.len());
        out.extend((json.len() as u64).to_le_bytes());
        out.extend(json);
        out.extend(data);
        Ok(out)
    }

    /// Write the file atomically (to a temporary name, then renamed).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = self.to_bytes()?;
        let tmp = path.with_extension("safetensors.partial");
        std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    }

    /// Build the network from these tensors (training form, batch-norm not folded).
    pub fn network(&self) -> Result<Network> {
        let vb = VarBuilder::from_tensors(self.tensors.clone(), DType::F32, &Device::Cpu);
        Ok(Network::load(vb, &self.config)?)
    }
}

/// Explain the shapes that depend on the class list or the embedding size.
fn shape_hint(name: &str, cfg: &ModelConfig) -> String {
    match name {
        n if n.starts_with("det_head.out.") => format!(
            " ({DET_OUTPUTS} outputs × {} thing classes)",
            cfg.num_things()
        ),
        n if n.starts_with("emb_head.point.") => format!(
            " (F = {} × Z = {} point-branch channels)",
            cfg.embedding_dim, cfg.z_bins
        ),
        n if n.starts_with("emb_head.stuff.") => format!(
            " ({} stuff classes × (F + 1) = {})",
            cfg.num_stuff(),
            cfg.embedding_dim + 1
        ),
        n if n.starts_with("backbone.stem.") => format!(
            " ({} sweeps × {} z bins input channels)",
            cfg.sweeps, cfg.z_bins
        ),
        _ => String::new(),
    }
}

/// The message of a BadWeights/BadConfig error without its "bad weights: " prefix.
fn strip(e: Error) -> String {
    match e {
        Error::BadWeights(m) | Error::BadConfig(m) => m,
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_weights_round_trip_and_are_deterministic() {
        let cfg = ModelConfig::tiny();
        let a = Weights::random(&cfg, 7).unwrap().to_bytes().unwrap();
        let b = Weights::random(&cfg, 7).unwrap().to_bytes().unwrap();
        let c = Weights::random(&cfg, 8).unwrap().to_bytes().unwrap();
        assert!(a == b, "same seed, different bytes");
        assert!(a != c, "different seeds, same bytes");
        let w = Weights::from_bytes(&a).unwrap();
        assert_eq!(w.config, cfg);
        assert_eq!(w.tensors.len(), tensor_specs(&cfg).unwrap().len());
    }

    #[test]
    fn specs_name_the_paper_layers() {
        let specs = tensor_specs(&ModelConfig::paper()).unwrap();
        assert_eq!(specs["backbone.stem.conv.weight"], vec![32, 160, 3, 3]);
        assert_eq!(specs["det_head.out.weight"], vec![21, 128, 1, 1]);
        assert_eq!(specs["emb_head.point.weight"], vec![16 * 32, 128, 1, 1]);
        assert_eq!(specs["emb_head.thing.weight"], vec![17, 128, 1, 1]);
        assert_eq!(specs["emb_head.stuff.weight"], vec![17, 128]);
        assert_eq!(specs["emb_head.unknown_score"], vec![1]);
    }
}
