//! Building blocks: a convolution followed by batch-norm (foldable for inference), a residual
//! block, and a nearest-neighbour 2× upsample whose gradient is correct in candle 0.11.

use candle_core::{Module, ModuleT, Result, Tensor};
use candle_nn::{BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, VarBuilder};

const BN_EPS: f64 = 1e-5;

/// conv (no bias) → batch-norm → optional ReLU. After [`ConvBn::fold`] the batch-norm is merged
/// into the convolution's weight and bias, which is what inference runs.
#[derive(Clone, Debug)]
pub struct ConvBn {
    conv: Conv2d,
    bn: Option<BatchNorm>,
    relu: bool,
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
        })
    }

    /// Merge batch-norm into the convolution: w' = w·γ/√(var+ε), b' = β − mean·γ/√(var+ε).
    pub fn fold(&self) -> Result<Self> {
        let Some(bn) = &self.bn else {
            return Ok(self.clone());
        };
        let (gamma, beta) = bn
            .weight_and_bias()
            .expect("ConvBn always builds an affine batch-norm");
        let scale = (gamma / (bn.running_var() + bn.eps())?.sqrt()?)?;
        let w = self.conv.weight();
        let cout = w.dim(0)?;
        let w = w.broadcast_mul(&scale.reshape((cout, 1, 1, 1))?)?;
        let b = (beta - (bn.running_mean() * &scale)?)?;
        let conv = Conv2d::new(w, Some(b), *self.conv.config());
        Ok(Self {
            conv,
            bn: None,
            relu: self.relu,
        })
    }

    /// Conv + BN without the ReLU (for the second conv of a residual block).
    fn forward_linear(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.conv.forward(x)?;
        match &self.bn {
            Some(bn) => bn.forward_t(&y, train),
            None => Ok(y),
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.forward_linear(x, train)?;
        if self.relu {
            y.relu()
        } else {
            Ok(y)
        }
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
        let y = self.b.forward_linear(&self.a.forward_t(x, train)?, train)?;
        let s = match &self.skip {
            Some(skip) => skip.forward_linear(x, train)?,
            None => x.clone(),
        };
        (y + s)?.relu()
    }
}

/// Nearest-neighbour 2× upsampling by broadcast. candle 0.11's `upsample_nearest2d` backward
/// overwrites instead of accumulating the gradient, which is wrong for FPN skips; this is not.
pub fn upsample2(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h, 1, w, 1))?
        .broadcast_as((n, c, h, 2, w, 2))?
        .reshape((n, c, 2 * h, 2 * w))
}

/// A 1×1 convolution with bias.
pub fn conv1x1(vb: VarBuilder, cin: usize, cout: usize) -> Result<Conv2d> {
    candle_nn::conv2d(cin, cout, 1, Conv2dConfig::default(), vb)
}
