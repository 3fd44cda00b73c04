//! BEV input: each sweep is voxelized by reversed trilinear interpolation (every point spreads
//! weight over the 8 voxel centres around it, weights summing to 1 inside the grid); the height
//! bins become channels, and the sweeps are stacked along the channels, newest first:
//! channel `t * Z + z` holds height bin `z` of sweep `t`, and pixel `(row, col)` is the cell at
//! `y = y_min + (row + ½)·v`, `x = x_min + (col + ½)·v`.

use rayon::prelude::*;

use crate::config::ModelConfig;
use crate::interp::{axis_weights, grid_coord};
use crate::sweep::Pose;

/// Number of floats of the BEV input of `cfg`.
pub fn input_len(cfg: &ModelConfig) -> usize {
    cfg.input_channels() * cfg.grid_h() * cfg.grid_w()
}

/// Voxelize one sweep's points (already in the newest sensor frame) into `out`, a Z×H×W block.
pub fn splat_sweep(cfg: &ModelConfig, points: impl Iterator<Item = [f32; 3]>, out: &mut [f32]) {
    let (h, w, z) = (cfg.grid_h(), cfg.grid_w(), cfg.z_bins);
    debug_assert_eq!(out.len(), z * h * w);
    let (v, vz) = (cfg.voxel_size, cfg.z_step());
    for p in points {
        if !cfg.roi.contains(p) {
            continue;
        }
        let xs = axis_weights(grid_coord(p[0], cfg.roi.x[0], v), w);
        let ys = axis_weights(grid_coord(p[1], cfg.roi.y[0], v), h);
        let zs = axis_weights(grid_coord(p[2], cfg.roi.z[0], vz), z);
        for (zi, wz) in zs {
            for (yi, wy) in ys {
                let row = (zi * h + yi) * w;
                let wzy = wz * wy;
                for (xi, wx) in xs {
                    out[row + xi] += wzy * wx;
                }
            }
        }
    }
}

/// Fill `out` (length [`input_len`]) with the BEV input of up to T sweeps, each given with its
/// transform into the newest sensor frame, newest first. Missing sweeps leave zero channels.
pub fn voxelize(cfg: &ModelConfig, sweeps: &[(&[[f32; 3]], Pose)], out: &mut [f32]) {
    let block = cfg.z_bins * cfg.grid_h() * cfg.grid_w();
    assert_eq!(
        out.len(),
        block * cfg.sweeps,
        "BEV buffer has the wrong size"
    );
    out.par_chunks_mut(block)
        .enumerate()
        .for_each(|(t, chunk)| {
            chunk.fill(0.0);
            if let Some((points, to_newest)) = sweeps.get(t) {
                if *to_newest == Pose::IDENTITY {
                    splat_sweep(cfg, points.iter().copied(), chunk);
                } else {
                    splat_sweep(cfg, points.iter().map(|p| to_newest.apply(*p)), chunk);
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(cfg: &ModelConfig, pts: &[[f32; 3]]) -> Vec<f32> {
        let mut out = vec![0.0; input_len(cfg)];
        voxelize(cfg, &[(pts, Pose::IDENTITY)], &mut out);
        out
    }

    #[test]
    fn one_point_spreads_its_trilinear_weights() {
        let cfg = ModelConfig::tiny(); // 0.5 m cells from -16, z bins of 1 m from -2.5
        let (h, w) = (cfg.grid_h(), cfg.grid_w());
        // x = -16 + 0.5·(3 + 0.5) + 0.5·0.25 → u = 3.25; y → v = 5.5; z → w = 1.0 exactly.
        let p = [-16.0 + 0.5 * 3.75, -16.0 + 0.5 * 6.0, -2.5 + 1.5];
        let g = grid(&cfg, &[p]);
        let at = |z: usize, r: usize, c: usize| g[(z * h + r) * w + c];
        let expect = [
            ((1, 5, 3), 0.75 * 0.5),
            ((1, 5, 4), 0.25 * 0.5),
            ((1, 6, 3), 0.75 * 0.5),
            ((1, 6, 4), 0.25 * 0.5),
        ];
        for ((z, r, c), want) in expect {
            assert!((at(z, r, c) - want).abs() < 1e-6, "cell {z},{r},{c}");
        }
        let total: f32 = g.iter().sum();
        assert!((total - 1.0).abs() < 1e-5);
    }

    #[test]
    fn a_point_one_voxel_over_moves_the_bev_by_one_cell() {
        let cfg = ModelConfig::tiny();
        let (h, w) = (cfg.grid_h(), cfg.grid_w());
        let p = [1.13, -2.71, -0.9];
        let a = grid(&cfg, &[p]);
        let b = grid(&cfg, &[[p[0] + cfg.voxel_size, p[1], p[2]]]);
        for z in 0..cfg.z_bins {
            for r in 0..h {
                for c in 1..w {
                    let i = (z * h + r) * w;
                    assert!((b[i + c] - a[i + c - 1]).abs() < 1e-6);
                }
            }
        }
        let c = grid(&cfg, &[[p[0], p[1] + cfg.voxel_size, p[2]]]);
        for z in 0..cfg.z_bins {
            for r in 1..h {
                for col in 0..w {
                    let i = |r: usize| (z * h + r) * w + col;
                    assert!((c[i(r)] - a[i(r - 1)]).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn sweeps_fill_their_own_channels_and_outside_points_are_skipped() {
        let cfg = ModelConfig::tiny();
        let block = cfg.z_bins * cfg.grid_h() * cfg.grid_w();
        let mut out = vec![1.0; input_len(&cfg)];
        let near = [[0.1, 0.2, -1.0]];
        let far = [[100.0, 0.0, 0.0]];
        voxelize(
            &cfg,
            &[(&far[..], Pose::IDENTITY), (&near[..], Pose::IDENTITY)],
            &mut out,
        );
        let s0: f32 = out[..block].iter().sum();
        let s1: f32 = out[block..2 * block].iter().sum();
        assert_eq!(s0, 0.0);
        assert!((s1 - 1.0).abs() < 1e-5);
    }
}
