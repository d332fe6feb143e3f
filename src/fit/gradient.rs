//! The `gradient` strategy: projected L-BFGS (`fit::lbfgs`) on the whole objective
//! (`fit::objective`), every voxel's optical depth at once, the gradient from the
//! exact adjoint. One "sweep" (the driver's unit of work, logging and checkpoints) is
//! `ITERATIONS_PER_SWEEP` iterations.

use super::lbfgs::{Memory, Point};
use super::objective::{Nuisance, Objective, Terms};
use super::optimize::{Prior, Problem, Rules, SweepStats};
use super::strategy::{NuisanceFit, Strategy};
use crate::model::volume::Volume;
use crate::render::Illumination;
use crate::render::adjoint::FrontModel;
use anyhow::Result;
use std::time::Instant;

/// L-BFGS iterations per sweep: enough that a sweep moves the fit about as far as a
/// Powell sweep does at the same cost, few enough that the prior's weight adapts and
/// checkpoints come often.
pub const ITERATIONS_PER_SWEEP: usize = 10;

/// Relative change of Err per sweep below which the fit counts as converged for the
/// current prior weight, so the driver may adapt the weight.
pub const ADAPT_BELOW: f64 = 0.05;

/// Where a gradient fit stands between sweeps: its optical depths (float64) and the
/// L-BFGS memory (built under the prior weight the log's last sweep records).
#[derive(Debug, Clone, PartialEq)]
pub struct GradientState {
    pub x: Vec<f64>,
    pub memory: Memory,
}

/// A point's terms, objective value, gradient and curvature, as `sweep_box` evaluates.
pub(crate) type Evaluate<'a, T> = &'a dyn Fn(&[f64]) -> (T, f64, Vec<f64>, Vec<f64>);

/// One sweep of projected L-BFGS in `[0, upper]`: `ITERATIONS_PER_SWEEP` iterations of
/// `memory` from `point`, `terms` (of which `chi2` is the data term) following the
/// accepted point. Where `deadline` stops it, everything goes back to the sweep's
/// start (a checkpoint holds only whole sweeps). The gradient and the bands strategies
/// sweep with it.
pub(crate) fn sweep_box<T: Clone>(
    point: &mut Point,
    memory: &mut Memory,
    terms: &mut T,
    upper: f64,
    deadline: Option<Instant>,
    chi2: fn(&T) -> f64,
    evaluate: Evaluate<T>,
) -> SweepStats {
    let first_step = (0.5 * point.x.iter().fold(0.0f64, |a, &b| a.max(b))).clamp(1e-3, 1.0);
    sweep_within(
        point,
        memory,
        terms,
        (0.0, upper),
        first_step,
        ITERATIONS_PER_SWEEP,
        deadline,
        chi2,
        evaluate,
    )
}

/// `sweep_box` in the box `bounds` (infinite: unconstrained, as the random field's
/// whitened coordinates), `iterations` of them, with `first_step` bounding a
/// steepest-descent step.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sweep_within<T: Clone>(
    point: &mut Point,
    memory: &mut Memory,
    terms: &mut T,
    (lower, upper): (f64, f64),
    first_step: f64,
    iterations: usize,
    deadline: Option<Instant>,
    chi2: fn(&T) -> f64,
    evaluate: Evaluate<T>,
) -> SweepStats {
    let t0 = Instant::now();
    // The sweep's start, to go back to when the deadline stops it (only then).
    let start = deadline.map(|_| (point.clone(), memory.clone(), terms.clone()));
    let err_before = chi2(terms);
    let mut last: Option<(T, f64)> = None;
    let mut eval = |x: &[f64]| {
        let (t, f, g, diag) = evaluate(x);
        last = Some((t, f));
        (f, g, diag)
    };
    let (evaluations, whole) = memory.iterate(
        point, lower, upper, first_step, iterations, deadline, &mut eval,
    );
    if !whole {
        // Back to the sweep boundary: a checkpoint holds only whole sweeps.
        if let Some(start) = start {
            (*point, *memory, *terms) = start;
        }
        return SweepStats {
            err_before,
            ..SweepStats::stopped(chi2(terms), evaluations, t0.elapsed().as_secs_f64())
        };
    }
    // The accepted point was the last one evaluated when the step moved; evaluate
    // afresh otherwise (a failed line search leaves other trial points behind).
    match last {
        Some((t, f)) if f == point.f => *terms = t,
        _ => {
            let (t, f, g, diag) = evaluate(&point.x);
            (point.f, point.g, point.diag) = (f, g, diag);
            *terms = t;
        }
    }
    SweepStats {
        err_before,
        err_after: chi2(terms),
        drift: 0.0,
        evaluations,
        seconds: t0.elapsed().as_secs_f64(),
        complete: true,
        kept_lower: None,
        at_ceiling: point.x.iter().filter(|&&x| x >= upper).count() as u64,
    }
}

pub struct Gradient {
    pub problem: Problem,
    objective: Objective,
    point: Point,
    terms: Terms,
    memory: Memory,
    kh: f64,
    upper: f64,
    /// Stars whose luminosities are fitted, and each star's model at unit
    /// luminosity (built when some are).
    free: super::luminosity::Free,
    /// The target with the stars' own light, where `free` has some.
    target_full: Option<Vec<f64>>,
    unit_models: Vec<FrontModel>,
}

impl Gradient {
    /// A level's fit from densities `rho`, or from `state` where a checkpoint has one.
    /// `rules.prior_weight` must be the weight `state`'s memory was built with (the
    /// driver's λ from the log).
    pub fn new(
        problem: Problem,
        rho: &[f32],
        illumination: Illumination,
        nuisance: Nuisance,
        rules: Rules,
        state: Option<GradientState>,
    ) -> Result<Self> {
        let n = problem.n;
        let kh = problem.dust.kappa * problem.h;
        // `auto` decides on the level's starting densities (issue 25).
        let illumination =
            illumination.choose_front(n, problem.h, problem.dust, &problem.stars, rho)?;
        let model = FrontModel::new(n, problem.h, problem.dust, &problem.stars, illumination)?;
        let objective = Objective {
            model,
            target: problem.target.clone(),
            weight: problem.weight.clone(),
            prior: rules.prior,
            prior_weight: rules.prior_weight,
            nuisance,
            unseen_weight: rules.tie,
        };
        let upper = rules.tau_max;
        let (x, memory) = match state {
            Some(s) if s.x.len() == n * n * n => (s.x, s.memory),
            _ => (
                rho.iter()
                    .map(|&r| (r as f64 * kh).clamp(0.0, upper))
                    .collect(),
                Memory::default(),
            ),
        };
        let (terms, g, diag) = objective.evaluate_with_curvature(&x, true);
        Ok(Self {
            problem,
            objective,
            point: Point {
                f: terms.value,
                x,
                g,
                diag: diag.unwrap_or_default(),
            },
            terms,
            memory,
            kh,
            upper,
            free: Default::default(),
            target_full: None,
            unit_models: vec![],
        })
    }

    /// Fits the luminosities of the stars in `groups` from now on: solved for the
    /// optical depths after every sweep, and here where `now` (see
    /// `Optimizer::set_free_luminosities`): variable projection at the sweep
    /// boundaries, so they stay a function of the state a checkpoint holds.
    pub fn set_free_luminosities(
        &mut self,
        free: super::luminosity::Free,
        now: bool,
    ) -> Result<()> {
        let p = &self.problem;
        self.unit_models = if free.is_empty() {
            vec![]
        } else {
            p.stars
                .iter()
                .map(|s| {
                    let unit = crate::model::scene::Star::new(s.position, 1.0)?;
                    FrontModel::new(p.n, p.h, p.dust, &[unit], self.objective.model.illumination)
                })
                .collect::<Result<_>>()?
        };
        if free.points.iter().any(|p| p.is_some()) {
            let full = self
                .target_full
                .take()
                .unwrap_or_else(|| self.problem.target.clone());
            let lums: Vec<f64> = self.problem.stars.iter().map(|s| s.luminosity).collect();
            self.problem.target = free.dust_target(&full, &lums);
            self.objective.target = self.problem.target.clone();
            self.target_full = Some(full);
            self.memory.reset();
            self.reevaluate();
        }
        self.free = free;
        if now {
            self.project_luminosities()?;
        }
        Ok(())
    }

    fn project_luminosities(&mut self) -> Result<()> {
        if self.free.is_empty() {
            return Ok(());
        }
        let unit: Vec<Vec<f64>> = self
            .unit_models
            .iter()
            .map(|m| m.forward(&self.point.x).image)
            .collect();
        let lums: Vec<f64> = self.problem.stars.iter().map(|s| s.luminosity).collect();
        let full = self.target_full.as_ref().unwrap_or(&self.problem.target);
        let new = self.free.solve(unit, &lums, full, &self.problem.weight);
        if new != lums {
            if let Some(full) = &self.target_full {
                self.problem.target = self.free.dust_target(full, &new);
                self.objective.target = self.problem.target.clone();
            }
            for (s, &l) in self.problem.stars.iter_mut().zip(&new) {
                *s = crate::model::scene::Star::new(s.position, l)?;
            }
            let p = &self.problem;
            self.objective.model = FrontModel::new(
                p.n,
                p.h,
                p.dust,
                &p.stars,
                self.objective.model.illumination,
            )?;
            // The curvature pairs belong to the old objective.
            self.memory.reset();
            self.reevaluate();
        }
        Ok(())
    }

    fn reevaluate(&mut self) {
        let (terms, g, diag) = self.objective.evaluate_with_curvature(&self.point.x, true);
        self.point.f = terms.value;
        self.point.g = g;
        self.point.diag = diag.unwrap_or_default();
        self.terms = terms;
    }

    /// Optical depth per voxel (the fit's variables).
    pub fn x(&self) -> &[f64] {
        &self.point.x
    }
}

impl Strategy for Gradient {
    fn n(&self) -> usize {
        self.problem.n
    }

    fn problem(&self) -> &Problem {
        &self.problem
    }

    fn stage(&self) -> &'static str {
        "gradient"
    }

    fn sweep(
        &mut self,
        deadline: Option<Instant>,
        _device: Option<&mut crate::render::opencl::OpenClBackend>,
    ) -> Result<SweepStats> {
        let t0 = Instant::now();
        let objective = &self.objective;
        let mut s = sweep_box(
            &mut self.point,
            &mut self.memory,
            &mut self.terms,
            self.upper,
            deadline,
            |t: &Terms| t.chi2,
            &|x: &[f64]| {
                let (t, g, diag) = objective.evaluate_with_curvature(x, true);
                let f = t.value;
                (t, f, g, diag.unwrap_or_default())
            },
        );
        if s.complete {
            self.project_luminosities()?;
            s.err_after = self.terms.chi2;
            s.seconds = t0.elapsed().as_secs_f64();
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
        self.point.x.iter().map(|&x| (x / self.kh) as f32).collect()
    }

    fn prior_sum(&self, prior: Prior) -> f64 {
        super::objective::prior_terms(prior, 1.0, self.n(), &self.point.x, None)
    }

    fn set_rules(&mut self, rules: Rules) {
        let o = &mut self.objective;
        if rules.take_into(&mut o.prior, &mut o.prior_weight, &mut self.upper) {
            // The curvature pairs belong to the old objective.
            self.memory.reset();
            self.reevaluate();
        }
    }

    fn set_free_luminosities(&mut self, free: super::luminosity::Free, now: bool) -> Result<()> {
        Gradient::set_free_luminosities(self, free, now)
    }

    fn volume(&self) -> Volume {
        super::strategy::volume_of(self)
    }

    /// The check renders with the illumination the fit used (fast and exact differ
    /// by 0.3-2.4%, docs/BENCHMARKS.md), then restores the backend's.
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
