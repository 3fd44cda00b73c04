//! The OSIS network: backbone → detection head and embedding head. One definition serves
//! training (`forward_t(x, true)`, batch-norm in training mode, gradients through candle Vars) and
//! inference (a [`Network::fold`]ed copy with batch-norm merged into the convolutions).

mod backbone;
pub mod conv;
mod heads;
mod layers;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

pub use backbone::Backbone;
pub use heads::{DetectionHead, EmbeddingHead, EmbeddingOutput};

use crate::config::ModelConfig;

#[derive(Clone, Debug)]
pub struct Network {
    pub backbone: Backbone,
    pub det_head: DetectionHead,
    pub emb_head: EmbeddingHead,
}

/// Everything the network produces for a batch of BEV inputs.
pub struct NetworkOutput {
    /// (N, 7·things, h, w)
    pub detection: Tensor,
    pub embedding: EmbeddingOutput,
}

impl Network {
    /// Build the network from a VarBuilder. Tensor names follow the struct path:
    /// `backbone.stage1.0.a.conv.weight`, `det_head.out.bias`, `emb_head.unknown_score`, ...
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(Self {
            backbone: Backbone::load(vb.pp("backbone"), cfg)?,
            det_head: DetectionHead::load(vb.pp("det_head"), cfg)?,
            emb_head: EmbeddingHead::load(vb.pp("emb_head"), cfg)?,
        })
    }

    /// A copy with every batch-norm folded into its convolution (inference only).
    pub fn fold(&self) -> Result<Self> {
        Ok(Self {
            backbone: self.backbone.fold()?,
            det_head: self.det_head.fold()?,
            emb_head: self.emb_head.fold()?,
        })
    }

    /// `input`: (N, T·Z, H, W).
    pub fn forward_t(&self, input: &Tensor, train: bool) -> Result<NetworkOutput> {
        let features = self.backbone.forward_t(input, train)?;
        self.heads(&features, train)
    }

    /// Inference on a borrowed CPU buffer of shape `dims` = (N, T·Z, H, W), read in place.
    pub fn forward_slice(
        &self,
        input: &[f32],
        dims: (usize, usize, usize, usize),
    ) -> Result<NetworkOutput> {
        let features = self.backbone.forward_slice(input, dims)?;
        self.heads(&features, false)
    }

    fn heads(&self, features: &Tensor, train: bool) -> Result<NetworkOutput> {
        Ok(NetworkOutput {
            detection: self.det_head.forward_t(features, train)?,
            embedding: self.emb_head.forward_t(features, train)?,
        })
    }
}
