//! A spinning multi-beam LiDAR by ray casting: beams at fixed elevations, azimuth steps around a
//! full turn, range limits, Gaussian range noise along the ray, random dropouts, rare spurious
//! returns, and an intensity from the surface's reflectivity and the angle of incidence.

use rayon::prelude::*;

use crate::catalog as cat;
use crate::geometry::Primitive;
use crate::world::World;

#[derive(Clone, Debug)]
pub struct Sensor {
    pub name: &'static str,
    /// Beam elevations in degrees, top first.
    pub elevations: Vec<f64>,
    pub azimuth_steps: usize,
    pub min_range: f64,
    pub max_range: f64,
    pub range_noise: f64,
    pub dropout: f64,
}

impl Sensor {
    fn evenly(top: f64, bottom: f64, beams: usize) -> Vec<f64> {
        (0..beams)
            .map(|i| top + (bottom - top) * i as f64 / (beams - 1) as f64)
            .collect()
    }

    pub fn preset(name: &str) -> Option<Sensor> {
        let base = |name, elevations, azimuth_steps| Sensor {
            name,
            elevations,
            azimuth_steps,
            min_range: 1.0,
            max_range: 120.0,
            range_noise: 0.02,
            dropout: 0.015,
        };
        match name {
            "hdl64" => Some(base("hdl64", Self::evenly(2.0, -24.9, 64), 2000)),
            "vlp32" => Some(base("vlp32", Self::evenly(10.67, -30.67, 32), 1800)),
            "os128" => Some(base("os128", Self::evenly(22.5, -22.5, 128), 1024)),
            _ => None,
        }
    }

    pub const PRESETS: [&'static str; 3] = ["hdl64", "vlp32", "os128"];
}

/// One return: sensor-frame point, intensity, label and instance of what it hit.
pub struct Return {
    pub xyz: [f32; 3],
    pub intensity: f32,
    pub label: u16,
    pub instance: u16,
}

/// A 64-bit mixer for per-ray randomness that does not depend on thread scheduling.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn unit(h: u64) -> f64 {
    ((h >> 11) as f64 + 0.5) / (1u64 << 53) as f64
}

/// Cast one sweep from `pose` (sensor to world) through the world's primitives; `noise_seed`
/// makes the noise of this sweep.
pub fn cast(
    sensor: &Sensor,
    world: &World,
    prims: &[Primitive],
    pose: &[f64; 16],
    noise_seed: u64,
) -> Vec<Return> {
    let origin = [pose[3], pose[7], pose[11]];
    let ego_yaw = pose[4].atan2(pose[0]);
    let n_az = sensor.azimuth_steps;
    let step = std::f64::consts::TAU / n_az as f64;
    // Bin primitives by the azimuth range they cover as seen from the sensor.
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); n_az];
    for (i, p) in prims.iter().enumerate() {
        let (c, r, _, _) = p.shape.bounds();
        let (dx, dy) = (c[0] - origin[0], c[1] - origin[1]);
        let d = dx.hypot(dy);
        if d - r > sensor.max_range {
            continue;
        }
        let r = r + 0.05;
        if d <= r {
            bins.iter_mut().for_each(|b| b.push(i as u32));
            continue;
        }
        let az = (dy.atan2(dx) - ego_yaw).rem_euclid(std::f64::consts::TAU);
        let hw = (r / d).asin();
        let (a0, a1) = (
            ((az - hw) / step).floor() as i64,
            ((az + hw) / step).ceil() as i64,
        );
        for a in a0..=a1 {
            bins[a.rem_euclid(n_az as i64) as usize].push(i as u32);
        }
    }
    let elev: Vec<(f64, f64)> = sensor
        .elevations
        .iter()
        .map(|e| e.to_radians().sin_cos())
        .collect();
    let (ys, yc) = ego_yaw.sin_cos();
    let beams = elev.len();
    (0..n_az)
        .into_par_iter()
        .flat_map_iter(|a| {
            let az = a as f64 * step;
            let (sa, ca) = az.sin_cos();
            let bin = &bins[a];
            let elev = &elev;
            (0..beams).filter_map(move |b| {
                let ray = (a * beams + b) as u64;
                let h = mix(noise_seed ^ ray.wrapping_mul(0x9E37_79B9_7F4A_7C15));
                if unit(h) < sensor.dropout {
                    return None;
                }
                let (se, ce) = elev[b];
                let ds = [ce * ca, ce * sa, se];
                let dw = [yc * ds[0] - ys * ds[1], ys * ds[0] + yc * ds[1], ds[2]];
                let mut best_t = f64::INFINITY;
                let mut best = (cat::UNLABELLED, 0u16, 0.0f32, [0.0; 3]);
                if dw[2] < -1e-9 {
                    let t = -origin[2] / dw[2];
                    let y = origin[1] + t * dw[1];
                    best_t = t;
                    let label = world.ground_label(y);
                    best = (
                        label,
                        0,
                        if label == cat::ROAD { 0.15 } else { 0.3 },
                        [0.0, 0.0, 1.0],
                    );
                }
                for &pi in bin {
                    let p = &prims[pi as usize];
                    if let Some(hit) = p.shape.hit(origin, dw) {
                        if hit.t < best_t {
                            if p.porosity > 0.0
                                && unit(
                                    mix(h ^ (pi as u64 + 1).wrapping_mul(0xD6E8_FEB8_6659_FD93)),
                                ) < p.porosity as f64
                            {
                                continue;
                            }
                            best_t = hit.t;
                            // A sidewalk's face towards the road is the curb.
                            let label = if p.label == cat::SIDEWALK && hit.normal[2].abs() < 0.5 {
                                cat::CURB
                            } else {
                                p.label
                            };
                            best = (label, p.instance, p.reflectivity, hit.normal);
                        }
                    }
                }
                let (u1, u2) = (unit(mix(h ^ 1)), unit(mix(h ^ 2)));
                let gauss = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                // A rare spurious return (dust, multipath): void.
                if unit(mix(h ^ 3)) < 5e-4 {
                    let t = sensor.min_range + unit(mix(h ^ 4)) * 40.0;
                    let p = [(t * ds[0]) as f32, (t * ds[1]) as f32, (t * ds[2]) as f32];
                    return Some(Return {
                        xyz: p,
                        intensity: 0.05,
                        label: cat::UNLABELLED,
                        instance: 0,
                    });
                }
                if !(sensor.min_range..sensor.max_range).contains(&best_t) {
                    return None;
                }
                let t = best_t + sensor.range_noise * gauss;
                let (label, instance, refl, n) = best;
                let cos_inc = -(n[0] * dw[0] + n[1] * dw[1] + n[2] * dw[2]);
                let intensity = (refl as f64 * cos_inc.abs() + 0.02 * (unit(mix(h ^ 5)) - 0.5))
                    .clamp(0.0, 1.0) as f32;
                Some(Return {
                    xyz: [(t * ds[0]) as f32, (t * ds[1]) as f32, (t * ds[2]) as f32],
                    intensity,
                    label,
                    instance,
                })
            })
        })
        .collect()
}
