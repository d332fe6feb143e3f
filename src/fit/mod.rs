//! Reconstruct: prepare the frame, then fit the density level by level (the paper's
//! multiresolution schedule), checkpointing into HDF5 so a run survives crashes and
//! batch-queue pre-emption, and write the volume, views and a report figure.

pub mod bands;
pub mod calibration;
pub mod checkpoint;
pub mod driver;
pub mod field;
pub mod figure;
pub mod gradient;
pub mod interrupt;
pub mod lbfgs;
pub mod linesearch;
pub mod luminosity;
pub mod newton;
pub mod objective;
pub mod optimize;
pub mod prior;
pub mod quality;
pub mod report;
pub mod settings;
pub mod strategy;
pub mod uncertainty;
pub mod upsample;

use crate::fit::objective::Nuisance;
use crate::fit::optimize::{Prior, Problem, brightness_bound};
use crate::fit::strategy::{OptimizerKind, Strategy};
use crate::io::volume::{Provenance, VolumeFile};
use crate::model::scene::{Camera, Scene, Star, ViewSpec};
use crate::prepare::{Prepared, checksum, prepare};
use crate::render::{Backend, BackendChoice, Image, Precision, open_backend};
use anyhow::{Context, Result, anyhow, bail};
pub use checkpoint::{BandsRun, CHECKPOINT_FORMAT, Checkpoint, LogLine};
pub use driver::{PRIOR_START_SHARE, PRIOR_WEIGHT_BOUNDS, PRIOR_WEIGHT_START};
use glam::DVec3;
pub use settings::{Init, Preset, SMOOTH_KEEP_RADIUS, Settings, level_sizes, level_sizes_from};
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
/// `settings.out`: the setup (the target prepared, the luminosity found, the outputs'
/// folder and the renderer), the levels (`driver`), then the outputs.
pub fn run(
    settings: &Settings,
    resume: Option<Checkpoint>,
    progress: &mut dyn Progress,
) -> Result<Outcome> {
    let started = Instant::now();
    let mut setup = setup(settings, resume.as_ref(), progress)?;
    let levels = driver::run(
        driver::Run {
            settings: &setup.settings,
            fit: &driver::OneBand {
                settings: &setup.settings,
                prepared: &setup.prepared,
            },
            input_checksum: &setup.sum,
            free: &setup.free,
            backend: setup.backend.as_mut(),
            device: setup.device.take(),
            started,
        },
        resume.as_ref(),
        progress,
    )?;
    outputs(&mut setup, levels, progress)
}

/// What the levels and the outputs are run on.
struct Setup {
    /// The run's settings with the luminosities resolved.
    settings: Settings,
    prepared: Prepared,
    /// The input's checksum.
    sum: String,
    route: luminosity::Route,
    /// How each star's luminosity was set.
    routes: Vec<String>,
    free: luminosity::Free,
    backend: Box<dyn Backend>,
    /// Where Powell's line searches run, if not on the CPU.
    device: Option<crate::render::opencl::OpenClBackend>,
}

/// Everything before the levels: refusals before anything is written, the target
/// prepared, the stars and their luminosities, the outputs' folder with prepare's
/// outputs, the renderer and the line searches' device.
fn setup(
    settings: &Settings,
    resume: Option<&Checkpoint>,
    progress: &mut dyn Progress,
) -> Result<Setup> {
    // Before anything is read or written (the command line refuses it first).
    if settings.prior == Prior::Field && !settings.optimizer.is_gradient_based() {
        return Err(crate::error::refused(anyhow!(
            "--prior field is fitted by --optimizer newton or gradient only"
        )));
    }
    if settings.optimizer == OptimizerKind::Newton && settings.prior != Prior::Field {
        return Err(crate::error::refused(anyhow!(
            "--optimizer newton fits the random field only (--prior field)"
        )));
    }
    let out = &settings.out;
    let sum = checksum(&settings.input)?;
    if let Some(c) = resume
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
    let backend = open(settings)?;
    let gradient_fit = settings.optimizer.is_gradient_based();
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

    Ok(Setup {
        settings: resolved,
        prepared,
        sum,
        route,
        routes,
        free,
        backend,
        device: device_opt,
    })
}

/// Everything after the levels: volume.h5, the views, the uncertainty ensemble and
/// the report.
fn outputs(
    setup: &mut Setup,
    levels: driver::Levels,
    progress: &mut dyn Progress,
) -> Result<Outcome> {
    let Setup {
        settings,
        prepared,
        sum,
        route,
        routes,
        free,
        backend,
        ..
    } = setup;
    let (settings, prepared, sum, route, free) =
        (&*settings, &*prepared, &*sum, route.clone(), &*free);
    let driver::Levels {
        strategy: opt,
        log,
        complete,
        prior_weight,
        worst_check,
        exceeded,
    } = levels;
    let out = &settings.out;
    let (line_tol, _, preset_sweeps) = settings.preset.tolerances();
    let rho_step = driver::rho_step(settings);
    let mut o = finish(
        settings,
        prepared,
        opt.as_ref(),
        backend.as_mut(),
        sum,
        log,
        complete,
        routes,
    )?;
    progress.note(&luminosity::physical_note(&o.volume_file));
    o.stars = opt
        .problem()
        .stars
        .iter()
        .copied()
        .zip(routes.iter().cloned())
        .collect();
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
        prior_weight,
        preset_sweeps,
        // With the field the members are posterior samples refitted from its θ.
        field: match opt
            .gradient_state()
            .filter(|_| settings.prior == Prior::Field)
        {
            Some(state) => Some(uncertainty::FieldKnobs {
                hyper: settings.field,
                illumination: settings.fit_illumination,
                nuisance: nuisance_at(prepared, settings, opt.n())?,
                state,
                solver: crate::fit::field::Solver::of(settings.optimizer),
                sampler: settings.sampler,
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
        Some(out),
    )?;
    if let Some(e) = &ens {
        e.write(out, &o.volume_file)?;
        uncertainty::forget_members(out);
        progress.note(&format!(
            "uncertainty ({mode}): {} members of {} sweep{} in {:.1} s{}; /density_{{lo,hi,std,median,lo95,hi95}} in volume.h5 and as FITS beside it; κ·M 68% interval {:.4e} to {:.4e}",
            e.members, e.sweeps, if e.sweeps == 1 { "" } else { "s" }, e.seconds,
            if e.resumed > 0 { format!(" ({} of them finished before the run was stopped)", e.resumed) } else { String::new() },
            e.extinction_area_interval.0, e.extinction_area_interval.1
        ));
    }
    report::write_all(
        out,
        settings,
        prepared,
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
