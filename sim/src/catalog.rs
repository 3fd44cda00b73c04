//! Every label of Sim4D, and how each object type is built from primitives. Object types have
//! label ids of their own, so that a split's contents can be audited from its labels.

use osis::rng::SplitMix64;

use crate::geometry::{Primitive, Shape};

/// What a label is in the benchmark's design (the split decides how it is annotated).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    Thing,
    Stuff,
    /// An object type present in train (unannotated) and annotated in val/test.
    Unknown,
    /// An object type only in the rare split (annotated there).
    Rare,
    Background,
    Void,
}

pub struct LabelDef {
    pub id: u16,
    pub name: &'static str,
    pub role: Role,
}

macro_rules! labels {
    ($($konst:ident = $id:literal $name:literal $role:ident,)*) => {
        $(pub const $konst: u16 = $id;)*
        pub const LABELS: &[LabelDef] = &[$(LabelDef { id: $id, name: $name, role: Role::$role },)*];
    };
}

labels! {
    UNLABELLED = 0 "unlabelled" Void,
    VEHICLE = 1 "vehicle" Thing,
    PEDESTRIAN = 2 "pedestrian" Thing,
    MOTORBIKE = 3 "motorbike" Thing,
    ROAD = 10 "road" Stuff,
    SIDEWALK = 40 "sidewalk" Background,
    CURB = 41 "curb" Background,
    TERRAIN = 42 "terrain" Background,
    BUILDING = 50 "building" Background,
    WALL = 51 "wall" Background,
    VEGETATION = 70 "vegetation" Background,
    TRUNK = 71 "trunk" Background,
    POLE = 80 "pole" Background,
    SIGN = 81 "traffic-sign" Background,
    CONE = 100 "traffic-cone" Unknown,
    BARREL = 101 "barrel" Unknown,
    BIN = 102 "bin" Unknown,
    CRATE = 103 "box" Unknown,
    DEBRIS = 104 "debris" Unknown,
    CART = 105 "shopping-cart" Unknown,
    STROLLER = 106 "stroller" Unknown,
    DOG = 107 "dog" Unknown,
    BARRIER = 108 "construction-barrier" Unknown,
    BICYCLE = 109 "bicycle" Unknown,
    // Random assemblies of boxes, cylinders and ellipsoids, 0.6–5.5 m long and up to 3 m high:
    // no split's object type, only the extra unlabelled objects of a `train` split generated
    // with clutter (`SplitSpec::clutter`), so that U is learned from more than small objects.
    CLUTTER = 110 "clutter" Unknown,
    HORSE = 150 "horse" Rare,
    DEER = 151 "deer" Rare,
    FORKLIFT = 152 "forklift" Rare,
    TRACTOR = 153 "tractor" Rare,
    WHEELCHAIR = 154 "wheelchair" Rare,
    FALLEN_TREE = 155 "fallen-tree" Rare,
    DEBRIS_PILE = 156 "debris-pile" Rare,
}

/// The label id predictions use for "unknown".
pub const PREDICTED_UNKNOWN: u16 = 255;

pub fn role(id: u16) -> Role {
    LABELS
        .iter()
        .find(|l| l.id == id)
        .map_or(Role::Void, |l| l.role)
}

pub const UNKNOWN_TYPES: &[u16] = &[
    CONE, BARREL, BIN, CRATE, DEBRIS, CART, STROLLER, DOG, BARRIER, BICYCLE,
];
pub const RARE_TYPES: &[u16] = &[
    HORSE,
    DEER,
    FORKLIFT,
    TRACTOR,
    WHEELCHAIR,
    FALLEN_TREE,
    DEBRIS_PILE,
];

/// Body styles of the vehicle class.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum VehicleStyle {
    Car,
    Van,
    Truck,
}

/// An object type with the dimensions drawn for one instance.
#[derive(Clone, Debug)]
pub struct Appearance {
    pub label: u16,
    pub style: VehicleStyle,
    /// Length (along heading), width, height.
    pub dims: [f64; 3],
    pub reflectivity: f32,
    /// Per-instance variation of multi-part shapes (debris piles).
    pub seed: u64,
}

impl Appearance {
    pub fn new(label: u16, rng: &mut SplitMix64) -> Self {
        let mut style = VehicleStyle::Car;
        let dims = match label {
            VEHICLE => {
                let u = rng.unit();
                style = if u < 0.7 {
                    VehicleStyle::Car
                } else if u < 0.9 {
                    VehicleStyle::Van
                } else {
                    VehicleStyle::Truck
                };
                match style {
                    VehicleStyle::Car => [
                        rng.range(3.9, 4.9),
                        rng.range(1.7, 1.9),
                        rng.range(1.4, 1.6),
                    ],
                    VehicleStyle::Van => [
                        rng.range(4.8, 5.6),
                        rng.range(1.9, 2.1),
                        rng.range(1.9, 2.3),
                    ],
                    VehicleStyle::Truck => [
                        rng.range(7.0, 10.0),
                        rng.range(2.3, 2.55),
                        rng.range(3.0, 3.6),
                    ],
                }
            }
            PEDESTRIAN => [
                rng.range(0.25, 0.35),
                rng.range(0.45, 0.65),
                rng.range(1.5, 1.95),
            ],
            MOTORBIKE => [
                rng.range(1.8, 2.2),
                rng.range(0.7, 0.9),
                rng.range(1.4, 1.6),
            ],
            CONE => [0.36, 0.36, rng.range(0.45, 0.9)],
            BARREL => {
                let d = rng.range(0.55, 0.65);
                [d, d, rng.range(0.85, 0.95)]
            }
            BIN => [
                rng.range(0.55, 0.7),
                rng.range(0.55, 0.7),
                rng.range(0.9, 1.15),
            ],
            CRATE => [
                rng.range(0.3, 1.2),
                rng.range(0.3, 1.0),
                rng.range(0.3, 1.0),
            ],
            DEBRIS => [
                rng.range(0.3, 0.8),
                rng.range(0.3, 0.7),
                rng.range(0.05, 0.25),
            ],
            CART => [0.9, 0.55, 1.0],
            STROLLER => [0.85, 0.55, 1.05],
            DOG => [
                rng.range(0.5, 1.0),
                rng.range(0.2, 0.3),
                rng.range(0.45, 0.8),
            ],
            BARRIER => [rng.range(1.5, 2.5), 0.5, 0.95],
            BICYCLE => [1.7, 0.5, 1.05],
            HORSE => [rng.range(2.0, 2.4), 0.65, rng.range(2.0, 2.3)],
            DEER => [rng.range(1.3, 1.7), 0.4, rng.range(1.3, 1.6)],
            FORKLIFT => [3.0, 1.15, 2.2],
            TRACTOR => [rng.range(3.5, 4.2), 1.8, 2.7],
            WHEELCHAIR => [1.0, 0.65, 0.95],
            FALLEN_TREE => [rng.range(4.0, 7.0), 1.2, rng.range(0.5, 0.8)],
            DEBRIS_PILE => [rng.range(1.5, 3.0), rng.range(1.2, 2.5), 0.6],
            CLUTTER => {
                let l = rng.range(0.6, 5.5);
                [l, rng.range(0.4, l.min(2.5)), rng.range(0.3, 3.0)]
            }
            _ => [1.0, 1.0, 1.0],
        };
        let reflectivity = match label {
            VEHICLE | MOTORBIKE | FORKLIFT | TRACTOR => rng.range(0.3, 0.9),
            CONE | BARRIER => 0.9,
            PEDESTRIAN | DOG | HORSE | DEER | STROLLER => rng.range(0.2, 0.5),
            _ => rng.range(0.2, 0.6),
        } as f32;
        Self {
            label,
            style,
            dims,
            reflectivity,
            seed: rng.next_u64(),
        }
    }

    /// The primitives of this object at BEV pose (x, y, yaw) on the ground, with `phase` the
    /// walking cycle (radians) for legged objects.
    pub fn build(
        &self,
        instance: u16,
        x: f64,
        y: f64,
        yaw: f64,
        phase: f64,
        out: &mut Vec<Primitive>,
    ) {
        let [l, w, h] = self.dims;
        let mut p = Parts {
            out,
            x,
            y,
            yaw,
            label: self.label,
            instance,
            reflectivity: self.reflectivity,
        };
        let swing = phase.sin();
        match self.label {
            VEHICLE => match self.style {
                VehicleStyle::Truck => {
                    p.bx(l / 2.0 - 0.9, 0.0, 0.4, 0.85 * h, 1.8, w, 0.0);
                    p.bx(-0.95, 0.0, 0.9, h, l - 1.9, w, 0.0);
                    p.bx(-0.95, 0.0, 0.5, 0.9, l - 1.9, w * 0.9, 0.0);
                }
                style => {
                    let cabin = if style == VehicleStyle::Van {
                        0.8
                    } else {
                        0.55
                    };
                    p.bx(0.0, 0.0, 0.3, 0.62 * h, l, w, 0.0);
                    p.bx(-0.05 * l, 0.0, 0.62 * h, h, cabin * l, 0.9 * w, 0.0);
                    for (fx, fy) in [(0.33, 1.0), (0.33, -1.0), (-0.33, 1.0), (-0.33, -1.0)] {
                        p.bx(fx * l, fy * (w / 2.0 - 0.15), 0.0, 0.62, 0.62, 0.25, 0.0);
                    }
                }
            },
            PEDESTRIAN => {
                let leg = 0.47 * h;
                p.bx(0.15 * swing, 0.1 * w, 0.0, leg, 0.14, 0.14, 0.0);
                p.bx(-0.15 * swing, -0.1 * w, 0.0, leg, 0.14, 0.14, 0.0);
                p.bx(0.0, 0.0, leg, 0.82 * h, l, 0.75 * w, 0.0);
                p.bx(-0.1 * swing, 0.45 * w, 0.5 * h, 0.8 * h, 0.1, 0.09, 0.0);
                p.bx(0.1 * swing, -0.45 * w, 0.5 * h, 0.8 * h, 0.1, 0.09, 0.0);
                let [hx, hy] = p.world(0.0, 0.0);
                p.put(
                    Shape::Ellipsoid {
                        c: [hx, hy, 0.9 * h],
                        r: [0.1, 0.09, 0.1 * h / 1.75],
                        yaw,
                    },
                    0.0,
                );
            }
            MOTORBIKE => {
                p.bx(0.0, 0.0, 0.35, 0.85, 0.7 * l, 0.35, 0.0);
                p.bx(0.33 * l, 0.0, 0.0, 0.62, 0.62, 0.12, 0.0);
                p.bx(-0.33 * l, 0.0, 0.0, 0.62, 0.62, 0.12, 0.0);
                p.bx(-0.1, 0.0, 0.85, 0.85 * h, 0.35, 0.45, 0.0); // rider
                let [hx, hy] = p.world(-0.05, 0.0);
                p.put(
                    Shape::Ellipsoid {
                        c: [hx, hy, 0.92 * h],
                        r: [0.13, 0.12, 0.13],
                        yaw,
                    },
                    0.0,
                );
            }
            CONE => {
                let [cx, cy] = p.world(0.0, 0.0);
                p.put(
                    Shape::Frustum {
                        c: [cx, cy],
                        z0: 0.03,
                        z1: h,
                        r0: 0.16,
                        r1: 0.03,
                    },
                    0.0,
                );
                p.bx(0.0, 0.0, 0.0, 0.03, 0.36, 0.36, 0.0);
            }
            BARREL => {
                let [cx, cy] = p.world(0.0, 0.0);
                p.put(
                    Shape::Frustum {
                        c: [cx, cy],
                        z0: 0.0,
                        z1: h,
                        r0: l / 2.0,
                        r1: l / 2.0,
                    },
                    0.0,
                );
            }
            BIN => {
                p.bx(0.0, 0.0, 0.05, 0.92 * h, l, w, 0.0);
                p.bx(0.03, 0.0, 0.92 * h, h, l + 0.06, w + 0.04, 0.0);
            }
            CRATE => p.bx(0.0, 0.0, 0.0, h, l, w, 0.0),
            DEBRIS => {
                p.bx(0.0, 0.0, 0.0, h, l, w, 0.0);
                p.bx(0.4 * l, 0.3 * w, 0.0, 0.6 * h, 0.5 * l, 0.6 * w, 0.0);
            }
            CART => {
                p.bx(0.0, 0.0, 0.45, 0.95, 0.85, 0.55, 0.45);
                for (fx, fy) in [(0.35, 0.22), (0.35, -0.22), (-0.35, 0.22), (-0.35, -0.22)] {
                    p.bx(fx, fy, 0.0, 0.45, 0.04, 0.04, 0.0);
                }
                p.bx(-0.45, 0.0, 0.95, 1.0, 0.04, 0.55, 0.0);
            }
            STROLLER => {
                let [cx, cy] = p.world(0.05, 0.0);
                p.put(
                    Shape::Ellipsoid {
                        c: [cx, cy, 0.65],
                        r: [0.4, 0.27, 0.25],
                        yaw,
                    },
                    0.25,
                );
                p.bx(-0.38, 0.0, 0.4, 1.05, 0.04, 0.45, 0.0);
                for (fx, fy) in [(0.3, 0.22), (0.3, -0.22), (-0.3, 0.22), (-0.3, -0.22)] {
                    p.bx(fx, fy, 0.0, 0.4, 0.08, 0.04, 0.0);
                }
            }
            DOG | HORSE | DEER => {
                // Four legs, an elongated body, a neck and a head, walking.
                let leg = 0.5 * h;
                for (fx, fy, ph) in [
                    (0.35, 0.3, 0.0),
                    (0.35, -0.3, 3.1),
                    (-0.35, 0.3, 3.1),
                    (-0.35, -0.3, 0.0),
                ] {
                    p.bx(
                        fx * l + 0.06 * l * (phase + ph).sin(),
                        fy * w,
                        0.0,
                        leg,
                        0.08 * l.max(0.7),
                        0.1 * w.max(0.5),
                        0.0,
                    );
                }
                let [bxw, byw] = p.world(0.0, 0.0);
                p.put(
                    Shape::Ellipsoid {
                        c: [bxw, byw, leg + 0.14 * h],
                        r: [0.45 * l, 0.5 * w, 0.16 * h],
                        yaw,
                    },
                    0.0,
                );
                let [nx, ny] = p.world(0.45 * l, 0.0);
                p.put(
                    Shape::Ellipsoid {
                        c: [nx, ny, 0.8 * h],
                        r: [0.12 * l, 0.3 * w, 0.15 * h],
                        yaw,
                    },
                    0.0,
                );
                let [hx, hy] = p.world(0.55 * l, 0.0);
                p.put(
                    Shape::Ellipsoid {
                        c: [hx, hy, 0.93 * h],
                        r: [0.1 * l, 0.28 * w, 0.07 * h],
                        yaw,
                    },
                    0.0,
                );
            }
            BARRIER => {
                p.bx(0.0, 0.0, 0.6, 0.9, l, 0.12, 0.0);
                p.bx(0.4 * l, 0.0, 0.0, 0.6, 0.1, w, 0.0);
                p.bx(-0.4 * l, 0.0, 0.0, 0.6, 0.1, w, 0.0);
            }
            BICYCLE => {
                p.bx(0.0, 0.0, 0.45, 0.85, 0.9, 0.05, 0.0);
                p.bx(0.55, 0.0, 0.0, 0.68, 0.66, 0.04, 0.3);
                p.bx(-0.55, 0.0, 0.0, 0.68, 0.66, 0.04, 0.3);
                p.bx(0.45, 0.0, 0.95, 1.0, 0.05, 0.5, 0.0);
            }
            FORKLIFT => {
                p.bx(-0.2, 0.0, 0.2, 1.3, 2.2, w, 0.0);
                for (fx, fy) in [(0.5, 0.5), (0.5, -0.5), (-0.6, 0.5), (-0.6, -0.5)] {
                    p.bx(fx, fy * w, 1.3, h, 0.06, 0.06, 0.0);
                }
                p.bx(0.0, 0.0, h - 0.05, h, 1.2, w, 0.0);
                p.bx(1.0, 0.0, 0.05, h + 0.2, 0.15, 0.9, 0.0);
                p.bx(1.55, 0.25, 0.05, 0.12, 1.0, 0.12, 0.0);
                p.bx(1.55, -0.25, 0.05, 0.12, 1.0, 0.12, 0.0);
            }
            TRACTOR => {
                p.bx(0.25 * l, 0.0, 0.6, 1.5, 0.55 * l, 0.5 * w, 0.0);
                p.bx(-0.2 * l, 0.0, 0.9, h, 0.3 * l, 0.65 * w, 0.0);
                p.bx(-0.22 * l, 0.5 * w - 0.25, 0.0, 1.5, 1.5, 0.45, 0.0);
                p.bx(-0.22 * l, -(0.5 * w - 0.25), 0.0, 1.5, 1.5, 0.45, 0.0);
                p.bx(0.33 * l, 0.4 * w, 0.0, 0.85, 0.85, 0.3, 0.0);
                p.bx(0.33 * l, -0.4 * w, 0.0, 0.85, 0.85, 0.3, 0.0);
            }
            WHEELCHAIR => {
                p.bx(0.05, 0.0, 0.48, 0.53, 0.45, 0.45, 0.0);
                p.bx(-0.2, 0.0, 0.53, h, 0.05, 0.45, 0.0);
                p.bx(-0.05, 0.3, 0.0, 0.62, 0.62, 0.04, 0.2);
                p.bx(-0.05, -0.3, 0.0, 0.62, 0.62, 0.04, 0.2);
                p.bx(0.35, 0.0, 0.0, 0.15, 0.1, 0.5, 0.0);
            }
            FALLEN_TREE => {
                let [tx, ty] = p.world(0.0, 0.0);
                p.put(
                    Shape::Ellipsoid {
                        c: [tx, ty, h / 2.0],
                        r: [l / 2.0, h / 2.0, h / 2.0],
                        yaw,
                    },
                    0.0,
                );
                for (fx, fy) in [(0.3, 0.5), (-0.2, -0.5), (0.4, -0.4)] {
                    let [bxw, byw] = p.world(fx * l, fy * w);
                    p.put(
                        Shape::Ellipsoid {
                            c: [bxw, byw, 0.5],
                            r: [0.8, 0.5, 0.5],
                            yaw: yaw + fy,
                        },
                        0.5,
                    );
                }
            }
            DEBRIS_PILE => {
                let mut r = SplitMix64::new(self.seed);
                for _ in 0..(8 + r.below(12)) {
                    let (px, py) = (r.range(-0.5, 0.5) * l, r.range(-0.5, 0.5) * w);
                    let hh = r.range(0.1, 0.6);
                    let [wx, wy] = p.world(px, py);
                    p.put(
                        Shape::Box {
                            c: [wx, wy, hh / 2.0],
                            half: [r.range(0.1, 0.4), r.range(0.1, 0.35), hh / 2.0],
                            yaw: r.range(0.0, std::f64::consts::PI),
                        },
                        0.0,
                    );
                }
            }
            CLUTTER => clutter(&mut p, self.seed, l, w, h),
            _ => p.bx(0.0, 0.0, 0.0, h, l, w, 0.0),
        }
    }
}

/// One random assembly within an l × w × h box: a body (a box, an upright cylinder or an
/// ellipsoid), standing on the ground or raised on four legs, and up to four more parts on it
/// or beside it.
fn clutter(p: &mut Parts, seed: u64, l: f64, w: f64, h: f64) {
    let mut r = SplitMix64::new(seed);
    let raised = r.chance(0.3);
    let z0 = if raised { r.range(0.2, 0.6) * h } else { 0.0 };
    let top = if raised { h } else { r.range(0.4, 1.0) * h };
    let (bl, bw) = (l * r.range(0.6, 1.0), w * r.range(0.6, 1.0));
    let solids = [Solid::Box, Solid::Cylinder, Solid::Ellipsoid];
    let body = solids[r.below(3)];
    p.solid(body, 0.0, 0.0, z0, top, bl, bw, 0.0);
    if raised {
        let leg = r.range(0.04, 0.25).min(bw / 3.0);
        for (fx, fy) in [(0.5, 0.5), (0.5, -0.5), (-0.5, 0.5), (-0.5, -0.5)] {
            p.bx(fx * (bl - leg), fy * (bw - leg), 0.0, z0, leg, leg, 0.0);
        }
    }
    for _ in 0..r.below(5) {
        let (pl, pw) = (l * r.range(0.1, 0.5), w * r.range(0.1, 0.6));
        let (px, py) = (r.range(-0.5, 0.5) * (l - pl), r.range(-0.5, 0.5) * (w - pw));
        // On the body (up to the assembly's height) or on the ground beside it.
        let (a, b) = if r.chance(0.6) && top < h - 0.1 {
            (top, r.range(top + 0.1, h))
        } else {
            (0.0, r.range(0.2, 1.0) * h)
        };
        p.solid(solids[r.below(3)], px, py, a, b, pl, pw, 0.0);
    }
}

#[derive(Clone, Copy)]
enum Solid {
    Box,
    Cylinder,
    Ellipsoid,
}

/// Places an object's parts, given in its local frame (x forward, y left, z up from the ground).
struct Parts<'a> {
    out: &'a mut Vec<Primitive>,
    x: f64,
    y: f64,
    yaw: f64,
    label: u16,
    instance: u16,
    reflectivity: f32,
}

impl Parts<'_> {
    fn world(&self, px: f64, py: f64) -> [f64; 2] {
        let (s, c) = self.yaw.sin_cos();
        [self.x + c * px - s * py, self.y + s * px + c * py]
    }

    fn put(&mut self, shape: Shape, porosity: f32) {
        self.out.push(Primitive {
            shape,
            label: self.label,
            instance: self.instance,
            reflectivity: self.reflectivity,
            porosity,
        });
    }

    /// A box centred at (px, py) from z0 to z1, `pl` long and `pw` wide.
    #[allow(clippy::too_many_arguments)]
    fn bx(&mut self, px: f64, py: f64, z0: f64, z1: f64, pl: f64, pw: f64, porosity: f32) {
        self.solid(Solid::Box, px, py, z0, z1, pl, pw, porosity);
    }

    /// A solid centred at (px, py) from z0 to z1, `pl` long and `pw` wide (a cylinder's
    /// diameter is the smaller of the two).
    #[allow(clippy::too_many_arguments)]
    fn solid(
        &mut self,
        kind: Solid,
        px: f64,
        py: f64,
        z0: f64,
        z1: f64,
        pl: f64,
        pw: f64,
        porosity: f32,
    ) {
        let [wx, wy] = self.world(px, py);
        let (c, r) = (
            [wx, wy, 0.5 * (z0 + z1)],
            [pl / 2.0, pw / 2.0, (z1 - z0) / 2.0],
        );
        let yaw = self.yaw;
        let shape = match kind {
            Solid::Box => Shape::Box { c, half: r, yaw },
            Solid::Cylinder => Shape::Frustum {
                c: [wx, wy],
                z0,
                z1,
                r0: r[0].min(r[1]),
                r1: r[0].min(r[1]),
            },
            Solid::Ellipsoid => Shape::Ellipsoid { c, r, yaw },
        };
        self.put(shape, porosity);
    }
}
