//! A small ray-cast driving scene for benchmarks: a 64-beam spinning LiDAR 1.73 m above flat
//! ground, a ring of buildings, parked and moving boxes, and an ego car driving and turning, so
//! that sweeps have a real LiDAR's density pattern and the history needs ego-motion compensation.
//! (The full open-set simulator is a separate tool; this is only load for `osis bench`.)

const SENSOR_HEIGHT: f64 = 1.73;
const BEAMS: usize = 64;
const ELEVATION_DEG: (f64, f64) = (2.0, -24.9);
const MAX_RANGE: f64 = 120.0;

struct Aabb {
    lo: [f64; 3],
    hi: [f64; 3],
}

impl Aabb {
    fn hit(&self, o: [f64; 3], d: [f64; 3]) -> Option<f64> {
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for k in 0..3 {
            let inv = 1.0 / d[k];
            let (a, b) = ((self.lo[k] - o[k]) * inv, (self.hi[k] - o[k]) * inv);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        (t0 <= t1 && t0 > 0.0).then_some(t0)
    }
}

struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

pub struct Scene {
    boxes: Vec<Aabb>,
}

/// A sweep in the sensor frame with its sensor-to-world pose.
pub struct SimSweep {
    pub points: Vec<f32>,
    pub pose: [f64; 16],
    pub timestamp_ns: i64,
}

impl Scene {
    pub fn new(seed: u64) -> Self {
        let mut rng = Lcg(seed);
        let mut boxes = Vec::new();
        let b = |cx: f64, cy: f64, l: f64, w: f64, h: f64| Aabb {
            lo: [cx - l / 2.0, cy - w / 2.0, 0.0],
            hi: [cx + l / 2.0, cy + w / 2.0, h],
        };
        // Buildings along both sides of a 16 m wide street, and across its far ends.
        for i in 0..12 {
            let x = -70.0 + i as f64 * 13.0;
            let h = 6.0 + 10.0 * rng.next();
            boxes.push(b(x, 18.0 + 4.0 * rng.next(), 11.0, 8.0, h));
            boxes.push(b(x, -18.0 - 4.0 * rng.next(), 11.0, 8.0, h));
        }
        boxes.push(b(90.0, 0.0, 4.0, 200.0, 20.0));
        boxes.push(b(-90.0, 0.0, 4.0, 200.0, 20.0));
        // Parked cars, pedestrians on the sidewalks, some clutter on the road.
        for i in 0..24 {
            let x = -60.0 + i as f64 * 5.5 + rng.next();
            let side = if i % 2 == 0 { 6.5 } else { -6.5 };
            boxes.push(b(x, side, 4.4, 1.8, 1.5));
        }
        for _ in 0..30 {
            let x = -60.0 + 120.0 * rng.next();
            let y = (if rng.next() < 0.5 { 1.0 } else { -1.0 }) * (9.0 + 3.0 * rng.next());
            boxes.push(b(x, y, 0.5, 0.6, 1.6 + 0.3 * rng.next()));
        }
        for _ in 0..10 {
            let x = -50.0 + 100.0 * rng.next();
            let y = -4.0 + 8.0 * rng.next();
            boxes.push(b(x, y, 0.4, 0.4, 0.7));
        }
        Scene { boxes }
    }

    /// Sweep `t` (10 Hz) of a car driving at 8 m/s while turning slowly, with about
    /// `points` returns.
    pub fn sweep(&self, t: usize, points: usize) -> SimSweep {
        let yaw = 0.01 * t as f64;
        let pos = [
            -20.0 + 0.8 * t as f64,
            0.5 * (0.1 * t as f64).sin(),
            SENSOR_HEIGHT,
        ];
        let (s, c) = yaw.sin_cos();
        let azimuths = points.div_ceil(BEAMS);
        let mut out = Vec::with_capacity(azimuths * BEAMS * 4);
        for a in 0..azimuths {
            let az = a as f64 / azimuths as f64 * std::f64::consts::TAU;
            for beam in 0..BEAMS {
                let el = (ELEVATION_DEG.0
                    + (ELEVATION_DEG.1 - ELEVATION_DEG.0) * beam as f64 / (BEAMS - 1) as f64)
                    .to_radians();
                // Direction in the sensor frame, then in the world frame.
                let ds = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                let dw = [c * ds[0] - s * ds[1], s * ds[0] + c * ds[1], ds[2]];
                let mut t_hit = if dw[2] < 0.0 {
                    -pos[2] / dw[2]
                } else {
                    f64::INFINITY
                };
                for bx in &self.boxes {
                    if let Some(th) = bx.hit(pos, dw) {
                        t_hit = t_hit.min(th);
                    }
                }
                if t_hit < MAX_RANGE {
                    let r = t_hit as f32;
                    out.extend_from_slice(&[
                        r * ds[0] as f32,
                        r * ds[1] as f32,
                        r * ds[2] as f32,
                        0.5,
                    ]);
                }
                if out.len() / 4 == points {
                    break;
                }
            }
        }
        SimSweep {
            points: out,
            pose: [
                c, -s, 0.0, pos[0], s, c, 0.0, pos[1], 0.0, 0.0, 1.0, pos[2], 0.0, 0.0, 0.0, 1.0,
            ],
            timestamp_ns: t as i64 * 100_000_000,
        }
    }
}
