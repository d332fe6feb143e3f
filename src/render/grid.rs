//! Exact ray–voxel traversal (Amanatides & Woo), the Rust twin of `walk_*` in
//! `kernels/common.cl`. Crossing parameters are computed afresh from the cell index
//! at every step rather than accumulated, so float32 errors do not grow along a ray.

use glam::DVec3;

/// Clips the segment `o + t·dir, t in [t0, t1]` to the box [0, n]; `None` when it
/// misses or touches the box in a single point.
pub fn clip_to_box(o: DVec3, dir: DVec3, n: [usize; 3], t0: f64, t1: f64) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (t0, t1);
    for a in 0..3 {
        let (oa, da, na) = (o[a], dir[a], n[a] as f64);
        if da == 0.0 {
            if oa < 0.0 || oa > na {
                return None;
            }
        } else {
            let ta = (0.0 - oa) / da;
            let tb = (na - oa) / da;
            lo = lo.max(ta.min(tb));
            hi = hi.min(ta.max(tb));
        }
    }
    (lo < hi).then_some((lo, hi))
}

/// Walks the voxels cut by `o + t·dir` for t in [t_start, t_end] (already clipped to
/// the box), yielding `(linear index, dt)` per segment; dt is in units of t.
/// Zero-length segments can appear where the ray passes exactly through an edge;
/// they contribute nothing.
pub struct Walk {
    o: DVec3,
    inv: DVec3,
    cell: [i64; 3],
    n: [i64; 3],
    /// Next crossing per axis, recomputed from the cell index when that axis steps.
    next: [f64; 3],
    step: [i64; 3],
    stride: [i64; 3],
    idx: i64,
    t: f64,
    t_end: f64,
    steps_left: usize,
}

impl Walk {
    pub fn new(o: DVec3, dir: DVec3, n: [usize; 3], t_start: f64, t_end: f64) -> Self {
        let p = o + dir * t_start;
        let n = [n[0] as i64, n[1] as i64, n[2] as i64];
        let mut w = Self {
            o,
            inv: DVec3::ONE / dir,
            cell: [0; 3],
            n,
            next: [f64::INFINITY; 3],
            step: [0; 3],
            stride: [1, n[0], n[0] * n[1]],
            idx: 0,
            t: t_start,
            t_end,
            steps_left: (n[0] + n[1] + n[2] + 3) as usize,
        };
        for a in 0..3 {
            // On a cell boundary the ray belongs to the cell it moves into.
            let c = if dir[a] < 0.0 {
                p[a].ceil() - 1.0
            } else {
                p[a].floor()
            };
            w.cell[a] = (c as i64).clamp(0, n[a] - 1);
            w.step[a] = if dir[a] > 0.0 {
                1
            } else if dir[a] < 0.0 {
                -1
            } else {
                0
            };
            w.next[a] = w.crossing(a);
        }
        w.idx = w.cell[0] + w.stride[1] * w.cell[1] + w.stride[2] * w.cell[2];
        w
    }

    /// Parameter where the ray leaves the current cell along axis `a`.
    fn crossing(&self, a: usize) -> f64 {
        match self.step[a] {
            1 => ((self.cell[a] + 1) as f64 - self.o[a]) * self.inv[a],
            -1 => (self.cell[a] as f64 - self.o[a]) * self.inv[a],
            _ => f64::INFINITY,
        }
    }
}

impl Iterator for Walk {
    type Item = (usize, f64);

    fn next(&mut self) -> Option<(usize, f64)> {
        if self.t >= self.t_end || self.steps_left == 0 {
            return None;
        }
        self.steps_left -= 1;
        let [tx, ty, tz] = self.next;
        let axis = if tx <= ty && tx <= tz {
            0
        } else if ty <= tz {
            1
        } else {
            2
        };
        let t_exit = self.next[axis].min(self.t_end).max(self.t);
        let item = (self.idx as usize, t_exit - self.t);
        self.t = t_exit;
        if t_exit < self.t_end {
            self.cell[axis] += self.step[axis];
            self.idx += self.step[axis] * self.stride[axis];
            if self.cell[axis] < 0 || self.cell[axis] >= self.n[axis] {
                self.t = self.t_end;
            }
            self.next[axis] = self.crossing(axis);
        }
        Some(item)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_sum_to_the_chord() {
        let n = [5, 7, 3];
        let o = DVec3::new(-1.3, 0.2, 0.4);
        let dir = DVec3::new(1.0, 0.37, 0.11);
        let (a, b) = clip_to_box(o, dir, n, f64::NEG_INFINITY, f64::INFINITY).unwrap();
        let total: f64 = Walk::new(o, dir, n, a, b).map(|(_, dt)| dt).sum();
        assert!((total - (b - a)).abs() < 1e-12);
    }

    #[test]
    fn axis_aligned_ray_visits_each_cell_once() {
        let n = [4, 4, 6];
        let o = DVec3::new(1.5, 2.5, 10.0);
        let dir = DVec3::NEG_Z;
        let (a, b) = clip_to_box(o, dir, n, f64::NEG_INFINITY, f64::INFINITY).unwrap();
        let cells: Vec<(usize, f64)> = Walk::new(o, dir, n, a, b).collect();
        assert_eq!(cells.len(), 6);
        for (k, (idx, dt)) in cells.iter().enumerate() {
            let z = 5 - k;
            assert_eq!(*idx, (z * 4 + 2) * 4 + 1);
            assert!((dt - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn misses_are_none() {
        assert!(clip_to_box(DVec3::new(-1.0, 5.0, 0.5), DVec3::X, [2, 2, 2], -9.0, 9.0).is_none());
    }
}
