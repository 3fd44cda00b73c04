//! Ray casting against the primitives scenes are built of: oriented boxes, vertical cone
//! frusta (cylinders when both radii are equal) and ellipsoids. Everything in world metres.

pub type V3 = [f64; 3];

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize(v: V3) -> V3 {
    let n = dot(v, v).sqrt().max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

#[derive(Clone, Copy, Debug)]
pub enum Shape {
    /// Box: centre, half extents (along its yaw, across, up), yaw about +z.
    Box { c: V3, half: V3, yaw: f64 },
    /// Vertical frustum from z0 to z1 with radii r0 (bottom) and r1 (top).
    Frustum {
        c: [f64; 2],
        z0: f64,
        z1: f64,
        r0: f64,
        r1: f64,
    },
    /// Axis-aligned (after yaw) ellipsoid: centre, radii, yaw.
    Ellipsoid { c: V3, r: V3, yaw: f64 },
}

/// A primitive with what a return from it reports.
#[derive(Clone, Copy, Debug)]
pub struct Primitive {
    pub shape: Shape,
    pub label: u16,
    pub instance: u16,
    /// Diffuse reflectivity in [0, 1].
    pub reflectivity: f32,
    /// Probability that a ray passes through (foliage, wire baskets).
    pub porosity: f32,
}

/// A hit: distance along the (unit) ray and the surface normal.
pub struct Hit {
    pub t: f64,
    pub normal: V3,
}

fn rotate_z(v: V3, yaw: f64) -> V3 {
    let (s, c) = yaw.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
}

impl Shape {
    /// Centre and radius of a circle containing the shape's footprint, and its z range.
    pub fn bounds(&self) -> ([f64; 2], f64, f64, f64) {
        match *self {
            Shape::Box { c, half, .. } => (
                [c[0], c[1]],
                half[0].hypot(half[1]),
                c[2] - half[2],
                c[2] + half[2],
            ),
            Shape::Frustum { c, z0, z1, r0, r1 } => (c, r0.max(r1), z0, z1),
            Shape::Ellipsoid { c, r, .. } => {
                ([c[0], c[1]], r[0].max(r[1]), c[2] - r[2], c[2] + r[2])
            }
        }
    }

    /// Nearest intersection with t > 1e-6 of the ray o + t·d (d unit).
    pub fn hit(&self, o: V3, d: V3) -> Option<Hit> {
        match *self {
            Shape::Box { c, half, yaw } => {
                let lo = rotate_z(sub(o, c), -yaw);
                let ld = rotate_z(d, -yaw);
                let (mut t0, mut t1, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0);
                for k in 0..3 {
                    if ld[k].abs() < 1e-12 {
                        if lo[k].abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let (a, b) = ((-half[k] - lo[k]) / ld[k], (half[k] - lo[k]) / ld[k]);
                    let (near, far) = (a.min(b), a.max(b));
                    if near > t0 {
                        t0 = near;
                        axis = k;
                    }
                    t1 = t1.min(far);
                }
                if t0 > t1 || t0 <= 1e-6 {
                    return None;
                }
                let mut n = [0.0; 3];
                n[axis] = -ld[axis].signum();
                Some(Hit {
                    t: t0,
                    normal: rotate_z(n, yaw),
                })
            }
            Shape::Frustum { c, z0, z1, r0, r1 } => {
                let k = (r1 - r0) / (z1 - z0);
                let (px, py, pz) = (o[0] - c[0], o[1] - c[1], o[2] - z0);
                let rr = r0 + k * pz;
                let a = d[0] * d[0] + d[1] * d[1] - k * k * d[2] * d[2];
                let b = 2.0 * (px * d[0] + py * d[1] - rr * k * d[2]);
                let cc = px * px + py * py - rr * rr;
                let mut best: Option<Hit> = None;
                if a.abs() > 1e-12 {
                    let disc = b * b - 4.0 * a * cc;
                    if disc >= 0.0 {
                        let s = disc.sqrt();
                        for t in [(-b - s) / (2.0 * a), (-b + s) / (2.0 * a)] {
                            let z = pz + t * d[2];
                            let r = r0 + k * z;
                            if t > 1e-6
                                && (0.0..=z1 - z0).contains(&z)
                                && r >= 0.0
                                && best.as_ref().is_none_or(|h| t < h.t)
                            {
                                let (x, y) = (px + t * d[0], py + t * d[1]);
                                best = Some(Hit {
                                    t,
                                    normal: normalize([x, y, -k * r]),
                                });
                            }
                        }
                    }
                }
                // Top cap.
                if d[2].abs() > 1e-12 && r1 > 0.0 {
                    let t = (z1 - o[2]) / d[2];
                    let (x, y) = (px + t * d[0], py + t * d[1]);
                    if t > 1e-6 && x * x + y * y <= r1 * r1 && best.as_ref().is_none_or(|h| t < h.t)
                    {
                        best = Some(Hit {
                            t,
                            normal: [0.0, 0.0, 1.0],
                        });
                    }
                }
                best
            }
            Shape::Ellipsoid { c, r, yaw } => {
                let lo = rotate_z(sub(o, c), -yaw);
                let ld = rotate_z(d, -yaw);
                let so = [lo[0] / r[0], lo[1] / r[1], lo[2] / r[2]];
                let sd = [ld[0] / r[0], ld[1] / r[1], ld[2] / r[2]];
                let a = dot(sd, sd);
                let b = 2.0 * dot(so, sd);
                let cc = dot(so, so) - 1.0;
                let disc = b * b - 4.0 * a * cc;
                if disc < 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                let t = [(-b - s) / (2.0 * a), (-b + s) / (2.0 * a)]
                    .into_iter()
                    .find(|&t| t > 1e-6)?;
                let p = [lo[0] + t * ld[0], lo[1] + t * ld[1], lo[2] + t * ld[2]];
                let n = normalize([
                    p[0] / (r[0] * r[0]),
                    p[1] / (r[1] * r[1]),
                    p[2] / (r[2] * r[2]),
                ]);
                Some(Hit {
                    t,
                    normal: rotate_z(n, yaw),
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hits_by_hand() {
        let o = [0.0, 0.0, 0.0];
        let x = [1.0, 0.0, 0.0];
        let b = Shape::Box {
            c: [10.0, 0.0, 0.0],
            half: [1.0, 1.0, 1.0],
            yaw: 0.0,
        };
        let h = b.hit(o, x).unwrap();
        assert!((h.t - 9.0).abs() < 1e-9 && h.normal == [-1.0, 0.0, 0.0]);
        let turned = Shape::Box {
            c: [10.0, 0.0, 0.0],
            half: [1.0, 1.0, 1.0],
            yaw: std::f64::consts::FRAC_PI_4,
        };
        assert!((turned.hit(o, x).unwrap().t - (10.0 - 2f64.sqrt())).abs() < 1e-9);
        let cyl = Shape::Frustum {
            c: [5.0, 0.0],
            z0: -1.0,
            z1: 1.0,
            r0: 0.5,
            r1: 0.5,
        };
        assert!((cyl.hit(o, x).unwrap().t - 4.5).abs() < 1e-9);
        let cone = Shape::Frustum {
            c: [5.0, 0.0],
            z0: -1.0,
            z1: 1.0,
            r0: 1.0,
            r1: 0.0,
        };
        assert!((cone.hit(o, x).unwrap().t - 4.5).abs() < 1e-9); // radius 0.5 at z = 0
        let e = Shape::Ellipsoid {
            c: [3.0, 0.0, 0.0],
            r: [2.0, 1.0, 1.0],
            yaw: 0.0,
        };
        assert!((e.hit(o, x).unwrap().t - 1.0).abs() < 1e-9);
        assert!(b.hit(o, [0.0, 1.0, 0.0]).is_none());
    }
}
