//! The random-field prior (`--prior field`): the log optical depth is a smooth radial
//! envelope about the stars plus a Gaussian random field with an isotropic power
//! spectrum, written in standard (whitened) coordinates ξ, after NIFTy's correlated
//! field (Arras et al. 2022) behind the Milky Way's 3D dust maps (Leike & Enßlin 2020):
//!
//! `u = m(r) + A ξ`,  `x = T (1 - exp(-e^u / T))`,  `E = ½ chi² + ½ |ξ|² + ½ Σ (c_j / w_j)²`
//!
//! with `x = kappa rho h` each voxel's optical depth, `m(r) = c0 + c1 r + c2 r²` in the
//! distance `r` from the nearest star (cube sides), `A` the convolution whose spectrum
//! is `σ √(q(k)/Q)` (`q(k) = (1 + (k ℓ)²)^(-α/2)`, normalised so the field's pointwise
//! standard deviation at the run's final resolution is σ), applied by FFT on a grid
//! padded by half the box (so opposite faces do not correlate), and `T` the optical
//! depth ceiling, reached smoothly so no voxel runs away and every gradient stays exact.
//! `½ chi²` is the Gaussian likelihood's negative log, `½|ξ|²` the prior's: the balance
//! between data and prior is the noise's and the field's own variance, with no weight
//! to search for. The fit is L-BFGS on (ξ, c) with the exact adjoint (`render::adjoint`
//! for ∂chi²/∂x, then the chain rule through the ceiling, exp and the FFT); levels pass
//! ξ on in Fourier space, where a coarse level's modes are the fine level's lowest.
//!
//! Hyperparameters are fixed (σ, α, ℓ below): measured, not fitted (docs/MODEL.md).

use super::gradient::GradientState;
use super::lbfgs::{Memory, Point};
use super::objective::{Nuisance, Objective, Terms};
use super::optimize::{Prior, Problem, Rules, SweepStats};
use super::strategy::{NuisanceFit, Strategy};
use crate::model::volume::Volume;
use crate::render::Illumination;
use crate::render::adjoint::FrontModel;
use anyhow::{Result, bail};
use rayon::prelude::*;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;
use std::time::Instant;

/// Pointwise standard deviation of the log optical depth about the envelope at the
/// run's final resolution: a factor e = 2.7 per standard deviation. Measured against
/// 0.7, 1.5 and 2.5 on frames of another generator (docs/BENCHMARKS.md): larger
/// values let the fit put dust at depths the image cannot tell apart.
pub const SIGMA: f64 = 1.0;

/// Slope α of the 3D power spectrum, `P(k) ∝ k^-α` above the outer scale: Kolmogorov's
/// 11/3, the slope of interstellar density fluctuations on these scales.
pub const SLOPE: f64 = 11.0 / 3.0;

/// Outer scale ℓ in cube sides: below `k = 1/ℓ` the spectrum is flat, so with 2 the
/// box's own scales follow the power law (0.5, which flattens the box's largest
/// modes, made whiter fields with runaway voxels: docs/BENCHMARKS.md).
pub const OUTER: f64 = 2.0;

/// Prior standard deviations of the envelope's coefficients (c0 in ln optical depth,
/// c1 per cube side, c2 per cube side²): wide enough to be uninformative for any
/// nebula in the box, finite so the objective has a minimum without data.
pub const ENVELOPE_WIDTH: [f64; 3] = [10.0, 30.0, 60.0];

/// L-BFGS iterations per sweep (the driver's unit of work, logging and checkpoints).
pub const ITERATIONS_PER_SWEEP: usize = 20;

/// Newton–CG's sweep: steps until this many metric products and evaluations are
/// spent, each step's CG capped at as many products. On two prior draws at 32³ a cap
/// of 20 ended at chi² per pixel 5.5 and 34, 50 at 2.0 and 3.7, 100 at 1.5 and 1.1
/// in twice 50's time (docs/BENCHMARKS.md, "Newton–CG").
pub const PRODUCTS_PER_SWEEP: usize = 50;

/// Parameters beyond ξ: the envelope's three coefficients.
pub const ENVELOPE: usize = 3;

/// The field's hyperparameters (`Settings::field`; the constants above by default).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hyper {
    /// Pointwise standard deviation of ln x about the envelope at the final level.
    pub sigma: f64,
    /// Slope α of the 3D power spectrum.
    pub slope: f64,
    /// Outer scale ℓ, cube sides.
    pub outer: f64,
}

impl Default for Hyper {
    fn default() -> Self {
        Self {
            sigma: SIGMA,
            slope: SLOPE,
            outer: OUTER,
        }
    }
}

impl Hyper {
    /// Refuses values no field can have, naming the parameter.
    pub fn check(&self) -> Result<()> {
        if !(self.sigma.is_finite() && self.sigma > 0.0 && self.sigma <= 10.0) {
            bail!(
                "field sigma {} must be in (0, 10] (ln optical depth)",
                self.sigma
            );
        }
        // Steeper than k^-3 keeps the pointwise variance finite as the grid refines.
        if !(self.slope.is_finite() && (3.0..=8.0).contains(&self.slope)) {
            bail!("field slope {} must be in [3, 8]", self.slope);
        }
        if !(self.outer.is_finite() && self.outer > 0.0 && self.outer <= 100.0) {
            bail!(
                "field outer scale {} must be in (0, 100] cube sides",
                self.outer
            );
        }
        Ok(())
    }
}

/// The padded grid's side for a box of side `n`: `n + 2 ⌈n/4⌉` (1.5 n for the usual
/// even levels), so every level's padded box has the same physical side and a coarse
/// level's Fourier modes are the fine level's.
pub fn padded(n: usize) -> usize {
    n + 2 * n.div_ceil(4)
}

/// The signed frequency of index `i` on a grid of `np`.
fn freq(i: usize, np: usize) -> i64 {
    if i <= np / 2 {
        i as i64
    } else {
        i as i64 - np as i64
    }
}

/// `q(k)` for the integer frequency vector (in cycles per padded box) on a level of
/// side `n` padded to `np`.
fn shape(k2: f64, n: usize, np: usize, hyper: &Hyper) -> f64 {
    // cycles per cube side = cycles per padded box / (np / n)
    let k = k2.sqrt() * n as f64 / np as f64;
    (1.0 + (k * hyper.outer).powi(2)).powf(-hyper.slope / 2.0)
}

/// Σ of `q` over the nonzero modes of the padded grid of a level of side `n`.
fn shape_sum(n: usize, hyper: &Hyper) -> f64 {
    let np = padded(n);
    (0..np)
        .into_par_iter()
        .map(|a| {
            let ka = freq(a, np) as f64;
            let mut s = 0.0;
            for b in 0..np {
                let kb = freq(b, np) as f64;
                for c in 0..np {
                    let kc = freq(c, np) as f64;
                    let k2 = ka * ka + kb * kb + kc * kc;
                    if k2 > 0.0 {
                        s += shape(k2, n, np, hyper);
                    }
                }
            }
            s
        })
        .sum()
}

/// The field's convolution `A` on one level's padded grid (real, symmetric: A = Aᵀ).
///
/// Applied by real-to-complex FFTs (half the complex transform's work) on the
/// half-spectrum `kx <= np/2`, pruned where the box makes lines zero or unwanted: ξ
/// fills the whole padded grid but the field is needed in the box only, and the
/// gradient comes from the box only but is needed on the whole grid. At 64³ (a 96³
/// padded grid) that is 0.43 of the full complex transform's line FFTs per product.
pub struct Spectrum {
    pub n: usize,
    pub np: usize,
    pub sigma: f64,
    /// `np / 2 + 1`: the half-spectrum's length along x.
    half: usize,
    /// Per mode of the half-spectrum, in the z pass's layout `(ky, kx, kz)`: the factor
    /// applied between an unnormalised forward and inverse FFT.
    factor: Vec<f64>,
    r2c: Arc<dyn RealToComplex<f64>>,
    c2r: Arc<dyn ComplexToReal<f64>>,
    fwd: Arc<dyn Fft<f64>>,
    inv: Arc<dyn Fft<f64>>,
}

/// Where a product's input or output lives: the whole padded grid, or the box alone
/// (the grid's corner `x, y, z < n`, stored as an `n³` array; zero elsewhere on input).
#[derive(Clone, Copy, PartialEq, Eq)]
enum Grid {
    Padded,
    Box,
}

impl Spectrum {
    /// Level `n` of a run whose final level is `final_n` (σ is the final level's).
    pub fn new(n: usize, final_n: usize, hyper: &Hyper) -> Result<Self> {
        hyper.check()?;
        let np = padded(n);
        let half = np / 2 + 1;
        let q_sum = shape_sum(final_n, hyper);
        let big_n = (np * np * np) as f64;
        let mut factor = vec![0.0; np * half * np];
        factor
            .par_chunks_mut(half * np)
            .enumerate()
            .for_each(|(b, lines)| {
                let kb = freq(b, np) as f64;
                for c in 0..half {
                    let kc = c as f64;
                    for a in 0..np {
                        let ka = freq(a, np) as f64;
                        let k2 = ka * ka + kb * kb + kc * kc;
                        // The zero mode is the envelope's c0.
                        if k2 > 0.0 {
                            lines[c * np + a] = hyper.sigma
                                * (shape(k2, n, np, hyper) / q_sum).sqrt()
                                / big_n.sqrt();
                        }
                    }
                }
            });
        let mut planner = FftPlanner::new();
        let fwd = planner.plan_fft_forward(np);
        let inv = planner.plan_fft_inverse(np);
        let mut real = RealFftPlanner::new();
        Ok(Self {
            n,
            np,
            sigma: hyper.sigma,
            half,
            factor,
            r2c: real.plan_fft_forward(np),
            c2r: real.plan_fft_inverse(np),
            fwd,
            inv,
        })
    }

    pub fn len(&self) -> usize {
        self.np * self.np * self.np
    }

    pub fn is_empty(&self) -> bool {
        self.np == 0
    }

    /// `A v` on the padded grid.
    pub fn apply(&self, v: &[f64]) -> Vec<f64> {
        self.convolve(v, Grid::Padded, Grid::Padded)
    }

    /// `crop(A v)`: the field in the box from ξ on the padded grid.
    pub fn to_box(&self, v: &[f64]) -> Vec<f64> {
        self.convolve(v, Grid::Padded, Grid::Box)
    }

    /// `A extend(g)`: the padded grid's pull-back of `g` given in the box.
    pub fn from_box(&self, g: &[f64]) -> Vec<f64> {
        self.convolve(g, Grid::Box, Grid::Padded)
    }

    /// `A` by a real FFT along x, complex ones along y and z, the factor, and back.
    /// Lines whose input is zero are not transformed, nor lines whose output is not
    /// wanted. Each line's transform is the same whatever the thread count.
    fn convolve(&self, v: &[f64], from: Grid, to: Grid) -> Vec<f64> {
        let (n, np, h) = (self.n, self.np, self.half);
        let zero = Complex64::new(0.0, 0.0);
        // Planes (z) and rows (y) of the grid that the input fills and the output needs.
        let rows_in = if from == Grid::Box { n } else { np };
        let rows_out = if to == Grid::Box { n } else { np };
        let plane = np * h;
        // s[z][y][kx]: after the x pass, then the y pass (planes z < rows_in).
        let mut s = vec![zero; np * plane];
        s.par_chunks_mut(plane)
            .take(rows_in)
            .enumerate()
            .for_each_init(
                || (vec![0.0; np], vec![zero; self.r2c.get_scratch_len()]),
                |(line, scratch), (z, p)| {
                    for y in 0..rows_in {
                        match from {
                            Grid::Padded => line.copy_from_slice(&v[(z * np + y) * np..][..np]),
                            Grid::Box => {
                                line[..n].copy_from_slice(&v[(z * n + y) * n..][..n]);
                                line[n..].fill(0.0);
                            }
                        }
                        self.r2c
                            .process_with_scratch(line, &mut p[y * h..(y + 1) * h], scratch)
                            .expect("the plan's lengths");
                    }
                    self.lines(p, h, self.fwd.as_ref());
                },
            );
        // t[ky][kx][kz]: the z pass, the factor and the inverse z pass, per ky.
        let mut t = vec![zero; np * plane];
        {
            let s = &s;
            t.par_chunks_mut(plane).enumerate().for_each_init(
                || vec![zero; self.fwd.get_inplace_scratch_len()],
                |scratch, (y, rows)| {
                    for z in 0..rows_in {
                        let line = &s[z * plane + y * h..][..h];
                        for (kx, c) in line.iter().enumerate() {
                            rows[kx * np + z] = *c;
                        }
                    }
                    self.fwd.process_with_scratch(rows, scratch);
                    rows.iter_mut()
                        .zip(&self.factor[y * plane..(y + 1) * plane])
                        .for_each(|(c, f)| *c *= f);
                    self.inv.process_with_scratch(rows, scratch);
                },
            );
        }
        // Back to s[z][y][kx] for the planes wanted, the inverse y pass, then the
        // inverse real FFT of the rows wanted.
        let side = if to == Grid::Box { n } else { np };
        let mut out = vec![0.0; side * side * side];
        let t = &t;
        out.par_chunks_mut(side * side)
            .zip(s.par_chunks_mut(plane))
            .take(rows_out)
            .enumerate()
            .for_each_init(
                || (vec![0.0; np], vec![zero; self.c2r.get_scratch_len()]),
                |(line, scratch), (z, (o, p))| {
                    for y in 0..np {
                        let rows = &t[y * plane..(y + 1) * plane];
                        for (kx, c) in p[y * h..(y + 1) * h].iter_mut().enumerate() {
                            *c = rows[kx * np + z];
                        }
                    }
                    self.lines(p, h, self.inv.as_ref());
                    for y in 0..rows_out {
                        let spectrum = &mut p[y * h..(y + 1) * h];
                        // A real field's half-spectrum: these are 0 but for rounding.
                        spectrum[0].im = 0.0;
                        if np % 2 == 0 {
                            spectrum[h - 1].im = 0.0;
                        }
                        self.c2r
                            .process_with_scratch(spectrum, line, scratch)
                            .expect("the plan's lengths");
                        o[y * side..(y + 1) * side].copy_from_slice(&line[..side]);
                    }
                },
            );
        out
    }

    /// The transform along y of one plane `p[y][kx]` (`np` rows of `h`), by transposing
    /// it so each kx's line is contiguous.
    fn lines(&self, p: &mut [Complex64], h: usize, fft: &dyn Fft<f64>) {
        let np = self.np;
        let mut t = vec![Complex64::new(0.0, 0.0); np * h];
        transpose::transpose(p, &mut t, h, np);
        fft.process(&mut t);
        transpose::transpose(&t, p, np, h);
    }

    /// The padded grid's index of box voxel `(x, y, z)` (the box is the grid's corner).
    #[cfg(test)]
    fn embed(&self, v: usize) -> usize {
        let (n, np) = (self.n, self.np);
        let (x, y, z) = (v % n, (v / n) % n, v / (n * n));
        (z * np + y) * np + x
    }

    /// The field in the box from its padded grid (`to_box` applies `A` and crops in one).
    #[cfg(test)]
    fn crop(&self, padded: &[f64]) -> Vec<f64> {
        (0..self.n * self.n * self.n)
            .into_par_iter()
            .map(|v| padded[self.embed(v)])
            .collect()
    }

    /// The padded grid holding `boxed` in the box and 0 elsewhere (`crop`'s adjoint).
    #[cfg(test)]
    fn extend(&self, boxed: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.len()];
        for (v, &b) in boxed.iter().enumerate() {
            out[self.embed(v)] = b;
        }
        out
    }

    /// ξ of this level from ξ of a coarser (or finer) level: each mode both grids hold
    /// keeps its unitary coefficient (with the phase of the voxel centres' shift), the
    /// others are 0 (the prior's mean), so the field is its band-limited interpolation.
    /// Nyquist modes of either grid are dropped (they have no Hermitian partner).
    pub fn transfer_from(&self, xi: &[f64], from_np: usize) -> Vec<f64> {
        let npc = from_np;
        let mut planner = FftPlanner::new();
        let mut c: Vec<Complex64> = xi.iter().map(|&r| Complex64::new(r, 0.0)).collect();
        fft3(&mut c, npc, planner.plan_fft_forward(npc).as_ref());
        let npf = self.np;
        let mut f = vec![Complex64::new(0.0, 0.0); npf * npf * npf];
        let limit = (npc.min(npf) / 2) as i64;
        // Shift of the voxel centres, per unit frequency: π (1/npf - 1/npc).
        let shift = std::f64::consts::PI * (1.0 / npf as f64 - 1.0 / npc as f64);
        let index = |k: i64, np: usize| (k.rem_euclid(np as i64)) as usize;
        let scale = 1.0 / ((npc * npc * npc) as f64 * (npf * npf * npf) as f64).sqrt();
        for kz in -limit + 1..limit {
            for ky in -limit + 1..limit {
                for kx in -limit + 1..limit {
                    let src = (index(kz, npc) * npc + index(ky, npc)) * npc + index(kx, npc);
                    let dst = (index(kz, npf) * npf + index(ky, npf)) * npf + index(kx, npf);
                    let phase = Complex64::from_polar(1.0, shift * (kx + ky + kz) as f64);
                    f[dst] = c[src] * phase * scale;
                }
            }
        }
        fft3(&mut f, npf, planner.plan_fft_inverse(npf).as_ref());
        f.into_iter().map(|c| c.re).collect()
    }
}

/// The unnormalised 3D FFT of a cube of side `np` (z, y, x order), in place: rows along
/// x, then each plane transposed for y, then z-lines gathered per y row for z. Every
/// pass runs in parallel over disjoint outputs, and each line's FFT is the same
/// whatever the thread count, so the result is too.
fn fft3(data: &mut [Complex64], np: usize, fft: &dyn Fft<f64>) {
    let plane = np * np;
    data.par_chunks_mut(plane).for_each(|p| fft.process(p));
    data.par_chunks_mut(plane).for_each(|p| {
        let mut t = vec![Complex64::new(0.0, 0.0); plane];
        transpose::transpose(p, &mut t, np, np);
        fft.process(&mut t);
        transpose::transpose(&t, p, np, np);
    });
    // t[y][x][z] = data[z][y][x]: each y row's z-lines contiguous, then transformed.
    let mut t = vec![Complex64::new(0.0, 0.0); data.len()];
    {
        let src = &*data;
        t.par_chunks_mut(plane).enumerate().for_each(|(y, rows)| {
            for z in 0..np {
                let line = &src[z * plane + y * np..z * plane + (y + 1) * np];
                for (x, v) in line.iter().enumerate() {
                    rows[x * np + z] = *v;
                }
            }
            fft.process(rows);
        });
    }
    let t = &t;
    data.par_chunks_mut(plane).enumerate().for_each(|(z, p)| {
        for y in 0..np {
            let rows = &t[y * plane..(y + 1) * plane];
            for (x, v) in p[y * np..(y + 1) * np].iter_mut().enumerate() {
                *v = rows[x * np + z];
            }
        }
    });
}

/// `T (1 - exp(-e^u / T))` and its derivative: e^u below the ceiling, T above it.
fn ceiling(u: f64, t: f64) -> (f64, f64) {
    let e = u.min(700.0).exp();
    let a = e / t;
    if a > 700.0 {
        (t, 0.0)
    } else {
        (-t * (-a).exp_m1(), e * (-a).exp())
    }
}

/// The distance of each voxel centre from the nearest star, in cube sides.
fn distances(problem: &Problem) -> Vec<f64> {
    let n = problem.n;
    let grid = Volume::new(n, n, n, problem.h).expect("a level's grid is valid");
    let stars: Vec<_> = problem
        .stars
        .iter()
        .map(|s| grid.to_grid(s.position))
        .collect();
    (0..n * n * n)
        .into_par_iter()
        .map(|v| {
            let c = glam::DVec3::new(
                (v % n) as f64 + 0.5,
                ((v / n) % n) as f64 + 0.5,
                (v / (n * n)) as f64 + 0.5,
            );
            stars
                .iter()
                .map(|s| (c - *s).length())
                .fold(f64::INFINITY, f64::min)
                / n as f64
        })
        .collect()
}

/// The envelope `c0 + c1 r + c2 r²` that fits `ln x` best (least squares over voxels),
/// the start where no ξ is known.
fn envelope_of(x: &[f64], r: &[f64]) -> [f64; 3] {
    let top = x.iter().fold(0.0f64, |a, &b| a.max(b));
    let floor = (1e-6 * top).max(1e-12);
    let mut ata = [[0.0f64; 3]; 3];
    let mut atb = [0.0f64; 3];
    for (&xv, &rv) in x.iter().zip(r) {
        let row = [1.0, rv, rv * rv];
        let u = xv.max(floor).ln();
        for i in 0..3 {
            atb[i] += row[i] * u;
            for j in 0..3 {
                ata[i][j] += row[i] * row[j];
            }
        }
    }
    // A tiny ridge keeps a degenerate box (one voxel, one distance) solvable.
    for (i, row) in ata.iter_mut().enumerate() {
        row[i] += 1e-9 * (1.0 + row[i]);
    }
    solve3(ata, atb).unwrap_or([floor.ln(), 0.0, 0.0])
}

#[allow(clippy::needless_range_loop)]
fn solve3(mut a: [[f64; 3]; 3], mut b: [f64; 3]) -> Option<[f64; 3]> {
    for col in 0..3 {
        let p = (col..3).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        a.swap(col, p);
        b.swap(col, p);
        if a[col][col].abs() < 1e-300 {
            return None;
        }
        for row in col + 1..3 {
            let f = a[row][col] / a[col][col];
            for k in col..3 {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; 3];
    for i in (0..3).rev() {
        let s: f64 = (i + 1..3).map(|k| a[i][k] * x[k]).sum();
        x[i] = (b[i] - s) / a[i][i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// One evaluation: the value `E`, its gradient and diagonal curvature in θ = (ξ, c),
/// the data term's parts and the optical depths.
struct Evaluation {
    value: f64,
    grad: Vec<f64>,
    diag: Vec<f64>,
    terms: Terms,
    x: Vec<f64>,
}

pub struct Field {
    pub problem: Problem,
    objective: Objective,
    spectrum: Spectrum,
    r: Vec<f64>,
    point: Point,
    terms: Terms,
    x: Vec<f64>,
    memory: Memory,
    kh: f64,
    upper: f64,
    /// The prior's centre in θ = (ξ, c): zeros for a fit; a draw from the prior for a
    /// randomize-then-optimize sample (`set_prior_centre`).
    centre: Vec<f64>,
    solver: Solver,
}

/// How the field's objective is minimised (`--optimizer newton` or `gradient`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Solver {
    /// L-BFGS on (ξ, c), `ITERATIONS_PER_SWEEP` iterations a sweep (the default).
    #[default]
    Lbfgs,
    /// Gauss–Newton with CG (`fit::newton`) on the Fisher metric plus the prior's,
    /// steps until a sweep has used `PRODUCTS_PER_SWEEP` gradients' worth of work.
    Newton,
}

impl Solver {
    pub fn of(kind: super::strategy::OptimizerKind) -> Self {
        match kind {
            super::strategy::OptimizerKind::Newton => Self::Newton,
            _ => Self::Lbfgs,
        }
    }
}

/// The linearisation at one point that the metric products `M v` reuse: the optical
/// depths, their derivative in u, the forward pass and the nuisance columns fitted.
struct Linear {
    x: Vec<f64>,
    dx: Vec<f64>,
    fwd: crate::render::adjoint::Forward,
    cols: Vec<Vec<f64>>,
}

impl Field {
    /// A level's fit of side `problem.n` in a run whose last level is `final_n`: from
    /// `state` (this level's, or a coarser level's ξ passed on), else from the densities
    /// `rho` (ξ = 0 and the envelope that fits them).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        problem: Problem,
        rho: &[f32],
        spectrum: Spectrum,
        illumination: Illumination,
        nuisance: Nuisance,
        rules: Rules,
        state: Option<GradientState>,
        solver: Solver,
    ) -> Result<Self> {
        let n = problem.n;
        let kh = problem.dust.kappa * problem.h;
        let model = FrontModel::new(n, problem.h, problem.dust, &problem.stars, illumination)?;
        let objective = Objective {
            model,
            target: problem.target.clone(),
            weight: problem.weight.clone(),
            prior: Prior::None,
            prior_weight: 0.0,
            nuisance,
            unseen_weight: 0.0,
        };
        if spectrum.n != n {
            bail!("internal: a {}³ field for a {n}³ level", spectrum.n);
        }
        let r = distances(&problem);
        let len = spectrum.len();
        let (theta, memory) = match state {
            Some(s) if s.x.len() == len + ENVELOPE => (s.x, s.memory),
            Some(s) => {
                let Some(npc) = state_side(s.x.len()) else {
                    bail!(
                        "internal: a random-field state of {} values fits no level",
                        s.x.len()
                    );
                };
                let mut theta = spectrum.transfer_from(&s.x[..npc * npc * npc], npc);
                theta.extend_from_slice(&s.x[npc * npc * npc..]);
                (theta, Memory::default())
            }
            None => {
                let x0: Vec<f64> = rho
                    .iter()
                    .map(|&r| (r as f64 * kh).clamp(0.0, rules.tau_max))
                    .collect();
                let mut theta = vec![0.0; len];
                theta.extend_from_slice(&envelope_of(&x0, &r));
                (theta, Memory::default())
            }
        };
        let mut f = Self {
            problem,
            objective,
            spectrum,
            r,
            point: Point {
                x: vec![],
                f: 0.0,
                g: vec![],
                diag: vec![],
            },
            terms: Terms {
                chi2: 0.0,
                prior_sum: 0.0,
                prior: 0.0,
                value: 0.0,
                sky: None,
                star_flux: None,
                image: vec![],
            },
            x: vec![],
            memory,
            kh,
            upper: rules.tau_max,
            centre: vec![0.0; len + ENVELOPE],
            solver,
        };
        f.point.x = theta;
        f.reevaluate();
        Ok(f)
    }

    fn reevaluate(&mut self) {
        let e = self.evaluate(&self.point.x);
        self.point.f = e.value;
        self.point.g = e.grad;
        self.point.diag = e.diag;
        self.terms = e.terms;
        self.x = e.x;
    }

    /// The optical depths of θ and each one's derivative in u.
    fn depths(&self, theta: &[f64]) -> (Vec<f64>, Vec<f64>) {
        self.field_of(theta)
            .into_par_iter()
            .map(|u| ceiling(u, self.upper))
            .unzip()
    }

    /// The linear map `L` from θ to the log optical depth in the box,
    /// `u = c0 + c1 r + c2 r² + crop(A ξ)` (for a change of θ, u's change).
    fn field_of(&self, theta: &[f64]) -> Vec<f64> {
        let len = self.spectrum.len();
        let c = &theta[len..];
        let s = self.spectrum.to_box(&theta[..len]);
        s.par_iter()
            .zip(&self.r)
            .map(|(s, r)| c[0] + c[1] * r + c[2] * r * r + s)
            .collect()
    }

    /// `Lᵀ g` for `g` per box voxel: `A` on the padded grid, then each envelope
    /// coefficient's `Σ g r^j` (θ's length).
    fn pull_back(&self, g: &[f64]) -> Vec<f64> {
        let mut out = self.spectrum.from_box(g);
        for j in 0..ENVELOPE {
            out.push(
                g.iter()
                    .zip(&self.r)
                    .map(|(g, r)| g * r.powi(j as i32))
                    .sum(),
            );
        }
        out
    }

    /// `J_θᵀ y` for `y` per pixel at `lin`: the adjoint renderer, the ceiling and exp
    /// (`lin.dx`), then `Lᵀ`.
    fn image_pull_back(&self, lin: &Linear, y: &[f64]) -> Vec<f64> {
        let gx = self.objective.model.gradient(&lin.x, &lin.fwd, y);
        let gu: Vec<f64> = gx.iter().zip(&lin.dx).map(|(g, d)| g * d).collect();
        self.pull_back(&gu)
    }

    fn evaluate(&self, theta: &[f64]) -> Evaluation {
        let len = self.spectrum.len();
        let (x, dx) = self.depths(theta);
        let (mut terms, gx, curv) = self.objective.evaluate_with_curvature(&x, true);
        let curv = curv.unwrap_or_else(|| vec![0.0; x.len()]);
        let xi = &theta[..len];
        let c = &theta[len..];
        let (xi0, c0) = self.centre.split_at(len);
        let xi2 = super::lbfgs::chunked_sum(len, |r| {
            xi[r.clone()]
                .iter()
                .zip(&xi0[r])
                .map(|(v, m)| (v - m) * (v - m))
                .sum()
        });
        let env: f64 = c
            .iter()
            .zip(c0)
            .zip(ENVELOPE_WIDTH)
            .map(|((c, m), w)| ((c - m) / w).powi(2))
            .sum();
        terms.prior_sum = 0.5 * xi2;
        terms.prior = 0.5 * (xi2 + env);
        terms.value = terms.chi2 + 2.0 * terms.prior;
        let value = 0.5 * terms.chi2 + terms.prior;
        // ∂E/∂u and the data term's curvature in u (Gauss–Newton on each voxel's column).
        let gu: Vec<f64> = gx.iter().zip(&dx).map(|(g, d)| 0.5 * g * d).collect();
        let hu: Vec<f64> = curv.iter().zip(&dx).map(|(h, d)| 0.5 * h * d * d).collect();
        let mut grad = self.pull_back(&gu);
        grad[..len]
            .par_iter_mut()
            .zip(xi)
            .zip(xi0)
            .for_each(|((g, x), m)| *g += x - m);
        // The prior's 1 plus the data's Gauss–Newton curvature spread evenly over ξ
        // (σ² × its mean): the exact Jacobi diagonal through A (`Spectrum::curvature`)
        // converged more slowly on the bundled example (chi² per pixel 13.1 against
        // 8.4 after the same sweeps), as it lets ξ far from the star take long steps.
        let mean_h = hu.iter().sum::<f64>() / len as f64;
        let sigma2 = self.spectrum.sigma * self.spectrum.sigma;
        let mut diag = vec![1.0 + sigma2 * mean_h; len];
        for j in 0..ENVELOPE {
            let h: f64 = hu
                .iter()
                .zip(&self.r)
                .map(|(h, r)| h * r.powi(j as i32) * r.powi(j as i32))
                .sum();
            let w2 = ENVELOPE_WIDTH[j] * ENVELOPE_WIDTH[j];
            grad[len + j] += (c[j] - c0[j]) / w2;
            diag.push(h + 1.0 / w2);
        }
        Evaluation {
            value,
            grad,
            diag,
            terms,
            x,
        }
    }

    fn linearise(&self, theta: &[f64], terms: &Terms) -> Linear {
        let (x, dx) = self.depths(theta);
        let fwd = self.objective.model.forward(&x);
        let cols = self.objective.active_columns(terms);
        Linear { x, dx, fwd, cols }
    }

    /// `M v` for the Gauss–Newton metric `M = Jᵀ W J + P` in θ at `lin`: `J` the
    /// image's Jacobian through the ceiling, exp and the FFT, the nuisance terms
    /// projected out, `P` the prior's (1 on ξ, 1/w_j² on the envelope).
    fn metric(&self, lin: &Linear, v: &[f64]) -> Vec<f64> {
        let len = self.spectrum.len();
        let dx: Vec<f64> = self
            .field_of(v)
            .into_par_iter()
            .zip(&lin.dx)
            .map(|(u, d)| u * d)
            .collect();
        let mut ji = self.objective.model.linearised(&lin.x, &lin.fwd, &dx);
        self.objective.project_out(&lin.cols, &mut ji);
        ji.iter_mut()
            .zip(&self.objective.weight)
            .for_each(|(j, w)| *j *= w);
        let mut out = self.image_pull_back(lin, &ji);
        out[..len]
            .par_iter_mut()
            .zip(&v[..len])
            .for_each(|(o, v)| *o += v);
        for (j, w) in ENVELOPE_WIDTH.iter().enumerate() {
            out[len + j] += v[len + j] / (w * w);
        }
        out
    }

    /// One sweep of L-BFGS (`gradient::sweep_within`, unbounded), on copies as
    /// `evaluate` borrows the field; the terms and optical depths follow the accepted
    /// point together.
    fn sweep_lbfgs(&mut self, deadline: Option<Instant>) -> SweepStats {
        // Moved out, not copied (the memory's pairs are most of a fit's bytes: 0.45 GB at
        // 128³): `evaluate` reads neither.
        let empty = Point {
            x: vec![],
            f: 0.0,
            g: vec![],
            diag: vec![],
        };
        let mut point = std::mem::replace(&mut self.point, empty);
        let mut memory = std::mem::take(&mut self.memory);
        let mut state = (self.terms.clone(), std::mem::take(&mut self.x));
        let this = &*self;
        let s = super::gradient::sweep_within(
            &mut point,
            &mut memory,
            &mut state,
            (f64::NEG_INFINITY, f64::INFINITY),
            1.0,
            ITERATIONS_PER_SWEEP,
            deadline,
            |t: &(Terms, Vec<f64>)| t.0.chi2,
            &|theta: &[f64]| {
                let e = this.evaluate(theta);
                ((e.terms, e.x), e.value, e.grad, e.diag)
            },
        );
        (self.point, self.memory) = (point, memory);
        (self.terms, self.x) = state;
        s
    }

    /// One sweep of Newton–CG: steps until `PRODUCTS_PER_SWEEP` gradients' worth of
    /// products and evaluations are spent (each step at most that many products).
    fn sweep_newton(&mut self, deadline: Option<Instant>) -> SweepStats {
        let t0 = Instant::now();
        let err_before = self.terms.chi2;
        let mut point = self.point.clone();
        let mut state = (self.terms.clone(), self.x.clone());
        // Products and line-search evaluations, and the steps (each step's
        // linearisation costs one forward pass).
        let (mut work, mut steps) = (0u64, 0u64);
        let this = &*self;
        while work + steps < PRODUCTS_PER_SWEEP as u64 {
            let lin = this.linearise(&point.x, &state.0);
            let (s, t) = super::newton::step(
                &mut point,
                &mut |v| this.metric(&lin, v),
                &mut |theta: &[f64]| {
                    let e = this.evaluate(theta);
                    ((e.terms, e.x), e.value, e.grad, e.diag)
                },
                PRODUCTS_PER_SWEEP,
                deadline,
            );
            steps += 1;
            work += s.products + s.evaluations;
            if s.stopped {
                // Back to the sweep's start: a checkpoint holds only whole sweeps.
                return SweepStats {
                    err_before,
                    ..SweepStats::stopped(err_before, work, t0.elapsed().as_secs_f64())
                };
            }
            match t {
                Some(t) => state = t,
                None => break,
            }
        }
        self.point = point;
        (self.terms, self.x) = state;
        SweepStats {
            err_before,
            err_after: self.terms.chi2,
            drift: 0.0,
            evaluations: work,
            seconds: t0.elapsed().as_secs_f64(),
            complete: true,
            kept_lower: None,
            at_ceiling: 0,
        }
    }

    /// A draw `δ ~ N(0, M⁻¹)` of the Laplace (Fisher) approximation of the posterior
    /// about the current point, `M` the metric of `metric`: the right-hand side
    /// `b = J_θᵀ W P⊥ n + P^{1/2} ε` (`n` a pixel noise draw, `ε ~ N(0, 1)`) has
    /// covariance `M`, so `M⁻¹ b` has `M⁻¹` (MGVI's samples, Knollmüller & Enßlin
    /// 2019). CG to `tolerance` of `|b|` or `cap` products; returns δ and the products.
    pub fn metric_sample(
        &self,
        rng: &mut crate::model::synth::Rng,
        cap: usize,
        tolerance: f64,
    ) -> (Vec<f64>, u64) {
        let lin = self.linearise(&self.point.x, &self.terms);
        let w = &self.objective.weight;
        let mut noise: Vec<f64> = w
            .iter()
            .map(|&w| {
                let e = rng.normal();
                if w > 0.0 { e / w.sqrt() } else { 0.0 }
            })
            .collect();
        self.objective.project_out(&lin.cols, &mut noise);
        noise.iter_mut().zip(w).for_each(|(n, w)| *n *= w);
        let mut b = self.image_pull_back(&lin, &noise);
        let len = self.spectrum.len();
        for v in b[..len].iter_mut() {
            *v += rng.normal();
        }
        for (j, width) in ENVELOPE_WIDTH.iter().enumerate() {
            b[len + j] += rng.normal() / width;
        }
        let (delta, products) = super::newton::conjugate_gradient(
            &mut |v| self.metric(&lin, v),
            &b,
            &self.point.diag,
            cap,
            tolerance,
            None,
        )
        .expect("no deadline");
        (delta, products)
    }

    /// θ: the padded grid's ξ, then the envelope's coefficients.
    pub fn theta(&self) -> &[f64] {
        &self.point.x
    }

    /// Moves the fit to `theta` (the optimizer's memory is dropped).
    pub fn move_to(&mut self, theta: Vec<f64>) -> Result<()> {
        if theta.len() != self.point.x.len() {
            bail!(
                "internal: a θ of {} values for a field of {}",
                theta.len(),
                self.point.x.len()
            );
        }
        self.point.x = theta;
        self.memory.reset();
        self.reevaluate();
        Ok(())
    }

    /// Moves the prior's centre to `centre` (θ's length: ξ on the padded grid, then the
    /// envelope's coefficients): the prior becomes `½|ξ - ξ₀|² + ½ Σ ((c_j - c₀_j)/w_j)²`.
    /// With ξ₀ ~ N(0, 1), c₀_j ~ N(0, w_j²) and the target's noise redrawn, the fit's
    /// minimum is a randomize-then-optimize sample of the posterior (issue 28).
    pub fn set_prior_centre(&mut self, centre: Vec<f64>) -> Result<()> {
        if centre.len() != self.point.x.len() {
            bail!(
                "internal: a prior centre of {} values for a field of {}",
                centre.len(),
                self.point.x.len()
            );
        }
        self.centre = centre;
        self.memory.reset();
        self.reevaluate();
        Ok(())
    }

    /// θ's length: the padded grid's ξ and the envelope's coefficients.
    pub fn parameters(&self) -> usize {
        self.point.x.len()
    }

    /// The envelope's coefficients (c0, c1, c2).
    pub fn envelope(&self) -> [f64; 3] {
        let len = self.spectrum.len();
        [
            self.point.x[len],
            self.point.x[len + 1],
            self.point.x[len + 2],
        ]
    }
}

/// The padded side whose state has `len` values, if any.
fn state_side(len: usize) -> Option<usize> {
    let cube = len.checked_sub(ENVELOPE)?;
    let np = (cube as f64).cbrt().round() as usize;
    (np * np * np == cube).then_some(np)
}

/// Whether `len` values are a random-field state of a level of side `n`.
pub fn is_state_of(len: usize, n: usize) -> bool {
    let np = padded(n);
    len == np * np * np + ENVELOPE
}

impl Strategy for Field {
    fn n(&self) -> usize {
        self.problem.n
    }

    fn problem(&self) -> &Problem {
        &self.problem
    }

    fn stage(&self) -> &'static str {
        "field"
    }

    fn sweep(
        &mut self,
        deadline: Option<Instant>,
        _device: Option<&mut crate::render::opencl::OpenClBackend>,
    ) -> Result<SweepStats> {
        let mut s = match self.solver {
            Solver::Newton => self.sweep_newton(deadline),
            Solver::Lbfgs => self.sweep_lbfgs(deadline),
        };
        if s.complete {
            let ceiling = 0.999 * self.upper;
            s.at_ceiling = self.x.iter().filter(|&&x| x >= ceiling).count() as u64;
        }
        Ok(s)
    }

    fn err(&self) -> f64 {
        self.terms.chi2
    }

    fn image(&self) -> Vec<f64> {
        self.terms.image.clone()
    }

    fn density(&self) -> Vec<f32> {
        self.x.iter().map(|&x| (x / self.kh) as f32).collect()
    }

    /// ½|ξ|² whatever `prior` is asked for: this strategy's prior is the field's.
    fn prior_sum(&self, _prior: Prior) -> f64 {
        self.terms.prior_sum
    }

    fn set_rules(&mut self, rules: Rules) {
        if rules.tau_max != self.upper {
            self.upper = rules.tau_max;
            self.memory.reset();
            self.reevaluate();
        }
    }

    fn set_free_luminosities(&mut self, free: super::luminosity::Free, _now: bool) -> Result<()> {
        if !free.is_empty() {
            bail!("--prior field does not fit star luminosities yet: give each star's luminosity");
        }
        Ok(())
    }

    fn volume(&self) -> Volume {
        super::strategy::volume_of(self)
    }

    fn check_against(&self, backend: &mut dyn crate::render::Backend) -> Result<f64> {
        super::strategy::check_image_with(self, backend, self.objective.model.illumination)
    }

    fn gradient_state(&self) -> Option<GradientState> {
        Some(GradientState {
            x: self.point.x.clone(),
            memory: self.memory.clone(),
        })
    }

    fn nuisance(&self) -> Option<NuisanceFit> {
        NuisanceFit::of(&self.terms)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plain O(N²) DFT-free check: `A` is symmetric, and its pointwise variance on
    /// white noise is σ² at the final level (the normalisation).
    #[test]
    fn the_convolution_is_symmetric_and_normalised() {
        let s = Spectrum::new(8, 8, &Hyper::default()).unwrap();
        let len = s.len();
        let mut rng = 12345u64;
        let mut draw = || {
            // Box–Muller on SplitMix64.
            let mut u = || {
                rng = rng.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = rng;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
            };
            let (a, b) = (u().max(1e-300), u());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        };
        let a: Vec<f64> = (0..len).map(|_| draw()).collect();
        let b: Vec<f64> = (0..len).map(|_| draw()).collect();
        let (aa, ab) = (s.apply(&a), s.apply(&b));
        let lhs: f64 = ab.iter().zip(&a).map(|(x, y)| x * y).sum();
        let rhs: f64 = aa.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!(
            (lhs - rhs).abs() < 1e-10 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
        // Variance: (1/N) Σ_k factor² N = σ² exactly; the sample's within 10%.
        let mut var = 0.0;
        let draws = 40;
        for _ in 0..draws {
            let w: Vec<f64> = (0..len).map(|_| draw()).collect();
            var += s.apply(&w).iter().map(|v| v * v).sum::<f64>() / len as f64;
        }
        var /= draws as f64;
        assert!((var / (SIGMA * SIGMA) - 1.0).abs() < 0.1, "variance {var}");
    }

    /// Passing ξ to a finer level keeps the field: the fine field sampled at the coarse
    /// voxel centres' neighbours agrees with the coarse one for a smooth draw.
    #[test]
    fn transfer_keeps_a_smooth_field() {
        let h = Hyper::default();
        let (coarse, fine) = (
            Spectrum::new(8, 16, &h).unwrap(),
            Spectrum::new(16, 16, &h).unwrap(),
        );
        let len = coarse.len();
        // One low mode: a smooth field.
        let xi: Vec<f64> = (0..len)
            .map(|i| {
                let x = (i % coarse.np) as f64 + 0.5;
                (std::f64::consts::TAU * x / coarse.np as f64).cos()
            })
            .collect();
        let fc = coarse.crop(&coarse.apply(&xi));
        let xf = fine.transfer_from(&xi, coarse.np);
        let ff = fine.crop(&fine.apply(&xf));
        // Fine voxels 2i and 2i+1 straddle coarse voxel i: their mean is close to it.
        let (n, m) = (8, 16);
        let mut worst: f64 = 0.0;
        let scale = fc.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let c = fc[(z * n + y) * n + x];
                    let mut s = 0.0;
                    for d in 0..8 {
                        let (dx, dy, dz) = (d & 1, (d >> 1) & 1, d >> 2);
                        s += ff[((2 * z + dz) * m + 2 * y + dy) * m + 2 * x + dx];
                    }
                    worst = worst.max((s / 8.0 - c).abs());
                }
            }
        }
        assert!(
            scale > 0.0 && worst < 0.05 * scale,
            "worst {worst} of {scale}"
        );
    }

    /// The real, pruned products against the full complex convolution `Re F⁻¹ f F v`
    /// (`fft3` and the spectrum's formula), on an even and an odd padded side: `apply`
    /// on the whole grid, `to_box` as its crop and `from_box` as the product of the
    /// box's extension by zeros.
    #[test]
    fn the_real_pruned_products_are_the_complex_convolution() {
        for n in [6, 5] {
            let h = Hyper::default();
            let s = Spectrum::new(n, 8, &h).unwrap();
            let np = s.np;
            let len = s.len();
            let q_sum = shape_sum(8, &h);
            let reference = |v: &[f64]| -> Vec<f64> {
                let mut c: Vec<Complex64> = v.iter().map(|&r| Complex64::new(r, 0.0)).collect();
                let mut planner = FftPlanner::new();
                fft3(&mut c, np, planner.plan_fft_forward(np).as_ref());
                for (i, c) in c.iter_mut().enumerate() {
                    let (a, b, d) = (i / (np * np), (i / np) % np, i % np);
                    let k2 = [a, b, d]
                        .iter()
                        .map(|&k| (freq(k, np) as f64).powi(2))
                        .sum::<f64>();
                    let f = if k2 > 0.0 {
                        h.sigma * (shape(k2, n, np, &h) / q_sum).sqrt() / (len as f64).sqrt()
                    } else {
                        0.0
                    };
                    *c *= f;
                }
                fft3(&mut c, np, planner.plan_fft_inverse(np).as_ref());
                c.iter().map(|c| c.re).collect()
            };
            let mut rng = crate::model::synth::Rng::new(n as u64);
            let v: Vec<f64> = (0..len).map(|_| rng.normal()).collect();
            let g: Vec<f64> = (0..n * n * n).map(|_| rng.normal()).collect();
            let close = |a: &[f64], b: &[f64], what: &str| {
                assert_eq!(a.len(), b.len(), "{what}");
                let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
                let worst = a
                    .iter()
                    .zip(b)
                    .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
                assert!(
                    scale > 0.0 && worst < 1e-12 * scale,
                    "{what} n {n}: {worst} of {scale}"
                );
            };
            let full = reference(&v);
            close(&s.apply(&v), &full, "apply");
            close(&s.to_box(&v), &s.crop(&full), "to_box");
            close(&s.from_box(&g), &reference(&s.extend(&g)), "from_box");
        }
    }

    /// `fft3` against the plain triple-sum DFT on a small cube of another side.
    #[test]
    fn fft3_is_the_dft() {
        let np = 6;
        let mut rng = crate::model::synth::Rng::new(3);
        let data: Vec<Complex64> = (0..np * np * np)
            .map(|_| Complex64::new(rng.uniform() - 0.5, rng.uniform() - 0.5))
            .collect();
        let mut fast = data.clone();
        fft3(
            &mut fast,
            np,
            FftPlanner::new().plan_fft_forward(np).as_ref(),
        );
        let w = |k: usize, j: usize| {
            Complex64::from_polar(1.0, -std::f64::consts::TAU * (k * j) as f64 / np as f64)
        };
        let mut worst: f64 = 0.0;
        for kz in 0..np {
            for ky in 0..np {
                for kx in 0..np {
                    let mut sum = Complex64::new(0.0, 0.0);
                    for z in 0..np {
                        for y in 0..np {
                            for x in 0..np {
                                sum += data[(z * np + y) * np + x] * w(kz, z) * w(ky, y) * w(kx, x);
                            }
                        }
                    }
                    worst = worst.max((fast[(kz * np + ky) * np + kx] - sum).norm());
                }
            }
        }
        assert!(worst < 1e-12, "worst {worst}");
    }

    #[test]
    fn ceiling_is_smooth_and_bounded() {
        for &u in &[-50.0, -1.0, 0.0, 1.0, 2.6, 5.0, 50.0, 1e6] {
            let (x, d) = ceiling(u, 14.0);
            assert!(
                (0.0..=14.0).contains(&x) && d >= 0.0 && d.is_finite(),
                "{u}: {x} {d}"
            );
            if u < 700.0 {
                let h = 1e-6;
                let fd = (ceiling(u + h, 14.0).0 - ceiling(u - h, 14.0).0) / (2.0 * h);
                assert!((fd - d).abs() <= 1e-5 * (1.0 + d), "{u}: {fd} vs {d}");
            }
        }
        assert!((ceiling(-5.0, 14.0).0 / (-5.0f64).exp() - 1.0).abs() < 1e-3);
    }

    /// A small field fit for the tests: one star near the centre, a random target and
    /// weights of scale `weight`, the sky plane fitted where `sky`.
    fn small(
        n: usize,
        seed: u64,
        weight: f64,
        sky: bool,
        solver: Solver,
    ) -> (Field, crate::model::synth::Rng) {
        use crate::model::dust::Dust;
        use crate::model::scene::Star;
        let dust = Dust::new(0.6, 0.6, 1.0).unwrap();
        let star = Star::new(glam::DVec3::new(0.03, -0.02, 0.01), 1.0).unwrap();
        let mut rng = crate::model::synth::Rng::new(seed);
        let problem = Problem {
            n,
            h: 1.0 / n as f64,
            dust,
            stars: vec![star],
            target: (0..n * n).map(|_| 0.02 * rng.uniform()).collect(),
            weight: (0..n * n).map(|_| weight * (0.5 + rng.uniform())).collect(),
        };
        let f = Field::new(
            problem,
            &vec![0.3f32; n * n * n],
            Spectrum::new(n, n, &Hyper::default()).unwrap(),
            Illumination::Exact,
            Nuisance {
                sky,
                star_psf: None,
            },
            Rules::default(),
            None,
            solver,
        )
        .unwrap();
        (f, rng)
    }

    /// Newton–CG's metric products: `M` is symmetric, and `vᵀ M v` is the prior's
    /// `vᵀ P v` plus `|P⊥ J v|²_W` with `J v` from central differences of the image
    /// (the sky plane's columns projected out, as variable projection's Jacobian).
    #[test]
    fn the_metric_is_the_gauss_newton_product() {
        let (f, mut rng) = small(6, 11, 1e7, true, Solver::Newton);
        let len = f.spectrum.len();
        let mut theta: Vec<f64> = (0..len).map(|_| rng.uniform() - 0.5).collect();
        theta.extend([-1.0, 0.5, -2.0]);
        let e = f.evaluate(&theta);
        let lin = f.linearise(&theta, &e.terms);
        let draw = |rng: &mut crate::model::synth::Rng| -> Vec<f64> {
            (0..len + ENVELOPE).map(|_| rng.uniform() - 0.5).collect()
        };
        let (v, w) = (draw(&mut rng), draw(&mut rng));
        let (mv, mw) = (f.metric(&lin, &v), f.metric(&lin, &w));
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let (a, b) = (dot(&mv, &w), dot(&v, &mw));
        assert!((a - b).abs() < 1e-10 * a.abs().max(1.0), "{a} vs {b}");
        let image = |t: &[f64]| f.objective.model.forward(&f.depths(t).0).image;
        let step = 1e-5;
        let shifted =
            |s: f64| -> Vec<f64> { theta.iter().zip(&v).map(|(t, d)| t + s * d).collect() };
        let mut jv: Vec<f64> = image(&shifted(step))
            .iter()
            .zip(image(&shifted(-step)))
            .map(|(p, m)| (p - m) / (2.0 * step))
            .collect();
        f.objective.project_out(&lin.cols, &mut jv);
        let data: f64 = jv
            .iter()
            .zip(&f.objective.weight)
            .map(|(j, w)| w * j * j)
            .sum();
        let prior: f64 = dot(&v[..len], &v[..len])
            + (0..ENVELOPE)
                .map(|j| (v[len + j] / ENVELOPE_WIDTH[j]).powi(2))
                .sum::<f64>();
        let vmv = dot(&v, &mv);
        assert!(
            data > prior,
            "the data term should matter: {data} vs {prior}"
        );
        assert!(
            (vmv - (data + prior)).abs() < 1e-6 * vmv,
            "vᵀMv {vmv} vs {data} + {prior}"
        );
    }

    /// MGVI's draws have covariance `M⁻¹`: over many draws the mean of `δᵀ M δ` is
    /// θ's dimension (`E[bᵀ M⁻¹ b] = tr(M⁻¹ M)`), within the sampling error.
    #[test]
    fn metric_samples_have_the_inverse_metric_as_covariance() {
        let (f, mut rng) = small(4, 5, 1e7, true, Solver::Newton);
        let lin = f.linearise(&f.point.x, &f.terms);
        let dim = f.parameters();
        let draws = 400;
        let mut sum = 0.0;
        for _ in 0..draws {
            let (d, _) = f.metric_sample(&mut rng, 4 * dim, 1e-10);
            let md = f.metric(&lin, &d);
            sum += d.iter().zip(&md).map(|(a, b)| a * b).sum::<f64>();
        }
        let mean = sum / draws as f64;
        // δᵀMδ is χ² with `dim` degrees of freedom: its mean's sd is √(2 dim / draws).
        let tol = 4.0 * (2.0 * dim as f64 / draws as f64).sqrt();
        assert!(
            (mean - dim as f64).abs() < tol,
            "mean {mean} against {dim} ± {tol}"
        );
    }

    /// ∂E/∂θ (through the ceiling, exp, the FFT and the adjoint renderer) against
    /// central finite differences, on ξ components and the envelope's coefficients.
    #[test]
    fn the_gradient_matches_finite_differences() {
        let (mut f, mut rng) = small(6, 7, 1e4, false, Solver::Lbfgs);
        let len = f.spectrum.len();
        let mut theta: Vec<f64> = (0..len).map(|_| rng.uniform() - 0.5).collect();
        theta.extend([-1.0, 0.5, -2.0]);
        // Some voxels near the ceiling, where its curve bends.
        theta[len] = 2.0;
        f.upper = 14.0;
        // A prior centre away from 0, as a randomize-then-optimize sample has.
        f.centre = (0..len + ENVELOPE).map(|_| rng.uniform() - 0.5).collect();
        let e = f.evaluate(&theta);
        let scale = e.grad.iter().fold(0.0f64, |a, g| a.max(g.abs()));
        let mut worst = 0.0f64;
        for k in (0..len).step_by(37).chain(len..len + ENVELOPE) {
            let h = 1e-5;
            let (mut a, mut b) = (theta.clone(), theta.clone());
            a[k] += h;
            b[k] -= h;
            let fd = (f.evaluate(&a).value - f.evaluate(&b).value) / (2.0 * h);
            worst = worst.max((fd - e.grad[k]).abs());
        }
        assert!(
            scale > 0.0 && worst < 1e-6 * scale.max(1.0),
            "worst {worst}, scale {scale}"
        );
    }
}
