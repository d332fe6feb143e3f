//! Per-voxel uncertainty (`--uncertainty off|fast|full`): an ensemble of fits of the
//! last level, each to the target with a fresh noise realisation drawn from its
//! weights (σ = 1/√w per pixel). Two routes, by prior:
//!
//! - `--prior field`: randomize-then-optimize samples of the posterior. Each member
//!   also redraws the prior's centre (ξ₀ ~ N(0, 1), c₀_j ~ N(0, w_j²)) and refits from
//!   the main fit's θ; for a linear-Gaussian model the minimum is an exact posterior
//!   draw. The intervals are a Gaussian in ln ρ from the members' mean and spread
//!   (`field_members`, `log_quantiles`).
//! - the other priors: the prior's weight λ drawn log-normally around the main fit's,
//!   started from the main fit's columns with part of each column's dust moved in
//!   depth (`redistribute`); a 68% interval around the main fit's density, which
//!   covers the noise but not the prior's bias (docs/MODEL.md).
//!
//! `off` runs nothing and writes nothing.

use crate::fit::field::{self, Field, Hyper};
use crate::fit::gradient::GradientState;
use crate::fit::objective::Nuisance;
use crate::fit::optimize::{Optimizer, Order, Prior, Problem, Rules};
use crate::fit::report::column_tau;
use crate::fit::strategy::Strategy;
use crate::io::atomic;
use crate::io::volume::VolumeFile;
use crate::model::scene::{Camera, Scene, ViewSpec};
use crate::model::synth::Rng;
use crate::model::volume::Volume;
use crate::render::{Backend, Illumination, Image};
use anyhow::{Context, Result};
use hdf5_metno as hdf5;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// No ensemble: nothing is run or written.
    #[default]
    Off,
    /// `FAST_MEMBERS` members of `FAST_SWEEPS` sweeps each (`FIELD_FAST` with the field).
    Fast,
    /// `FULL_MEMBERS` members of the preset's sweeps per level each (at least
    /// `FAST_SWEEPS`; `FIELD_FULL` with the field).
    Full,
}

crate::keywords!(Mode { Off => "off", Fast => "fast", Full => "full" });

pub const FAST_MEMBERS: usize = 3;
pub const FAST_SWEEPS: usize = 1;
pub const FULL_MEMBERS: usize = 12;

/// `--prior field`: (members, L-BFGS sweeps of `field::ITERATIONS_PER_SWEEP`
/// iterations each) for `fast` and `full`, from the costs measured at 64³
/// (docs/BENCHMARKS.md, "Uncertainty under the random-field prior").
pub const FIELD_FAST: (usize, usize) = (4, 12);
pub const FIELD_FULL: (usize, usize) = (8, 24);

/// Spread of ln λ over the members: λ varies by a factor of about 1.6 (1σ), as
/// widely as the discrepancy principle's λ moves between comparable fits.
pub const LN_LAMBDA_SIGMA: f64 = 0.5;

/// The two central intervals the ensemble gives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// 68.27% (16–84%).
    P68,
    /// 95% (2.5–97.5%).
    P95,
}

/// Student's t quantile (0.8413 for `P68`, 0.975 for `P95`) at `df` degrees of freedom:
/// the table to 15, then the Cornish–Fisher expansion about the normal's quantile.
fn t_quantile(df: usize, level: Level) -> f64 {
    const T68: [f64; 15] = [
        1.837, 1.321, 1.197, 1.142, 1.111, 1.091, 1.077, 1.067, 1.059, 1.053, 1.048, 1.043, 1.040,
        1.037, 1.034,
    ];
    const T95: [f64; 15] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131,
    ];
    let (table, z) = match level {
        Level::P68 => (&T68, 1.0),
        Level::P95 => (&T95, 1.959964),
    };
    match df {
        0 => z,
        1..=15 => table[df - 1],
        _ => {
            let v = df as f64;
            let (z3, z5) = (z * z * z, z * z * z * z * z);
            z + (z3 + z) / (4.0 * v) + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * v * v)
        }
    }
}

/// The half-width of an interval in units of the members' standard deviation:
/// Student's t (K−1 degrees of freedom) times √(1 + 1/K), the prediction interval
/// of a new draw from K samples of a normal distribution.
pub fn half_width_factor(k: usize, level: Level) -> f64 {
    t_quantile(k.saturating_sub(1), level) * (1.0 + 1.0 / k.max(1) as f64).sqrt()
}

/// Which ensemble ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    /// `--prior field`: randomize-then-optimize posterior samples.
    Posterior,
    /// The other priors: noise and λ redrawn around the main fit.
    Noise,
}

/// What the ensemble gives.
#[derive(Debug, Clone)]
pub struct Ensemble {
    pub mode: Mode,
    pub route: Route,
    pub members: usize,
    pub sweeps: usize,
    /// Per voxel, (nz, ny, nx) order as `/density`: the members' standard deviation,
    /// the interval's centre (`Route::Posterior`: the members' median; `Noise`: the
    /// main fit) and the 68% and 95% intervals.
    pub std: Vec<f32>,
    pub median: Vec<f32>,
    pub lo: Vec<f32>,
    pub hi: Vec<f32>,
    pub lo95: Vec<f32>,
    pub hi95: Vec<f32>,
    /// Per front-view pixel: the 68% interval of the column optical depth.
    pub column_tau_lo: Vec<f64>,
    pub column_tau_hi: Vec<f64>,
    /// κ·M of every member, and its 68% interval.
    pub extinction_area: Vec<f64>,
    pub extinction_area_interval: (f64, f64),
    /// Per side-view pixel: the members' standard deviation of the side view; the
    /// same of the top view (observer at +y, as the report's).
    pub side_std: Image,
    pub top_std: Image,
    /// Each member's chi² per weighted pixel against its own noisy target.
    pub member_chi2: Vec<f64>,
    /// Seconds of this run's work on the ensemble (members a stopped run had finished
    /// are read back, not redone: `resumed` of them).
    pub seconds: f64,
    pub resumed: usize,
}

/// What a random-field fit's members need beyond the problem: the main fit's
/// hyperparameters, illumination, nuisance terms and final state θ.
pub struct FieldKnobs {
    pub hyper: Hyper,
    pub illumination: Illumination,
    pub nuisance: Nuisance,
    pub state: GradientState,
    pub solver: field::Solver,
    pub sampler: Sampler,
}

/// How `--prior field`'s posterior samples are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampler {
    /// Randomize-then-optimize: each member refits with the noise and the prior's
    /// centre redrawn (`field_member`).
    #[default]
    Rto,
    /// The Gaussian `N(θ_MAP, M⁻¹)` of the Fisher metric plus the prior at the main
    /// fit (MGVI's samples), one CG solve per antithetic pair (`Field::metric_sample`).
    Mgvi,
}

crate::keywords!(Sampler { Rto => "rto", Mgvi => "mgvi" });

/// MGVI: CG per sample to this share of the right-hand side, at most `MGVI_CAP`
/// metric products.
pub const MGVI_TOLERANCE: f64 = 0.01;
pub const MGVI_CAP: usize = 200;

/// MGVI's members for `fast` and `full` (antithetic pairs: half as many CG solves).
pub const MGVI_FAST: usize = 8;
pub const MGVI_FULL: usize = 16;

/// Knobs of the main fit the members reuse.
pub struct Knobs {
    pub order: Order,
    pub rho_step: f64,
    pub line_tol: f64,
    pub prior: Prior,
    pub prior_weight: f64,
    pub preset_sweeps: usize,
    /// `Some` with `--prior field`: the members are posterior samples.
    pub field: Option<FieldKnobs>,
}

fn mgvi(k: &Knobs) -> bool {
    k.field.as_ref().is_some_and(|f| f.sampler == Sampler::Mgvi)
}

/// MGVI's members: `members` (even) samples `θ_MAP ± δ` of the main fit's Laplace
/// approximation, each with its chi² against the target.
fn mgvi_members(
    p: &Problem,
    rho: &[f32],
    f: &FieldKnobs,
    members: usize,
    rng: &mut Rng,
    stopped: &dyn Fn(usize) -> Result<()>,
) -> Result<Vec<(Volume, f64)>> {
    let n = p.n;
    let mut fit = Field::new(
        p.clone(),
        rho,
        field::Spectrum::new(n, n, &f.hyper)?,
        f.illumination,
        f.nuisance.clone(),
        Rules::default(),
        Some(f.state.clone()),
        f.solver,
    )?;
    let centre = fit.theta().to_vec();
    let mut out = vec![];
    while out.len() < members {
        stopped(out.len())?;
        let (delta, _) = fit.metric_sample(rng, MGVI_CAP, MGVI_TOLERANCE);
        for sign in [1.0, -1.0] {
            let theta = centre
                .iter()
                .zip(&delta)
                .map(|(c, d)| c + sign * d)
                .collect();
            fit.move_to(theta)?;
            out.push((fit.volume(), fit.err()));
        }
        fit.move_to(centre.clone())?;
    }
    out.truncate(members);
    Ok(out)
}

/// (members, sweeps) of `mode` with these knobs; None for `off`.
pub fn size(mode: Mode, k: &Knobs) -> Option<(usize, usize)> {
    match (mode, k.field.is_some()) {
        (Mode::Off, _) => None,
        (Mode::Fast, true) if mgvi(k) => Some((MGVI_FAST, 0)),
        (Mode::Full, true) if mgvi(k) => Some((MGVI_FULL, 0)),
        (Mode::Fast, true) => Some(FIELD_FAST),
        (Mode::Full, true) => Some(FIELD_FULL),
        (Mode::Fast, false) => Some((FAST_MEMBERS, FAST_SWEEPS)),
        (Mode::Full, false) => Some((FULL_MEMBERS, k.preset_sweeps.max(FAST_SWEEPS))),
    }
}

/// The target plus a fresh noise realisation from its weights (σ = 1/√w).
fn redraw_noise(p: &Problem, rng: &mut Rng) -> Vec<f64> {
    p.target
        .iter()
        .zip(&p.weight)
        .map(|(t, w)| {
            if *w > 0.0 {
                t + rng.normal() / w.sqrt()
            } else {
                *t
            }
        })
        .collect()
}

/// One randomize-then-optimize member: the prior's centre drawn from the prior
/// itself (ξ₀ ~ N(0, 1), c₀_j ~ N(0, w_j²)), then `sweeps` L-BFGS sweeps from the main
/// fit's θ with ξ shifted by ξ₀. For a linear-Gaussian model the member's minimum
/// is ξ_MAP + (I + H)⁻¹ (ξ₀ + Jᵀ W ε): in the directions the data do not constrain
/// (almost all of ξ) the shifted start is already there, so the sweeps only undo ξ₀
/// where the image pins it. From the unshifted θ the members moved little in 40
/// iterations and held the truth in under 1% of voxels at 16³.
fn field_member(
    problem: Problem,
    rho: &[f32],
    f: &FieldKnobs,
    sweeps: usize,
    rng: &mut Rng,
    stopped: &dyn Fn() -> Result<()>,
) -> Result<(Volume, f64)> {
    let n = problem.n;
    let len = f.state.x.len() - field::ENVELOPE;
    let mut centre: Vec<f64> = (0..len).map(|_| rng.normal()).collect();
    centre.extend(field::ENVELOPE_WIDTH.map(|w| w * rng.normal()));
    // The envelope's few coefficients are pinned by the data: they start where the
    // main fit left them.
    let mut start = f.state.x.clone();
    for (x, c) in start.iter_mut().zip(&centre[..len]) {
        *x += c;
    }
    let mut fit = Field::new(
        problem,
        rho,
        field::Spectrum::new(n, n, &f.hyper)?,
        f.illumination,
        f.nuisance.clone(),
        Rules::default(),
        Some(GradientState {
            x: start,
            memory: Default::default(),
        }),
        f.solver,
    )?;
    fit.set_prior_centre(centre)?;
    for _ in 0..sweeps {
        stopped()?;
        fit.sweep(None, None)?;
    }
    Ok((fit.volume(), fit.err()))
}

/// One member of the noise route: λ drawn log-normally, the start's depth mixed.
fn noise_member(
    problem: Problem,
    rho: &[f32],
    k: &Knobs,
    sweeps: usize,
    rng: &mut Rng,
    stopped: &dyn Fn() -> Result<()>,
) -> Result<(Volume, f64)> {
    let start = redistribute(rho, problem.n, rng);
    let mut opt = Optimizer::new(problem, start, k.order, k.rho_step, k.line_tol)?;
    let lambda = if k.prior == Prior::None {
        0.0
    } else {
        k.prior_weight * (LN_LAMBDA_SIGMA * rng.normal()).exp()
    };
    opt.set_rules(Rules {
        prior: k.prior,
        prior_weight: lambda,
        ..Rules::default()
    });
    for _ in 0..sweeps {
        stopped()?;
        opt.sweep(None);
    }
    Ok((opt.volume(), opt.err()))
}

/// Mean and sample standard deviation (K − 1) of `xs`.
fn mean_sd(xs: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = xs.clone().count() as f64;
    let m = xs.clone().sum::<f64>() / n;
    let s = (xs.map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
    (m, s)
}

/// The densest value a log-normal interval is taken over: below it, ln ρ is the
/// floor's (no member of a field fit reaches 0; a float32 underflow could).
const LOG_FLOOR: f64 = 1e-30;

/// The centre and interval of `level` from the members' values `xs`:
/// `Route::Posterior` a Gaussian in ln x (median e^m, bounds e^(m ± c s)), the
/// noise route the main fit's `main` ± c s in x, clipped at 0.
pub fn interval(route: Route, xs: &[f64], main: f64, level: Level) -> (f64, f64, f64) {
    let c = half_width_factor(xs.len(), level);
    match route {
        Route::Posterior => {
            let (m, s) = mean_sd(xs.iter().map(|x| x.max(LOG_FLOOR).ln()));
            (m.exp(), (m - c * s).exp(), (m + c * s).exp())
        }
        Route::Noise => {
            let (_, s) = mean_sd(xs.iter().copied());
            (main, (main - c * s).max(0.0), main + c * s)
        }
    }
}

/// Runs the ensemble for `mode` around the main fit (`problem`, the last level's,
/// and its densities `rho`); None for `off`. `seed` makes it reproducible (the
/// input's checksum). Without the field the members run the per-voxel line searches
/// whichever strategy made the main fit.
///
/// With `out`, each finished member is kept in `OUT/ensemble/` (`Members`), so a run
/// stopped by a signal during the ensemble resumes from its last finished member
/// (`forget_members` removes them once the ensemble is written).
#[allow(clippy::too_many_arguments)]
pub fn estimate(
    mode: Mode,
    p: &Problem,
    rho: &[f32],
    k: &Knobs,
    seed: u64,
    backend: &mut dyn Backend,
    vf: &VolumeFile,
    out: Option<&Path>,
) -> Result<Option<Ensemble>> {
    let Some((members, sweeps)) = size(mode, k) else {
        return Ok(None);
    };
    // MGVI draws every member from one linearisation up front: nothing to resume.
    let store = match out {
        Some(dir) if !mgvi(k) => Some(Members::new(dir, mode, members, sweeps, seed, p, rho, k)),
        _ => None,
    };
    let route = if k.field.is_some() {
        Route::Posterior
    } else {
        Route::Noise
    };
    let t0 = Instant::now();
    let mut fits: Vec<Vec<f32>> = vec![];
    let mut cols: Vec<Vec<f64>> = vec![];
    let mut areas = vec![];
    let mut sides: Vec<Image> = vec![];
    let mut tops: Vec<Image> = vec![];
    let mut rng = Rng::new(seed ^ 0x5EED_0021);
    let stars = vf.scene_stars()?;
    let npix = p.weight.iter().filter(|&&w| w > 0.0).count().max(1) as f64;
    let mut member_chi2 = vec![];
    let mut resumed = 0;
    let stopped_at = |m: usize| -> Result<()> {
        match super::interrupt::requested() {
            Some(signal) => Err(super::interrupt::Stopped {
                signal,
                during: format!("the uncertainty ensemble (member {} of {members})", m + 1),
            }
            .into()),
            None => Ok(()),
        }
    };
    let mut sampled = match &k.field {
        Some(f) if f.sampler == Sampler::Mgvi => {
            mgvi_members(p, rho, f, members, &mut rng, &stopped_at)?.into_iter()
        }
        _ => vec![].into_iter(),
    };
    for m in 0..members {
        let stopped = || stopped_at(m);
        stopped()?;
        let kept = store.as_ref().and_then(|s| s.load(m, p.n));
        let (v, err) = if let Some((v, err, state)) = kept {
            rng = Rng::from_state(state);
            resumed += 1;
            (v, err)
        } else if let Some(s) = sampled.next() {
            s
        } else {
            let problem = Problem {
                target: redraw_noise(p, &mut rng),
                ..p.clone()
            };
            let member = match &k.field {
                Some(f) => field_member(problem, rho, f, sweeps, &mut rng, &stopped)?,
                None => noise_member(problem, rho, k, sweeps, &mut rng, &stopped)?,
            };
            if let Some(s) = &store {
                s.save(m, &member.0, member.1, rng.state())?;
            }
            member
        };
        cols.push(column_tau(&v, p.dust.kappa));
        areas.push(
            p.dust.kappa * v.density.iter().map(|&d| d as f64).sum::<f64>() * v.voxel_size.powi(3),
        );
        let scene = Scene::new(&v, vf.dust, &stars)?;
        sides.push(backend.render(&scene, &Camera::new(ViewSpec::Side, &v, None, Some(1))?)?);
        tops.push(backend.render(&scene, &Camera::new(TOP, &v, None, Some(1))?)?);
        fits.push(v.density);
        member_chi2.push(err / npix);
    }
    let centre = &vf.volume.density;
    let nv = centre.len();
    let mut out = [(); 6].map(|_| vec![0f32; nv]);
    let mut xs = vec![0.0; members];
    for i in 0..nv {
        for (x, f) in xs.iter_mut().zip(&fits) {
            *x = f[i] as f64;
        }
        let main = centre[i] as f64;
        let (med, lo, hi) = interval(route, &xs, main, Level::P68);
        let (_, lo95, hi95) = interval(route, &xs, main, Level::P95);
        for (o, v) in out
            .iter_mut()
            .zip([mean_sd(xs.iter().copied()).1, med, lo, hi, lo95, hi95])
        {
            o[i] = v as f32;
        }
    }
    let [std, median, lo, hi, lo95, hi95] = out;
    let main_cols = column_tau(&vf.volume, p.dust.kappa);
    let (mut column_tau_lo, mut column_tau_hi) = (vec![], vec![]);
    for (px, &c0) in main_cols.iter().enumerate() {
        let xs: Vec<f64> = cols.iter().map(|c| c[px]).collect();
        let (_, a, b) = interval(route, &xs, c0, Level::P68);
        column_tau_lo.push(a);
        column_tau_hi.push(b);
    }
    let v = &vf.volume;
    let main_area =
        p.dust.kappa * v.density.iter().map(|&d| d as f64).sum::<f64>() * v.voxel_size.powi(3);
    let (_, a, b) = interval(route, &areas, main_area, Level::P68);
    let side_std = spread(&sides);
    let top_std = spread(&tops);
    Ok(Some(Ensemble {
        mode,
        route,
        members,
        sweeps,
        std,
        median,
        lo,
        hi,
        lo95,
        hi95,
        column_tau_lo,
        column_tau_hi,
        extinction_area: areas,
        extinction_area_interval: (a, b),
        side_std,
        top_std,
        member_chi2,
        seconds: t0.elapsed().as_secs_f64(),
        resumed,
    }))
}

/// The finished members of one ensemble, one file each in `OUT/ensemble/`: a member's
/// densities, chi² and the generator's state after it, under a key of everything the
/// ensemble depends on (the main fit's densities and θ, the target, its weights, the
/// mode and the seed). A file whose key, shape or checksum does not match is not used
/// (that member is redone), so a stale or damaged file never changes a result.
struct Members {
    dir: std::path::PathBuf,
    key: String,
}

const MEMBER_MAGIC: &[u8] = b"nebula3d ensemble member 1\n";

impl Members {
    #[allow(clippy::too_many_arguments)]
    fn new(
        out: &Path,
        mode: Mode,
        members: usize,
        sweeps: usize,
        seed: u64,
        p: &Problem,
        rho: &[f32],
        k: &Knobs,
    ) -> Self {
        use crate::io::volume::{f32_bytes, f64_bytes, sha256_parts};
        let knobs = format!(
            "{mode:?} {members} {sweeps} {seed} {:?} {:e} {:e} {:?} {:e} {} {:?}",
            k.order,
            k.rho_step,
            k.line_tol,
            k.prior,
            k.prior_weight,
            k.preset_sweeps,
            k.field.as_ref().map(|f| (
                f.hyper,
                f.illumination,
                &f.nuisance.sky,
                f.solver,
                f.sampler
            )),
        );
        let theta = k
            .field
            .as_ref()
            .map(|f| f64_bytes(&f.state.x))
            .unwrap_or_default();
        let key = sha256_parts(&[
            knobs.as_bytes(),
            &f32_bytes(rho),
            &f64_bytes(&p.target),
            &f64_bytes(&p.weight),
            &theta,
        ]);
        Self {
            dir: out.join("ensemble"),
            key,
        }
    }

    fn path(&self, m: usize) -> std::path::PathBuf {
        self.dir.join(format!("member-{:03}.bin", m + 1))
    }

    fn save(&self, m: usize, v: &Volume, err: f64, state: u64) -> Result<()> {
        std::fs::create_dir_all(&self.dir)
            .with_context(|| format!("cannot create {}", self.dir.display()))?;
        let mut b = MEMBER_MAGIC.to_vec();
        b.extend(self.key.as_bytes());
        for x in [m as u64, state, v.nx as u64] {
            b.extend(x.to_le_bytes());
        }
        for x in [err, v.voxel_size] {
            b.extend(x.to_le_bytes());
        }
        b.extend(crate::io::volume::f32_bytes(&v.density));
        let sum = crate::io::volume::sha256_parts(&[&b]);
        b.extend(sum.as_bytes());
        atomic::write_bytes(&self.path(m), &b)
    }

    /// Member `m` of a cube of side `n` as `save` wrote it: (volume, chi², generator
    /// state after it), or None.
    fn load(&self, m: usize, n: usize) -> Option<(Volume, f64, u64)> {
        let b = std::fs::read(self.path(m)).ok()?;
        let sum_len = crate::io::volume::sha256_parts(&[b""]).len();
        let body = b.len().checked_sub(sum_len)?;
        let (b, sum) = b.split_at(body);
        if sum != crate::io::volume::sha256_parts(&[b]).as_bytes() {
            return None;
        }
        let rest = b
            .strip_prefix(MEMBER_MAGIC)?
            .strip_prefix(self.key.as_bytes())?;
        let word = |i: usize| -> Option<[u8; 8]> { rest.get(8 * i..8 * i + 8)?.try_into().ok() };
        let (index, state, side) = (
            u64::from_le_bytes(word(0)?),
            u64::from_le_bytes(word(1)?),
            u64::from_le_bytes(word(2)?),
        );
        let (err, h) = (f64::from_le_bytes(word(3)?), f64::from_le_bytes(word(4)?));
        let data = &rest[40..];
        if index != m as u64 || side != n as u64 || data.len() != 4 * n * n * n {
            return None;
        }
        let density = data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        let v = Volume::from_density(n, n, n, h, density).ok()?;
        Some((v, err, state))
    }
}

/// Removes the finished members `estimate` kept in `out` (call once the ensemble is
/// written: until then they are what a resumed run goes on from).
pub fn forget_members(out: &Path) {
    let _ = std::fs::remove_dir_all(out.join("ensemble"));
}

/// The report's top view: the observer at +y.
pub const TOP: ViewSpec = ViewSpec::AzEl(0.0, 90.0);

/// Per pixel, the members' standard deviation of their renders.
fn spread(views: &[Image]) -> Image {
    let (w, h) = (views[0].width, views[0].height);
    let data = (0..w * h)
        .map(|i| mean_sd(views.iter().map(|s| s.data[i] as f64)).1 as f32)
        .collect();
    Image {
        width: w,
        height: h,
        data,
    }
}

/// Share of each column's dust that a member's start moves along the line of sight:
/// drawn uniformly in this range per member.
pub const MOVED_SHARE: (f64, f64) = (0.3, 1.0);

/// A start with the main fit's columns (each column's sum kept, so its image is
/// close) and their depth profiles mixed with a random one: a Gaussian in z whose
/// centre is a smooth random field over the sky (three random plane waves) and whose
/// width is drawn per member. The single image barely constrains depth, so the
/// members' sweeps explore what it leaves open instead of staying at the main fit.
fn redistribute(rho: &[f32], n: usize, rng: &mut Rng) -> Vec<f32> {
    let beta = rng.range(MOVED_SHARE.0, MOVED_SHARE.1);
    let width = rng.range(0.1, 0.3) * n as f64;
    let waves: Vec<(f64, f64, f64)> = (0..3)
        .map(|_| {
            (
                rng.range(-2.0, 2.0) * std::f64::consts::TAU / n as f64,
                rng.range(-2.0, 2.0) * std::f64::consts::TAU / n as f64,
                rng.range(0.0, std::f64::consts::TAU),
            )
        })
        .collect();
    let mut out = vec![0f32; rho.len()];
    let plane = n * n;
    for y in 0..n {
        for x in 0..n {
            let c = y * n + x;
            let sum: f64 = (0..n).map(|z| rho[z * plane + c] as f64).sum();
            if sum <= 0.0 {
                continue;
            }
            let field: f64 = waves
                .iter()
                .map(|(kx, ky, ph)| (kx * x as f64 + ky * y as f64 + ph).cos())
                .sum::<f64>()
                / 3.0;
            let zc = (n as f64 - 1.0) / 2.0 + 0.4 * n as f64 * field;
            let prof: Vec<f64> = (0..n)
                .map(|z| (-0.5 * ((z as f64 - zc) / width).powi(2)).exp())
                .collect();
            let norm: f64 = prof.iter().sum::<f64>().max(1e-300);
            for (z, p) in prof.iter().enumerate() {
                let i = z * plane + c;
                let mixed = (1.0 - beta) * rho[i] as f64 + beta * sum * p / norm;
                out[i] = mixed as f32;
            }
        }
    }
    out
}

impl Ensemble {
    /// The per-voxel datasets: (name, values, description).
    pub fn datasets(&self) -> [(&'static str, &Vec<f32>, &'static str); 6] {
        let (centre, lo, hi, lo95, hi95) = match self.route {
            Route::Posterior => (
                "median of the posterior samples (a Gaussian in ln density from the members)",
                "16% quantile of the posterior samples (68% interval, lower bound)",
                "84% quantile of the posterior samples (68% interval, upper bound)",
                "2.5% quantile of the posterior samples (95% interval, lower bound)",
                "97.5% quantile of the posterior samples (95% interval, upper bound)",
            ),
            Route::Noise => (
                "the main fit's density (the intervals' centre)",
                "68% interval of the density, lower bound (main fit - t std of the ensemble)",
                "68% interval of the density, upper bound (main fit + t std of the ensemble)",
                "95% interval of the density, lower bound (main fit - t std of the ensemble)",
                "95% interval of the density, upper bound (main fit + t std of the ensemble)",
            ),
        };
        // The names the exports look for, from the one list of them.
        let [n_median, n_lo, n_hi, n_lo95, n_hi95, n_std] = crate::io::volume::INTERVALS;
        [
            (n_lo, &self.lo, lo),
            (n_hi, &self.hi, hi),
            (
                n_std,
                &self.std,
                "standard deviation of the density over the ensemble",
            ),
            (n_median, &self.median, centre),
            (n_lo95, &self.lo95, lo95),
            (n_hi95, &self.hi95, hi95),
        ]
    }

    /// Adds the per-voxel datasets (`datasets`: shaped, chunked and compressed as
    /// /density) to the volume file, atomically (a copy is written and renamed over
    /// it); and writes each as NAME.fits beside it, in the units `nebula3d export
    /// --format fits` uses.
    pub fn write(&self, out: &Path, vf: &VolumeFile) -> Result<()> {
        let path = out.join("volume.h5");
        let v = &vf.volume;
        atomic::write_with(&path, |tmp| {
            std::fs::copy(&path, tmp)?;
            let file = crate::io::h5::open_rw(tmp)?;
            for (name, data, what) in self.datasets() {
                let arr = ndarray::Array3::from_shape_vec((v.nz, v.ny, v.nx), data.clone())?;
                let ds = file
                    .new_dataset_builder()
                    .chunk((v.nz.min(32), v.ny.min(32), v.nx.min(32)))
                    .shuffle()
                    .deflate(4)
                    .with_data(&arr)
                    .create(name)?;
                ds.new_attr::<hdf5::types::VarLenUnicode>()
                    .create("description")?
                    .write_scalar(&what.parse::<hdf5::types::VarLenUnicode>()?)?;
                ds.new_attr::<i64>()
                    .create("members")?
                    .write_scalar(&(self.members as i64))?;
                ds.new_attr::<hdf5::types::VarLenUnicode>()
                    .create("method")?
                    .write_scalar(&self.method().parse::<hdf5::types::VarLenUnicode>()?)?;
            }
            file.flush()?;
            Ok(())
        })
        .with_context(|| format!("{}: cannot add the uncertainty", path.display()))?;
        for (name, data, _) in self.datasets() {
            let mut part = vf.clone();
            part.volume.density = data.clone();
            crate::io::export::write_fits(
                &part,
                &out.join(format!("{name}.fits")),
                crate::fit::report::OPACITY_CGS,
                &[],
            )?;
        }
        Ok(())
    }

    pub fn method(&self) -> String {
        match self.route {
            Route::Posterior => format!(
                "randomize-then-optimize posterior samples under the random-field prior: {} \
                 refits of the last level ({} L-BFGS sweeps of {} iterations each, from the \
                 main fit), each to a noise realisation drawn from the target's weights with \
                 the prior's centre drawn from the prior; quantiles from a Gaussian in ln \
                 density with the members' mean and spread (Student's t prediction factors); \
                 hyperparameters fixed",
                self.members,
                self.sweeps,
                field::ITERATIONS_PER_SWEEP
            ),
            Route::Noise => format!(
                "ensemble of {} fits of the last level ({} sweeps each, started from the main \
                 fit's columns with part of their dust moved in depth) to noise realisations \
                 drawn from the target's weights, lambda drawn log-normally (sigma \
                 {LN_LAMBDA_SIGMA} in ln)",
                self.members, self.sweeps
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A kept member reads back exactly; one with a flipped byte, another ensemble's
    /// key or another member's index is not used.
    #[test]
    fn kept_members_read_back_exactly_and_damaged_ones_are_not_used() {
        use crate::model::dust::Dust;
        use crate::model::scene::Star;
        let n = 3;
        let p = Problem {
            n,
            h: 1.0 / n as f64,
            dust: Dust::new(0.6, 0.6, 1.0).unwrap(),
            stars: vec![Star::new(glam::DVec3::ZERO, 1.0).unwrap()],
            target: vec![0.5; n * n],
            weight: vec![1.0; n * n],
        };
        let k = Knobs {
            order: Order::Shells,
            rho_step: 1e-3,
            line_tol: 3e-3,
            prior: Prior::None,
            prior_weight: 0.0,
            preset_sweeps: 4,
            field: None,
        };
        let dir = tempfile::tempdir().unwrap();
        let rho = vec![0.25f32; n * n * n];
        let store = Members::new(dir.path(), Mode::Fast, 3, 1, 7, &p, &rho, &k);
        let mut v = Volume::new(n, n, n, p.h).unwrap();
        v.density = (0..n * n * n).map(|i| i as f32 * 0.125).collect();
        store.save(1, &v, 2.5, 0xDEAD_BEEF).unwrap();
        let (w, err, state) = store.load(1, n).expect("the member reads back");
        assert_eq!(
            (w.density, w.voxel_size, err, state),
            (v.density.clone(), v.voxel_size, 2.5, 0xDEAD_BEEF)
        );
        assert!(store.load(0, n).is_none(), "no file for member 1");
        assert!(store.load(1, n + 1).is_none(), "another grid");
        let other = Members::new(dir.path(), Mode::Fast, 3, 1, 8, &p, &rho, &k);
        assert!(other.load(1, n).is_none(), "another seed's key");
        let path = store.path(1);
        let mut b = std::fs::read(&path).unwrap();
        let i = b.len() - 100;
        b[i] ^= 1;
        std::fs::write(&path, &b).unwrap();
        assert!(store.load(1, n).is_none(), "a flipped byte");
        std::fs::write(&path, b"short").unwrap();
        assert!(store.load(1, n).is_none(), "a truncated file");
        forget_members(dir.path());
        assert!(!dir.path().join("ensemble").exists());
    }

    #[test]
    fn the_interval_factor_is_the_normal_prediction_interval() {
        // Large K: the normal's quantiles; K = 4: t(3) times √1.25.
        assert!((half_width_factor(4, Level::P68) - 1.197 * 1.25f64.sqrt()).abs() < 1e-12);
        assert!((half_width_factor(4, Level::P95) - 3.182 * 1.25f64.sqrt()).abs() < 1e-12);
        assert!((half_width_factor(1000, Level::P68) - 1.0005).abs() < 1e-3);
        assert!((half_width_factor(1000, Level::P95) - 1.9633).abs() < 1e-3);
        // The expansion past the table meets it: t(16) just below t(15).
        for level in [Level::P68, Level::P95] {
            let (t15, t16) = (t_quantile(15, level), t_quantile(16, level));
            assert!(t16 < t15 && t15 - t16 < 0.02, "{t15} {t16}");
            for k in 2..60 {
                assert!(half_width_factor(k, level) >= half_width_factor(k + 1, level));
            }
        }
    }

    /// The posterior route's interval is a Gaussian in ln x: members e^{±1} give the
    /// median 1 and bounds e^{±c·s}; the noise route's is centred on the main fit.
    #[test]
    fn intervals_are_log_normal_for_the_field_and_linear_otherwise() {
        let xs = [1f64.exp(), (-1f64).exp(), 1f64.exp(), (-1f64).exp()];
        let s = (4.0f64 / 3.0).sqrt();
        let (med, lo, hi) = interval(Route::Posterior, &xs, 5.0, Level::P68);
        let c = half_width_factor(4, Level::P68);
        assert!((med - 1.0).abs() < 1e-12);
        assert!((lo - (-c * s).exp()).abs() < 1e-12 && (hi - (c * s).exp()).abs() < 1e-12);
        let (m, lo, hi) = interval(Route::Noise, &[1.0, 3.0], 2.5, Level::P95);
        let c = half_width_factor(2, Level::P95) * 2f64.sqrt();
        assert_eq!(m, 2.5);
        assert!(lo == 0.0 && (hi - (2.5 + c)).abs() < 1e-12);
    }
}
