//! The detection head and the embedding head (paper, "Detection head", "Embedding head").

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};

use super::conv::Dims;
use super::layers::ConvBn;
use super::Workspace;
use crate::config::{ModelConfig, DET_OUTPUTS};

/// `head_layers` 3×3 ConvBn+ReLU layers, shared shape of both heads' trunks.
fn trunk(vb: VarBuilder, cfg: &ModelConfig) -> Result<Vec<ConvBn>> {
    let b = &cfg.backbone;
    (0..b.head_layers)
        .map(|i| {
            let cin = if i == 0 { b.fpn_width } else { b.head_width };
            ConvBn::load(vb.pp(i.to_string()), cin, b.head_width, 3, 1, true)
        })
        .collect()
}

fn run_trunk(layers: &[ConvBn], x: &Tensor, train: bool) -> Result<Tensor> {
    layers
        .iter()
        .try_fold(x.clone(), |x, l| l.forward_t(&x, train))
}

/// The trunk on borrowed buffers, alternating between `bufs`: its output (`x` itself when it
/// has no layer) and that output's dims.
fn run_trunk_into<'a>(
    layers: &[ConvBn],
    x: &'a [f32],
    dims: Dims,
    bufs: &'a mut [Vec<f32>; 2],
) -> Result<(&'a [f32], Dims)> {
    let mut d = dims;
    for (i, l) in layers.iter().enumerate() {
        let slot = i % 2;
        let mut dst = std::mem::take(&mut bufs[slot]);
        let src: &[f32] = if i == 0 { x } else { &bufs[1 - slot] };
        d = l.run(src, d, None, None, &mut dst)?;
        bufs[slot] = dst;
    }
    Ok(match layers.len() {
        0 => (x, d),
        n => (&bufs[(n - 1) % 2], d),
    })
}

fn fold_trunk(layers: &[ConvBn]) -> Result<Vec<ConvBn>> {
    layers.iter().map(ConvBn::fold).collect()
}

/// Four 3×3 convs and a 1×1 conv giving (α, dx, dy, log w, log l, sin 2θ, cos 2θ) for each
/// thing class: channel `class * 7 + j`.
#[derive(Clone, Debug)]
pub struct DetectionHead {
    layers: Vec<ConvBn>,
    out: ConvBn,
}

impl DetectionHead {
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(Self {
            layers: trunk(vb.pp("layers"), cfg)?,
            out: ConvBn::plain_1x1(
                vb.pp("out"),
                cfg.backbone.head_width,
                DET_OUTPUTS * cfg.num_things(),
            )?,
        })
    }

    pub fn fold(&self) -> Result<Self> {
        Ok(Self {
            layers: fold_trunk(&self.layers)?,
            out: self.out.fold()?,
        })
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.out
            .forward_t(&run_trunk(&self.layers, x, train)?, train)
    }

    /// Inference on borrowed buffers: the detection map of `features` into `ws.detection`.
    pub fn run(&self, features: &[f32], dims: Dims, ws: &mut Workspace) -> Result<()> {
        let (src, d) = run_trunk_into(&self.layers, features, dims, &mut ws.head)?;
        self.out.run(src, d, None, None, &mut ws.detection)?;
        Ok(())
    }
}

/// The embedding head: a four-layer trunk, then the point branch (F·Z channels, channel
/// `z * F + f`), the thing branch (F+1 channels: μ then log σ²), the stuff branch (global
/// average pool of the backbone features, one linear map giving (μ, log σ²) per stuff class) and
/// the learned "unknown" score U.
#[derive(Clone, Debug)]
pub struct EmbeddingHead {
    layers: Vec<ConvBn>,
    point: ConvBn,
    thing: ConvBn,
    stuff: Linear,
    unknown: Tensor,
    num_stuff: usize,
}

/// What the embedding head produces for a batch.
pub struct EmbeddingOutput {
    /// (N, F·Z, h, w)
    pub point: Tensor,
    /// (N, F+1, h, w)
    pub thing: Tensor,
    /// (N, S, F+1)
    pub stuff: Tensor,
    /// (1,): the score U of associating with no prototype.
    pub unknown: Tensor,
}

impl EmbeddingHead {
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let f = cfg.embedding_dim;
        let hw = cfg.backbone.head_width;
        let num_stuff = cfg.num_stuff();
        Ok(Self {
            layers: trunk(vb.pp("layers"), cfg)?,
            point: ConvBn::plain_1x1(vb.pp("point"), hw, f * cfg.z_bins)?,
            thing: ConvBn::plain_1x1(vb.pp("thing"), hw, f + 1)?,
            stuff: candle_nn::linear(cfg.backbone.fpn_width, num_stuff * (f + 1), vb.pp("stuff"))?,
            unknown: vb.get_with_hints(1, "unknown_score", candle_nn::Init::Const(-(f as f64)))?,
            num_stuff,
        })
    }

    pub fn fold(&self) -> Result<Self> {
        Ok(Self {
            layers: fold_trunk(&self.layers)?,
            point: self.point.fold()?,
            thing: self.thing.fold()?,
            ..self.clone()
        })
    }

    /// `features` is the backbone's fused map (N, C, h, w).
    pub fn forward_t(&self, features: &Tensor, train: bool) -> Result<EmbeddingOutput> {
        let t = run_trunk(&self.layers, features, train)?;
        let pooled = features.mean(D::Minus1)?.mean(D::Minus1)?; // (N, C)
        let n = pooled.dim(0)?;
        let stuff = self
            .stuff
            .forward(&pooled)?
            .reshape((n, self.num_stuff, ()))?;
        Ok(EmbeddingOutput {
            point: self.point.forward_t(&t, train)?,
            thing: self.thing.forward_t(&t, train)?,
            stuff,
            unknown: self.unknown.clone(),
        })
    }

    /// Inference on borrowed buffers: the point, thing and stuff branches of `features` into
    /// `ws.point` and `ws.thing` (in the layout `ws.hwc` asks for) and `ws.stuff`
    /// (N × S × (F+1)), and U into `ws.unknown`.
    pub fn run(&self, features: &[f32], dims: Dims, ws: &mut Workspace) -> Result<()> {
        let (src, d) = run_trunk_into(&self.layers, features, dims, &mut ws.head)?;
        if ws.hwc {
            self.point.run_hwc(src, d, &mut ws.point, &mut ws.turned)?;
            self.thing.run_hwc(src, d, &mut ws.thing, &mut ws.turned)?;
        } else {
            self.point.run(src, d, None, None, &mut ws.point)?;
            self.thing.run(src, d, None, None, &mut ws.thing)?;
        }
        // Stuff: global average pool of the features (summed in f64: a plane of the paper
        // preset has 65,536 values), then the linear map (y = W·x + b).
        let (n, c, h, w) = dims;
        let weight = self.stuff.weight().to_vec2::<f32>()?;
        let bias = match self.stuff.bias() {
            Some(b) => b.to_vec1::<f32>()?,
            None => vec![0.0; weight.len()],
        };
        ws.stuff.clear();
        for image in features.chunks_exact(c * h * w) {
            let pooled: Vec<f32> = image
                .chunks_exact(h * w)
                .map(|plane| (plane.iter().map(|&v| v as f64).sum::<f64>() / (h * w) as f64) as f32)
                .collect();
            ws.stuff.extend(
                weight.iter().zip(&bias).map(|(row, b)| {
                    b + row.iter().zip(&pooled).map(|(wi, xi)| wi * xi).sum::<f32>()
                }),
            );
        }
        debug_assert_eq!(
            ws.stuff.len(),
            n * self.num_stuff * (weight.len() / self.num_stuff)
        );
        ws.unknown = self.unknown.flatten_all()?.to_vec1::<f32>()?[0];
        Ok(())
    }
}
