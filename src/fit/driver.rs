//! The level driver: the one loop over a run's levels (coarse to fine) and each
//! level's sweeps, whatever strategy it drives (`strategy::build` makes them). It
//! owns the uniform-depth start, the prior's weight schedule (λ), the stop rules, the
//! render check after every sweep, checkpoints and resume, `--max-time` and
//! interrupts, and log.jsonl. A resumed run repeats the uninterrupted one bit for
//! bit: everything it decides is a function of the checkpoint (densities, the
//! strategy's state, the log).

use super::checkpoint::{BandsRun, Checkpoint, LogLine};
use super::gradient::{self, GradientState};
use super::interrupt;
use super::luminosity::Free;
use super::optimize::{Optimizer, Prior, Problem, Rules, SweepStats};
use super::settings::{SMOOTH_KEEP_RADIUS, Settings};
use super::strategy::{self, NuisanceFit, Start, Strategy};
use super::upsample::upsample;
use super::{Progress, nuisance_at, problem_at};
use crate::io::atomic;
use crate::prepare::Prepared;
use crate::render::Backend;
use crate::render::opencl::OpenClBackend;
use anyhow::{Context, Result};
use glam::DVec3;
use std::path::Path;
use std::time::Instant;

/// λ of the prior to start from when the data set it (chi² per unit of the prior)
/// and the start has no structure for `PRIOR_START_SHARE` to scale by (a flat start:
/// the prior's sum is 0).
pub const PRIOR_WEIGHT_START: f64 = 1.0;

/// Fraction of the data's weight the prior starts with when the data set λ: at the
/// start of the first per-voxel sweep, λ = PRIOR_START_SHARE · (weighted pixels) /
/// (the prior's sum there), so the prior term is a tenth of a fit's chi² (one per
/// pixel); with a flat start (prior sum 0) λ starts at `PRIOR_WEIGHT_START`.
pub const PRIOR_START_SHARE: f64 = 0.1;

/// Bounds of λ when the data set it.
pub const PRIOR_WEIGHT_BOUNDS: (f64, f64) = (1e-6, 1e9);

/// Multiplies λ after a sweep so that chi² per pixel goes to 1 (the discrepancy
/// principle): a fit below the noise is smoothed more, one above it less; the step
/// (the square root of the ratio, within 0.25..4) is damped so a sweep that has not
/// converged cannot swing it far, yet λ can move by 10⁷ within a level of 12 sweeps.
fn adapt_prior_weight(lambda: f64, chi2_per_pixel: f64) -> f64 {
    if !(chi2_per_pixel.is_finite() && chi2_per_pixel > 0.0) {
        return lambda;
    }
    (lambda * (1.0 / chi2_per_pixel).sqrt().clamp(0.25, 4.0))
        .clamp(PRIOR_WEIGHT_BOUNDS.0, PRIOR_WEIGHT_BOUNDS.1)
}

/// λ for the sweep after `line` (data-set λ): adapted to its chi², except that the
/// gradient fit moves λ only once it has converged for the current one (a fit still
/// far from its optimum would drive λ to its floor). One rule for the run and for a
/// resume, which finds λ from the log.
fn next_prior_weight(line: &LogLine) -> f64 {
    let lbfgs = matches!(line.stage.as_str(), "gradient" | "bands");
    if lbfgs && line.relative_change.abs() >= gradient::ADAPT_BELOW {
        line.prior_weight
    } else {
        adapt_prior_weight(line.prior_weight, line.chi2_per_pixel)
    }
}

fn weighted_pixels(p: &Problem) -> usize {
    p.weight.iter().filter(|&&w| w > 0.0).count().max(1)
}

/// What the driver fits at each level: one band (`OneBand`) or several
/// (`fit::bands::BandsLevels`). The driver does the rest.
pub trait Fit {
    /// The level's one-band problem: its grid and stars (the upsample keeps the
    /// stars' neighbourhoods) and the target the uniform-depth start fits.
    fn problem(&self, n: usize) -> Result<Problem>;
    /// The level's strategy (`level.problem` is `problem`'s).
    fn build(
        &self,
        level: strategy::Level,
        start: Start,
        state: Option<GradientState>,
    ) -> Result<Box<dyn Strategy>>;
    /// The image unit, for the notes.
    fn unit(&self) -> &str;
    /// What a checkpoint holds beyond the settings to resume the fit.
    fn bands(&self) -> Option<BandsRun> {
        None
    }
}

/// The one-band fit of a prepared target.
pub struct OneBand<'a> {
    pub settings: &'a Settings,
    pub prepared: &'a Prepared,
}

impl Fit for OneBand<'_> {
    fn problem(&self, n: usize) -> Result<Problem> {
        problem_at(self.prepared, self.settings, n)
    }

    fn build(
        &self,
        level: strategy::Level,
        start: Start,
        state: Option<GradientState>,
    ) -> Result<Box<dyn Strategy>> {
        // The gradient strategies' nuisance terms (Powell fits none).
        let nuisance = match self.settings.optimizer {
            strategy::OptimizerKind::Powell => Default::default(),
            _ => nuisance_at(self.prepared, self.settings, level.problem.n)?,
        };
        strategy::build(level, nuisance, start, state)
    }

    fn unit(&self) -> &str {
        &self.prepared.unit
    }
}

/// The smallest density step of Powell's line searches (and the flat start's density).
pub fn rho_step(s: &Settings) -> f64 {
    1e-3 / (s.kappa.max(1e-300) * s.cube_side)
}

/// What the levels are run on: the setup's products.
pub struct Run<'a> {
    pub settings: &'a Settings,
    pub fit: &'a dyn Fit,
    /// The input's checksum, recorded in every checkpoint.
    pub input_checksum: &'a str,
    /// The stars whose luminosities the fit finds.
    pub free: &'a Free,
    /// The full renders that check every sweep.
    pub backend: &'a mut dyn Backend,
    /// Where Powell's line searches run, if not on the CPU.
    pub device: Option<OpenClBackend>,
    /// When this invocation started (`--max-time` counts from it).
    pub started: Instant,
}

/// What the levels produced.
pub struct Levels {
    /// The last level's strategy (rebuilt from the checkpoint where a resume found
    /// the run finished).
    pub strategy: Box<dyn Strategy>,
    pub log: Vec<LogLine>,
    /// False where `--max-time` stopped the run.
    pub complete: bool,
    /// λ the last sweep left (0 without a prior).
    pub prior_weight: f64,
    /// The largest disagreement of a strategy's image with a full render, and
    /// whether it exceeded the bound for the renderer's precision.
    pub worst_check: f64,
    pub exceeded: bool,
}

/// Writes checkpoints of one run: between sweeps only (position 0), see `Checkpoint`.
struct Checkpoints<'a> {
    settings: &'a Settings,
    input_checksum: &'a str,
    path: std::path::PathBuf,
    /// The time earlier invocations ran (from the checkpoint resumed).
    elapsed0: f64,
    started: Instant,
    /// Whether the strategy's state passes from a finished level to the next.
    carried: bool,
    /// When the last was written.
    last: Instant,
    bands: Option<BandsRun>,
}

impl Checkpoints<'_> {
    fn write(
        &mut self,
        level: usize,
        sweep: usize,
        level_done: bool,
        density: &[f32],
        state: Option<GradientState>,
        log: &[LogLine],
    ) -> Result<()> {
        Checkpoint {
            settings: self.settings.clone(),
            input_checksum: self.input_checksum.to_string(),
            level,
            sweep,
            level_done,
            density: density.to_vec(),
            log: log.to_vec(),
            elapsed: self.elapsed0 + self.started.elapsed().as_secs_f64(),
            finished: level_done && level + 1 == self.settings.levels.len(),
            gradient: if level_done && !self.carried {
                None
            } else {
                state
            },
            bands: self.bands.clone(),
        }
        .write(&self.path)?;
        self.last = Instant::now();
        Ok(())
    }
}

/// Runs (or continues, from `resume`) the levels of `run.settings`.
pub fn run(run: Run, resume: Option<&Checkpoint>, progress: &mut dyn Progress) -> Result<Levels> {
    let Run {
        settings,
        fit,
        input_checksum,
        free,
        backend,
        mut device,
        started,
    } = run;
    let out = &settings.out;
    let last_n = *settings.levels.last().context("no levels")?;
    let (line_tol, sweep_tol, preset_sweeps) = settings.preset.tolerances();
    let max_sweeps = settings.sweeps.unwrap_or(preset_sweeps);
    let check_bound = super::render_check_bound(&backend.describe());
    let (mut worst_check, mut exceeded) = (0.0f64, false);
    // λ goes on from the last sweep the checkpoint logged, so a resume is exact.
    // None: set from the state at the first per-voxel sweep (see PRIOR_START_SHARE).
    let mut lambda: Option<f64> = match (settings.prior, settings.prior_weight) {
        (Prior::None, _) => Some(0.0),
        // The field's balance is the noise's and its own variance: λ stays 1.
        (Prior::Field, _) => Some(1.0),
        (_, Some(w)) => Some(w),
        (_, None) => resume
            .and_then(|c| c.log.iter().rev().find(|l| l.stage != "uniform-depth"))
            .filter(|l| l.prior_weight > 0.0)
            // The sweep after it used λ as an unbroken run left it (`next_prior_weight`).
            .map(next_prior_weight),
    };
    let rho_step = rho_step(settings);
    let elapsed0 = resume.map(|c| c.elapsed).unwrap_or(0.0);
    // --max-time counts this invocation only: a resume gets a fresh budget.
    let deadline = settings
        .max_time
        // A budget too long for an Instant is no deadline (not a panic).
        .and_then(|t| std::time::Duration::try_from_secs_f64(t).ok())
        .and_then(|d| started.checked_add(d));
    // The first sweep of an invocation always completes, so that a chain of short
    // `resume --max-time` runs ends even where one sweep outlasts the budget.
    let mut swept = false;
    let mut log = resume.map(|c| c.log.clone()).unwrap_or_default();
    // log.jsonl restarts from what the checkpoint knew: sweeps after it are redone.
    atomic::write_with(&out.join("log.jsonl"), |tmp| {
        let text: String = log
            .iter()
            .map(|l| serde_json::to_string(l).map(|s| s + "\n"))
            .collect::<Result<_, _>>()?;
        Ok(std::fs::write(tmp, text)?)
    })
    .with_context(|| format!("{}: cannot write", out.join("log.jsonl").display()))?;
    let (mut level, mut sweep0, mut density) = match resume {
        // The checkpoint closed a level: start the next from its densities.
        Some(c) if c.level_done => (c.level + 1, 0, Some(c.density.clone())),
        Some(c) => (c.level, c.sweep, Some(c.density.clone())),
        None => (0, 0, None),
    };
    // A strategy resumed mid-level continues from its own state; one whose state
    // passes between levels (a random field's ξ) also from a finished level's.
    let (_, carried) = strategy::state_kind(settings);
    let mut resume_state = resume
        .filter(|c| !c.level_done || carried)
        .and_then(|c| c.gradient.clone());
    let mut ckpt = Checkpoints {
        settings,
        input_checksum,
        path: out.join("checkpoint.h5"),
        elapsed0,
        started,
        carried,
        last: Instant::now(),
        bands: fit.bands(),
    };
    let elapsed = || elapsed0 + started.elapsed().as_secs_f64();
    let rules_of = |prior_weight: f64| Rules {
        prior: settings.prior,
        prior_weight,
        ..Rules::default()
    };
    let mut complete = true;
    let mut final_opt: Option<Box<dyn Strategy>> = None;
    while level < settings.levels.len() {
        let n = settings.levels[level];
        let problem = fit.problem(n)?;
        let rho = match density.take() {
            Some(d) if d.len() == n * n * n => d,
            Some(d) => {
                let prev = settings.levels[level - 1];
                let grid = crate::model::volume::Volume::new(n, n, n, problem.h)?;
                let stars: Vec<DVec3> = problem
                    .stars
                    .iter()
                    .map(|s| grid.to_grid(s.position))
                    .collect();
                upsample(&d, prev, n, settings.smooth, &stars, SMOOTH_KEEP_RADIUS)
            }
            None => vec![rho_step as f32; n * n * n],
        };
        // The uniform-depth start's pixels, then the strategy's.
        let npix = weighted_pixels(&problem) as f64;
        let mut rules = rules_of(lambda.unwrap_or(0.0));
        progress.level_start(level, n, max_sweeps);
        let mut sweep = sweep0;
        // Fitted luminosities start from these densities unless they are the flat
        // start (see `Optimizer::set_free_luminosities`).
        let fitted_start = level > 0 || sweep0 > 0 || settings.init.columns_at(level);
        // A level resumed mid-way has its uniform-depth start in its densities already.
        // The uniform-depth fit runs on the Powell optimizer (its column line searches
        // need the footprints); Powell goes on with it, the others from its densities.
        let start = if settings.init.columns_at(level) && sweep0 == 0 {
            let mut columns =
                Optimizer::new(problem.clone(), rho, settings.order, rho_step, line_tol)?;
            columns.set_rules(rules);
            for k in 0..preset_sweeps {
                let s = columns.sweep_columns();
                let line = log_line(
                    n,
                    columns.relative_rms(),
                    &s,
                    level,
                    k,
                    "uniform-depth",
                    0.0,
                    npix,
                    elapsed(),
                );
                append_log(out, &line)?;
                log.push(line.clone());
                progress.sweep(&line);
                if line.relative_change < sweep_tol {
                    break;
                }
            }
            progress.note(&format!(
                "uniform-depth fit at {n}³: relative rms {:.4e}, chi² per pixel {:.3}",
                columns.relative_rms(),
                columns.err() / npix
            ));
            Start::Columns(Box::new(columns))
        } else {
            Start::Densities(rho)
        };
        sweep0 = 0;
        let mut opt = fit.build(
            strategy::Level {
                settings,
                problem,
                final_n: last_n,
                rules,
                rho_step,
                line_tol,
            },
            start,
            resume_state.take(),
        )?;
        let npix = opt.pixels() as f64;
        if !free.is_empty() {
            opt.set_free_luminosities(free.clone(), fitted_start)?;
        }
        if lambda.is_none() {
            // A function of the densities only, so a resume finds the same λ.
            let sum = opt.prior_sum(settings.prior);
            let w = if sum > 0.0 {
                (PRIOR_START_SHARE * npix / sum).clamp(PRIOR_WEIGHT_BOUNDS.0, PRIOR_WEIGHT_BOUNDS.1)
            } else {
                PRIOR_WEIGHT_START
            };
            lambda = Some(w);
            rules.prior_weight = w;
            opt.set_rules(rules);
        }
        let mut boundary = opt.density();
        // With λ set from the data and not yet settled, a level may run up to twice
        // the preset's sweeps (not past an explicit --sweeps).
        let adaptive = !matches!(settings.prior, Prior::None | Prior::Field)
            && settings.prior_weight.is_none();
        let field = settings.prior == Prior::Field;
        // A random field's L-BFGS may run up to twice as long while it still gains.
        let sweep_cap = if (adaptive || field) && settings.sweeps.is_none() {
            2 * max_sweeps
        } else {
            max_sweeps
        };
        // A level goes on after every checkpoint it wrote (one is written only when
        // the level is not done), so a resumed level starts unsettled.
        let mut settled_now = !adaptive && !field;
        while sweep < max_sweeps || (!settled_now && sweep < sweep_cap) {
            let dl = if swept { deadline } else { None };
            swept = true;
            let s = opt.sweep(dl, device.as_mut())?;
            let mut line = log_line(
                n,
                opt.relative_rms(),
                &s,
                level,
                sweep,
                opt.stage(),
                rules.prior_weight,
                npix,
                elapsed(),
            );
            let change = line.relative_change;
            // Every sweep ends with a full render by the backend: the incremental
            // bookkeeping must agree with the renderer, not only with itself. Beyond
            // the renderer's precision the run says so and goes on: a finished fit is
            // never thrown away by a check.
            line.render_check = if s.complete {
                opt.check_against(backend)?
            } else {
                0.0
            };
            worst_check = worst_check.max(line.render_check).max(s.drift);
            if (line.render_check > check_bound || s.drift > check_bound) && !exceeded {
                exceeded = true;
                progress.note(&format!(
                    "warning: the optimizer's image differs from a full render on {} by {:.1e} (drift {:.1e}), above the {:.0e} its precision allows; the fit goes on and the volume is written",
                    backend.describe(),
                    line.render_check,
                    s.drift,
                    check_bound
                ));
            }
            if !s.complete {
                complete = false;
                progress.note("--max-time reached: stopping; `nebula3d resume` continues from the last checkpoint");
                break;
            }
            log.push(line.clone());
            append_log(out, &line)?;
            progress.sweep(&line);
            sweep += 1;
            boundary = opt.density();
            if adaptive {
                let w = next_prior_weight(&line);
                lambda = Some(w);
                if w != rules.prior_weight {
                    rules.prior_weight = w;
                    opt.set_rules(rules);
                }
            }
            // With λ still moving, a small change of Err does not end the level; λ at
            // a bound cannot move further.
            let settled = if field {
                change.abs() < sweep_tol
            } else {
                !adaptive
                    || (0.8..=1.25).contains(&line.chi2_per_pixel)
                    || rules.prior_weight <= PRIOR_WEIGHT_BOUNDS.0
                    || rules.prior_weight >= PRIOR_WEIGHT_BOUNDS.1
            };
            settled_now = settled;
            let done = (settled && (change.abs() < sweep_tol || sweep >= max_sweeps))
                || sweep >= sweep_cap;
            let stop = interrupt::requested();
            if !done
                && (stop.is_some()
                    || ckpt.last.elapsed().as_secs_f64() >= settings.checkpoint_every)
            {
                // The gradient fit's state after λ moved: a resume rebuilds it exactly.
                ckpt.write(level, sweep, false, &boundary, opt.gradient_state(), &log)?;
            }
            if let Some(signal) = stop
                && !done
            {
                progress.level_end();
                return Err(interrupt::Interrupted {
                    signal,
                    level,
                    sweep,
                }
                .into());
            }
            if done {
                break;
            }
        }
        progress.level_end();
        if !complete {
            // Keep the last sweep boundary in the checkpoint so a resume is exact
            // (an incomplete gradient sweep is back at its boundary already).
            ckpt.write(level, sweep, false, &boundary, opt.gradient_state(), &log)?;
            final_opt = Some(opt);
            break;
        }
        let check = opt.check_against(backend)?;
        worst_check = worst_check.max(check);
        exceeded |= check > check_bound;
        let nuisance_note = match opt.nuisance() {
            Some(f) => nuisance_note(&f, fit.unit()),
            None => String::new(),
        };
        progress.note(&format!(
            "level {}³ done: relative rms {:.4e}, chi² per pixel {:.3}{}{}; {} agrees with the optimizer's image to {:.1e}{}",
            n,
            opt.relative_rms(),
            opt.err() / npix,
            if rules.prior != Prior::None { format!(", prior {} weight {:.3e}", rules.prior, rules.prior_weight) } else { String::new() },
            nuisance_note,
            backend.describe(),
            check,
            if check > check_bound { format!(" (above the {check_bound:.0e} its precision allows)") } else { String::new() }
        ));
        let dens = opt.density();
        // A state that passes between levels goes on (the next level starts a fresh
        // L-BFGS memory).
        let carry = opt
            .gradient_state()
            .filter(|_| carried)
            .map(|g| GradientState {
                x: g.x,
                memory: Default::default(),
            });
        ckpt.write(level, sweep, true, &dens, carry.clone(), &log)?;
        resume_state = carry;
        // After the last level only the outputs remain: write them rather than stop.
        if let Some(signal) = interrupt::requested()
            && level + 1 < settings.levels.len()
        {
            let (level, sweep) = (level + 1, 0);
            return Err(interrupt::Interrupted {
                signal,
                level,
                sweep,
            }
            .into());
        }
        density = Some(dens);
        level += 1;
        final_opt = Some(opt);
    }
    let strategy = match final_opt {
        Some(o) => o,
        None => {
            // Resumed from a finished checkpoint: rebuild the final level's state.
            let n = last_n;
            let d = density.context("checkpoint has no densities")?;
            let mut o = fit.build(
                strategy::Level {
                    settings,
                    problem: fit.problem(n)?,
                    final_n: last_n,
                    rules: rules_of(lambda.unwrap_or(0.0)),
                    rho_step,
                    line_tol,
                },
                Start::Densities(d),
                // A finished gradient level keeps no state (its densities are it).
                resume_state.take().filter(|_| carried),
            )?;
            if !free.is_empty() {
                o.set_free_luminosities(free.clone(), true)?;
            }
            o
        }
    };
    Ok(Levels {
        strategy,
        log,
        complete,
        prior_weight: lambda.unwrap_or(0.0),
        worst_check,
        exceeded,
    })
}

/// ", sky plane a + b x + c y (unit), central star flux F" for a level's line.
fn nuisance_note(f: &NuisanceFit, unit: &str) -> String {
    let mut s = String::new();
    if let Some([a, b, c]) = f.sky {
        s += &format!(", residual sky {a:.4e} {b:+.3e} x {c:+.3e} y ({unit}; x, y in cube sides)");
    }
    if let Some(flux) = f.star_flux {
        s += &format!(", central star flux {flux:.4e} ({unit} x pixels)");
    }
    s
}

/// The log line of a finished sweep (its render check is filled in by the caller).
#[allow(clippy::too_many_arguments)]
fn log_line(
    n: usize,
    relative_rms: f64,
    s: &SweepStats,
    level: usize,
    sweep: usize,
    stage: &str,
    prior_weight: f64,
    npix: f64,
    elapsed: f64,
) -> LogLine {
    LogLine {
        level,
        n,
        sweep,
        err: s.err_after,
        relative_rms,
        relative_change: if s.err_before > 0.0 {
            (s.err_before - s.err_after) / s.err_before
        } else {
            0.0
        },
        drift: s.drift,
        render_check: 0.0,
        evaluations: s.evaluations,
        seconds: s.seconds,
        elapsed,
        stage: stage.into(),
        chi2_per_pixel: s.err_after / npix,
        prior_weight,
        kept_lower: s.kept_lower,
        at_ceiling: s.at_ceiling,
    }
}

fn append_log(out: &Path, line: &LogLine) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(out.join("log.jsonl"))
        .with_context(|| format!("{}: cannot write log.jsonl", out.display()))?;
    // One write of the whole line, unbuffered, so a failure is seen here.
    f.write_all(format!("{}\n", serde_json::to_string(line)?).as_bytes())
        .with_context(|| format!("{}: cannot write", out.join("log.jsonl").display()))?;
    Ok(())
}
