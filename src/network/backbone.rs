//! The residual feature-pyramid backbone (paper, "Backbone network"): residual stages at 1/4,
//! 1/8 and 1/16 of the input, upsampled to 1/4 and fused by residual (additive) connections.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::layers::{upsample2, ConvBn, ResBlock};
use crate::config::ModelConfig;

#[derive(Clone, Debug)]
pub struct Backbone {
    stem: ConvBn,
    stages: Vec<Vec<ResBlock>>,
    laterals: Vec<ConvBn>,
}

impl Backbone {
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let b = &cfg.backbone;
        let stem = ConvBn::load(
            vb.pp("stem"),
            cfg.input_channels(),
            b.stem_width,
            3,
            2,
            true,
        )?;
        let mut stages = Vec::with_capacity(3);
        let mut laterals = Vec::with_capacity(3);
        let mut cin = b.stem_width;
        for (s, (&width, &blocks)) in b.stage_widths.iter().zip(&b.stage_blocks).enumerate() {
            let vbs = vb.pp(format!("stage{s}"));
            let stage = (0..blocks)
                .map(|i| {
                    let (c, stride) = if i == 0 { (cin, 2) } else { (width, 1) };
                    ResBlock::load(vbs.pp(i.to_string()), c, width, stride)
                })
                .collect::<Result<Vec<_>>>()?;
            stages.push(stage);
            laterals.push(ConvBn::plain_1x1(
                vb.pp(format!("lateral{s}")),
                width,
                b.fpn_width,
            )?);
            cin = width;
        }
        Ok(Self {
            stem,
            stages,
            laterals,
        })
    }

    pub fn fold(&self) -> Result<Self> {
        Ok(Self {
            stem: self.stem.fold()?,
            stages: self
                .stages
                .iter()
                .map(|st| st.iter().map(ResBlock::fold).collect())
                .collect::<Result<_>>()?,
            laterals: self
                .laterals
                .iter()
                .map(ConvBn::fold)
                .collect::<Result<_>>()?,
        })
    }

    /// (N, T·Z, H, W) → (N, C, H/4, W/4).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.after_stem(self.stem.forward_t(x, train)?, train)
    }

    /// Inference on a borrowed (N, T·Z, H, W) buffer.
    pub fn forward_slice(&self, x: &[f32], dims: (usize, usize, usize, usize)) -> Result<Tensor> {
        self.after_stem(self.stem.forward_slice(x, dims)?, false)
    }

    fn after_stem(&self, mut x: Tensor, train: bool) -> Result<Tensor> {
        let mut scales = Vec::with_capacity(3);
        for stage in &self.stages {
            for block in stage {
                x = block.forward_t(&x, train)?;
            }
            scales.push(x.clone());
        }
        // Top-down: start at 1/16 and add each finer lateral to the upsampled coarser map.
        let mut fused = self.laterals[2].forward_t(&scales[2], train)?;
        for s in (0..2).rev() {
            fused = self.laterals[s].forward_add(&scales[s], &upsample2(&fused)?, train)?;
        }
        Ok(fused)
    }
}
