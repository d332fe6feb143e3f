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

/// The transpose of `column_to`: adds `weight ×` (path length in grid units) to
/// `out[idx]` for every voxel the segment crosses. `out` covers the box `lo..lo+dims`
/// of the grid (the walk never leaves the box spanned by the star's cell and the
/// voxel, see `tau_adjoint`).
fn column_to_transpose(n: [usize; 3], s: DVec3, d: DVec3, weight: f64, out: &mut OctantBuffer) {
    let Some((a, b)) = clip_to_box(s, d, n, 0.0, 1.0) else {
        return;
    };
    let len = d.length();
    for (idx, dt) in Walk::new(s, d, n, a, b) {
        if dt > 0.0 {
            out.add(idx, weight * dt * len);
        }
    }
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
    octant_signs().par_iter().for_each(|sign| {
        let rx = octant_range(sc, n, 0, sign[0]);
        let ry = octant_range(sc, n, 1, sign[1]);
        let rz = octant_range(sc, n, 2, sign[2]);
        for &z in &rz {
            for &y in &ry {
                for &x in &rx {
                    let i = [x, y, z];
                    if exact_cell(i, sc, n, radius) {
                        continue;
                    }
                    let st = stencil(&geometry, i);
                    // SAFETY: reads and writes stay in this octant's voxels or the
                    // exact ones, which no octant writes (see above).
                    let v = sweep_cell(&st, density, n, spec.kh, |j| unsafe { *ptr.0.add(j) });
                    let idx = x as usize + n[0] * (y as usize + n[1] * z as usize);
                    unsafe { *ptr.0.add(idx) = v };
                }
            }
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

    fn add(&mut self, idx: usize, v: f64) {
        let l = self.local(idx);
        self.data[l] += v;
    }

    fn get(&self, idx: usize) -> f64 {
        self.data[self.local(idx)]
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

/// The transpose of `tau_field`: given `lambda[v]` = ∂E/∂tau_star(v) for every voxel,
/// returns ∂E/∂density(u) = Σ_v lambda[v] ∂tau_star(v)/∂density(u) (the fast sweep run
/// backwards, then the exact traversals scattered). The same work as one
/// `tau_field`, O(n³) memory; deterministic: every octant accumulates in its own
/// box, summed in a fixed order.
pub fn tau_adjoint(plan: &Plan, mut lambda: Vec<f64>, s: DVec3) -> Vec<f64> {
    let spec = &plan.spec;
    let n = [spec.nx, spec.ny, spec.nz];
    let total = n[0] * n[1] * n[2];
    let mut grad = vec![0.0f64; total];
    if !spec.extinction {
        return grad;
    }
    let fast = spec.fast();
    let sc = star_cell(s, n);
    let (radius, step) = (spec.sweep_radius as i64, spec.sweep_step.max(1) as i64);
    let signs = octant_signs();
    let index = |i: [i64; 3]| i[0] as usize + n[0] * (i[1] as usize + n[1] * i[2] as usize);
    if fast {
        // The sweep backwards: each octant's voxels in reverse order hand their
        // lambda to their stencil's upwind nodes (lambda) and segment (grad).
        let geometry = SweepGeometry { n, s, sc, step };
        let lam = &lambda;
        let parts: Vec<(OctantBuffer, OctantBuffer)> = signs
            .par_iter()
            .map(|&sign| {
                let mut up = OctantBuffer::new(sc, n, sign);
                let mut g = OctantBuffer::new(sc, n, sign);
                let rx = octant_range(sc, n, 0, sign[0]);
                let ry = octant_range(sc, n, 1, sign[1]);
                let rz = octant_range(sc, n, 2, sign[2]);
                for &z in rz.iter().rev() {
                    for &y in ry.iter().rev() {
                        for &x in rx.iter().rev() {
                            let i = [x, y, z];
                            if exact_cell(i, sc, n, radius) {
                                continue;
                            }
                            let idx = index(i);
                            let l = lam[idx] + up.get(idx);
                            if l == 0.0 {
                                continue;
                            }
                            let st = stencil(&geometry, i);
                            for k in 0..4 {
                                up.add(st.node[k], st.w[k] * l);
                            }
                            let w = spec.kh * l * st.seg.length();
                            for (j, dt) in Walk::new(st.p, st.seg, n, 0.0, 1.0) {
                                if dt > 0.0 {
                                    g.add(j, w * dt);
                                }
                            }
                        }
                    }
                }
                (up, g)
            })
            .collect();
        // What reached the exact voxels joins their own lambda; the others' lambda
        // is spent.
        let mut exact_lambda = vec![0.0f64; total];
        for (up, g) in &parts {
            up.add_into(&mut exact_lambda);
            g.add_into(&mut grad);
        }
        for (k, l) in lambda.iter_mut().enumerate() {
            let i = [
                (k % n[0]) as i64,
                ((k / n[0]) % n[1]) as i64,
                (k / (n[0] * n[1])) as i64,
            ];
            *l = if exact_cell(i, sc, n, radius) {
                *l + exact_lambda[k]
            } else {
                0.0
            };
        }
    }
    // The exact traversals, transposed: each voxel's lambda along its ray.
    let lam = &lambda;
    let parts: Vec<OctantBuffer> = signs
        .par_iter()
        .enumerate()
        .map(|(o, &sign)| {
            let mut g = OctantBuffer::new(sc, n, sign);
            for (k, &l) in lam.iter().enumerate() {
                if l == 0.0 {
                    continue;
                }
                let i = [
                    (k % n[0]) as i64,
                    ((k / n[0]) % n[1]) as i64,
                    (k / (n[0] * n[1])) as i64,
                ];
                if octant_of(i, sc) != o {
                    continue;
                }
                let c = DVec3::new(i[0] as f64 + 0.5, i[1] as f64 + 0.5, i[2] as f64 + 0.5);
                let d = c - s;
                if d.length_squared() > 0.0 {
                    column_to_transpose(n, s, d, spec.kh * l, &mut g);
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
        let plan = Plan::new(scene, camera, true).with_illumination(self.illumination());
        let density = &scene.volume.density;
        let src = source(&plan, density, camera.toward_observer);
        finish_image(&plan, project(&plan, density, &src))
    }
}
