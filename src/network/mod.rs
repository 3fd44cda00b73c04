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

/// The buffers of [`Network::run`], kept from call to call (one per stream): every map of the
/// network has one of its own, so a stream of same-size inputs reuses them all.
#[derive(Debug, Default)]
pub struct Workspace {
    stem: Vec<f32>,
    /// Per stage: its output (kept for the FPN), a spare for its earlier blocks, and a block's
    /// first conv and shortcut.
    scales: [Vec<f32>; 3],
    spare: [Vec<f32>; 3],
    a: [Vec<f32>; 3],
    skip: [Vec<f32>; 3],
    /// The FPN's map per level (1/4, 1/8, 1/16; the first is the fused map the heads read),
    /// and the upsampled coarser map per finer level.
    fpn: [Vec<f32>; 3],
    up: [Vec<f32>; 2],
    /// The heads' trunks alternate between these.
    head: [Vec<f32>; 2],
    /// A head's (N, C, h, w) output before it is turned into `point` or `thing`, where its
    /// conv does not write (N, h, w, C) itself (see `hwc`).
    turned: Vec<f32>,
    /// (N, 7·things, h, w)
    pub detection: Vec<f32>,
    /// (N, F·Z, h, w), channel `z·F + f`; (N, h, w, F·Z) where `hwc` is set
    pub point: Vec<f32>,
    /// Whether `point` and `thing` are laid out (N, h, w, C), each pixel's channels
    /// contiguous, as a caller that samples them wants them (see
    /// [`conv::FusedConv::run_into_hwc`]); off by default.
    pub hwc: bool,
    /// (N, F+1, h, w); (N, h, w, F+1) where `hwc` is set
    pub thing: Vec<f32>,
    /// (N, S, F+1)
    pub stuff: Vec<f32>,
    /// U
    pub unknown: f32,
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

    /// Inference on a borrowed CPU buffer of shape `dims` = (N, T·Z, H, W), read in place (its
    /// channel planes `plane` ≥ H·W floats apart), into `ws` (outputs in `ws.detection`,
    /// `ws.point`, `ws.thing`, `ws.stuff`, `ws.unknown`). A workspace reused for inputs of one
    /// size allocates nothing after the first call.
    pub fn run(
        &self,
        input: &[f32],
        dims: conv::Dims,
        plane: usize,
        ws: &mut Workspace,
    ) -> Result<()> {
        let fd = self.backbone.run(input, dims, plane, ws)?;
        let features = std::mem::take(&mut ws.fpn[0]);
        let heads = self
            .det_head
            .run(&features, fd, ws)
            .and_then(|_| self.emb_head.run(&features, fd, ws));
        ws.fpn[0] = features;
        heads
    }

    fn heads(&self, features: &Tensor, train: bool) -> Result<NetworkOutput> {
        Ok(NetworkOutput {
            detection: self.det_head.forward_t(features, train)?,
            embedding: self.emb_head.forward_t(features, train)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::Weights;
    use candle_core::Device;

    fn max_rel(a: &[f32], b: &Tensor) -> f32 {
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
            / scale
    }

    #[test]
    fn run_on_a_workspace_matches_the_tensor_forward_and_reuses_its_buffers() {
        // The tiny preset, and one with odd block and layer counts (the other ping-pong
        // parities), folded and not (the candle fallback), one image and two.
        let mut odd = ModelConfig::tiny();
        odd.backbone.stage_blocks = [3, 2, 1];
        odd.backbone.head_layers = 3;
        for (cfg, fold, n) in [
            (ModelConfig::tiny(), true, 1),
            (odd.clone(), true, 2),
            (odd, false, 1),
        ] {
            let w = Weights::random(&cfg, 4).unwrap();
            let net = w.network().unwrap();
            let net = if fold { net.fold().unwrap() } else { net };
            let dims = (n, cfg.input_channels(), cfg.grid_h(), cfg.grid_w());
            let x = Tensor::rand(0f32, 1f32, dims, &Device::Cpu).unwrap();
            let input = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let want = net.forward_t(&x, false).unwrap();
            let mut ws = Workspace::default();
            let hw = dims.2 * dims.3;
            net.run(&input, dims, hw, &mut ws).unwrap();
            let check = |ws: &Workspace| {
                for (got, want) in [
                    (&ws.detection, &want.detection),
                    (&ws.point, &want.embedding.point),
                    (&ws.thing, &want.embedding.thing),
                    (&ws.stuff, &want.embedding.stuff),
                ] {
                    let e = max_rel(got, want);
                    assert!(e < 1e-5, "fold {fold}, n {n}: relative difference {e}");
                }
                let u = want.embedding.unknown.to_vec1::<f32>().unwrap()[0];
                assert_eq!(ws.unknown, u);
            };
            check(&ws);
            // A second input of the same size: the same answers, from the same buffers.
            let buffers = |ws: &Workspace| -> Vec<*const f32> {
                let mut v = vec![ws.stem.as_ptr(), ws.detection.as_ptr(), ws.point.as_ptr()];
                for group in [
                    &ws.scales[..],
                    &ws.spare,
                    &ws.a,
                    &ws.skip,
                    &ws.fpn,
                    &ws.up,
                    &ws.head,
                ] {
                    v.extend(group.iter().map(|b| b.as_ptr()));
                }
                v
            };
            let before = buffers(&ws);
            net.run(&input, dims, hw, &mut ws).unwrap();
            check(&ws);
            // The same input with its planes spaced apart, as a stream's BEV lays them out.
            let pad = crate::bev::PLANE_PAD;
            let spaced: Vec<f32> = input
                .chunks_exact(hw)
                .flat_map(|p| p.iter().copied().chain(std::iter::repeat_n(f32::NAN, pad)))
                .collect();
            net.run(&spaced, dims, hw + pad, &mut ws).unwrap();
            check(&ws);
            if fold {
                assert_eq!(buffers(&ws), before, "a buffer was reallocated");
            }
            // The point and thing maps asked for as (N, h, w, C): the same values, each
            // pixel's together.
            let (point, thing) = (ws.point.clone(), ws.thing.clone());
            ws.hwc = true;
            net.run(&input, dims, hw, &mut ws).unwrap();
            let d = want.embedding.point.dims();
            let pixels = d[2] * d[3];
            for (chw, got) in [(&point, &ws.point), (&thing, &ws.thing)] {
                let c = chw.len() / n / pixels;
                let mut turned = Vec::new();
                crate::hwc::images_to_hwc(chw, c, pixels, &mut turned);
                assert_eq!(got, &turned, "fold {fold}, n {n}, {c} channels");
            }
        }
    }
}
