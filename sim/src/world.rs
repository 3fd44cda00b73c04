//! One sequence's world: a straight street with lanes, curbs and sidewalks, buildings, walls,
//! trees, bushes, poles and signs; parked and moving vehicles, walking pedestrians, motorbikes;
//! unknown (or, in the rare split, rare) objects, some right beside known things; the ego car
//! driving through. Positions are functions of time, so every sweep sees the same world move.

use osis::rng::SplitMix64;

use crate::catalog::{self as cat, Appearance, Role};
use crate::geometry::{Primitive, Shape};

/// Half width of the carriageway (two lanes each way would be 7 m; here one lane each way plus
/// a parking strip on both sides).
pub const ROAD_HALF: f64 = 6.0;
pub const SIDEWALK: f64 = 3.0;
pub const CURB_HEIGHT: f64 = 0.15;
pub const SENSOR_HEIGHT: f64 = 1.73;

/// Which objects a split contains, and which of them carry instance labels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SplitKind {
    /// Known things annotated; unknown objects present but not annotated; no rare objects.
    Train,
    /// Known things and unknown objects annotated.
    Eval,
    /// Known things and rare objects annotated; no ordinary unknown objects.
    Rare,
}

/// Random objects of no split's type ([`cat::CLUTTER`]) added to a world, placed where unknown
/// objects go.
pub struct Clutter {
    /// Objects per 100 m of street.
    pub per_100m: f64,
    pub rng: SplitMix64,
}

/// An object moving (or standing) on the ground.
#[derive(Clone, Debug)]
pub struct Agent {
    pub instance: u16,
    pub look: Appearance,
    pub start: [f64; 2],
    pub heading: f64,
    pub speed: f64,
    /// Walking cycle frequency (rad/s); 0 for rigid objects.
    pub gait: f64,
    /// Carries an instance label in this split.
    pub annotated: bool,
}

impl Agent {
    pub fn pose(&self, t: f64) -> (f64, f64, f64) {
        let (s, c) = self.heading.sin_cos();
        (
            self.start[0] + c * self.speed * t,
            self.start[1] + s * self.speed * t,
            self.heading,
        )
    }

    pub fn build(&self, t: f64, out: &mut Vec<Primitive>) {
        let (x, y, yaw) = self.pose(t);
        let inst = if self.annotated { self.instance } else { 0 };
        self.look.build(inst, x, y, yaw, self.gait * t, out);
    }
}

pub struct World {
    pub statics: Vec<Primitive>,
    pub agents: Vec<Agent>,
    pub ego_speed: f64,
    pub ego_lane: f64,
    sway: (f64, f64),
}

/// A static part of the scene (no instance).
fn background(shape: Shape, label: u16, reflectivity: f32, porosity: f32) -> Primitive {
    Primitive {
        shape,
        label,
        instance: 0,
        reflectivity,
        porosity,
    }
}

fn static_box(
    c: [f64; 3],
    half: [f64; 3],
    yaw: f64,
    label: u16,
    reflectivity: f32,
    porosity: f32,
) -> Primitive {
    background(Shape::Box { c, half, yaw }, label, reflectivity, porosity)
}

impl World {
    /// The world of one sequence of `duration` seconds, with extra unlabelled clutter objects
    /// where `clutter` says (train splits).
    pub fn generate(
        rng: &mut SplitMix64,
        kind: SplitKind,
        duration: f64,
        clutter: Option<&mut Clutter>,
    ) -> Self {
        let ego_speed = rng.range(4.0, 11.0);
        let (x0, x1) = (-70.0, ego_speed * duration + 90.0);
        let mut statics = Vec::new();
        // Sidewalks (their faces towards the road are the curbs).
        for side in [-1.0, 1.0] {
            let mut x = x0;
            while x < x1 {
                let len = 20.0;
                let cy = side * (ROAD_HALF + SIDEWALK / 2.0);
                statics.push(static_box(
                    [x + len / 2.0, cy, CURB_HEIGHT / 2.0],
                    [len / 2.0, SIDEWALK / 2.0, CURB_HEIGHT / 2.0],
                    0.0,
                    cat::SIDEWALK,
                    0.35,
                    0.0,
                ));
                x += len;
            }
        }
        // Buildings with gaps, walls, trees, bushes, poles and signs along both sides.
        for side in [-1.0, 1.0] {
            let mut x = x0;
            while x < x1 {
                let len = rng.range(8.0, 25.0);
                if rng.chance(0.75) {
                    let setback = ROAD_HALF + SIDEWALK + rng.range(2.0, 8.0);
                    let depth = rng.range(8.0, 15.0);
                    let height = rng.range(4.0, 20.0);
                    statics.push(static_box(
                        [x + len / 2.0, side * (setback + depth / 2.0), height / 2.0],
                        [len / 2.0, depth / 2.0, height / 2.0],
                        0.0,
                        cat::BUILDING,
                        rng.range(0.3, 0.6) as f32,
                        0.0,
                    ));
                } else if rng.chance(0.6) {
                    let y = side * (ROAD_HALF + SIDEWALK + rng.range(0.5, 2.0));
                    statics.push(static_box(
                        [x + len / 2.0, y, 0.6],
                        [len / 2.0, 0.12, 0.6],
                        0.0,
                        cat::WALL,
                        0.4,
                        0.0,
                    ));
                }
                x += len + rng.range(0.0, 6.0);
            }
            let mut x = x0;
            while x < x1 {
                let y = side * (ROAD_HALF + rng.range(0.4, SIDEWALK - 0.3));
                match rng.below(4) {
                    0 | 1 => {
                        let h = rng.range(2.0, 4.0);
                        statics.push(background(
                            Shape::Frustum {
                                c: [x, y],
                                z0: 0.0,
                                z1: h,
                                r0: 0.15,
                                r1: 0.12,
                            },
                            cat::TRUNK,
                            0.3,
                            0.0,
                        ));
                        let r = rng.range(1.5, 3.0);
                        statics.push(background(
                            Shape::Ellipsoid {
                                c: [x, y, h + r * 0.6],
                                r: [r, r, r * 0.8],
                                yaw: 0.0,
                            },
                            cat::VEGETATION,
                            0.5,
                            0.55,
                        ));
                    }
                    2 => {
                        let h = rng.range(4.0, 8.0);
                        statics.push(background(
                            Shape::Frustum {
                                c: [x, y],
                                z0: 0.0,
                                z1: h,
                                r0: 0.1,
                                r1: 0.08,
                            },
                            cat::POLE,
                            0.5,
                            0.0,
                        ));
                        if rng.chance(0.5) {
                            statics.push(static_box(
                                [x, y, h - 0.5],
                                [0.04, 0.4, 0.35],
                                0.0,
                                cat::SIGN,
                                0.95,
                                0.0,
                            ));
                        }
                    }
                    _ => {
                        let yb = side * (ROAD_HALF + SIDEWALK + rng.range(0.5, 2.5));
                        let r = rng.range(0.4, 1.2);
                        statics.push(background(
                            Shape::Ellipsoid {
                                c: [x, yb, r * 0.7],
                                r: [r * 1.5, r, r * 0.8],
                                yaw: rng.range(0.0, 3.0),
                            },
                            cat::VEGETATION,
                            0.45,
                            0.35,
                        ));
                    }
                }
                x += rng.range(5.0, 14.0);
            }
        }

        let ego_lane = -1.9; // centre of the right lane
        let mut agents: Vec<Agent> = Vec::new();
        let mut next = 1u16;
        let mut add = |agents: &mut Vec<Agent>,
                       rng: &mut SplitMix64,
                       label: u16,
                       start: [f64; 2],
                       heading: f64,
                       speed: f64,
                       gait: f64| {
            let look = Appearance::new(label, rng);
            let annotated = match cat::role(label) {
                Role::Thing => true,
                Role::Unknown => kind == SplitKind::Eval,
                Role::Rare => kind == SplitKind::Rare,
                _ => false,
            };
            agents.push(Agent {
                instance: next,
                look,
                start,
                heading,
                speed,
                gait,
                annotated,
            });
            next += 1;
        };
        // Parked vehicles along both curbs.
        for side in [-1.0, 1.0] {
            let mut x = x0 + 5.0;
            while x < x1 - 5.0 {
                if rng.chance(0.35) {
                    let y = side * (ROAD_HALF - 1.1);
                    let heading = if rng.chance(0.8) {
                        if side < 0.0 {
                            0.0
                        } else {
                            std::f64::consts::PI
                        }
                    } else {
                        0.0
                    };
                    let heading = heading + rng.range(-0.05, 0.05);
                    add(&mut agents, rng, cat::VEHICLE, [x, y], heading, 0.0, 0.0);
                }
                x += rng.range(6.0, 9.0);
            }
        }
        let length = x1 - x0;
        // Traffic in both lanes.
        for _ in 0..(length / 30.0) as usize {
            let dir = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let y = if dir > 0.0 { ego_lane } else { -ego_lane };
            let x = rng.range(x0, x1);
            if dir > 0.0 && (x - 0.0).abs() < 12.0 {
                continue; // keep clear of the ego car
            }
            let label = if rng.chance(0.85) {
                cat::VEHICLE
            } else {
                cat::MOTORBIKE
            };
            let heading = if dir > 0.0 { 0.0 } else { std::f64::consts::PI };
            let speed = if dir > 0.0 {
                ego_speed * rng.range(0.8, 1.1)
            } else {
                rng.range(5.0, 13.0)
            };
            add(&mut agents, rng, label, [x, y], heading, speed, 0.0);
        }
        // Pedestrians walking along the sidewalks, some crossing.
        let mut walkers = Vec::new();
        for _ in 0..(length / 7.0) as usize {
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let x = rng.range(x0, x1);
            let speed = rng.range(0.8, 1.6);
            let (start, heading) = if rng.chance(0.12) {
                (
                    [x, side * (ROAD_HALF + 0.5)],
                    -side * std::f64::consts::FRAC_PI_2,
                )
            } else {
                let y = side * (ROAD_HALF + rng.range(0.6, SIDEWALK - 0.4));
                (
                    [x, y],
                    if rng.chance(0.5) {
                        0.0
                    } else {
                        std::f64::consts::PI
                    },
                )
            };
            add(
                &mut agents,
                rng,
                cat::PEDESTRIAN,
                start,
                heading,
                speed,
                speed * 5.0,
            );
            walkers.push(agents.len() - 1);
        }
        // Unknown or rare objects: on the road edge, on sidewalks, or beside a known thing.
        let types: &[u16] = match kind {
            SplitKind::Rare => cat::RARE_TYPES,
            _ => cat::UNKNOWN_TYPES,
        };
        let count = (length / if kind == SplitKind::Rare { 12.0 } else { 8.0 }) as usize;
        let mut place = |agents: &mut Vec<Agent>, rng: &mut SplitMix64, label: u16| {
            let heading = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
            let u = rng.unit();
            let known: Vec<usize> = (0..agents.len())
                .filter(|&i| cat::role(agents[i].look.label) == Role::Thing)
                .collect();
            if u < 0.3 && !known.is_empty() {
                // Beside a known thing, moving with it (a dog on a leash, a cart pushed, a cone by a car).
                let a = agents[known[rng.below(known.len())]].clone();
                let (s, c) = a.heading.sin_cos();
                let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
                let gap = a.look.dims[1] / 2.0 + rng.range(0.5, 1.2);
                let along = rng.range(-0.5, 0.5) * a.look.dims[0];
                let start = [
                    a.start[0] + c * along - s * side * gap,
                    a.start[1] + s * along + c * side * gap,
                ];
                let gait = if matches!(label, cat::DOG | cat::HORSE | cat::DEER) {
                    a.speed.max(0.5) * 6.0
                } else {
                    0.0
                };
                let speed = if a.speed < 3.0 { a.speed } else { 0.0 };
                add(
                    agents,
                    rng,
                    label,
                    start,
                    if speed > 0.0 { a.heading } else { heading },
                    speed,
                    gait,
                );
            } else {
                let y = if u < 0.65 {
                    let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
                    side * rng.range(ROAD_HALF - 2.2, ROAD_HALF - 0.4) // parking strip / road edge
                } else if u < 0.8 {
                    rng.range(-0.5, 0.5) // in the opposite lane's edge or on the centre line
                } else {
                    let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
                    side * (ROAD_HALF + rng.range(0.5, SIDEWALK - 0.3))
                };
                let x = rng.range(x0, x1);
                let moving = matches!(label, cat::DOG | cat::HORSE | cat::DEER) && rng.chance(0.5);
                let speed = if moving { rng.range(0.5, 1.5) } else { 0.0 };
                let gait = if matches!(label, cat::DOG | cat::HORSE | cat::DEER) {
                    6.0 * speed.max(0.3)
                } else {
                    0.0
                };
                add(agents, rng, label, [x, y], heading, speed, gait);
            }
        };
        for _ in 0..count {
            let label = types[rng.below(types.len())];
            place(&mut agents, rng, label);
        }
        // Clutter from a stream of its own, so that a split without it is the same as before.
        if let Some(c) = clutter {
            for _ in 0..(length / 100.0 * c.per_100m) as usize {
                place(&mut agents, &mut c.rng, cat::CLUTTER);
            }
        }
        Self {
            statics,
            agents,
            ego_speed,
            ego_lane,
            sway: (rng.range(0.2, 0.6), rng.range(0.05, 0.15)),
        }
    }

    /// Sensor-to-world pose of the ego LiDAR at time t (row-major 4×4).
    pub fn ego_pose(&self, t: f64) -> [f64; 16] {
        let (amp, freq) = self.sway;
        let x = self.ego_speed * t;
        let y = self.ego_lane + amp * (std::f64::consts::TAU * freq * t).sin();
        let dy = amp * std::f64::consts::TAU * freq * (std::f64::consts::TAU * freq * t).cos();
        let yaw = dy.atan2(self.ego_speed);
        let (s, c) = yaw.sin_cos();
        [
            c,
            -s,
            0.0,
            x,
            s,
            c,
            0.0,
            y,
            0.0,
            0.0,
            1.0,
            SENSOR_HEIGHT,
            0.0,
            0.0,
            0.0,
            1.0,
        ]
    }

    /// Every primitive at time t.
    pub fn primitives(&self, t: f64) -> Vec<Primitive> {
        let mut out = self.statics.clone();
        for a in &self.agents {
            a.build(t, &mut out);
        }
        out
    }

    /// The label of the ground plane at world (x, y).
    pub fn ground_label(&self, y: f64) -> u16 {
        if y.abs() < ROAD_HALF {
            cat::ROAD
        } else {
            cat::TERRAIN
        }
    }
}
