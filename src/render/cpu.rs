//! Pure-Rust mirror of `kernels/illuminate.cl` and `kernels/project.cl`, in float64.
//! It is the oracle in tests and the fallback when no OpenCL device exists.

use super::grid::{Walk, clip_to_box};
use super::{Backend, Illumination, Image, Plan, finish_image};
use crate::model::dust::HenyeyGreenstein;
use crate::model::scene::{Camera, Scene};
use anyhow::Result;
use glam::DVec3;
use rayon::prelude::*;
use std::f64::consts::PI;

/// Squared distance floor in grid units: r >= h/2 keeps a star inside a voxel from
/// giving that voxel an infinite flux (MODEL.md, `r^2 = max(|c - s|^2, (h/2)^2)`).
pub const MIN_R2_GRID: f64 = 0.25;

#[derive(Debug, Default)]
pub struct CpuBackend {
    illumination: Option<Illumination>,
}

impl CpuBackend {
    pub fn new() -> Self {
        Self::default()
    }
}

/// A density the traversals read: the renderer's float32 volumes, and the gradient
/// fit's float64 optical depths (so its finite-difference checks see no rounding).
pub trait Density: Copy + Into<f64> + Send + Sync {}
impl Density for f32 {}
impl Density for f64 {}

/// Optical depth in units of density × grid length along `s + t·d`, t in [0, 1]
/// (from the star to a voxel centre), exact for piecewise-constant density.
pub fn column_to<D: Density>(density: &[D], n: [usize; 3], s: DVec3, d: DVec3) -> f64 {
    let Some((a, b)) = clip_to_box(s, d, n, 0.0, 1.0) else {
        return 0.0;
    };
    let len = d.length();
    Walk::new(s, d, n, a, b)
        .map(|(idx, dt)| density[idx].into() * dt)
        .sum::<f64>()
        * len
}

/// The grid cell of a star, clamped to [-1, n] per axis (a star further outside acts
/// the same in the sweep). The host computes it in float64 and hands it to the
/// kernels, so both backends treat the same voxels exactly.
pub fn star_cell(star: DVec3, n: [usize; 3]) -> [i64; 3] {
    let c = |a: usize| star[a].floor().clamp(-1.0, n[a] as f64) as i64;
    [c(0), c(1), c(2)]
}

/// Whether the fast sweep traverses voxel `i` exactly: on a plane of voxels through
/// the star's cell, within `FAST_EXACT_RADIUS` of it (Chebyshev), or where a
/// neighbour toward the star lies outside the box (a star outside it).
/// Mirrored by `exact_cell` in `kernels/illuminate.cl`.
pub fn exact_cell(i: [i64; 3], star: [i64; 3], n: [usize; 3], radius: i64) -> bool {
    let mut cheb = 0;
    for a in 0..3 {
        let d = i[a] - star[a];
        if d == 0 {
            return true;
        }
        let j = i[a] - d.signum();
        if j < 0 || j >= n[a] as i64 {
            return true;
        }
        cheb = cheb.max(d.abs());
    }
    cheb <= radius
}

/// What every step of one star's sweep shares.
#[derive(Clone, Copy)]
struct SweepGeometry {
    n: [usize; 3],
    /// The star (grid units) and its cell (`star_cell`).
    s: DVec3,
    sc: [i64; 3],
    step: i64,
}

/// One fast-sweep voxel's dependence on the others: `tau_star` is
/// `Σ w[k] tau_star(node[k])` plus `kh ×` the optical depth of the segment `p .. p + seg`.
struct Stencil {
    node: [usize; 4],
    w: [f64; 4],
    p: DVec3,
    seg: DVec3,
}

/// Short-characteristics step for voxel `i` (not an `exact_cell`): `tau_star` of the
/// point `p` where the ray from the voxel's centre toward the star `s` crosses the
/// plane of voxel centres `m` planes back along its dominant axis, bilinear in the
/// four centres around `p` (already computed), plus the exact optical depth
/// from `p` to the centre. `m` is `step`, or less where fewer planes lie between the
/// voxel and the star's cell (or the box's face) on some axis, so the four centres
/// never leave the voxel's octant around the star. Mirrored by `sweep_cell` in
/// `kernels/illuminate.cl`; the forward sweep and its transpose both use it.
fn stencil(g: &SweepGeometry, i: [i64; 3]) -> Stencil {
    let SweepGeometry { n, s, sc, step } = *g;
    let c = DVec3::new(i[0] as f64 + 0.5, i[1] as f64 + 0.5, i[2] as f64 + 0.5);
    let d = c - s;
    let ad = d.abs();
    let a = if ad.x >= ad.y && ad.x >= ad.z {
        0
    } else if ad.y >= ad.z {
        1
    } else {
        2
    };
    // Per axis, the centres between the voxel and the star's cell (or the face).
    let mut lo = [0i64; 3];
    let mut hi = [0i64; 3];
    let mut m = step;
    for k in 0..3 {
        let end = if i[k] > sc[k] {
            sc[k].max(0)
        } else {
            sc[k].min(n[k] as i64 - 1)
        };
        lo[k] = end.min(i[k]);
        hi[k] = end.max(i[k]);
        m = m.min(hi[k] - lo[k]);
    }
    let seg = d * (m as f64 / ad[a]);
    let p = c - seg;
    let mut node = i;
    node[a] = if d[a] > 0.0 { i[a] - m } else { i[a] + m };
    // Bracketing centres and weights on the two other axes.
    let (b, e) = ((a + 1) % 3, (a + 2) % 3);
    let bracket = |k: usize| {
        let q = (p[k] - 0.5).clamp(lo[k] as f64, hi[k] as f64);
        let l = (q.floor() as i64).min(hi[k]);
        (l, (l + 1).min(hi[k]), q - l as f64)
    };
    let ((b0, b1, u), (e0, e1, v)) = (bracket(b), bracket(e));
    let at = |jb: i64, je: i64| {
        let mut j = node;
        j[b] = jb;
        j[e] = je;
        j[0] as usize + n[0] * (j[1] as usize + n[1] * j[2] as usize)
    };
    Stencil {
        node: [at(b0, e0), at(b1, e0), at(b0, e1), at(b1, e1)],
        w: [(1.0 - u) * (1.0 - v), u * (1.0 - v), (1.0 - u) * v, u * v],
        p,
        seg,
    }
}

/// `tau_star` of a fast-sweep voxel from its stencil and the upwind values.
fn sweep_cell<D: Density>(
    st: &Stencil,
    density: &[D],
    n: [usize; 3],
    kh: f64,
    tau: impl Fn(usize) -> f64,
) -> f64 {
    let upwind = st.w[0] * tau(st.node[0])
        + st.w[1] * tau(st.node[1])
        + st.w[2] * tau(st.node[2])
        + st.w[3] * tau(st.node[3]);
    let local: f64 = Walk::new(st.p, st.seg, n, 0.0, 1.0)
        .map(|(idx, dt)| density[idx].into() * dt)
        .sum::<f64>()
        * st.seg.length();
    upwind + kh * local
}

/// A pointer that octants of the sweep write through at disjoint voxels.
struct Shared(*mut f64);
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

/// The eight octants around the star's cell, as signs per axis.
fn octant_signs() -> Vec<[i64; 3]> {
    (0..8)
        .map(|o| [1 - 2 * (o & 1), 1 - (o & 2), 1 - ((o & 4) >> 1)])
        .collect()
}

/// The voxel indices of one octant along axis `a`, from the star's cell outward:
/// beyond the cell for `sign > 0`, before it for `sign < 0` (the cell's own plane
/// belongs to neither: its voxels are exact).
fn octant_range(sc: [i64; 3], n: [usize; 3], a: usize, sign: i64) -> Vec<i64> {
    if sign > 0 {
        ((sc[a] + 1).max(0)..n[a] as i64).collect()
    } else {
        (0..sc[a].min(n[a] as i64)).rev().collect()
    }
}

/// The swept (not exact) voxels of one octant, in the order the sweep visits them:
/// outward from the star's cell along z, then y, then x. `tau_field` and the
/// illumination operator share it, so the operator is the sweep it stores.
fn octant_sweep_order(sc: [i64; 3], n: [usize; 3], sign: [i64; 3], radius: i64) -> Vec<[i64; 3]> {
    let rx = octant_range(sc, n, 0, sign[0]);
    let ry = octant_range(sc, n, 1, sign[1]);
    let rz = octant_range(sc, n, 2, sign[2]);
    let mut out = Vec::with_capacity(rx.len() * ry.len() * rz.len());
    for &z in &rz {
        for &y in &ry {
            for &x in &rx {
                let i = [x, y, z];
                if !exact_cell(i, sc, n, radius) {
                    out.push(i);
                }
            }
        }
    }
    out
}

/// The grid cell of linear voxel index `v`.
fn cell_of(v: usize, n: [usize; 3]) -> [i64; 3] {
    [
        (v % n[0]) as i64,
        ((v / n[0]) % n[1]) as i64,
        (v / (n[0] * n[1])) as i64,
    ]
}

/// `tau_star` of every voxel for star `s` (grid units), as the plan's illumination
/// says: exact traversal, or the short-characteristics sweep (`Illumination::Fast`).
/// Zero everywhere when the plan sees no extinction.
pub fn tau_field<D: Density>(plan: &Plan, density: &[D], s: DVec3) -> Vec<f64> {
    let spec = &plan.spec;
    let n = [spec.nx, spec.ny, spec.nz];
    let mut tau = vec![0.0f64; density.len()];
    if !spec.extinction {
        return tau;
    }
    let fast = spec.fast();
    let sc = star_cell(s, n);
    let (radius, step) = (spec.sweep_radius as i64, spec.sweep_step.max(1) as i64);
    let slice = n[0] * n[1];
    // Pass 1: exact traversals (every voxel, or the sweep's exact voxels).
    tau.par_chunks_mut(slice)
        .enumerate()
        .for_each(|(z, plane)| {
            for (k, o) in plane.iter_mut().enumerate() {
                let i = [(k % n[0]) as i64, (k / n[0]) as i64, z as i64];
                if fast && !exact_cell(i, sc, n, radius) {
                    continue;
                }
                let c = DVec3::new(i[0] as f64 + 0.5, i[1] as f64 + 0.5, i[2] as f64 + 0.5);
                let d = c - s;
                if d.length_squared() > 0.0 {
                    *o = spec.kh * column_to(density, n, s, d);
                }
            }
        });
    if !fast {
        return tau;
    }
    // Pass 2: the eight octants around the star's cell, each swept outward. A
    // voxel's upwind centres are no further from the star's cell on any axis and
    // closer on one, so they lie earlier in its octant's loops or on the exact
    // planes; octants write disjoint voxels and read only their own or pass 1's.
    let geometry = SweepGeometry { n, s, sc, step };
    let ptr = Shared(tau.as_mut_ptr());
    let ptr = &ptr;
    octant_signs().par_iter().for_each(|&sign| {
        for i in octant_sweep_order(sc, n, sign, radius) {
            let st = stencil(&geometry, i);
            // SAFETY: reads and writes stay in this octant's voxels or the exact
            // ones, which no octant writes (see above).
            let v = sweep_cell(&st, density, n, spec.kh, |j| unsafe { *ptr.0.add(j) });
            let idx = i[0] as usize + n[0] * (i[1] as usize + n[1] * i[2] as usize);
            unsafe { *ptr.0.add(idx) = v };
        }
    });
    tau
}

/// A dense accumulator over one octant's closed box of voxels (the octant and the
/// planes through the star's cell that bound it): rays from the star to the
/// octant's voxels, and the fast sweep's stencils there, touch only this box, so
/// each octant accumulates alone and the boxes are summed in a fixed order.
struct OctantBuffer {
    lo: [usize; 3],
    dims: [usize; 3],
    n: [usize; 3],
    data: Vec<f64>,
}

impl OctantBuffer {
    fn new(sc: [i64; 3], n: [usize; 3], sign: [i64; 3]) -> Self {
        let mut lo = [0usize; 3];
        let mut dims = [0usize; 3];
        for a in 0..3 {
            let last = n[a] as i64 - 1;
            let (l, h) = if sign[a] > 0 {
                (sc[a].clamp(0, last), last)
            } else {
                (0, sc[a].clamp(0, last))
            };
            lo[a] = l as usize;
            dims[a] = (h - l + 1) as usize;
        }
        Self {
            lo,
            dims,
            n,
            data: vec![0.0; dims[0] * dims[1] * dims[2]],
        }
    }

    fn local(&self, idx: usize) -> usize {
        let (x, y, z) = (
            idx % self.n[0],
            (idx / self.n[0]) % self.n[1],
            idx / (self.n[0] * self.n[1]),
        );
        let (lx, ly, lz) = (x - self.lo[0], y - self.lo[1], z - self.lo[2]);
        debug_assert!(lx < self.dims[0] && ly < self.dims[1] && lz < self.dims[2]);
        lx + self.dims[0] * (ly + self.dims[1] * lz)
    }

    fn contains(&self, idx: usize) -> bool {
        let (x, y, z) = (
            idx % self.n[0],
            (idx / self.n[0]) % self.n[1],
            idx / (self.n[0] * self.n[1]),
        );
        (x >= self.lo[0] && x - self.lo[0] < self.dims[0])
            && (y >= self.lo[1] && y - self.lo[1] < self.dims[1])
            && (z >= self.lo[2] && z - self.lo[2] < self.dims[2])
    }

    /// The box's values of the whole-grid `x`, as float64 (exact: every density type
    /// converts exactly).
    fn gather<D: Density>(&self, x: &[D]) -> Vec<f64> {
        let [dx, dy, dz] = self.dims;
        let mut out = Vec::with_capacity(dx * dy * dz);
        for z in 0..dz {
            for y in 0..dy {
                let g = self.lo[0] + self.n[0] * (self.lo[1] + y + self.n[1] * (self.lo[2] + z));
                out.extend(x[g..g + dx].iter().map(|&v| v.into()));
            }
        }
        out
    }

    /// Adds the box into a full grid.
    fn add_into(&self, out: &mut [f64]) {
        let [dx, dy, dz] = self.dims;
        for z in 0..dz {
            for y in 0..dy {
                let g = self.lo[0] + self.n[0] * (self.lo[1] + y + self.n[1] * (self.lo[2] + z));
                let l = dx * (y + dy * z);
                for x in 0..dx {
                    out[g + x] += self.data[l + x];
                }
            }
        }
    }
}

/// Which octant's closed box a voxel's ray from the star lies in: `+` on an axis
/// where the voxel is at or beyond the star's cell.
fn octant_of(i: [i64; 3], sc: [i64; 3]) -> usize {
    let mut o = 0;
    for a in 0..3 {
        if i[a] < sc[a] {
            o |= 1 << a;
        }
    }
    o
}

/// Segments of rays in CSR form: entries `start[k]..start[k+1]` of (`cell`, `len`),
/// `len` in grid units.
#[derive(Debug, Clone, Default)]
struct Segments {
    start: Vec<u64>,
    cell: Vec<u32>,
    len: Vec<f32>,
}

impl Segments {
    fn push(&mut self, walk: impl Iterator<Item = (usize, f64)>, scale: f64) {
        if self.start.is_empty() {
            self.start.push(0);
        }
        for (idx, dt) in walk {
            if dt > 0.0 {
                self.cell.push(idx as u32);
                self.len.push((dt * scale) as f32);
            }
        }
        self.start.push(self.cell.len() as u64);
    }

    fn range(&self, k: usize) -> std::ops::Range<usize> {
        self.start[k] as usize..self.start[k + 1] as usize
    }

    fn dot(&self, k: usize, x: &[f64]) -> f64 {
        self.range(k)
            .map(|e| x[self.cell[e] as usize] * self.len[e] as f64)
            .sum()
    }

    /// Moves every cell to its index in `b` (each segment lies in the box).
    fn localise(&mut self, b: &OctantBuffer, ranges: impl Iterator<Item = std::ops::Range<usize>>) {
        for r in ranges {
            for c in &mut self.cell[r] {
                *c = b.local(*c as usize) as u32;
            }
        }
    }

    fn bytes(&self) -> usize {
        self.start.len() * 8 + self.cell.len() * 8
    }
}

/// One octant's swept voxels in sweep order, with their stencils.
#[derive(Debug, Clone)]
struct OctantSweep {
    sign: [i64; 3],
    voxel: Vec<u32>,
    node: Vec<[u32; 4]>,
    w: Vec<[f32; 4]>,
    /// The stencils' segments, their cells as indices into the octant's box.
    local: Segments,
    /// The same voxels and nodes as indices into the octant's box (`OctantBuffer`),
    /// for the transpose.
    voxel_box: Vec<u32>,
    node_box: Vec<[u32; 4]>,
}

/// `tau_field` of one star as a precomputed linear operator `tau = kh · M x`: the
/// same exact traversals and fast-sweep stencils (geometry only), stored once per
/// level so that the gradient fit's many evaluations, and their transposes, are
/// sums over stored segments. Deterministic: the transpose accumulates per octant
/// box, summed in a fixed order.
#[derive(Debug, Clone)]
pub struct IlluminationOperator {
    n: [usize; 3],
    sc: [i64; 3],
    kh: f64,
    /// Voxels whose `tau_star` is an exact traversal, and their rays.
    exact: Vec<u32>,
    rays: Segments,
    octants: Vec<OctantSweep>,
    /// Per exact voxel: the octant whose box holds its ray (whose cells are indices
    /// into that box).
    exact_octant: Vec<u8>,
    /// Per octant: (exact voxel's position in `exact`, its index in the box) for the
    /// exact voxels inside the box (where the sweep hands them lambda).
    exact_in_box: Vec<Vec<(u32, u32)>>,
}

impl IlluminationOperator {
    /// The operator of `plan`'s illumination for star `s` (grid units); refused
    /// before allocating when it would not fit in memory.
    pub fn new(plan: &Plan, s: DVec3) -> anyhow::Result<Self> {
        let spec = &plan.spec;
        let n = [spec.nx, spec.ny, spec.nz];
        let total = n[0] * n[1] * n[2];
        let fast = spec.fast();
        let sc = star_cell(s, n);
        let (radius, step) = (spec.sweep_radius as i64, spec.sweep_step.max(1) as i64);
        // Exact rays are about n/2 segments, stencils about 2·step: refuse first.
        let exact_est = if fast {
            let r = (2 * radius + 1).min(n[0].max(n[1]).max(n[2]) as i64) as usize;
            (r * r * r + n[0] * n[1] + n[1] * n[2] + n[0] * n[2]).min(total)
        } else {
            total
        };
        let nmax = n[0].max(n[1]).max(n[2]);
        let entries = exact_est * nmax + if fast { total * 3 * step as usize } else { 0 };
        crate::model::memory::check_items(
            entries + total * 5,
            8,
            &format!("the {}x{}x{} illumination operator", n[0], n[1], n[2]),
        )?;
        let centre =
            |i: [i64; 3]| DVec3::new(i[0] as f64 + 0.5, i[1] as f64 + 0.5, i[2] as f64 + 0.5);
        let mut exact = vec![];
        let mut rays = Segments::default();
        for k in 0..total {
            let i = cell_of(k, n);
            if fast && !exact_cell(i, sc, n, radius) {
                continue;
            }
            exact.push(k as u32);
            let d = centre(i) - s;
            match clip_to_box(s, d, n, 0.0, 1.0) {
                Some((a, b)) if d.length_squared() > 0.0 => {
                    rays.push(Walk::new(s, d, n, a, b), d.length())
                }
                _ => rays.push(std::iter::empty(), 1.0),
            }
        }
        let mut octants = vec![];
        if fast {
            let geometry = SweepGeometry { n, s, sc, step };
            for sign in octant_signs() {
                let mut o = OctantSweep {
                    sign,
                    voxel: vec![],
                    node: vec![],
                    w: vec![],
                    local: Segments::default(),
                    voxel_box: vec![],
                    node_box: vec![],
                };
                let b = OctantBuffer::new(sc, n, sign);
                for i in octant_sweep_order(sc, n, sign, radius) {
                    let st = stencil(&geometry, i);
                    o.voxel.push(
                        (i[0] as usize + n[0] * (i[1] as usize + n[1] * i[2] as usize)) as u32,
                    );
                    o.node.push(st.node.map(|v| v as u32));
                    o.w.push(st.w.map(|v| v as f32));
                    o.local
                        .push(Walk::new(st.p, st.seg, n, 0.0, 1.0), st.seg.length());
                }
                o.voxel_box = o
                    .voxel
                    .iter()
                    .map(|&v| b.local(v as usize) as u32)
                    .collect();
                o.node_box = o
                    .node
                    .iter()
                    .map(|nd| nd.map(|v| b.local(v as usize) as u32))
                    .collect();
                let all = 0..o.local.cell.len();
                o.local.localise(&b, std::iter::once(all));
                octants.push(o);
            }
        }
        let boxes: Vec<OctantBuffer> = octant_signs()
            .into_iter()
            .map(|sign| OctantBuffer::new(sc, n, sign))
            .collect();
        let exact_octant: Vec<u8> = exact
            .iter()
            .map(|&v| octant_of(cell_of(v as usize, n), sc) as u8)
            .collect();
        // Each exact ray lies in its octant's box: its cells are stored as indices
        // there (one index per cell serves the render and the transpose).
        for (o, b) in boxes.iter().enumerate() {
            let mine: Vec<std::ops::Range<usize>> = exact_octant
                .iter()
                .enumerate()
                .filter(|(_, e)| **e as usize == o)
                .map(|(k, _)| rays.range(k))
                .collect();
            rays.localise(b, mine.into_iter());
        }
        let exact_in_box = if fast {
            boxes
                .iter()
                .map(|b| {
                    exact
                        .iter()
                        .enumerate()
                        .filter(|(_, v)| b.contains(**v as usize))
                        .map(|(k, &v)| (k as u32, b.local(v as usize) as u32))
                        .collect()
                })
                .collect()
        } else {
            vec![]
        };
        Ok(Self {
            n,
            sc,
            kh: spec.kh,
            exact,
            rays,
            octants,
            exact_octant,
            exact_in_box,
        })
    }

    /// Bytes the operator holds.
    pub fn bytes(&self) -> usize {
        self.exact.len() * 5
            + self.rays.bytes()
            + self
                .octants
                .iter()
                .map(|o| o.voxel.len() * 56 + o.local.bytes())
                .sum::<usize>()
    }

    /// `tau_star` of every voxel for densities `x` (the plan's `tau_field`, with the
    /// stencil weights rounded to float32).
    pub fn apply<D: Density>(&self, x: &[D]) -> Vec<f64> {
        let total = self.n[0] * self.n[1] * self.n[2];
        let mut tau = vec![0.0f64; total];
        let ptr = Shared(tau.as_mut_ptr());
        let ptr = &ptr;
        let kh = self.kh;
        // The densities of each octant's box, where the segments' cells point.
        let boxed: Vec<Vec<f64>> = octant_signs()
            .into_par_iter()
            .map(|sign| OctantBuffer::new(self.sc, self.n, sign).gather(x))
            .collect();
        self.exact.par_iter().enumerate().for_each(|(k, &v)| {
            let x = &boxed[self.exact_octant[k] as usize];
            // SAFETY: every exact voxel is written once.
            unsafe { *ptr.0.add(v as usize) = kh * self.rays.dot(k, x) };
        });
        // `octants` holds every octant in `octant_signs` order, as `boxed` does.
        self.octants.par_iter().zip(&boxed).for_each(|(o, x)| {
            for k in 0..o.voxel.len() {
                // SAFETY: octants write their own voxels and read their own or the
                // exact ones (see `tau_field`).
                let up: f64 = (0..4)
                    .map(|j| o.w[k][j] as f64 * unsafe { *ptr.0.add(o.node[k][j] as usize) })
                    .sum();
                let v = up + kh * o.local.dot(k, x);
                unsafe { *ptr.0.add(o.voxel[k] as usize) = v };
            }
        });
        tau
    }

    /// The transpose: given `lambda[v]` = ∂E/∂tau_star(v), returns ∂E/∂x(u) =
    /// Σ_v lambda[v] ∂tau_star(v)/∂x(u) (the sweep backwards, then the exact rays).
    pub fn transpose(&self, lambda: &[f64]) -> Vec<f64> {
        let (n, sc, kh) = (self.n, self.sc, self.kh);
        let total = n[0] * n[1] * n[2];
        let mut grad = vec![0.0f64; total];
        let mut exact_lambda: Vec<f64> = self.exact.iter().map(|&v| lambda[v as usize]).collect();
        if !self.octants.is_empty() {
            let parts: Vec<(OctantBuffer, OctantBuffer)> = self
                .octants
                .par_iter()
                .map(|o| {
                    let mut up = OctantBuffer::new(sc, n, o.sign);
                    let mut g = OctantBuffer::new(sc, n, o.sign);
                    for k in (0..o.voxel.len()).rev() {
                        let l = lambda[o.voxel[k] as usize] + up.data[o.voxel_box[k] as usize];
                        if l == 0.0 {
                            continue;
                        }
                        for j in 0..4 {
                            up.data[o.node_box[k][j] as usize] += o.w[k][j] as f64 * l;
                        }
                        let kl = kh * l;
                        for e in o.local.range(k) {
                            g.data[o.local.cell[e] as usize] += kl * o.local.len[e] as f64;
                        }
                    }
                    (up, g)
                })
                .collect();
            for (o, (up, g)) in parts.iter().enumerate() {
                for &(k, l) in &self.exact_in_box[o] {
                    exact_lambda[k as usize] += up.data[l as usize];
                }
                g.add_into(&mut grad);
            }
        }
        let el = &exact_lambda;
        let parts: Vec<OctantBuffer> = octant_signs()
            .into_par_iter()
            .enumerate()
            .map(|(o, sign)| {
                let mut g = OctantBuffer::new(sc, n, sign);
                for (k, &l) in el.iter().enumerate() {
                    if l == 0.0 || self.exact_octant[k] as usize != o {
                        continue;
                    }
                    let kl = kh * l;
                    for e in self.rays.range(k) {
                        g.data[self.rays.cell[e] as usize] += kl * self.rays.len[e] as f64;
                    }
                }
                g
            })
            .collect();
        for g in &parts {
            g.add_into(&mut grad);
        }
        grad
    }
}

/// The scattered source of every voxel toward `w_out`, for unit luminosity:
/// `albedo · Σ_k w_k P(cos t_k) exp(-tau_k) / (4 pi r_k²)` (grid units; MODEL.md `E`, `P`).
pub fn source(plan: &Plan, density: &[f32], w_out: DVec3) -> Vec<f64> {
    let spec = &plan.spec;
    let n = [spec.nx, spec.ny, spec.nz];
    let phase = HenyeyGreenstein::new(spec.g).expect("validated in Dust");
    let slice = spec.nx * spec.ny;
    let taus: Vec<Vec<f64>> = if spec.fast() {
        plan.stars
            .iter()
            .map(|st| tau_field(plan, density, DVec3::new(st[0], st[1], st[2])))
            .collect()
    } else {
        vec![]
    };
    let mut out = vec![0.0f64; density.len()];
    out.par_chunks_mut(slice)
        .enumerate()
        .for_each(|(z, plane)| {
            for (i, o) in plane.iter_mut().enumerate() {
                let (x, y) = (i % spec.nx, i / spec.nx);
                let c = DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5);
                let mut acc = 0.0;
                for (k, st) in plan.stars.iter().enumerate() {
                    let s = DVec3::new(st[0], st[1], st[2]);
                    let d = c - s;
                    let r2 = d.length_squared();
                    let tau = if let Some(t) = taus.get(k) {
                        t[z * slice + i]
                    } else if spec.extinction && r2 > 0.0 {
                        spec.kh * column_to(density, n, s, d)
                    } else {
                        0.0
                    };
                    let p = if spec.isotropic || r2 == 0.0 {
                        1.0 / (4.0 * PI)
                    } else {
                        phase.eval_dirs(d / r2.sqrt(), w_out)
                    };
                    acc += st[3] * p * (-tau).exp() / (4.0 * PI * r2.max(MIN_R2_GRID));
                }
                *o = spec.albedo * acc;
            }
        });
    out
}

/// MODEL.md's `J` of one voxel toward the observer: its unattenuated source (albedo
/// · P · L / 4πr²) dimmed by `tau_star` on the way in, times the fraction
/// `1 - exp(-tau_self)` of the light that interacts in the voxel. The renderer and
/// the optimizer both evaluate it here (the kernels have their own copy, in
/// `kernels/project.cl` and `kernels/optimize.cl`).
pub fn emission(source: f64, tau_star: f64, tau_self: f64) -> f64 {
    source * (-tau_star).exp() * -(-tau_self).exp_m1()
}

/// Integrates one pixel: the mean over `oversample²` parallel rays of
/// `Σ T · (1 - exp(-sigma_t l)) · S` front to back.
fn pixel(plan: &Plan, density: &[f32], src: &[f64], px: usize, py: usize) -> f64 {
    let spec = &plan.spec;
    let cam = &plan.camera;
    let n = [spec.nx, spec.ny, spec.nz];
    let k = spec.oversample as usize;
    let centre = plan.box_centre();
    let dir = -cam.toward_observer;
    let mut sum = 0.0;
    for b in 0..k {
        for a in 0..k {
            let fu = px as f64 + (a as f64 + 0.5) / k as f64 - cam.width as f64 / 2.0;
            let fv = py as f64 + (b as f64 + 0.5) / k as f64 - cam.height as f64 / 2.0;
            let o = centre + cam.right * (fu * cam.pixel_grid) + cam.up * (fv * cam.pixel_grid);
            let Some((t0, t1)) = clip_to_box(o, dir, n, f64::NEG_INFINITY, f64::INFINITY) else {
                continue;
            };
            let (mut intensity, mut transmit) = (0.0, 1.0);
            for (idx, dt) in Walk::new(o, dir, n, t0, t1) {
                let tau = spec.kh * density[idx] as f64 * dt;
                intensity += transmit * emission(src[idx], 0.0, tau);
                if spec.extinction {
                    transmit *= (-tau).exp();
                }
            }
            sum += intensity;
        }
    }
    sum / (k * k) as f64
}

/// The unit-luminosity image of `plan` (row 0 at the bottom).
pub fn project(plan: &Plan, density: &[f32], src: &[f64]) -> Vec<f64> {
    let (w, h) = (plan.camera.width, plan.camera.height);
    let mut out = vec![0.0f64; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(py, row)| {
        for (px, o) in row.iter_mut().enumerate() {
            *o = pixel(plan, density, src, px, py);
        }
    });
    out
}

/// Optical depth of the whole box along each pixel's central ray (in the plan's
/// extinction), for dimming background stars in pictures.
pub fn column_depth(plan: &Plan, density: &[f32]) -> Vec<f64> {
    let spec = &plan.spec;
    let cam = &plan.camera;
    let n = [spec.nx, spec.ny, spec.nz];
    let centre = plan.box_centre();
    let dir = -cam.toward_observer;
    let (w, h) = (cam.width, cam.height);
    (0..w * h)
        .into_par_iter()
        .map(|i| {
            let fu = (i % w) as f64 + 0.5 - w as f64 / 2.0;
            let fv = (i / w) as f64 + 0.5 - h as f64 / 2.0;
            let o = centre + cam.right * (fu * cam.pixel_grid) + cam.up * (fv * cam.pixel_grid);
            match clip_to_box(o, dir, n, f64::NEG_INFINITY, f64::INFINITY) {
                Some((t0, t1)) => Walk::new(o, dir, n, t0, t1)
                    .map(|(idx, dt)| spec.kh * density[idx] as f64 * dt)
                    .sum(),
                None => 0.0,
            }
        })
        .collect()
}

impl Backend for CpuBackend {
    fn describe(&self) -> String {
        format!(
            "CPU (Rust, float64, {} threads)",
            rayon::current_num_threads()
        )
    }

    fn source(&mut self, plan: &Plan, density: &[f32]) -> Result<Vec<f64>> {
        Ok(source(plan, density, plan.camera.toward_observer))
    }

    fn set_illumination(&mut self, choice: Illumination) {
        self.illumination = Some(choice);
    }

    fn illumination(&self) -> Illumination {
        self.illumination.unwrap_or(Illumination::Exact)
    }

    fn render(&mut self, scene: &Scene, camera: &Camera) -> Result<Image> {
        let plan = Plan::new(scene, camera, true)
            .with_illumination(self.illumination().choose(scene, camera));
        let density = &scene.volume.density;
        let src = source(&plan, density, camera.toward_observer);
        finish_image(&plan, project(&plan, density, &src))
    }
}
