//! Building blocks: a convolution followed by batch-norm (foldable for inference), a residual
//! block, and a nearest-neighbour 2× upsample whose gradient is correct in candle 0.11.

use candle_core::{ModuleT, Result, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, VarBuilder};

use super::conv::{self, ConvShape, Dims, FusedConv};

const BN_EPS: f64 = 1e-5;

/// conv → batch-norm (or a bias) → optional ReLU. After [`ConvBn::fold`] the batch-norm is merged
/// into the convolution's weight and bias and the layer runs as one fused kernel pass (bias,
/// residual add and ReLU included), which is what inference runs.
#[derive(Clone, Debug)]
pub struct ConvBn {
    conv: Conv2d,
    bn: Option<BatchNorm>,
    relu: bool,
    fused: Option<FusedConv>,
}

impl ConvBn {
    pub fn load(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        relu: bool,
    ) -> Result<Self> {
        let cfg = Conv2dConfig {
            padding: kernel / 2,
            stride,
            ..Default::default()
        };
        let conv = candle_nn::conv2d_no_bias(cin, cout, kernel, cfg, vb.pp("conv"))?;
        let bn_cfg = BatchNormConfig {
            eps: BN_EPS,
            remove_mean: true,
            affine: true,
            momentum: 0.1,
        };
        let bn = candle_nn::batch_norm(cout, bn_cfg, vb.pp("bn"))?;
        Ok(Self {
            conv,
            bn: Some(bn),
            relu,
            fused: None,
        })
    }

    /// A 1×1 convolution with a bias and no batch-norm (tensors `weight`, `bias` under `vb`).
    pub fn plain_1x1(vb: VarBuilder, cin: usize, cout: usize) -> Result<Self> {
        Ok(Self {
            conv: candle_nn::conv2d(cin, cout, 1, Conv2dConfig::default(), vb)?,
            bn: None,
            relu: false,
            fused: None,
        })
    }

    fn shape(&self) -> Result<ConvShape> {
        let (cout, cin, k, _) = self.conv.weight().dims4()?;
        let cfg = self.conv.config();
        Ok(ConvShape {
            cin,
            cout,
            kernel: k,
            stride: cfg.stride,
            pad: cfg.padding,
        })
    }

    /// Merge batch-norm into the convolution: w' = w·γ/√(var+ε), b' = β − mean·γ/√(var+ε).
    pub fn fold(&self) -> Result<Self> {
        let conv = match &self.bn {
            None => self.conv.clone(),
            Some(bn) => {
                let (gamma, beta) = bn
                    .weight_and_bias()
                    .expect("ConvBn always builds an affine batch-norm");
                let scale = (gamma / (bn.running_var() + bn.eps())?.sqrt()?)?;
                let w = self.conv.weight();
                let cout = w.dim(0)?;
                let w = w.broadcast_mul(&scale.reshape((cout, 1, 1, 1))?)?;
                let b = (beta - (bn.running_mean() * &scale)?)?;
                Conv2d::new(w, Some(b), *self.conv.config())
            }
        };
        let fused = FusedConv::new(self.shape()?, conv.weight(), conv.bias())?;
        Ok(Self {
            conv,
            bn: None,
            relu: self.relu,
            fused,
        })
    }

    /// `relu?(bn(conv(x)) + residual?)`; one fused pass once folded, outside training.
    fn apply(
        &self,
        x: &Tensor,
        train: bool,
        residual: Option<&Tensor>,
        relu: bool,
    ) -> Result<Tensor> {
        if let (Some(f), false) = (&self.fused, train) {
            if x.dtype() == candle_core::DType::F32 && x.device().is_cpu() {
                return f.apply(x, residual, relu);
            }
        }
        let cfg = self.conv.config();
        let mut y = conv::conv2d(x, self.conv.weight(), cfg.stride, cfg.padding)?;
        if let Some(b) = self.conv.bias() {
            y = y.broadcast_add(&b.reshape((1, (), 1, 1))?)?;
        }
        if let Some(bn) = &self.bn {
            y = bn.forward_t(&y, train)?;
        }
        if let Some(r) = residual {
            y = (y + r)?;
        }
        if relu {
            y.relu()
        } else {
            Ok(y)
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.apply(x, train, None, self.relu)
    }

    /// Inference on borrowed CPU buffers: `out` ← the layer's `relu?(bn(conv(x)) + residual?)`
    /// of the (N, C, H, W) buffer `x` (with the layer's own ReLU when `relu` is None). Once
    /// folded this is one kernel pass into `out`, whose capacity is reused; an unfolded layer
    /// (or a shape the kernels do not cover) goes through candle. Returns the output's dims.
    pub fn run(
        &self,
        x: &[f32],
        dims: Dims,
        residual: Option<&[f32]>,
        relu: Option<bool>,
        out: &mut Vec<f32>,
    ) -> Result<Dims> {
        let relu = relu.unwrap_or(self.relu);
        if let Some(f) = &self.fused {
            return f.run_into(x, dims, residual, relu, out);
        }
        let cpu = &candle_core::Device::Cpu;
        let (n, _, h, w) = dims;
        let shape = self.shape()?;
        let (ho, wo) = shape.out_hw(h, w)?;
        let out_dims = (n, shape.cout, ho, wo);
        let r = residual
            .map(|r| Tensor::from_slice(r, out_dims, cpu))
            .transpose()?;
        let y = self.apply(&Tensor::from_slice(x, dims, cpu)?, false, r.as_ref(), relu)?;
        out.clear();
        out.extend(y.flatten_all()?.to_vec1::<f32>()?);
        Ok(out_dims)
    }

    /// [`Self::run`] (its own ReLU, no residual) with the output laid out (N, H, W, C), each
    /// pixel's channels contiguous (see [`super::conv::FusedConv::run_into_hwc`]), through
    /// `turned` (reused) where the layer does not write that layout itself; the dims returned
    /// are still (N, C, H, W).
    pub fn run_hwc(
        &self,
        x: &[f32],
        dims: Dims,
        out: &mut Vec<f32>,
        turned: &mut Vec<f32>,
    ) -> Result<Dims> {
        if let Some(f) = &self.fused {
            return f.run_into_hwc(x, dims, self.relu, out, turned);
        }
        let d @ (_, c, h, w) = self.run(x, dims, None, None, turned)?;
        crate::hwc::images_to_hwc(turned, c, h * w, out);
        Ok(d)
    }

    /// [`Self::run`] (its own ReLU, no residual) of an input whose channel planes lie `plane`
    /// floats apart (see [`super::conv::FusedConv::run_into_planes`]).
    pub fn run_planes(
        &self,
        x: &[f32],
        dims: Dims,
        plane: usize,
        out: &mut Vec<f32>,
    ) -> Result<Dims> {
        if let Some(f) = &self.fused {
            return f.run_into_planes(x, dims, plane, None, self.relu, out);
        }
        let (n, c, h, w) = dims;
        if plane < h * w || x.len() != n * c * plane {
            candle_core::bail!(
                "input of {} values is not {n}×{c} planes of {plane} ({h}×{w})",
                x.len()
            );
        }
        let mut planes = Vec::new();
        super::conv::close_up_planes(x, plane, h * w, &mut planes);
        self.run(&planes, dims, None, None, out)
    }

    /// `self(x) + residual` (no ReLU, whatever the layer's own setting).
    pub fn forward_add(&self, x: &Tensor, residual: &Tensor, train: bool) -> Result<Tensor> {
        self.apply(x, train, Some(residual), false)
    }
}

/// Two 3×3 ConvBn with an identity (or 1×1 ConvBn projection) shortcut, ReLU after the sum.
#[derive(Clone, Debug)]
pub struct ResBlock {
    a: ConvBn,
    b: ConvBn,
    skip: Option<ConvBn>,
}

impl ResBlock {
    pub fn load(vb: VarBuilder, cin: usize, cout: usize, stride: usize) -> Result<Self> {
        let a = ConvBn::load(vb.pp("a"), cin, cout, 3, stride, true)?;
        let b = ConvBn::load(vb.pp("b"), cout, cout, 3, 1, false)?;
        let skip = if stride != 1 || cin != cout {
            Some(ConvBn::load(vb.pp("skip"), cin, cout, 1, stride, false)?)
        } else {
            None
        };
        Ok(Self { a, b, skip })
    }

    pub fn fold(&self) -> Result<Self> {
        Ok(Self {
            a: self.a.fold()?,
            b: self.b.fold()?,
            skip: self.skip.as_ref().map(ConvBn::fold).transpose()?,
        })
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let s = match &self.skip {
            Some(skip) => skip.forward_t(x, train)?,
            None => x.clone(),
        };
        let y = self.a.forward_t(x, train)?;
        self.b.apply(&y, train, Some(&s), true)
    }

    /// Inference on borrowed buffers: `out` ← the block of `x`; `a` and `skip` hold the
    /// intermediate maps (all reused from frame to frame).
    pub fn run(
        &self,
        x: &[f32],
        dims: Dims,
        a: &mut Vec<f32>,
        skip: &mut Vec<f32>,
        out: &mut Vec<f32>,
    ) -> Result<Dims> {
        let shortcut: &[f32] = match &self.skip {
            Some(s) => {
                s.run(x, dims, None, None, skip)?;
                &skip[..]
            }
            None => x,
        };
        let a_dims = self.a.run(x, dims, None, None, a)?;
        self.b.run(a, a_dims, Some(shortcut), Some(true), out)
    }
}

/// Nearest-neighbour 2× upsampling of an (N, C, H, W) buffer into `out` (reused).
pub fn upsample2_into(x: &[f32], (n, c, h, w): Dims, out: &mut Vec<f32>) -> Dims {
    let (h2, w2) = (2 * h, 2 * w);
    out.resize(n * c * h2 * w2, 0.0);
    for (src, dst) in x.chunks_exact(h * w).zip(out.chunks_exact_mut(h2 * w2)) {
        for (r, row) in src.chunks_exact(w).enumerate() {
            let (top, bottom) = dst[2 * r * w2..(2 * r + 2) * w2].split_at_mut(w2);
            for (pair, &v) in top.chunks_exact_mut(2).zip(row) {
                pair.fill(v);
            }
            bottom.copy_from_slice(top);
        }
    }
    (n, c, h2, w2)
}

/// Nearest-neighbour 2× upsampling by broadcast. candle 0.11's `upsample_nearest2d` backward
/// overwrites instead of accumulating the gradient, which is wrong for FPN skips; this is not.
pub fn upsample2(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h, 1, w, 1))?
        .broadcast_as((n, c, h, 2, w, 2))?
        .reshape((n, c, 2 * h, 2 * w))
}
