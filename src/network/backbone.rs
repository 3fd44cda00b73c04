//! The residual feature-pyramid backbone (paper, "Backbone network"): residual stages at 1/4,
//! 1/8 and 1/16 of the input, upsampled to 1/4 and fused by residual (additive) connections.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::conv::Dims;
use super::layers::{upsample2, upsample2_into, ConvBn, ResBlock};
use super::Workspace;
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

    /// Inference on borrowed buffers: the fused 1/4-scale map of the (N, T·Z, H, W) input `x`
    /// (its channel planes `plane` floats apart) into `ws.fpn[0]`; every intermediate map goes
    /// to a buffer of `ws` of its own, so that a stream of same-size inputs reuses them all.
    /// Returns the fused map's dims.
    pub fn run(&self, x: &[f32], dims: Dims, plane: usize, ws: &mut Workspace) -> Result<Dims> {
        let mut input = std::mem::take(&mut ws.stem);
        let mut d = self.stem.run_planes(x, dims, plane, &mut input)?;
        let mut scale_dims = [d; 3];
        for (s, stage) in self.stages.iter().enumerate() {
            // The last block writes the stage's own buffer, earlier ones alternate with a spare.
            let mut bufs = [
                std::mem::take(&mut ws.scales[s]),
                std::mem::take(&mut ws.spare[s]),
            ];
            for (i, block) in stage.iter().enumerate() {
                let slot = (stage.len() - 1 - i) % 2;
                let mut dst = std::mem::take(&mut bufs[slot]);
                let src: &[f32] = if i == 0 { &input } else { &bufs[1 - slot] };
                d = block.run(src, d, &mut ws.a[s], &mut ws.skip[s], &mut dst)?;
                bufs[slot] = dst;
            }
            let [out, spare] = bufs;
            ws.spare[s] = spare;
            // The stage's input goes back to its place; its output feeds the next stage.
            match s {
                0 => ws.stem = std::mem::replace(&mut input, out),
                _ => ws.scales[s - 1] = std::mem::replace(&mut input, out),
            }
            scale_dims[s] = d;
        }
        ws.scales[2] = input;
        // Top-down, as in `after_stem`: each level's map in a buffer of its own.
        let mut fd =
            self.laterals[2].run(&ws.scales[2], scale_dims[2], None, None, &mut ws.fpn[2])?;
        for s in (0..2).rev() {
            let ud = upsample2_into(&ws.fpn[s + 1], fd, &mut ws.up[s]);
            if ud != (scale_dims[s].0, ud.1, scale_dims[s].2, scale_dims[s].3) {
                candle_core::bail!(
                    "FPN: upsampled {ud:?} does not match stage {s} {:?}",
                    scale_dims[s]
                );
            }
            fd = self.laterals[s].run(
                &ws.scales[s],
                scale_dims[s],
                Some(&ws.up[s]),
                Some(false),
                &mut ws.fpn[s],
            )?;
        }
        Ok(fd)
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
