//! The fit's strategies behind one interface. A strategy holds one level's state and
//! advances it a sweep at a time; the driver (`fit::driver`) owns the levels, the
//! prior's weight schedule, checkpoints and interrupts, and does not know which it
//! drives. `build` is the one place a strategy is made: a new optimizer or prior is
//! its own file, an enum value and an arm there.
//!
//! - `powell`: the paper's shell-ordered per-voxel line searches with footprints
//!   (`fit::optimize::Optimizer`), on the CPU or an OpenCL device.
//! - `gradient`: projected L-BFGS on the exact adjoint (`fit::gradient`).
//! - `gradient` with `--prior field`: L-BFGS on a random field's whitened
//!   coordinates (`fit::field`).

use super::field::{Field, Solver, Spectrum};
use super::gradient::{Gradient, GradientState};
use super::objective::Nuisance;
use super::optimize::{Optimizer, Prior, Problem, Rules, SweepStats};
use super::settings::Settings;
use crate::model::scene::{Camera, Scene, ViewSpec};
use crate::model::volume::Volume;
use crate::render::Backend;
use crate::render::opencl::OpenClBackend;
use anyhow::{Result, bail};
use std::time::Instant;

/// Which strategy fits the density.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// Shell-ordered per-voxel Powell line searches (the paper's method).
    #[default]
    Powell,
    /// Projected L-BFGS on the exact gradient of the whole objective.
    Gradient,
    /// Gauss–Newton with conjugate gradients (`fit::newton`) on the random field's
    /// whitened coordinates: `--prior field` only.
    Newton,
}

crate::keywords!(OptimizerKind { Powell => "powell", Gradient => "gradient", Newton => "newton" });

impl OptimizerKind {
    /// Whether the strategy fits every voxel at once from the exact adjoint, on the
    /// CPU, with the nuisance terms (everything but Powell).
    pub fn is_gradient_based(self) -> bool {
        self != Self::Powell
    }
}

/// The nuisance terms a strategy fitted with the density.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NuisanceFit {
    /// Residual sky plane: offset, per cube side in x, per cube side in y (image units).
    pub sky: Option<[f64; 3]>,
    /// The central star's flux on its PSF (counts).
    pub star_flux: Option<f64>,
}

impl NuisanceFit {
    /// What an objective's terms fitted, if anything.
    pub fn of(terms: &super::objective::Terms) -> Option<Self> {
        (terms.sky.is_some() || terms.star_flux.is_some()).then_some(Self {
            sky: terms.sky,
            star_flux: terms.star_flux,
        })
    }
}

/// Where a level's strategy starts.
pub enum Start {
    /// From densities (the flat start, or the level before upsampled).
    Densities(Vec<f32>),
    /// From the uniform-depth column fit: Powell goes on with its optimizer, the
    /// others start from its densities.
    Columns(Box<Optimizer>),
}

/// One level of a run, as a strategy is built for it.
pub struct Level<'a> {
    pub settings: &'a Settings,
    pub problem: Problem,
    /// The side of the run's last level (a random field's spectrum is the final one's).
    pub final_n: usize,
    pub rules: Rules,
    /// Powell's smallest density step and line-search tolerance.
    pub rho_step: f64,
    pub line_tol: f64,
}

/// The one-band strategy of `settings.optimizer` and `settings.prior` for `level`
/// (the gradient strategies with `nuisance`), from `start`, or from `state` where a
/// checkpoint (or the level before, for a random field) has one: the one place a
/// strategy is chosen and made.
pub fn build(
    level: Level,
    nuisance: Nuisance,
    start: Start,
    state: Option<GradientState>,
) -> Result<Box<dyn Strategy>> {
    let Level {
        settings: s,
        problem,
        final_n,
        rules,
        rho_step,
        line_tol,
    } = level;
    let n = problem.n;
    let rho = |start: Start| match start {
        Start::Densities(d) => d,
        Start::Columns(o) => o.rho,
    };
    Ok(match (s.optimizer, s.prior) {
        (OptimizerKind::Powell, _) => {
            let o = match start {
                Start::Columns(o) => *o,
                Start::Densities(d) => Optimizer::new(problem, d, s.order, rho_step, line_tol)?,
            };
            let mut p = Powell(o);
            p.set_rules(rules);
            Box::new(p)
        }
        (OptimizerKind::Gradient | OptimizerKind::Newton, Prior::Field) => Box::new(Field::new(
            problem,
            &rho(start),
            Spectrum::new(n, final_n, &s.field)?,
            s.fit_illumination,
            nuisance,
            rules,
            state,
            Solver::of(s.optimizer),
        )?),
        (OptimizerKind::Newton, _) => {
            bail!("--optimizer newton fits the random field only (--prior field)")
        }
        (OptimizerKind::Gradient, _) => Box::new(Gradient::new(
            problem,
            &rho(start),
            s.fit_illumination,
            nuisance,
            rules,
            state,
        )?),
    })
}

/// Whether the strategy of `settings` keeps state beyond the densities that a
/// checkpoint must hold, and whether that state passes from one level to the next
/// (a random field's ξ does; the gradient's optical depths are the densities').
pub fn state_kind(settings: &Settings) -> (bool, bool) {
    match (settings.optimizer, settings.prior) {
        (OptimizerKind::Powell, _) => (false, false),
        (OptimizerKind::Gradient | OptimizerKind::Newton, Prior::Field) => (true, true),
        (OptimizerKind::Gradient | OptimizerKind::Newton, _) => (true, false),
    }
}

/// How many values a checkpoint's strategy state holds at a level of side `n`, and
/// whether they are >= 0 (optical depths) or of any sign (a field's ξ and envelope).
pub fn state_shape(settings: &Settings, n: usize) -> (usize, bool) {
    match settings.prior {
        Prior::Field => {
            let np = super::field::padded(n);
            (np * np * np + super::field::ENVELOPE, false)
        }
        _ => (n * n * n, true),
    }
}

pub trait Strategy {
    fn n(&self) -> usize;
    fn problem(&self) -> &Problem;
    /// The log's name for this strategy's sweeps.
    fn stage(&self) -> &'static str;
    /// One sweep; stops early (incomplete, state at the sweep's start for `gradient`,
    /// at a run boundary for `powell`) once `deadline` passes.
    fn sweep(
        &mut self,
        deadline: Option<Instant>,
        device: Option<&mut OpenClBackend>,
    ) -> Result<SweepStats>;
    /// The data term: Σ w (model − target)².
    fn err(&self) -> f64;
    /// Pixels with weight (chi² per pixel is `err` over them).
    fn pixels(&self) -> usize {
        self.problem()
            .weight
            .iter()
            .filter(|&&w| w > 0.0)
            .count()
            .max(1)
    }
    /// The dust's front view (without nuisance terms).
    fn image(&self) -> Vec<f64>;
    fn density(&self) -> Vec<f32>;
    /// The prior's sum for the current densities, per unit of λ.
    fn prior_sum(&self, prior: Prior) -> f64;
    fn set_rules(&mut self, rules: Rules);
    /// Fits the luminosities of `free`'s stars from now on (at every sweep boundary;
    /// here too where `now`: see `Optimizer::set_free_luminosities`).
    fn set_free_luminosities(
        &mut self,
        free: crate::fit::luminosity::Free,
        now: bool,
    ) -> Result<()>;
    fn volume(&self) -> Volume;
    /// State beyond the densities that a checkpoint must hold (None: the densities
    /// determine everything).
    fn gradient_state(&self) -> Option<GradientState> {
        None
    }
    fn nuisance(&self) -> Option<NuisanceFit> {
        None
    }

    /// sqrt(Σ w (I − t)² / Σ w t²): the image error relative to the target.
    fn relative_rms(&self) -> f64 {
        let p = self.problem();
        let den: f64 = p.weight.iter().zip(&p.target).map(|(w, t)| w * t * t).sum();
        if den > 0.0 {
            (self.err() / den).sqrt()
        } else {
            0.0
        }
    }

    /// Relative L2 between the strategy's image and a full render by `backend`.
    fn check_against(&self, backend: &mut dyn Backend) -> Result<f64> {
        check_image(self, backend)
    }
}

/// A strategy's densities as a volume of its level.
pub fn volume_of<S: Strategy + ?Sized>(s: &S) -> Volume {
    let n = s.n();
    Volume::from_density(n, n, n, s.problem().h, s.density()).expect("densities stay valid")
}

/// `check_image` with the backend set to `illumination` (the fit's), restored after.
pub fn check_image_with<S: Strategy + ?Sized>(
    s: &S,
    backend: &mut dyn Backend,
    illumination: crate::render::Illumination,
) -> Result<f64> {
    let before = backend.illumination();
    backend.set_illumination(illumination);
    let r = check_image(s, backend);
    backend.set_illumination(before);
    r
}

/// Relative L2 between a strategy's image and a full render of its volume.
pub fn check_image<S: Strategy + ?Sized>(s: &S, backend: &mut dyn Backend) -> Result<f64> {
    let vol = s.volume();
    let p = s.problem();
    let scene = Scene::new(&vol, p.dust, &p.stars)?;
    let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1))?;
    let img = backend.render(&scene, &cam)?;
    Ok(crate::render::relative_l2_of(
        s.image()
            .iter()
            .zip(&img.data)
            .map(|(a, b)| (*a as f32 as f64, *b as f64)),
    ))
}

/// The Powell strategy: the per-voxel optimizer, on an OpenCL device when given one.
pub struct Powell(pub Optimizer);

impl Strategy for Powell {
    fn n(&self) -> usize {
        self.0.n()
    }

    fn problem(&self) -> &Problem {
        &self.0.problem
    }

    fn stage(&self) -> &'static str {
        "voxels"
    }

    fn sweep(
        &mut self,
        deadline: Option<Instant>,
        device: Option<&mut OpenClBackend>,
    ) -> Result<SweepStats> {
        match device {
            // The OpenCL line searches take one star; several run on the CPU (the
            // driver says so).
            Some(cl) if self.0.problem.stars.len() == 1 => self.0.sweep_opencl(cl, deadline),
            _ => Ok(self.0.sweep(deadline)),
        }
    }

    fn err(&self) -> f64 {
        self.0.err()
    }

    fn image(&self) -> Vec<f64> {
        self.0.image().to_vec()
    }

    fn density(&self) -> Vec<f32> {
        self.0.rho.clone()
    }

    fn prior_sum(&self, prior: Prior) -> f64 {
        self.0.prior_sum(prior)
    }

    fn set_rules(&mut self, rules: Rules) {
        self.0.set_rules(rules)
    }

    fn set_free_luminosities(
        &mut self,
        free: crate::fit::luminosity::Free,
        now: bool,
    ) -> Result<()> {
        self.0.set_free_luminosities(free, now)
    }

    fn volume(&self) -> Volume {
        self.0.volume()
    }
}
