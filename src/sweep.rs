//! Sweeps and the per-session history: validation of points, timestamps and poses, and
//! ego-motion compensation of the past sweeps into the newest sweep's sensor frame.

use std::collections::VecDeque;

use crate::error::{Error, Result};

/// Largest deviation of RᵀR from the identity (and of det R from 1) accepted for a pose.
pub const ROTATION_TOLERANCE: f64 = 1e-4;

/// A rigid sensor-to-world transform (row-major 4×4, last row 0 0 0 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub m: [[f64; 4]; 4],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        m: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ],
    };

    /// Check that `m` (16 row-major values) is finite and rigid: orthonormal rotation with
    /// determinant +1 and last row (0, 0, 0, 1).
    pub fn from_row_major(v: &[f64; 16]) -> Result<Self> {
        let bad = |m: String| Err(Error::BadSweep(m));
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return bad(format!(
                "pose entry ({}, {}) is not finite ({})",
                i / 4,
                i % 4,
                v[i]
            ));
        }
        let mut m = [[0.0; 4]; 4];
        for (i, x) in v.iter().enumerate() {
            m[i / 4][i % 4] = *x;
        }
        let last = [0.0, 0.0, 0.0, 1.0];
        if m[3].iter().zip(last).any(|(a, b)| (a - b).abs() > 1e-9) {
            return bad(format!(
                "pose last row must be (0, 0, 0, 1), got {:?}",
                m[3]
            ));
        }
        let mut worst: f64 = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| m[k][i] * m[k][j]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((dot - want).abs());
            }
        }
        if worst > ROTATION_TOLERANCE {
            return bad(format!(
                "pose rotation is not orthonormal: |RᵀR − I| reaches {worst:.3e} (tolerance {ROTATION_TOLERANCE:e}); a sensor pose must be rigid"
            ));
        }
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        if (det - 1.0).abs() > ROTATION_TOLERANCE {
            return bad(format!(
                "pose rotation has determinant {det:.6}, expected +1 (a reflection is not a pose)"
            ));
        }
        Ok(Pose { m })
    }

    /// The inverse of a rigid transform: [Rᵀ, −Rᵀt].
    #[allow(clippy::needless_range_loop)] // matrix indices read best as indices
    pub fn inverse(&self) -> Pose {
        let m = &self.m;
        let mut r = Pose::IDENTITY;
        for i in 0..3 {
            for j in 0..3 {
                r.m[i][j] = m[j][i];
            }
            r.m[i][3] = -(0..3).map(|k| m[k][i] * m[k][3]).sum::<f64>();
        }
        r
    }

    /// self · other
    pub fn compose(&self, other: &Pose) -> Pose {
        let mut r = [[0.0; 4]; 4];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..4).map(|k| self.m[i][k] * other.m[k][j]).sum();
            }
        }
        Pose { m: r }
    }

    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let m = &self.m;
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        [0, 1, 2].map(|i| (m[i][0] * x + m[i][1] * y + m[i][2] * z + m[i][3]) as f32)
    }
}

/// One validated sweep as the history keeps it.
#[derive(Clone, Debug)]
pub struct Sweep {
    /// Finite points, sensor frame.
    pub points: Vec<[f32; 3]>,
    /// For each kept point, its index in the caller's input.
    pub input_index: Vec<u32>,
    /// Number of points the caller passed (kept + dropped).
    pub num_input: usize,
    pub timestamp_ns: i64,
    pub pose: Pose,
}

/// What `push_sweep` did with a sweep.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PushReport {
    pub kept: usize,
    /// Points dropped because a coordinate was NaN or infinite.
    pub dropped_non_finite: usize,
}

impl Sweep {
    /// Validate a caller's sweep. Nothing is kept of `points` but a copy of x, y, z.
    pub fn new(
        points: &[f32],
        stride: usize,
        timestamp_ns: i64,
        sensor_to_world: Option<&[f64; 16]>,
    ) -> Result<Self> {
        if stride < 3 {
            return Err(Error::BadSweep(format!(
                "point stride is {stride} floats; it must be at least 3 (x, y, z first)"
            )));
        }
        if points.is_empty() {
            return Err(Error::BadSweep("sweep has no points".into()));
        }
        if points.len() % stride != 0 {
            return Err(Error::BadSweep(format!(
                "{} floats is not a whole number of {stride}-float points",
                points.len()
            )));
        }
        let num_input = points.len() / stride;
        if num_input > u32::MAX as usize {
            return Err(Error::BadSweep(format!(
                "{num_input} points is more than a sweep can hold (2^32 − 1)"
            )));
        }
        let pose = match sensor_to_world {
            Some(m) => Pose::from_row_major(m)?,
            None => Pose::IDENTITY,
        };
        let mut kept = Vec::with_capacity(num_input);
        let mut input_index = Vec::with_capacity(num_input);
        for (i, p) in points.chunks_exact(stride).enumerate() {
            let q = [p[0], p[1], p[2]];
            if q.iter().all(|v| v.is_finite()) {
                kept.push(q);
                input_index.push(i as u32);
            }
        }
        Ok(Sweep {
            points: kept,
            input_index,
            num_input,
            timestamp_ns,
            pose,
        })
    }

    pub fn report(&self) -> PushReport {
        PushReport {
            kept: self.points.len(),
            dropped_non_finite: self.num_input - self.points.len(),
        }
    }
}

/// The last T sweeps of one stream, newest first.
#[derive(Clone, Debug)]
pub struct History {
    capacity: usize,
    sweeps: VecDeque<Sweep>,
}

impl History {
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            sweeps: VecDeque::with_capacity(capacity.max(1)),
        }
    }

    /// Add a sweep; timestamps must strictly increase. On error the history is unchanged.
    pub fn push(&mut self, sweep: Sweep) -> Result<PushReport> {
        if let Some(last) = self.sweeps.front() {
            if sweep.timestamp_ns <= last.timestamp_ns {
                return Err(Error::BadSweep(format!(
                    "timestamp {} ns is not after the previous sweep's {} ns; timestamps must strictly increase",
                    sweep.timestamp_ns, last.timestamp_ns
                )));
            }
        }
        let report = sweep.report();
        if self.sweeps.len() == self.capacity {
            self.sweeps.pop_back();
        }
        self.sweeps.push_front(sweep);
        Ok(report)
    }

    pub fn newest(&self) -> Option<&Sweep> {
        self.sweeps.front()
    }

    pub fn len(&self) -> usize {
        self.sweeps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sweeps.is_empty()
    }

    pub fn clear(&mut self) {
        self.sweeps.clear();
    }

    /// For each sweep, newest first, the transform from its sensor frame into the newest
    /// sweep's sensor frame (identity for the newest): P_newest⁻¹ · P_t.
    pub fn to_newest_frame(&self) -> Vec<(&Sweep, Pose)> {
        let Some(newest) = self.sweeps.front() else {
            return Vec::new();
        };
        let inv = newest.pose.inverse();
        self.sweeps
            .iter()
            .map(|s| (s, inv.compose(&s.pose)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose_yaw_translate(yaw: f64, t: [f64; 3]) -> [f64; 16] {
        let (s, c) = yaw.sin_cos();
        [
            c, -s, 0.0, t[0], s, c, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0,
        ]
    }

    #[test]
    fn non_finite_points_are_dropped_and_counted() {
        let pts = [
            1.0,
            2.0,
            3.0,
            9.0,
            f32::NAN,
            0.0,
            0.0,
            0.0,
            4.0,
            5.0,
            6.0,
            9.0,
        ];
        let s = Sweep::new(&pts, 4, 0, None).unwrap();
        assert_eq!(s.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(s.input_index, vec![0, 2]);
        assert_eq!(s.report().dropped_non_finite, 1);
    }

    #[test]
    fn bad_sweeps_are_rejected_with_reasons() {
        let e = |r: Result<Sweep>| r.unwrap_err().to_string();
        assert!(e(Sweep::new(&[1.0, 2.0], 2, 0, None)).contains("at least 3"));
        assert!(e(Sweep::new(&[], 3, 0, None)).contains("no points"));
        assert!(e(Sweep::new(&[1.0; 5], 3, 0, None)).contains("whole number"));
        let mut shear = pose_yaw_translate(0.0, [0.0; 3]);
        shear[1] = 0.5;
        assert!(e(Sweep::new(&[0.0; 3], 3, 0, Some(&shear))).contains("orthonormal"));
        let mut mirror = pose_yaw_translate(0.0, [0.0; 3]);
        mirror[10] = -1.0;
        assert!(e(Sweep::new(&[0.0; 3], 3, 0, Some(&mirror))).contains("determinant"));
    }

    #[test]
    fn timestamps_must_increase_and_history_is_bounded() {
        let mut h = History::new(2);
        for t in [10, 20, 30] {
            h.push(Sweep::new(&[t as f32, 0.0, 0.0], 3, t, None).unwrap())
                .unwrap();
        }
        assert_eq!(h.len(), 2);
        let err = h
            .push(Sweep::new(&[0.0; 3], 3, 30, None).unwrap())
            .unwrap_err();
        assert!(err.to_string().contains("strictly increase"));
        assert_eq!(h.newest().unwrap().timestamp_ns, 30);
        assert_eq!(h.len(), 2);
    }

    #[test]
    fn ego_motion_maps_a_static_world_point_to_the_same_place() {
        // A landmark at world (10, 5, 0). The car moves and turns between two sweeps; each sweep
        // observes the landmark in its own sensor frame. After compensation the old observation
        // must coincide with the new one.
        let world = [10.0f64, 5.0, 0.0];
        let poses = [
            pose_yaw_translate(0.1, [1.0, 2.0, 0.0]),
            pose_yaw_translate(0.4, [3.0, 2.5, 0.1]),
        ];
        let mut h = History::new(3);
        for (i, p) in poses.iter().enumerate() {
            let local = Pose::from_row_major(p).unwrap().inverse();
            let q = local.apply(world.map(|v| v as f32));
            h.push(Sweep::new(&q, 3, i as i64, Some(p)).unwrap())
                .unwrap();
        }
        let frames = h.to_newest_frame();
        let a = frames[0].1.apply(frames[0].0.points[0]);
        let b = frames[1].1.apply(frames[1].0.points[0]);
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-4, "{a:?} vs {b:?}");
        }
    }
}
