//! Optimize: the paper's per-voxel Powell search (Section 5). One voxel at a time, a
//! bracketing and Brent line search over its density minimises
//! `Err = Σ w (I - I_target)²`, visiting voxels in shells from the star outward.
//!
//! Footprints make each candidate cheap: a voxel `v` changes only its own column and
//! the columns of the voxels in its shadow as seen from the star. The shadow lists
//! (which voxels `u` the star's ray to `u` crosses `v` on, and for how long) depend on
//! geometry alone and are built once per level. The state kept per voxel is the
//! optical depth from the star outside the voxel itself (`tau_ext`), its emission `J`
//! and its transmission to the observer `T`; MODEL.md's front view is `I = Σ_z T J`.
//!
//! The state is a pure function of the densities and is rebuilt from them at the
//! start of every sweep, so a run resumed from a checkpoint (always written at a sweep
//! boundary) continues bit for bit like an uninterrupted one.

use super::linesearch::minimize;
use crate::model::dust::Dust;
use crate::model::scene::{Camera, Scene, Star, ViewSpec};
use crate::model::volume::Volume;
use crate::render::cpu::{emission, source};
use crate::render::grid::{Walk, clip_to_box};
use crate::render::{Plan, relative_l2, relative_l2_of};
use anyhow::{Result, bail};
use glam::DVec3;
use std::time::Instant;

/// Order in which voxels are visited.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Order {
    /// Concentric shells from the star outward (the paper's Fig. 4).
    Shells,
    /// x fastest, then y, then z (the paper's Fig. 3, for comparison).
    Scanline,
}

crate::keywords!(Order { Shells => "shells", Scanline => "scanline" });

/// What settles what the image cannot (MODEL.md): a term added to Err, in chi² units
/// per unit of optical depth `tau = kappa rho h` of a voxel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Prior {
    /// Today's plain fit.
    None,
    /// λ Σ over neighbour pairs (tau_a - tau_b)²: 3D smoothness.
    Smooth,
    /// λ Σ over neighbour pairs |tau_a - tau_b|: total variation.
    Tv,
    /// λ Σ tau: the least dust.
    Mass,
    /// The log-density a random field about a radial envelope (`fit::field`): the
    /// gradient fit in whitened coordinates; Powell has no part in it.
    Field,
}

crate::keywords!(Prior { None => "none", Smooth => "smooth", Tv => "tv", Mass => "mass", Field => "field" });

/// The optical depth across one voxel beyond which it is opaque to the precision of
/// the fit: exp(-14) = 8e-7, below float32's resolution of a rendered pixel (the
/// renderers and volume files are float32) and below the noise of any image with a
/// dynamic range under 10⁶; denser dust changes nothing an image can show.
pub const TAU_MAX: f64 = 14.0;

/// A change of Err (chi², Σ w ΔI²) below which a density change is not told apart
/// from the noise: Δchi² = 1 is one parameter's 1-sigma interval, and a hundredth of it
/// keeps the rule from eroding faint dust that many voxels share.
pub const TIE_CHI2: f64 = 1e-2;

/// The rules of each line search beyond the plain fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rules {
    /// Ceiling on each voxel's optical depth (`TAU_MAX`).
    pub tau_max: f64,
    /// Δchi² within which the lower density wins (`TIE_CHI2`).
    pub tie: f64,
    pub prior: Prior,
    /// λ of the prior (chi² per unit of the prior's sum).
    pub prior_weight: f64,
}

impl Default for Rules {
    fn default() -> Self {
        Self {
            tau_max: TAU_MAX,
            tie: TIE_CHI2,
            prior: Prior::None,
            prior_weight: 0.0,
        }
    }
}

/// What decided one line search's result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    Best,
    /// The lower density won within `Rules::tie`.
    KeptLower,
    /// The best density was at the ceiling.
    Ceiling,
}

/// One level's fitting problem: a cube of `n³` voxels of edge `h` and its target.
#[derive(Debug, Clone)]
pub struct Problem {
    pub n: usize,
    pub h: f64,
    pub dust: Dust,
    /// The illuminating stars; `stars[0]` is the primary (the crop's centre). Never empty.
    pub stars: Vec<Star>,
    /// Target surface brightness, `n × n`, row 0 at the bottom.
    pub target: Vec<f64>,
    /// 1/sigma² per pixel; 0 where the pixel carries no information.
    pub weight: Vec<f64>,
}

impl Problem {
    /// The primary star (the one the crop is centred on).
    pub fn star(&self) -> Star {
        self.stars[0]
    }
}

/// Geometry of one level: per star, its shadow lists and unattenuated source.
struct Geometry {
    kh: f64,
    stars: Vec<StarGeometry>,
}

/// One star's part of a level's geometry.
struct StarGeometry {
    /// `source0` as built, for the star's luminosity then (`base_l`): a new
    /// luminosity scales this, so the source does not depend on the luminosities
    /// the fit went through (a resumed fit's are the same bits).
    source_base: Vec<f64>,
    base_l: f64,
    /// albedo · P · L / (4π r²) per voxel (physical units): the source before extinction.
    source0: Vec<f64>,
    /// Path from where the star's ray enters the voxel to its centre (grid units).
    l_self: Vec<f32>,
    /// CSR: for voxel v, entries `start[v]..start[v+1]` of (u, l): the voxels whose
    /// star ray crosses v, grouped by pixel (u's column).
    start: Vec<u64>,
    shadow_u: Vec<u32>,
    shadow_l: Vec<f32>,
}

impl Geometry {
    fn build(p: &Problem) -> Result<Self> {
        if p.stars.is_empty() {
            bail!("internal: a fitting problem needs at least one star");
        }
        let stars = p
            .stars
            .iter()
            .map(|&star| StarGeometry::build(p, star))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            kh: p.dust.kappa * p.h,
            stars,
        })
    }
}

impl StarGeometry {
    fn build(p: &Problem, star: Star) -> Result<Self> {
        let n = p.n;
        let vol = Volume::new(n, n, n, p.h)?;
        let stars = [star];
        let scene = Scene::new(&vol, p.dust, &stars)?;
        let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1))?;
        let plan = Plan::new(&scene, &cam, true);
        // With no dust, the CPU oracle's source is exactly albedo·P/(4π r²).
        let source0: Vec<f64> = source(&plan, &vol.density, DVec3::Z)
            .iter()
            .map(|s| s * plan.scale)
            .collect();
        let s = vol.to_grid(star.position);
        let dims = [n, n, n];
        let nn = n * n * n;
        let centre = |u: usize| {
            DVec3::new(
                (u % n) as f64 + 0.5,
                ((u / n) % n) as f64 + 0.5,
                (u / (n * n)) as f64 + 0.5,
            )
        };
        let walk = |u: usize, f: &mut dyn FnMut(usize, f64)| {
            let d = centre(u) - s;
            let len = d.length();
            if len == 0.0 {
                return;
            }
            if let Some((a, b)) = clip_to_box(s, d, dims, 0.0, 1.0) {
                for (v, dt) in Walk::new(s, d, dims, a, b) {
                    if dt > 0.0 {
                        f(v, dt * len);
                    }
                }
            }
        };
        // Visit voxels pixel by pixel (then z), so each shadow list comes grouped by pixel.
        let pixel_major = |k: usize| -> usize {
            let (p, z) = (k / n, k % n);
            z * n * n + p
        };
        let mut count = vec![0u64; nn + 1];
        let mut l_self = vec![0f32; nn];
        for k in 0..nn {
            let u = pixel_major(k);
            walk(u, &mut |v, l| {
                if v == u {
                    l_self[u] += l as f32;
                } else {
                    count[v + 1] += 1;
                }
            });
        }
        for v in 0..nn {
            count[v + 1] += count[v];
        }
        let total = count[nn] as usize;
        // Footprints grow as n⁴: refuse before allocating what the machine lacks.
        crate::model::memory::check_items(total, 8, &format!("the {n}³ level's footprints"))?;
        let mut shadow_u = vec![0u32; total];
        let mut shadow_l = vec![0f32; total];
        let mut fill = count.clone();
        for k in 0..nn {
            let u = pixel_major(k);
            walk(u, &mut |v, l| {
                if v != u {
                    let i = fill[v] as usize;
                    shadow_u[i] = u as u32;
                    shadow_l[i] = l as f32;
                    fill[v] += 1;
                }
            });
        }
        Ok(Self {
            source_base: source0.clone(),
            base_l: star.luminosity,
            source0,
            l_self,
            start: count,
            shadow_u,
            shadow_l,
        })
    }

    fn entries(&self, v: usize) -> std::ops::Range<usize> {
        self.start[v] as usize..self.start[v + 1] as usize
    }
}

/// What one sweep did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepStats {
    pub err_before: f64,
    pub err_after: f64,
    /// |I_incremental − I_full| / |I_full| at the end of the sweep (bookkeeping drift).
    pub drift: f64,
    pub evaluations: u64,
    pub seconds: f64,
    /// False when the deadline stopped the sweep early.
    pub complete: bool,
    /// Line searches where the rule against unseen dust chose the lower density
    /// (None where the device does not report it).
    pub kept_lower: Option<u64>,
    /// Voxels at the optical-depth ceiling after the sweep.
    pub at_ceiling: u64,
}

impl Rules {
    /// Writes this prior, weight and ceiling into a strategy's own copies; true when
    /// any changed (the strategy then re-evaluates and drops its curvature pairs).
    pub fn take_into(&self, prior: &mut Prior, weight: &mut f64, upper: &mut f64) -> bool {
        let changed =
            self.prior != *prior || self.prior_weight != *weight || self.tau_max != *upper;
        (*prior, *weight, *upper) = (self.prior, self.prior_weight, self.tau_max);
        changed
    }
}

impl SweepStats {
    /// A sweep the deadline stopped: the state is back at its start, error `err`.
    pub fn stopped(err: f64, evaluations: u64, seconds: f64) -> Self {
        Self {
            err_before: err,
            err_after: err,
            drift: 0.0,
            evaluations,
            seconds,
            complete: false,
            kept_lower: None,
            at_ceiling: 0,
        }
    }
}

pub struct Optimizer {
    pub problem: Problem,
    geo: Geometry,
    pub rho: Vec<f32>,
    /// Per star: the optical depth from it outside each voxel.
    tau_ext: Vec<Vec<f64>>,
    /// Per star: each voxel's emission lit by it; `j` is their sum.
    jk: Vec<Vec<f64>>,
    j: Vec<f64>,
    t: Vec<f64>,
    image: Vec<f64>,
    err: f64,
    order: Vec<u32>,
    /// Starts of the runs of independent voxels in `order` (see `independent_runs`).
    runs: Vec<usize>,
    /// Smallest density step (the initial fill), per length unit.
    pub rho_step: f64,
    /// Relative tolerance of each line search.
    pub line_tol: f64,
    pub rules: Rules,
    /// Stars whose luminosities are fitted (`luminosity::project` at every sweep
    /// boundary); empty: all given.
    free: super::luminosity::Free,
    /// The target with the stars' own light, where `free` has some.
    target_full: Option<Vec<f64>>,
}

/// Footprint entries per chunk when one voxel's ΔErr is summed on all threads.
const CHUNK: usize = 8192;
/// Footprint entries (summed over a run) above which a run is searched on all threads.
const PARALLEL_WORK: u64 = 2000;

impl Optimizer {
    pub fn new(
        problem: Problem,
        rho: Vec<f32>,
        order: Order,
        rho_step: f64,
        line_tol: f64,
    ) -> Result<Self> {
        let n = problem.n;
        if rho.len() != n * n * n || problem.target.len() != n * n || problem.weight.len() != n * n
        {
            bail!("internal: problem sizes disagree");
        }
        let geo = Geometry::build(&problem)?;
        let vol = Volume::new(n, n, n, problem.h)?;
        let grid: Vec<DVec3> = problem
            .stars
            .iter()
            .map(|s| vol.to_grid(s.position))
            .collect();
        let mut idx: Vec<u32> = (0..(n * n * n) as u32).collect();
        if order == Order::Shells {
            // Shells around the nearest star: each star's dust is fitted from it outward.
            let d2 = |u: u32| {
                let u = u as usize;
                let c = DVec3::new(
                    (u % n) as f64 + 0.5,
                    ((u / n) % n) as f64 + 0.5,
                    (u / (n * n)) as f64 + 0.5,
                );
                grid.iter()
                    .map(|&s| (c - s).length_squared())
                    .fold(f64::INFINITY, f64::min)
            };
            idx.sort_by(|&a, &b| d2(a).total_cmp(&d2(b)).then(a.cmp(&b)));
        }
        let nn = n * n * n;
        let ns = problem.stars.len();
        let mut o = Self {
            problem,
            geo,
            rho,
            tau_ext: vec![vec![0.0; nn]; ns],
            jk: vec![vec![0.0; nn]; ns],
            j: vec![0.0; nn],
            t: vec![0.0; nn],
            image: vec![0.0; n * n],
            err: 0.0,
            order: idx,
            runs: vec![],
            rho_step,
            line_tol,
            rules: Rules::default(),
            free: Default::default(),
            target_full: None,
        };
        o.rebuild();
        o.runs = o.independent_runs();
        Ok(o)
    }

    pub fn n(&self) -> usize {
        self.problem.n
    }

    pub fn err(&self) -> f64 {
        self.err
    }

    pub fn image(&self) -> &[f64] {
        &self.image
    }

    /// sqrt(Σ w (I − t)² / Σ w t²): the image error relative to the target.
    pub fn relative_rms(&self) -> f64 {
        let den: f64 = self
            .problem
            .weight
            .iter()
            .zip(&self.problem.target)
            .map(|(w, t)| w * t * t)
            .sum();
        if den > 0.0 {
            (self.err / den).sqrt()
        } else {
            0.0
        }
    }

    /// Voxel u's emission lit by star `k` alone, at density `rho`.
    fn emission_of(&self, k: usize, u: usize, rho: f32) -> f64 {
        let kr = self.geo.kh * rho as f64;
        let g = &self.geo.stars[k];
        emission(
            g.source0[u],
            self.tau_ext[k][u] + kr * g.l_self[u] as f64,
            kr,
        )
    }

    /// Voxel u's emission lit by all stars, at density `rho`.
    fn emission(&self, u: usize, rho: f32) -> f64 {
        (1..self.geo.stars.len()).fold(self.emission_of(0, u, rho), |a, k| {
            a + self.emission_of(k, u, rho)
        })
    }

    /// Sets voxel u's per-star and total emission for its density.
    fn set_emission(&mut self, u: usize) {
        let r = self.rho[u];
        for k in 0..self.geo.stars.len() {
            self.jk[k][u] = self.emission_of(k, u, r);
        }
        self.j[u] = self.sum_emission(u);
    }

    fn sum_emission(&self, u: usize) -> f64 {
        (1..self.jk.len()).fold(self.jk[0][u], |a, k| a + self.jk[k][u])
    }

    /// Fits the luminosities of the stars in `groups` from now on: solved for the
    /// densities after every sweep, and here where `now` (densities that were fitted,
    /// not the flat start: from there the best luminosities would light a near-empty
    /// volume, dust and luminosity trading against each other), so they stay a
    /// function of the densities at every sweep boundary (a resumed run finds the same).
    pub fn set_free_luminosities(
        &mut self,
        free: super::luminosity::Free,
        now: bool,
    ) -> Result<()> {
        if free.points.iter().any(|p| p.is_some()) {
            let full = self
                .target_full
                .take()
                .unwrap_or_else(|| self.problem.target.clone());
            let lums: Vec<f64> = self.problem.stars.iter().map(|s| s.luminosity).collect();
            self.problem.target = free.dust_target(&full, &lums);
            self.target_full = Some(full);
        }
        self.free = free;
        self.rebuild();
        if now {
            self.project_luminosities()?;
        }
        Ok(())
    }

    fn project_luminosities(&mut self) -> Result<()> {
        if self.free.is_empty() {
            return Ok(());
        }
        let lums: Vec<f64> = self.problem.stars.iter().map(|s| s.luminosity).collect();
        let unit: Vec<Vec<f64>> = self
            .star_images()
            .into_iter()
            .zip(&lums)
            .map(|(img, l)| img.iter().map(|v| v / l).collect())
            .collect();
        let full = self.target_full.as_ref().unwrap_or(&self.problem.target);
        let new = self.free.solve(unit, &lums, full, &self.problem.weight);
        if let Some(full) = &self.target_full {
            self.problem.target = self.free.dust_target(full, &new);
            // set_luminosities rebuilds the state when a luminosity changed; only
            // when none did is the new target's rebuild left to do here.
            if new == lums {
                self.rebuild();
            }
        }
        self.set_luminosities(&new)
    }

    /// Sets the stars' luminosities (the unattenuated sources scale with them) and
    /// rebuilds the state.
    pub fn set_luminosities(&mut self, lums: &[f64]) -> Result<()> {
        if lums.len() != self.problem.stars.len() {
            bail!(
                "internal: {} luminosities for {} stars",
                lums.len(),
                self.problem.stars.len()
            );
        }
        let mut changed = false;
        for (k, &l) in lums.iter().enumerate() {
            let old = self.problem.stars[k].luminosity;
            if l != old {
                self.problem.stars[k] = Star::new(self.problem.stars[k].position, l)?;
                let g = &mut self.geo.stars[k];
                let f = l / g.base_l;
                for (s, b) in g.source0.iter_mut().zip(&g.source_base) {
                    *s = b * f;
                }
                changed = true;
            }
        }
        if changed {
            self.rebuild();
        }
        Ok(())
    }

    /// Footprint entries of voxel v over all stars.
    fn footprint(&self, v: usize) -> u64 {
        self.geo
            .stars
            .iter()
            .map(|g| g.start[v + 1] - g.start[v])
            .sum()
    }

    /// The front view lit by each star alone (`Σ_z T J_k`), in star order: the image is
    /// their sum, linear in each star's luminosity at fixed densities.
    pub fn star_images(&self) -> Vec<Vec<f64>> {
        let n = self.n();
        let nxy = n * n;
        self.jk
            .iter()
            .map(|jk| {
                (0..nxy)
                    .map(|p| {
                        (0..n)
                            .rev()
                            .map(|z| self.t[z * nxy + p] * jk[z * nxy + p])
                            .sum()
                    })
                    .collect()
            })
            .collect()
    }

    fn column(&mut self, p: usize) {
        let n = self.n();
        let mut trans = 1.0;
        let mut sum = 0.0;
        for z in (0..n).rev() {
            let u = z * n * n + p;
            self.t[u] = trans;
            sum += trans * self.j[u];
            trans *= (-self.geo.kh * self.rho[u] as f64).exp();
        }
        self.image[p] = sum;
    }

    fn total_err(&self) -> f64 {
        let p = &self.problem;
        self.image
            .iter()
            .zip(&p.target)
            .zip(&p.weight)
            .map(|((i, t), w)| w * (i - t) * (i - t))
            .sum()
    }

    /// Recomputes the whole state from the densities (deterministic order).
    fn rebuild(&mut self) {
        let n = self.n();
        let nn = n * n * n;
        for (g, tau) in self.geo.stars.iter().zip(&mut self.tau_ext) {
            tau.iter_mut().for_each(|t| *t = 0.0);
            for v in 0..nn {
                let kr = self.geo.kh * self.rho[v] as f64;
                if kr == 0.0 {
                    continue;
                }
                for k in g.entries(v) {
                    tau[g.shadow_u[k] as usize] += kr * g.shadow_l[k] as f64;
                }
            }
        }
        for u in 0..nn {
            self.set_emission(u);
        }
        for p in 0..n * n {
            self.column(p);
        }
        self.err = self.total_err();
    }

    /// Change of Err if voxel v had density `rho_new`. `behind` is Σ T J over the
    /// voxels behind v in its column, excluding those in v's shadow. Large footprints
    /// (the voxels next to the star shadow a good part of the volume) are summed in
    /// fixed chunks on all threads; the chunks and their order depend only on the
    /// footprint, so the result is the same on every run.
    fn delta_err(&self, v: usize, rho_new: f32, behind: f64) -> f64 {
        let nxy = self.n() * self.n();
        let pv = v % nxy;
        let d = self.geo.kh * (rho_new as f64 - self.rho[v] as f64);
        let (mut derr, own) = if self.geo.stars.len() == 1 {
            self.shadow_err(v, d, 0)
        } else {
            self.shadow_err_stars(v, d)
        };
        let (tgt, wgt) = (&self.problem.target, &self.problem.weight);
        if wgt[pv] > 0.0 {
            let j_new = self.emission(v, rho_new);
            let di_own = own + self.t[v] * (j_new - self.j[v]) + behind * ((-d).exp() - 1.0);
            let r = self.image[pv] - tgt[pv];
            derr += wgt[pv] * ((r + di_own) * (r + di_own) - r * r);
        }
        derr
    }

    /// Chunk boundaries of star k's shadow entries of v for summing on all threads, at
    /// pixel changes so that no pixel is split between chunks; the chunks depend only
    /// on the footprint, so sums over them are the same on every run.
    fn chunks(&self, v: usize, k: usize) -> Vec<usize> {
        let nxy = self.n() * self.n();
        let g = &self.geo.stars[k];
        let range = g.entries(v);
        let mut bounds = vec![range.start];
        if range.len() > 2 * CHUNK {
            let mut i = range.start + CHUNK;
            while i < range.end {
                while i < range.end
                    && g.shadow_u[i] as usize % nxy == g.shadow_u[i - 1] as usize % nxy
                {
                    i += 1;
                }
                if i < range.end {
                    bounds.push(i);
                }
                i += CHUNK;
            }
        }
        bounds.push(range.end);
        bounds
    }

    /// ΔErr over the shadow of v from star k (pixels other than v's own column) and
    /// the change that shadow makes to v's own pixel. Large footprints (the voxels
    /// next to the star shadow a good part of the volume) are summed in fixed chunks
    /// on all threads.
    fn shadow_err(&self, v: usize, d: f64, k: usize) -> (f64, f64) {
        use rayon::prelude::*;
        let bounds = self.chunks(v, k);
        if bounds.len() > 2 {
            let parts: Vec<(f64, f64)> = bounds
                .par_windows(2)
                .map(|w| self.shadow_part(v, d, k, w[0]..w[1], &mut |_, _| {}))
                .collect();
            parts.iter().fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1))
        } else {
            self.shadow_part(v, d, k, bounds[0]..bounds[1], &mut |_, _| {})
        }
    }

    /// `shadow_err` for several stars: a pixel may lie in the shadow of v from more
    /// than one star, so the changes to each pixel are summed over the stars first
    /// (in star order, then by pixel: deterministic) and squared once.
    fn shadow_err_stars(&self, v: usize, d: f64) -> (f64, f64) {
        let mut changes: Vec<(usize, f64)> = vec![];
        let mut own = 0.0;
        for k in 0..self.geo.stars.len() {
            let r = self.geo.stars[k].entries(v);
            own += self
                .shadow_part(v, d, k, r, &mut |p, di| changes.push((p, di)))
                .1;
        }
        changes.sort_by_key(|c| c.0);
        let (tgt, wgt) = (&self.problem.target, &self.problem.weight);
        let mut derr = 0.0;
        let mut i = 0;
        while i < changes.len() {
            let p = changes[i].0;
            let mut di = 0.0;
            while i < changes.len() && changes[i].0 == p {
                di += changes[i].1;
                i += 1;
            }
            if wgt[p] > 0.0 {
                let r = self.image[p] - tgt[p];
                derr += wgt[p] * ((r + di) * (r + di) - r * r);
            }
        }
        (derr, own)
    }

    /// ΔErr over the pixels of star k's shadow entries `range` other than v's own
    /// column, and the change those entries make to v's own pixel; each pixel's
    /// change goes to `change` too (pixel, ΔI).
    fn shadow_part(
        &self,
        v: usize,
        d: f64,
        k: usize,
        range: std::ops::Range<usize>,
        change: &mut dyn FnMut(usize, f64),
    ) -> (f64, f64) {
        let nxy = self.n() * self.n();
        let g = &self.geo.stars[k];
        let jk = &self.jk[k];
        let (pv, zv) = (v % nxy, v / nxy);
        let (tgt, wgt) = (&self.problem.target, &self.problem.weight);
        let absorb_behind = (-d).exp();
        let (mut derr, mut own, mut di) = (0.0, 0.0, 0.0);
        let mut cur = usize::MAX;
        let mut flush = |p: usize, di: f64, derr: &mut f64| {
            if p != usize::MAX {
                change(p, di);
                if wgt[p] > 0.0 {
                    let r = self.image[p] - tgt[p];
                    *derr += wgt[p] * ((r + di) * (r + di) - r * r);
                }
            }
        };
        for i in range {
            let u = g.shadow_u[i] as usize;
            let p = u % nxy;
            let f = (-d * g.shadow_l[i] as f64).exp();
            if p == pv {
                let behind_factor = if u / nxy < zv { absorb_behind } else { 1.0 };
                own += self.t[u] * jk[u] * (f * behind_factor - 1.0);
                continue;
            }
            if p != cur {
                flush(cur, di, &mut derr);
                cur = p;
                di = 0.0;
            }
            di += self.t[u] * jk[u] * (f - 1.0);
        }
        flush(cur, di, &mut derr);
        (derr, own)
    }

    /// Σ T J behind v in its column, excluding v's own shadow there.
    fn behind_sum(&self, v: usize) -> f64 {
        let n = self.n();
        let nxy = n * n;
        let (pv, zv) = (v % nxy, v / nxy);
        let mut sum: f64 = (0..zv)
            .map(|z| self.t[z * nxy + pv] * self.j[z * nxy + pv])
            .sum();
        for (g, jk) in self.geo.stars.iter().zip(&self.jk) {
            for k in g.entries(v) {
                let u = g.shadow_u[k] as usize;
                if u % nxy == pv && u / nxy < zv {
                    sum -= self.t[u] * jk[u];
                }
            }
        }
        sum
    }

    /// Sets voxel v's density and updates the state (its shadow, its column).
    fn accept(&mut self, v: usize, rho_new: f32) {
        let n = self.n();
        let nxy = n * n;
        let pv = v % nxy;
        let d = self.geo.kh * (rho_new as f64 - self.rho[v] as f64);
        let old_err_px = |s: &Self, p: usize| {
            let r = s.image[p] - s.problem.target[p];
            s.problem.weight[p] * r * r
        };
        let mut derr = 0.0;
        let mut cur = usize::MAX;
        let mut old_cur = 0.0;
        let single = self.geo.stars.len() == 1;
        for s in 0..self.geo.stars.len() {
            for k in self.geo.stars[s].entries(v) {
                let u = self.geo.stars[s].shadow_u[k] as usize;
                let p = u % nxy;
                self.tau_ext[s][u] += d * self.geo.stars[s].shadow_l[k] as f64;
                let j_new = self.emission_of(s, u, self.rho[u]);
                if p != pv {
                    if p != cur {
                        if cur != usize::MAX {
                            derr += old_err_px(self, cur) - old_cur;
                        }
                        cur = p;
                        old_cur = old_err_px(self, p);
                    }
                    self.image[p] += self.t[u] * (j_new - self.jk[s][u]);
                }
                self.jk[s][u] = j_new;
                self.j[u] = if single { j_new } else { self.sum_emission(u) };
            }
        }
        if cur != usize::MAX {
            derr += old_err_px(self, cur) - old_cur;
        }
        let before = old_err_px(self, pv);
        self.rho[v] = rho_new;
        self.set_emission(v);
        self.column(pv);
        derr += old_err_px(self, pv) - before;
        self.err += derr;
    }

    /// The prior's change when voxel v goes from its density to `x` (chi² units):
    /// `fit::prior::local_change`, which reads v's six neighbours only.
    fn prior_delta(&self, v: usize, x: f64) -> f64 {
        super::prior::local_change(
            self.rules.prior,
            self.rules.prior_weight,
            self.geo.kh,
            self.n(),
            v,
            x,
            |u| self.rho[u] as f64,
        )
    }

    /// The prior's sum over the volume for the current densities, per unit of λ
    /// (optical depth units, each neighbour pair once; `fit::prior::sum`).
    pub fn prior_sum(&self, prior: Prior) -> f64 {
        super::prior::sum(prior, self.n(), self.geo.kh, &self.rho)
    }

    fn prior_reads_neighbours(&self) -> bool {
        super::prior::reads_neighbours(self.rules.prior) && self.rules.prior_weight > 0.0
    }

    /// Sets the rules; the runs of independent voxels depend on whether the prior
    /// reads neighbours.
    pub fn set_rules(&mut self, rules: Rules) {
        self.rules = rules;
        self.runs = self.independent_runs();
    }

    /// The densest a voxel may become: optical depth `rules.tau_max` across it.
    pub fn rho_max(&self) -> f64 {
        self.rules.tau_max / self.geo.kh
    }

    /// Bracketing then Brent's method on f(rho) = ΔErr + Δprior, 0 <= rho <= rho_max,
    /// then the rule against unseen dust: zero, or the current density when it is
    /// lower than the best, wins when it is within `rules.tie` (chi²) of the best.
    /// Returns the density, its Δ (<= tie), the evaluations and what decided it.
    fn line_search(&self, v: usize) -> (f32, f64, u64, Decision) {
        let behind = self.behind_sum(v);
        let mut f = |x: f64| -> f64 {
            let x = x as f32;
            self.delta_err(v, x, behind) + self.prior_delta(v, x as f64)
        };
        let x0 = (self.rho[v] as f64).min(self.rho_max());
        let tol = (self.line_tol, 1e-3 * self.rho_step);
        let (best_x, best_f, mut evals) = minimize(&mut f, x0, self.rho_step, self.rho_max(), tol);
        let f0 = if x0 > 0.0 {
            evals += 1;
            f(0.0)
        } else {
            0.0
        };
        let tie = self.rules.tie;
        let mut decision = if best_x as f32 as f64 >= self.rho_max() as f32 as f64 {
            Decision::Ceiling
        } else {
            Decision::Best
        };
        let (x, fx) = if f0 < best_f {
            (0.0, f0)
        } else if best_x > 0.0 && f0 <= best_f + tie {
            decision = Decision::KeptLower;
            (0.0, f0)
        } else if x0 < best_x && best_f >= -tie {
            decision = Decision::KeptLower;
            (x0, 0.0)
        } else {
            (best_x, best_f)
        };
        (x as f32, fx, evals, decision)
    }

    /// Voxel v takes the line search's result when it lowers the objective, or when
    /// the rule against unseen dust chose a lower density.
    fn take(&self, v: usize, x: f32, df: f64, decision: Decision) -> bool {
        x != self.rho[v] && (df < 0.0 || (decision == Decision::KeptLower && x < self.rho[v]))
    }

    /// One sweep over the visiting order; stops early (at a run boundary, incomplete)
    /// once `deadline` passes. Runs of
    /// voxels with disjoint footprints (`independent_runs`) are searched in parallel and
    /// accepted in order, which gives the same result, bit for bit, as visiting them
    /// one by one (`sweep_in_order`). The state is rebuilt from the densities at the
    /// end, and the drift of the incremental image against that rebuild is reported.
    pub fn sweep(&mut self, deadline: Option<Instant>) -> SweepStats {
        use rayon::prelude::*;
        let t0 = Instant::now();
        // The state is a pure function of the densities here: `new` and the end of
        // every sweep rebuild it.
        let err_before = self.err;
        let mut evals = 0;
        let mut kept = 0;
        let mut complete = true;
        let runs = std::mem::take(&mut self.runs);
        // The loop runs on a pool thread: parallel iterators started from there are
        // cheap work-stealing jobs, not wake-ups of sleeping threads from outside.
        let me = &mut *self;
        rayon::scope(|_| {
            for w in runs.windows(2) {
                if let Some(dl) = deadline
                    && Instant::now() >= dl
                {
                    complete = false;
                    break;
                }
                let voxels: Vec<usize> = me.order[w[0]..w[1]].iter().map(|&v| v as usize).collect();
                // Threads pay off only for enough work.
                let work: u64 = voxels
                    .iter()
                    .map(|&v| me.footprint(v) + me.n() as u64)
                    .sum();
                let found: Vec<(f32, f64, u64, Decision)> =
                    if voxels.len() > 1 && work > PARALLEL_WORK {
                        voxels.par_iter().map(|&v| me.line_search(v)).collect()
                    } else {
                        voxels.iter().map(|&v| me.line_search(v)).collect()
                    };
                for (&v, (x, df, k, why)) in voxels.iter().zip(found) {
                    evals += k;
                    kept += (why == Decision::KeptLower) as u64;
                    if me.take(v, x, df, why) {
                        me.accept(v, x);
                    }
                }
            }
        });
        self.runs = runs;
        self.finish_sweep(t0, err_before, evals, complete, Some(kept))
    }

    /// One sweep of the uniform-depth fit: every column's density is one number along
    /// the line of sight, fitted by the same line search (ceiling included) with the
    /// column's Err found by setting its voxels and undoing them. Columns are visited
    /// from the star's outward; no prior. The baseline a prior must beat.
    pub fn sweep_columns(&mut self) -> SweepStats {
        let t0 = Instant::now();
        let err_before = self.err;
        let n = self.n();
        let nxy = n * n;
        // Columns in the order their nearest voxel comes in the shell order.
        let mut seen = vec![false; nxy];
        let columns: Vec<usize> = self
            .order
            .iter()
            .filter_map(|&v| {
                let p = v as usize % nxy;
                (!std::mem::replace(&mut seen[p], true)).then_some(p)
            })
            .collect();
        let (mut evals, mut kept) = (0, 0);
        let x_max = self.rho_max();
        let (step, tol, tie) = (
            self.rho_step,
            (self.line_tol, 1e-3 * self.rho_step),
            self.rules.tie,
        );
        for p in columns {
            let old: Vec<f32> = (0..n).map(|z| self.rho[z * nxy + p]).collect();
            let mean = old.iter().map(|&r| r as f64).sum::<f64>() / n as f64;
            let e0 = self.err;
            let set = |o: &mut Self, x: f32| {
                for z in 0..n {
                    o.accept(z * nxy + p, x);
                }
            };
            // Start from the uniform column of the same dust, then search.
            set(self, mean.min(x_max) as f32);
            let base = self.err - e0;
            let me = &mut *self;
            let mut f = |x: f64| {
                let keep = me.err;
                set(me, x as f32);
                let d = me.err - keep;
                set(me, mean.min(x_max) as f32);
                me.err = keep;
                d
            };
            let x0 = mean.min(x_max);
            let (mut bx, mut bf, k) = minimize(&mut f, x0, step, x_max, tol);
            evals += k;
            let f0 = if x0 > 0.0 {
                evals += 1;
                f(0.0)
            } else {
                0.0
            };
            if f0 < bf || (bx > 0.0 && f0 <= bf + tie) {
                kept += (f0 >= bf) as u64;
                (bx, bf) = (0.0, f0);
            }
            if base + bf < 0.0 || bx == 0.0 {
                set(self, bx as f32);
            } else {
                // The old column was better than any uniform one: keep it.
                for (z, &r) in old.iter().enumerate() {
                    self.accept(z * nxy + p, r);
                }
            }
        }
        self.finish_sweep(t0, err_before, evals, true, Some(kept))
    }

    /// The plain sequential sweep, one voxel after another (the reference for `sweep`).
    pub fn sweep_in_order(&mut self) -> SweepStats {
        let t0 = Instant::now();
        let err_before = self.err;
        let (mut evals, mut kept) = (0, 0);
        for pos in 0..self.order.len() {
            let v = self.order[pos] as usize;
            let (x, df, k, why) = self.line_search(v);
            evals += k;
            kept += (why == Decision::KeptLower) as u64;
            if self.take(v, x, df, why) {
                self.accept(v, x);
            }
        }
        self.finish_sweep(t0, err_before, evals, true, Some(kept))
    }

    fn finish_sweep(
        &mut self,
        t0: Instant,
        err_before: f64,
        evals: u64,
        complete: bool,
        kept_lower: Option<u64>,
    ) -> SweepStats {
        let incremental = self.image.clone();
        self.rebuild();
        let drift = relative_l2_of(incremental.iter().copied().zip(self.image.iter().copied()));
        // Positive luminosities of positions that are valid: cannot fail.
        self.project_luminosities()
            .expect("fitted luminosities stay valid");
        let ceiling = self.rho_max() as f32;
        SweepStats {
            err_before,
            err_after: self.err,
            drift,
            evaluations: evals,
            seconds: t0.elapsed().as_secs_f64(),
            complete,
            kept_lower,
            at_ceiling: self.rho.iter().filter(|&&r| r >= ceiling).count() as u64,
        }
    }

    /// Splits the visiting order into maximal runs of consecutive voxels whose pixel
    /// footprints (own column and shadow columns) are pairwise disjoint: within a run
    /// the line searches are independent, so processing a run at once equals processing
    /// it in order. Returns the start of each run (and the order's length at the end).
    pub fn independent_runs(&self) -> Vec<usize> {
        let n = self.n();
        let nxy = n * n;
        let mut stamp = vec![usize::MAX; nxy];
        let mut starts = vec![0];
        let mut run = 0usize;
        let mut pixels: Vec<usize> = vec![];
        for (pos, &v) in self.order.iter().enumerate() {
            let v = v as usize;
            pixels.clear();
            pixels.push(v % nxy);
            for g in &self.geo.stars {
                let mut last = usize::MAX;
                for k in g.entries(v) {
                    let p = g.shadow_u[k] as usize % nxy;
                    if p != last {
                        pixels.push(p);
                        last = p;
                    }
                }
            }
            // A prior reads the neighbours' densities: their columns must not change
            // within the run either.
            let pv = v % nxy;
            let reads = self.prior_reads_neighbours();
            let nb = [
                (!pv.is_multiple_of(n)).then(|| pv - 1),
                (pv % n + 1 < n).then(|| pv + 1),
                (pv >= n).then(|| pv - n),
                (pv + n < nxy).then(|| pv + n),
            ];
            if pixels.iter().any(|&p| stamp[p] == run)
                || (reads && nb.iter().flatten().any(|&p| stamp[p] == run))
            {
                run += 1;
                starts.push(pos);
            }
            for &p in &pixels {
                stamp[p] = run;
            }
        }
        starts.push(self.order.len());
        starts
    }

    /// One sweep with the line searches on an OpenCL device (`kernels/optimize.cl`, a
    /// line-for-line port of `line_search` and `accept`): one launch per run of
    /// independent voxels, one work-item per voxel. The rebuild and drift check at the
    /// end are the same as `sweep`'s.
    pub fn sweep_opencl(
        &mut self,
        cl: &mut crate::render::opencl::OpenClBackend,
        deadline: Option<Instant>,
    ) -> Result<SweepStats> {
        if self.geo.stars.len() != 1 {
            bail!(
                "internal: the OpenCL line searches take one star ({} given); several stars run on the CPU",
                self.geo.stars.len()
            );
        }
        let t0 = Instant::now();
        let err_before = self.err;
        let options = self.opencl_options(cl.is_double())?;
        let job = crate::render::opencl::OptimizeJob {
            options: &options,
            rho: &self.rho,
            tau_ext: &self.tau_ext[0],
            j: &self.j,
            t: &self.t,
            image: &self.image,
            target: &self.problem.target,
            weight: &self.problem.weight,
            source: &self.geo.stars[0].source0,
            l_self: &self.geo.stars[0].l_self,
            start: &self.geo.stars[0].start,
            shadow_u: &self.geo.stars[0].shadow_u,
            shadow_l: &self.geo.stars[0].shadow_l,
            order: &self.order,
            runs: &self.runs,
            rho_step: self.rho_step,
            line_tol: self.line_tol,
            deadline,
        };
        let r = cl.optimize_sweep(&job)?;
        self.rho = r.rho;
        self.image = r.image;
        Ok(self.finish_sweep(t0, err_before, r.evaluations, r.complete, None))
    }

    /// The build options of the device line search (`kernels/optimize.cl`,
    /// `kernels/prior.cl`): the scene's, and the rules as constants, so a kernel is
    /// built once per level and rule set.
    pub fn opencl_options(&self, double: bool) -> Result<String> {
        let n = self.n();
        let vol = Volume::new(n, n, n, self.problem.h)?;
        let stars = [self.problem.star()];
        let scene = Scene::new(&vol, self.problem.dust, &stars)?;
        let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1))?;
        Ok(format!(
            "{} -DRHO_MAX={:e} -DTIE={:e} -DPRIOR={} -DPRIOR_W={:e}",
            Plan::new(&scene, &cam, double).spec.build_options(),
            self.rho_max(),
            self.rules.tie,
            super::prior::opencl_code(self.rules.prior),
            self.rules.prior_weight
        ))
    }

    /// The densities as a volume of this level.
    pub fn volume(&self) -> Volume {
        let n = self.n();
        Volume::from_density(n, n, n, self.problem.h, self.rho.clone())
            .expect("densities stay valid")
    }

    /// Relative L2 between the state's image and a full render by `backend`.
    pub fn check_against(&self, backend: &mut dyn crate::render::Backend) -> Result<f64> {
        let vol = self.volume();
        let scene = Scene::new(&vol, self.problem.dust, &self.problem.stars)?;
        let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1))?;
        let img = backend.render(&scene, &cam)?;
        let mine = crate::render::Image {
            width: img.width,
            height: img.height,
            data: self.image.iter().map(|&v| v as f32).collect(),
        };
        Ok(relative_l2(&mine, &img))
    }
}

/// Upper bound of the front view's brightness per pixel for any densities: a column
/// gives at most the largest unattenuated source along it, since Σ T (1 - e^{-σh})
/// telescopes to 1 - T_total <= 1.
pub fn brightness_bound(p: &Problem) -> Result<Vec<f64>> {
    let n = p.n;
    let vol = Volume::new(n, n, n, p.h)?;
    let scene = Scene::new(&vol, p.dust, &p.stars)?;
    let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1))?;
    let plan = Plan::new(&scene, &cam, true);
    // All stars' unattenuated sources summed: a column gives at most its largest.
    let g = source(&plan, &vol.density, DVec3::Z);
    Ok((0..n * n)
        .map(|px| (0..n).map(|z| g[z * n * n + px]).fold(0.0, f64::max) * plan.scale)
        .collect())
}
