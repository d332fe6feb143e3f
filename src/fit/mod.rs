//! Reconstruct: prepare the frame, then fit the density level by level (the paper's
//! multiresolution schedule), checkpointing into HDF5 so a run survives crashes and
//! batch-queue pre-emption, and write the volume, views and a report figure.

pub mod bands;
pub mod calibration;
pub mod checkpoint;
pub mod field;
pub mod figure;
pub mod gradient;
pub mod interrupt;
pub mod lbfgs;
pub mod linesearch;
pub mod luminosity;
pub mod objective;
pub mod optimize;
pub mod prior;
pub mod quality;
pub mod report;
pub mod settings;
pub mod strategy;
pub mod uncertainty;
pub mod upsample;

use crate::fit::gradient::{Gradient, GradientState};
use crate::fit::objective::Nuisance;
use crate::fit::optimize::{Optimizer, Prior, Problem, Rules, SweepStats, brightness_bound};
use crate::fit::strategy::{NuisanceFit, OptimizerKind, Powell, Strategy};
use crate::fit::upsample::upsample;
use crate::io::atomic;
use crate::io::volume::{Provenance, VolumeFile};
use crate::model::scene::{Camera, Scene, Star, ViewSpec};
use crate::prepare::{Prepared, checksum, prepare};
use crate::render::{Backend, BackendChoice, Image, Precision, open_backend};
use anyhow::{Context, Result, anyhow, bail};
pub use checkpoint::{CHECKPOINT_FORMAT, Checkpoint, LogLine};
use glam::DVec3;
pub use settings::{Init, Preset, SMOOTH_KEEP_RADIUS, Settings, level_sizes, level_sizes_from};
use std::path::Path;
use std::time::Instant;

/// Progress and messages, passed in so the stage knows nothing of the terminal.
pub trait Progress {
    fn level_start(&mut self, level: usize, n: usize, max_sweeps: usize);
    fn sweep(&mut self, line: &LogLine);
    fn level_end(&mut self);
    fn note(&mut self, msg: &str);
}

/// No output (tests, --quiet).
pub struct Silent;

impl Progress for Silent {
    fn level_start(&mut self, _: usize, _: usize, _: usize) {}
    fn sweep(&mut self, _: &LogLine) {}
    fn level_end(&mut self) {}
    fn note(&mut self, _: &str) {}
}

/// What a finished (or time-limited) run produced.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub volume_file: VolumeFile,
    pub front: Image,
    pub relative_rms: f64,
    pub luminosity_scale: f64,
    pub complete: bool,
    pub log: Vec<LogLine>,
    /// The luminosity used and how it was found.
    pub luminosity: f64,
    pub luminosity_route: luminosity::Route,
    /// Every star (the primary first) at the luminosity the fit ended with, and how
    /// that luminosity was set.
    pub stars: Vec<(Star, String)>,
    /// The largest disagreement of the optimizer's image with a full render, and
    /// whether it exceeded the bound for the renderer's precision (the volume is
    /// written either way).
    pub render_check: f64,
    pub render_check_exceeded: bool,
    /// Whether the fit explains its target to within the noise (src/fit/quality.rs).
    pub quality: quality::Quality,
}

/// Bound on |optimizer image − full render| / |full render| for the renderer's
/// precision: float64 (CPU, or OpenCL with doubles) agrees to rounding; a float32
/// render of optical depths up to the ceiling loses about 1e-4 in exp(-tau).
pub fn render_check_bound(backend: &str) -> f64 {
    if backend.contains("float32") {
        1e-3
    } else {
        1e-5
    }
}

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
pub(crate) fn adapt_prior_weight(lambda: f64, chi2_per_pixel: f64) -> f64 {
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
    if line.stage == "gradient" && line.relative_change.abs() >= gradient::ADAPT_BELOW {
        line.prior_weight
    } else {
        adapt_prior_weight(line.prior_weight, line.chi2_per_pixel)
    }
}

fn weighted_pixels(p: &Problem) -> usize {
    p.weight.iter().filter(|&&w| w > 0.0).count().max(1)
}

/// The stars in length units, the primary first: the crop centre is the box centre,
/// each star in the box's mid-plane (z = 0) at its offset from the crop centre (a
/// star beyond the crop lights the box from outside it: the renderer and the fit
/// take stars anywhere).
fn star_positions(p: &Prepared, side: f64) -> Vec<DVec3> {
    let f = side / p.fine.side as f64;
    p.star_offsets_fine()
        .into_iter()
        .map(|(ox, oy)| DVec3::new(ox * f, oy * f, 0.0))
        .collect()
}

/// The stars of a run: positions from prepare, luminosities from the settings (the
/// fitted ones start at the primary's).
fn stars_of(p: &Prepared, s: &Settings) -> Result<Vec<Star>> {
    let pos = star_positions(p, s.cube_side);
    if !s.star_luminosities.is_empty() && s.star_luminosities.len() != pos.len() {
        bail!(
            "internal: {} luminosity specs for {} stars",
            s.star_luminosities.len(),
            pos.len()
        );
    }
    let (lums, _) = luminosity::star_luminosities(&s.star_luminosities, s.star_luminosity)?;
    pos.iter()
        .enumerate()
        .map(|(k, &x)| Star::new(x, lums.get(k).copied().unwrap_or(s.star_luminosity)))
        .collect()
}

/// The stars whose luminosities the fit finds. Prepare masks the stars' own light,
/// so the dust's light alone fits them (no point images).
fn free_of(s: &Settings) -> Result<luminosity::Free> {
    let (_, groups) = luminosity::star_luminosities(&s.star_luminosities, s.star_luminosity)?;
    Ok(luminosity::Free {
        groups,
        points: vec![],
    })
}

/// The fitting problem of level `n`: the prepared target resampled, masked pixels filled.
pub fn problem_at(p: &Prepared, s: &Settings, n: usize) -> Result<Problem> {
    let (img, _) = p.at_resolution(n)?;
    let stars = stars_of(p, s)?;
    let mut target: Vec<f64> = img.value.iter().map(|&v| v as f64).collect();
    let mut weight: Vec<f64> = img.weight().iter().map(|&w| w as f64).collect();
    if s.masked_weight > 0.0 {
        fill_masked(&mut target, &mut weight, n, s.masked_weight);
    }
    Ok(Problem {
        n,
        h: s.cube_side / n as f64,
        dust: s.dust()?,
        stars,
        target,
        weight,
    })
}

/// Fills masked pixels (weight 0) from their neighbours, ring by ring inward (the
/// mean of the 8 neighbours already known), and gives them `fraction` of the median
/// weight: a weak prior that keeps masked columns from staying empty, as the paper's
/// hand-retouched inputs did, without letting guesses compete with measurements.
pub fn fill_masked(target: &mut [f64], weight: &mut [f64], n: usize, fraction: f64) {
    let mut known: Vec<bool> = weight.iter().map(|&w| w > 0.0).collect();
    if known.iter().all(|&k| k) || !known.iter().any(|&k| k) {
        return;
    }
    let mut valid: Vec<f64> = weight.iter().copied().filter(|&w| w > 0.0).collect();
    let mid = valid.len() / 2;
    let median = *valid.select_nth_unstable_by(mid, f64::total_cmp).1;
    let filled_weight = fraction * median;
    loop {
        let mut newly = vec![];
        for y in 0..n {
            for x in 0..n {
                let i = y * n + x;
                if known[i] {
                    continue;
                }
                let (mut s, mut c) = (0.0, 0);
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if (dx, dy) != (0, 0)
                            && xx >= 0
                            && yy >= 0
                            && xx < n as i64
                            && yy < n as i64
                        {
                            let j = yy as usize * n + xx as usize;
                            if known[j] {
                                s += target[j];
                                c += 1;
                            }
                        }
                    }
                }
                if c > 0 {
                    newly.push((i, s / c as f64));
                }
            }
        }
        if newly.is_empty() {
            break;
        }
        for (i, v) in newly {
            target[i] = v;
            weight[i] = filled_weight;
            known[i] = true;
        }
    }
}

/// Where a target is out of any dust's reach with this star: the brightest possible
/// pixel is bounded (see `brightness_bound`); `Some((share, factor))` when the target
/// exceeds it by 3 sigma in more than 1% of its weighted pixels, with that share and
/// the factor on the luminosity that would reach 99% of them (at least 1).
pub(crate) fn unreachable(problem: &Problem) -> Result<Option<(f64, f64)>> {
    let bound = brightness_bound(problem)?;
    let mut ratios = vec![];
    let mut valid = 0usize;
    for ((t, w), b) in problem.target.iter().zip(&problem.weight).zip(&bound) {
        if *w <= 0.0 {
            continue;
        }
        valid += 1;
        let sigma = 1.0 / w.sqrt();
        if *t > b + 3.0 * sigma {
            ratios.push((t - 3.0 * sigma) / b.max(1e-300));
        }
    }
    if valid > 0 && ratios.len() as f64 > 0.01 * valid as f64 {
        ratios.sort_by(f64::total_cmp);
        let factor = ratios[(ratios.len() as f64 * 0.99) as usize].max(1.0);
        return Ok(Some((ratios.len() as f64 / valid as f64, factor)));
    }
    Ok(None)
}

/// Refuses a target that no dust can reach with this star (`unreachable`), with the
/// luminosity that would be needed.
fn check_reachable(problem: &Problem, unit: &str) -> Result<()> {
    if let Some((share, factor)) = unreachable(problem)? {
        let need = problem.star().luminosity * factor;
        return Err(crate::error::refused(anyhow!(
            "the star is too faint to light this image: {:.1}% of the pixels are brighter than any dust \
             lit by a star of luminosity {:e} can be (in {unit}); a luminosity of at least {need:.3e} \
             would fit (--star-luminosity {need:.3e})",
            100.0 * share,
            problem.star().luminosity
        )));
    }
    Ok(())
}

/// Where the line searches run: OpenCL for `--backend opencl`, and for `auto` when the
/// device is a GPU (on a CPU OpenCL driver the Rust optimizer is as fast and uses no
/// driver); float64 where the device has it.
fn optimizer_device(s: &Settings) -> Result<Option<crate::render::opencl::OpenClBackend>> {
    use crate::render::opencl::OpenClBackend;
    let open = || {
        OpenClBackend::new(s.device, Precision::F64)
            .or_else(|_| OpenClBackend::new(s.device, Precision::F32))
    };
    match s.backend.as_str() {
        "opencl" => Ok(Some(open()?)),
        "auto" => Ok(open().ok().filter(|d| d.info().kind == "GPU")),
        _ => Ok(None),
    }
}

fn open(s: &Settings) -> Result<Box<dyn Backend>> {
    let choice: BackendChoice = s.backend.parse().map_err(|e: String| anyhow!(e))?;
    Ok(open_backend(choice, s.device, Precision::F32)?.0)
}

/// Runs (or continues, from `resume`) a reconstruction; writes everything into
/// `settings.out`.
pub fn run(
    settings: &Settings,
    resume: Option<Checkpoint>,
    progress: &mut dyn Progress,
) -> Result<Outcome> {
    let t_start = Instant::now();
    // Before anything is read or written (the command line refuses it first).
    if settings.prior == Prior::Field && settings.optimizer != OptimizerKind::Gradient {
        return Err(crate::error::refused(anyhow!(
            "--prior field is fitted by the gradient strategy only (--optimizer gradient)"
        )));
    }
    let out = &settings.out;
    let sum = checksum(&settings.input)?;
    if let Some(c) = &resume
        && c.input_checksum != sum
    {
        bail!(
            "{}: the input changed since the checkpoint was written ({} now, {} then); refusing to resume",
            settings.input.display(),
            sum,
            c.input_checksum
        );
    }
    let prepared = prepare(&settings.input, &settings.prepare_options()?)?;
    progress.note(&prepared.star_note);
    progress.note(&prepared.noise.note());
    let with_distance = luminosity::with_distance(settings, &prepared)?;
    let settings = &with_distance;
    let last_n = *settings.levels.last().context("no levels")?;
    let (lum, route, lum_note) = {
        let mut unit = settings.clone();
        unit.star_luminosity = 1.0;
        luminosity::resolve(settings, &prepared, &problem_at(&prepared, &unit, last_n)?)?
    };
    if !lum_note.is_empty() {
        progress.note(&lum_note);
    } else if settings.luminosity_default {
        progress.note(
            "star luminosity 1 (the default; --star-luminosity sets it, in image units x length^2)",
        );
    }
    let (others, counts_notes) = luminosity::counts_of_others(settings, &prepared)?;
    for n in &counts_notes {
        progress.note(n);
    }
    let routes_specs = settings.star_luminosities.clone();
    let resolved = Settings {
        star_luminosity: lum,
        star_luminosities: others,
        ..settings.clone()
    };
    let settings = &resolved;
    let free = free_of(settings)?;
    let start_stars = stars_of(&prepared, settings)?;
    let routes = luminosity::star_routes(
        &routes_specs,
        start_stars.len(),
        &luminosity::route_words(&route),
    );
    if start_stars.len() > 1 {
        let list: Vec<String> = start_stars
            .iter()
            .zip(&routes)
            .enumerate()
            .map(|(k, (s, r))| {
                format!(
                    "star {} at ({:.4}, {:.4}) {}: luminosity {:.4e}{}, {r}",
                    k + 1,
                    s.position.x,
                    s.position.y,
                    settings.length_unit,
                    s.luminosity,
                    if free.groups.iter().flatten().any(|e| e.0 == k) {
                        " to start"
                    } else {
                        ""
                    }
                )
            })
            .collect();
        progress.note(&format!("{} stars: {}", start_stars.len(), list.join("; ")));
        if !free.is_empty() {
            progress.note(concat!(
                "warning: fitted luminosities come from the dust's light alone (prepare masks ",
                "the stars' own light): a brighter star lighting less dust looks much the same, ",
                "so they are poorly determined; give them (--star-luminosity) or tie them ",
                "(--star-dmag) where you can"
            ));
        }
    }
    let final_problem = problem_at(&prepared, settings, last_n)?;
    check_reachable(&final_problem, &prepared.unit).map_err(|e| match route {
        // A luminosity the data gave that cannot light the image: say where it came
        // from (a processed photograph's counts are not photometry).
        luminosity::Route::StarCounts { .. } | luminosity::Route::Magnitude { .. } => {
            crate::error::refused(anyhow!("{e:#} (the luminosity came from {lum_note})"))
        }
        _ => e,
    })?;
    std::fs::create_dir_all(out)
        .with_context(|| format!("{}: cannot create the folder", out.display()))?;
    crate::prepare::write_outputs(&prepared, out)?;
    let mut backend = open(settings)?;
    let gradient_fit = settings.optimizer == OptimizerKind::Gradient;
    // The Powell line searches run on an OpenCL device where one is chosen; the
    // gradient fit runs on the CPU (rayon).
    let mut device_opt = if gradient_fit {
        None
    } else {
        optimizer_device(settings)?
    };
    if start_stars.len() > 1 && device_opt.is_some() {
        // kernels/optimize.cl keeps one star's optical depths per voxel.
        device_opt = None;
        progress.note(&format!(
            "{} stars: the Powell line searches run on the CPU (the OpenCL kernel takes one star)",
            start_stars.len()
        ));
    }
    progress.note(&format!(
        "{} optimizer on {}; full re-renders on {}",
        settings.optimizer,
        device_opt
            .as_ref()
            .map(|d| d.describe())
            .unwrap_or_else(|| format!("the CPU ({} threads)", rayon::current_num_threads())),
        backend.describe()
    ));

    let (line_tol, sweep_tol, preset_sweeps) = settings.preset.tolerances();
    let max_sweeps = settings.sweeps.unwrap_or(preset_sweeps);
    let check_bound = render_check_bound(&backend.describe());
    let (mut worst_check, mut exceeded) = (0.0f64, false);
    // λ goes on from the last sweep the checkpoint logged, so a resume is exact.
    // None: set from the state at the first per-voxel sweep (see PRIOR_START_SHARE).
    let mut lambda: Option<f64> = match (settings.prior, settings.prior_weight) {
        (Prior::None, _) => Some(0.0),
        // The field's balance is the noise's and its own variance: λ stays 1.
        (Prior::Field, _) => Some(1.0),
        (_, Some(w)) => Some(w),
        (_, None) => resume
            .as_ref()
            .and_then(|c| c.log.iter().rev().find(|l| l.stage != "uniform-depth"))
            .filter(|l| l.prior_weight > 0.0)
            // The sweep after it used λ as an unbroken run left it (`next_prior_weight`).
            .map(next_prior_weight),
    };
    let rho_step = 1e-3 / (settings.kappa.max(1e-300) * settings.cube_side);
    let elapsed0 = resume.as_ref().map(|c| c.elapsed).unwrap_or(0.0);
    // --max-time counts this invocation only: a resume gets a fresh budget.
    let deadline = settings
        .max_time
        // A budget too long for an Instant is no deadline (not a panic).
        .and_then(|t| std::time::Duration::try_from_secs_f64(t).ok())
        .and_then(|d| t_start.checked_add(d));
    // The first sweep of an invocation always completes, so that a chain of short
    // `resume --max-time` runs ends even where one sweep outlasts the budget.
    let mut swept = false;
    let mut log = resume.as_ref().map(|c| c.log.clone()).unwrap_or_default();
    // log.jsonl restarts from what the checkpoint knew: sweeps after it are redone.
    atomic::write_with(&out.join("log.jsonl"), |tmp| {
        let text: String = log
            .iter()
            .map(|l| serde_json::to_string(l).map(|s| s + "\n"))
            .collect::<Result<_, _>>()?;
        Ok(std::fs::write(tmp, text)?)
    })
    .with_context(|| format!("{}: cannot write", out.join("log.jsonl").display()))?;
    let (mut level, mut sweep0, mut density) = match &resume {
        // The checkpoint closed a level: start the next from its densities.
        Some(c) if c.level_done => (c.level + 1, 0, Some(c.density.clone())),
        Some(c) => (c.level, c.sweep, Some(c.density.clone())),
        None => (0, 0, None),
    };
    // A gradient fit resumed mid-level continues from its own state; a random-field
    // fit's state also carries a finished level's ξ on to the next.
    let field = settings.prior == Prior::Field;
    let mut resume_state = resume
        .as_ref()
        .filter(|c| !c.level_done || field)
        .and_then(|c| c.gradient.clone());
    let ckpt_path = out.join("checkpoint.h5");
    // Checkpoints are taken between sweeps only (position 0), see `Checkpoint`.
    let checkpoint = |level: usize,
                      sweep: usize,
                      level_done: bool,
                      density: &[f32],
                      gradient: Option<GradientState>,
                      log: &[LogLine]| {
        Checkpoint {
            settings: settings.clone(),
            input_checksum: sum.clone(),
            level,
            sweep,
            level_done,
            density: density.to_vec(),
            log: log.to_vec(),
            elapsed: elapsed0 + t_start.elapsed().as_secs_f64(),
            finished: level_done && level + 1 == settings.levels.len(),
            gradient: if level_done && !field { None } else { gradient },
        }
        .write(&ckpt_path)
    };
    let mut last_ckpt = Instant::now();
    let mut complete = true;
    let mut final_opt: Option<Box<dyn Strategy>> = None;
    while level < settings.levels.len() {
        let n = settings.levels[level];
        let problem = problem_at(&prepared, settings, n)?;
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
        let npix = weighted_pixels(&problem) as f64;
        let mut rules = Rules {
            prior: settings.prior,
            prior_weight: lambda.unwrap_or(0.0),
            ..Rules::default()
        };
        progress.level_start(level, n, max_sweeps);
        let mut sweep = sweep0;
        // The uniform-depth fit runs on the Powell optimizer (its column line
        // searches need the footprints); a gradient fit starts from its densities.
        let mut powell = None;
        // Fitted luminosities start from these densities unless they are the flat
        // start (see `Optimizer::set_free_luminosities`).
        let fitted_start = level > 0 || sweep0 > 0 || settings.init.columns_at(level);
        // A level resumed mid-way has its uniform-depth start in its densities already.
        let rho = if settings.init.columns_at(level) && sweep0 == 0 {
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
                    elapsed0 + t_start.elapsed().as_secs_f64(),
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
            let rho = columns.rho.clone();
            powell = Some(columns);
            rho
        } else {
            rho
        };
        sweep0 = 0;
        let mut opt: Box<dyn Strategy> = match settings.optimizer {
            OptimizerKind::Powell => {
                let o = match powell {
                    Some(o) => o,
                    None => Optimizer::new(problem, rho, settings.order, rho_step, line_tol)?,
                };
                let mut p = Powell(o);
                p.set_rules(rules);
                Box::new(p)
            }
            OptimizerKind::Gradient if field => Box::new(field::Field::new(
                problem,
                &rho,
                field::Spectrum::new(n, last_n, &settings.field)?,
                settings.fit_illumination,
                nuisance_at(&prepared, settings, n)?,
                rules,
                resume_state.take(),
            )?),
            OptimizerKind::Gradient => {
                let nuisance = nuisance_at(&prepared, settings, n)?;
                Box::new(Gradient::new(
                    problem,
                    &rho,
                    settings.fit_illumination,
                    nuisance,
                    rules,
                    resume_state.take(),
                )?)
            }
        };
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
            let s = opt.sweep(dl, device_opt.as_mut())?;
            let mut line = log_line(
                n,
                opt.relative_rms(),
                &s,
                level,
                sweep,
                opt.stage(),
                rules.prior_weight,
                npix,
                elapsed0 + t_start.elapsed().as_secs_f64(),
            );
            let change = line.relative_change;
            // Every sweep ends with a full render by the backend: the incremental
            // bookkeeping must agree with the renderer, not only with itself. Beyond
            // the renderer's precision the run says so and goes on: a finished fit is
            // never thrown away by a check.
            line.render_check = if s.complete {
                opt.check_against(backend.as_mut())?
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
                    || last_ckpt.elapsed().as_secs_f64() >= settings.checkpoint_every)
            {
                // The gradient fit's state after λ moved: a resume rebuilds it exactly.
                checkpoint(level, sweep, false, &boundary, opt.gradient_state(), &log)?;
                last_ckpt = Instant::now();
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
            checkpoint(level, sweep, false, &boundary, opt.gradient_state(), &log)?;
            final_opt = Some(opt);
            break;
        }
        let check = opt.check_against(backend.as_mut())?;
        worst_check = worst_check.max(check);
        exceeded |= check > check_bound;
        let nuisance_note = match opt.nuisance() {
            Some(f) => nuisance_note(&f, &prepared.unit),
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
        // A random field passes its ξ on (the next level starts a fresh memory).
        let carry = opt
            .gradient_state()
            .filter(|_| field)
            .map(|g| GradientState {
                x: g.x,
                memory: Default::default(),
            });
        checkpoint(level, sweep, true, &dens, carry.clone(), &log)?;
        resume_state = carry;
        last_ckpt = Instant::now();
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
    let opt: Box<dyn Strategy> = match final_opt {
        Some(o) => o,
        None => {
            // Resumed from a finished checkpoint: rebuild the final level's state.
            let n = last_n;
            let d = density.context("checkpoint has no densities")?;
            let problem = problem_at(&prepared, settings, n)?;
            let rules = Rules {
                prior: settings.prior,
                prior_weight: lambda.unwrap_or(0.0),
                ..Rules::default()
            };
            let mut o: Box<dyn Strategy> = match settings.optimizer {
                OptimizerKind::Powell => Box::new(Powell(Optimizer::new(
                    problem,
                    d,
                    settings.order,
                    rho_step,
                    line_tol,
                )?)),
                OptimizerKind::Gradient if field => Box::new(field::Field::new(
                    problem,
                    &d,
                    field::Spectrum::new(n, last_n, &settings.field)?,
                    settings.fit_illumination,
                    nuisance_at(&prepared, settings, n)?,
                    rules,
                    resume_state.take(),
                )?),
                OptimizerKind::Gradient => Box::new(Gradient::new(
                    problem,
                    &d,
                    settings.fit_illumination,
                    nuisance_at(&prepared, settings, n)?,
                    rules,
                    None,
                )?),
            };
            if !free.is_empty() {
                o.set_free_luminosities(free.clone(), true)?;
            }
            o
        }
    };
    let mut o = finish(
        settings,
        &prepared,
        opt.as_ref(),
        backend.as_mut(),
        &sum,
        log,
        complete,
        &routes,
    )?;
    progress.note(&luminosity::physical_note(&o.volume_file));
    o.stars = opt.problem().stars.iter().copied().zip(routes).collect();
    if o.stars.len() > 1 || !free.is_empty() {
        let list: Vec<String> = o
            .stars
            .iter()
            .enumerate()
            .map(|(k, (s, r))| format!("star {}: luminosity {:.4e} ({r})", k + 1, s.luminosity))
            .collect();
        progress.note(&list.join("; "));
    }
    o.luminosity = opt.problem().star().luminosity;
    o.luminosity_route = route;
    o.render_check = worst_check;
    o.render_check_exceeded = exceeded;
    let knobs = uncertainty::Knobs {
        order: settings.order,
        rho_step,
        line_tol,
        prior: settings.prior,
        prior_weight: lambda.unwrap_or(0.0),
        preset_sweeps,
        // With the field the members are posterior samples refitted from its θ.
        field: match opt.gradient_state().filter(|_| field) {
            Some(state) => Some(uncertainty::FieldKnobs {
                hyper: settings.field,
                illumination: settings.fit_illumination,
                nuisance: nuisance_at(&prepared, settings, opt.n())?,
                state,
            }),
            None => None,
        },
    };
    let mode = if complete {
        settings.uncertainty
    } else {
        uncertainty::Mode::Off
    };
    let seed = u64::from_str_radix(sum.get(..16).unwrap_or("0"), 16).unwrap_or(0);
    let ens = uncertainty::estimate(
        mode,
        opt.problem(),
        &opt.density(),
        &knobs,
        seed,
        backend.as_mut(),
        &o.volume_file,
    )?;
    if let Some(e) = &ens {
        e.write(out, &o.volume_file)?;
        progress.note(&format!(
            "uncertainty ({mode}): {} members of {} sweep{} in {:.1} s; /density_{{lo,hi,std,median,lo95,hi95}} in volume.h5 and as FITS beside it; κ·M 68% interval {:.4e} to {:.4e}",
            e.members, e.sweeps, if e.sweeps == 1 { "" } else { "s" }, e.seconds, e.extinction_area_interval.0, e.extinction_area_interval.1
        ));
    }
    report::write_all(
        out,
        settings,
        &prepared,
        opt.problem(),
        &o,
        ens.as_ref(),
        backend.as_mut(),
    )?;
    Ok(o)
}

/// The nuisance terms of level `n`: the sky plane where asked for, and the central
/// star's PSF where asked for (or, with `auto`, where prepare left its light in the
/// target).
fn nuisance_at(p: &Prepared, s: &Settings, n: usize) -> Result<Nuisance> {
    use settings::Switch;
    let star = match s.fit_star_flux {
        Switch::On => true,
        Switch::Off => false,
        Switch::Auto => p.central.is_some_and(|c| c.left_in_target),
    };
    let star_psf = if star {
        Some(p.central_psf_at(n)?.ok_or_else(|| {
            anyhow!(
                "--fit-star-flux on: prepare has no model of the central star to fit (its \
                 PSF and position); use --fit-star-flux off"
            )
        })?)
    } else {
        None
    };
    Ok(Nuisance {
        sky: s.fit_sky == Switch::On,
        star_psf,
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

#[allow(clippy::too_many_arguments)]
fn finish(
    settings: &Settings,
    prepared: &Prepared,
    opt: &dyn Strategy,
    backend: &mut dyn Backend,
    sum: &str,
    log: Vec<LogLine>,
    complete: bool,
    routes: &[String],
) -> Result<Outcome> {
    let out = &settings.out;
    let vol = opt.volume();
    let n = vol.nx;
    let wcs = prepared.at_resolution(n)?.1;
    let mut vf = VolumeFile {
        volume: vol,
        length_unit: settings.length_unit.clone(),
        dust: settings.dust()?,
        // Star 0 here; every star below (`set_stars`).
        star_position: opt.problem().star().position,
        star_luminosity: opt.problem().star().luminosity,
        image_unit: prepared.unit.clone(),
        star_teff: settings.teff,
        provenance: Provenance {
            program_version: crate::version_string(),
            input_file: settings.input.display().to_string(),
            input_checksum: sum.to_string(),
            wcs: wcs.as_ref().map(|w| w.to_text()).unwrap_or_default(),
            optimizer_settings: serde_json::to_string(settings)?,
            final_error: opt.err(),
            ..Default::default()
        },
        bands: vec![],
        calibration: Default::default(),
        frame_pixel: None,
        stars: vec![],
    };
    luminosity::stamp(&mut vf, settings, prepared);
    let p = opt.problem();
    if p.stars.len() > 1 {
        let how = |k: usize| {
            let placed = if k == 0 {
                "the crop's centre star".to_string()
            } else {
                format!("star {} placed from its frame position", k + 1)
            };
            format!(
                "{placed}; luminosity {}",
                routes.get(k).map(String::as_str).unwrap_or("given")
            )
        };
        vf.set_stars(
            p.stars
                .iter()
                .enumerate()
                .map(|(k, s)| crate::io::volume::StarRecord {
                    position: s.position,
                    luminosity: s.luminosity,
                    // The run's --teff is the primary's; the others' are unknown.
                    teff: if k == 0 { settings.teff } else { None },
                    origin: how(k),
                })
                .collect(),
        )?;
    }
    vf.write(&out.join("volume.h5"))?;
    let stars = vf.scene_stars()?;
    let scene = Scene::new(&vf.volume, vf.dust, &stars)?;
    let front_cam = Camera::new(ViewSpec::Front, &vf.volume, None, Some(1))?;
    let front = backend.render(&scene, &front_cam)?;
    let header = crate::io::headers::image_header(
        &vf,
        &stars[0],
        &front_cam,
        &out.join("volume.h5"),
        &backend.describe(),
    );
    crate::io::output::write_fits(&out.join("front.fits"), &[&front], &header)?;
    let masked = report::masked_pixels(prepared, n)?;
    let h = opt.problem().h;
    let star = opt.problem().star().position;
    let quality = quality::assess(
        opt.problem(),
        &front,
        &masked,
        report::masked_share(prepared),
        opt.relative_rms(),
        vf.volume.max_density() == 0.0,
        (
            star.x / h + n as f64 / 2.0 - 0.5,
            star.y / h + n as f64 / 2.0 - 0.5,
        ),
        report::optical_depths(&vf.volume, vf.dust.kappa).0,
        log.last().map(|l| l.at_ceiling).unwrap_or(0),
        &vf.volume,
    );
    // The luminosity that would fit these densities best (the image is linear in L).
    let (mut ti, mut ii) = (0.0, 0.0);
    for ((t, w), i) in opt
        .problem()
        .target
        .iter()
        .zip(&opt.problem().weight)
        .zip(&front.data)
    {
        ti += w * t * *i as f64;
        ii += w * (*i as f64) * (*i as f64);
    }
    let scale = if ii > 0.0 { ti / ii } else { 1.0 };
    Ok(Outcome {
        relative_rms: opt.relative_rms(),
        volume_file: vf,
        front,
        luminosity_scale: scale,
        complete,
        log,
        luminosity: opt.problem().star().luminosity,
        luminosity_route: luminosity::Route::Given,
        stars: vec![],
        render_check: 0.0,
        render_check_exceeded: false,
        quality,
    })
}
