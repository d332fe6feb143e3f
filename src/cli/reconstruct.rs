//! `nebula3d reconstruct`, `run` and `resume`: a fit with terminal progress.

use super::args::{PipelineFile, PrepareArgs, ReconstructArgs, settings};
use super::{Reporter, progress_bar};
use crate::io::lock::DirLock;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Args, Debug)]
pub struct ReconstructCmd {
    /// Input frame (FITS or picture). With --bands: a cube of the bands, or one file
    /// per band, e.g. `reconstruct b.fits v.fits r.fits --bands auto --teff 10000
    /// --out DIR` (each file's band from its FILTER keyword, or --bands B,V,R in order).
    #[arg(required = true, num_args = 1..)]
    pub input: Vec<PathBuf>,
    /// Output folder: volume.h5, front.fits, target.fits, mask.png, report.html, report.png, log.jsonl, checkpoint.h5.
    #[arg(long, short)]
    pub out: PathBuf,
    #[command(flatten)]
    pub prep: PrepareArgs,
    #[command(flatten)]
    pub rec: ReconstructArgs,
    /// Fit several bands at once: the input cube's planes or the input files, named
    /// B,V,R (one name per plane or file, in order) or `auto` (FILTERn / BANDn, a
    /// FILTER list, an RGB photograph's planes as R, V, B; each file's FILTER). Needs
    /// --teff (or --target) and the gradient optimizer; e.g. `--bands auto --teff 10000`.
    #[arg(long)]
    pub bands: Option<String>,
    /// With --bands: how the bands' brightness is scaled. `given`: by the star's
    /// luminosity (--star-luminosity) and blackbody, calibrated bands; `shared`: one
    /// factor for all bands, so the colours fit the luminosity; `per-band`: a factor
    /// (zero point) per band, for bands of unknown or inconsistent calibration, such as
    /// a processed colour photograph. Default: `given` with --star-luminosity L, else
    /// `shared`.
    #[arg(long, value_enum, requires = "bands")]
    pub band_flux: Option<BandFlux>,
    /// Start afresh even if DIR holds an unfinished run's checkpoint (it is overwritten).
    #[arg(long)]
    pub force: bool,
}

#[derive(Args, Debug)]
pub struct RunCmd {
    /// Pipeline file (TOML: input, out, [prepare], [reconstruct]).
    pub pipeline: PathBuf,
    /// Override the pipeline's input.
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Override the pipeline's output folder.
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    #[command(flatten)]
    pub prep: PrepareArgs,
    #[command(flatten)]
    pub rec: ReconstructArgs,
    /// Start afresh even if the output folder holds an unfinished run's checkpoint.
    #[arg(long)]
    pub force: bool,
}

#[derive(Args, Debug, Clone, Default)]
pub struct ResumeCmd {
    /// The run's output folder (holds checkpoint.h5).
    pub dir: PathBuf,
    /// Stop after this many seconds of this resume (a fresh budget; default: no limit).
    #[arg(long, value_parser = super::ranges::real_in("max-time"), allow_hyphen_values = true)]
    pub max_time: Option<f64>,
    /// Renderer and optimizer device for the rest of the run: auto, cpu or opencl.
    #[arg(long)]
    pub backend: Option<String>,
    /// OpenCL device index from `nebula3d devices`.
    #[arg(long)]
    pub device: Option<usize>,
    /// The input frame at a new path (refused unless its SHA-256 is the checkpoint's).
    #[arg(long)]
    pub input: Option<PathBuf>,
}

/// Terminal progress for a reconstruction: one bar per level, a line per level.
pub struct TermProgress<'a> {
    rep: &'a Reporter,
    bar: Option<indicatif::ProgressBar>,
}

impl crate::fit::Progress for TermProgress<'_> {
    fn level_start(&mut self, level: usize, n: usize, max_sweeps: usize) {
        let bar = progress_bar(
            self.rep,
            max_sweeps as u64,
            &format!("level {} ({n}³)", level + 1),
        );
        self.bar = Some(bar);
    }
    fn sweep(&mut self, l: &crate::fit::LogLine) {
        if let Some(b) = &self.bar {
            b.set_message(format!(
                "level {} ({}³) sweep {} Err {:.4e} rms {:.2e} change {:.1e}",
                l.level + 1,
                l.n,
                l.sweep + 1,
                l.err,
                l.relative_rms,
                l.relative_change
            ));
            b.inc(1);
        }
        // The `type` is added here, at serialisation, so LogLine (log.jsonl) keeps its schema.
        let mut line = serde_json::to_value(l).unwrap_or_default();
        if let Some(obj) = line.as_object_mut() {
            obj.insert("type".into(), "sweep".into());
        }
        self.rep.json(line);
    }
    fn level_end(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
    fn note(&mut self, msg: &str) {
        if msg.starts_with("warning: ") {
            self.rep.warn(msg);
        } else {
            self.rep.say(msg);
        }
    }
}

/// Creates the output folder and takes its lock: one run at a time writes there.
pub fn lock_out(out: &Path) -> Result<DirLock> {
    DirLock::acquire(out)
}

/// A new run must not overwrite an unfinished run's checkpoint without being told to.
pub fn refuse_unfinished(out: &Path, force: bool) -> Result<()> {
    let path = out.join("checkpoint.h5");
    if force || !path.exists() {
        return Ok(());
    }
    match crate::fit::Checkpoint::read(&path) {
        Ok(c) if c.finished => Ok(()),
        Ok(c) => bail!(
            "{}: holds an unfinished run (level {} of {}, sweep {}); continue it with `nebula3d resume {}`, or start afresh with --force",
            out.display(),
            c.level + 1,
            c.settings.levels.len(),
            c.sweep,
            out.display()
        ),
        Err(e) => bail!("{e:#}; --force starts afresh and overwrites it"),
    }
}

/// The settings a resume continues with: the checkpoint's, with the input found again
/// (a new path only with the same checksum, checked by the run) and the options given.
pub fn resume_settings(a: &ResumeCmd) -> Result<(crate::fit::Settings, crate::fit::Checkpoint)> {
    // The options first, refused as `reconstruct` refuses them (exit status 2).
    if let Some(b) = &a.backend {
        b.parse::<crate::render::BackendChoice>()
            .map_err(|e| super::invalid(anyhow!("--backend: {e}")))?;
    }
    if let Some(t) = a.max_time
        && !(t.is_finite() && t > 0.0)
    {
        return Err(super::invalid(anyhow!(
            "--max-time must be a positive number of seconds"
        )));
    }
    if a.device.is_some() {
        super::args::check_device(a.backend.as_deref() == Some("cpu"), a.device)
            .map_err(super::invalid)?;
    }
    let c = super::isolate::read_checkpoint(&a.dir.join("checkpoint.h5"))?;
    let mut s = c.settings.clone();
    s.out = a.dir.clone();
    s.input = match (&a.input, &s.input_absolute) {
        (Some(p), _) => p.clone(),
        // The path as given was relative to the folder the run started in.
        (None, Some(abs)) if !s.input.exists() => abs.clone(),
        _ => s.input.clone(),
    };
    if !s.input.exists() {
        bail!(
            "{}: the run's input {} is not there; give its new place with --input PATH",
            a.dir.display(),
            s.input.display()
        );
    }
    crate::io::paths::input_file(&s.input, "--input")?;
    s.input_absolute = std::fs::canonicalize(&s.input).ok();
    s.max_time = match a.max_time {
        Some(t) if !(t.is_finite() && t > 0.0) => {
            bail!("--max-time must be a positive number of seconds")
        }
        t => t,
    };
    if let Some(b) = &a.backend {
        b.parse::<crate::render::BackendChoice>()
            .map_err(|e| anyhow!("--backend: {e}"))?;
        s.backend = b.clone();
    }
    if a.device.is_some() {
        s.device = a.device;
    }
    Ok((s, c))
}

pub fn reconstruct_cmd(
    s: &crate::fit::Settings,
    resume: Option<crate::fit::Checkpoint>,
    rep: &Reporter,
) -> Result<crate::fit::Outcome> {
    crate::fit::interrupt::install().context("cannot install the signal handlers")?;
    if let Some(d) = s.distance_pc
        && !s.luminosity_auto
        && !s.luminosity_default
    {
        // The luminosity's length unit follows --distance: say so, since the same number
        // without --distance meant image units × (cube sides)².
        rep.warn(format!(
            "--star-luminosity {:e} is read in image units × pc² (--distance {d} makes the length unit pc, the cube's side its angle at {d} pc); a luminosity for a cube of side 1 is L × (the cube's side in pc)², or drop --distance",
            s.star_luminosity
        ));
    }
    let t0 = Instant::now();
    let mut progress = TermProgress { rep, bar: None };
    let o = crate::fit::run(s, resume, &mut progress)?;
    let n = o.volume_file.volume.nx;
    rep.say(format!(
        "{} {}³ reconstruction in {:.1} s: image relative rms {:.4e} over {} sweeps; outputs in {}: volume.h5, front.fits, target.fits, mask.png, report.html, report.png, log.jsonl, checkpoint.h5",
        if o.complete { "finished the" } else { "stopped (--max-time) the" },
        n,
        t0.elapsed().as_secs_f64(),
        o.relative_rms,
        o.log.len(),
        s.out.display()
    ));
    let (tau_med, tau_p99, tau_voxel) =
        crate::fit::report::optical_depths(&o.volume_file.volume, o.volume_file.dust.kappa);
    let last = o.log.iter().rev().find(|l| l.stage != "uniform-depth");
    let chi2 = last.map(|l| l.chi2_per_pixel).unwrap_or(f64::NAN);
    let prior_weight = last.map(|l| l.prior_weight).unwrap_or(0.0);
    rep.say(format!(
        "chi² per pixel {chi2:.3} (residual/noise {:.3}); prior {}{}; star luminosity {:.4e} ({}); column optical depth median {tau_med:.3}, 99th percentile {tau_p99:.3}; densest voxel optical depth {tau_voxel:.3}",
        chi2.sqrt(),
        s.prior,
        if s.prior != crate::fit::optimize::Prior::None { format!(" weight {prior_weight:.3e}") } else { String::new() },
        o.luminosity,
        route_name(&o.luminosity_route),
    ));
    if o.render_check_exceeded {
        rep.warn(format!("the optimizer and the renderer disagreed by up to {:.1e}, above the renderer's precision (volume written)", o.render_check));
    }
    rep.json(serde_json::json!({
        "command": "reconstruct",
        "complete": o.complete,
        "n": n,
        "relative_rms": o.relative_rms,
        "chi2_per_pixel": chi2,
        "prior": s.prior,
        "prior_weight": prior_weight,
        "star_luminosity": o.luminosity,
        "luminosity_route": route_name(&o.luminosity_route),
        "stars": crate::fit::report::StarNumbers::list(&o),
        "column_tau_median": tau_med,
        "column_tau_p99": tau_p99,
        "voxel_tau_max": tau_voxel,
        "render_check": o.render_check,
        "render_check_exceeded": o.render_check_exceeded,
        "sweeps": o.log.len(),
        "seconds": t0.elapsed().as_secs_f64(),
        "luminosity_scale": o.luminosity_scale,
        "quality": o.quality,
        "out": s.out,
    }));
    if o.complete {
        rep.say(o.quality.summary());
    }
    check_explains_something(s, &o)?;
    if o.luminosity_scale > 1.2 {
        rep.warn(format!(
            "warning: the fit stays {:.0}% fainter than the target overall; a star luminosity of about {:.3e} would fit these densities better",
            100.0 * (1.0 - 1.0 / o.luminosity_scale),
            o.luminosity * o.luminosity_scale
        ));
    }
    Ok(o)
}

fn route_name(r: &crate::fit::luminosity::Route) -> &'static str {
    use crate::fit::luminosity::Route;
    match r {
        Route::Given => "given",
        Route::StarCounts { .. } => "star counts",
        Route::Magnitude { .. } => "magnitude and zero point",
        Route::Reachable { .. } => "guess: least reachable x factor",
    }
}

/// A finished fit that the quality gates call poor (src/fit/quality.rs: chi² per
/// pixel far above the noise, almost nothing of the target explained, or an empty
/// volume) ends with exit status 3 and a message, never as a quiet success.
fn check_explains_something(s: &crate::fit::Settings, o: &crate::fit::Outcome) -> Result<()> {
    use crate::fit::quality::Grade;
    let v = &o.volume_file.volume;
    if o.complete && (!o.relative_rms.is_finite() || v.density.iter().any(|d| !d.is_finite())) {
        return Err(anyhow::Error::new(super::Coded {
            code: super::EXIT_POOR_FIT,
            error: anyhow!(
                "{}: the fit is meaningless: its densities or its image are not finite \
                 numbers (relative rms {}); check --kappa, --cube-side and --star-luminosity",
                s.out.display(),
                o.relative_rms
            ),
        }));
    }
    if !o.complete || o.quality.grade != Grade::Poor {
        return Ok(());
    }
    let empty = o.quality.empty_volume;
    let hint = if o.luminosity_scale.is_finite() && o.luminosity_scale > 1.2 && !empty {
        format!(
            "; a star luminosity of about {:.3e} would fit these densities better",
            s.star_luminosity * o.luminosity_scale
        )
    } else {
        String::new()
    };
    Err(anyhow::Error::new(super::Coded {
        code: super::EXIT_POOR_FIT,
        error: anyhow!(
            "{}: poor fit, not a result: {}{} (relative rms {:.3}, where 1 is an empty volume){hint}; the outputs are written for inspection (report.html)",
            s.out.display(),
            if empty || o.relative_rms >= crate::fit::quality::EXPLAINS_NOTHING_RMS {
                "the fit explains almost nothing of the target; "
            } else {
                ""
            },
            o.quality.summary(),
            o.relative_rms
        ),
    }))
}

/// A run that --max-time stopped ends with exit status 75, like a signal: its
/// checkpoint is written and `resume` continues; only a finished fit exits 0.
fn finished(s: &crate::fit::Settings, o: &crate::fit::Outcome) -> Result<()> {
    stopped_unless(s, o.complete)
}

/// The exit of a run `--max-time` stopped (75, as a signal's): its checkpoint resumes it.
fn stopped_unless(s: &crate::fit::Settings, complete: bool) -> Result<()> {
    if complete {
        return Ok(());
    }
    Err(anyhow::Error::new(super::Coded {
        code: crate::fit::interrupt::EXIT_INTERRUPTED,
        error: anyhow!(
            "stopped by --max-time {} s: checkpoint written; `nebula3d resume {}` continues",
            s.max_time.unwrap_or(0.0),
            s.out.display()
        ),
    }))
}

/// A pipeline file read and checked as `run` does before the fit: its settings and
/// its steps, each output checked to stay inside the run's folder.
fn load_pipeline(a: &RunCmd) -> Result<(crate::fit::Settings, Vec<Step>)> {
    let text = crate::io::paths::read_text(&a.pipeline, "a pipeline file")?;
    // A value of the wrong type is as much a refused value as one out of range.
    let file: PipelineFile = toml::from_str(&text).map_err(|e| {
        super::invalid(anyhow!(
            "{}: {}",
            a.pipeline.display(),
            e.to_string().replace('\n', " ")
        ))
    })?;
    let base = a.pipeline.parent().unwrap_or(Path::new("."));
    let rel = |p: &Path| {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            base.join(p)
        }
    };
    let input = a
        .input
        .clone()
        .or(file.input.as_deref().map(rel))
        .ok_or_else(|| super::invalid(anyhow!("{}: no input", a.pipeline.display())))?;
    let out = a
        .out
        .clone()
        .or(file.out.as_deref().map(rel))
        .ok_or_else(|| super::invalid(anyhow!("{}: no out", a.pipeline.display())))?;
    let mut file = file;
    if let Some(m) = &file.prepare.mask {
        file.prepare.mask = Some(rel(m));
    }
    let s = settings(&input, &out, &a.prep, &a.rec, &file)?;
    // The [render] and [export] steps are checked before the fit, so a typo there
    // costs seconds, not a whole fit.
    let steps = pipeline_steps(&file, &out, &rel)
        .map_err(|e| super::invalid(anyhow!("{}: {e:#}", a.pipeline.display())))?;
    Ok((s, steps))
}

/// The run folder and every output path of the pipeline file at `path`, as `run`
/// checks them before the fit (for the fuzzer: each lies inside the folder).
pub fn pipeline_outputs(path: &Path) -> Result<(PathBuf, Vec<PathBuf>)> {
    let cli = super::parse_from(["nebula3d".as_ref(), "run".as_ref(), path.as_os_str()])
        .map_err(|e| super::invalid(anyhow!(super::clap_error_line(&e))))?;
    let super::Command::Run(a) = cli.command else {
        unreachable!("parsed as run")
    };
    let (s, steps) = load_pipeline(&a)?;
    let mut outs = vec![];
    for step in &steps {
        match step {
            Step::Render(r) => outs.extend(r.out.iter().cloned()),
            Step::Export(e) => outs.push(e.out.clone()),
        }
    }
    Ok((s.out, outs))
}

/// `nebula3d run PIPELINE.toml`: the file's options, with flags given over them.
pub fn run_cmd(a: &RunCmd, rep: &Reporter) -> Result<()> {
    let (s, steps) = load_pipeline(a)?;
    let _lock = lock_out(&s.out)?;
    refuse_unfinished(&s.out, a.force)?;
    // The fit's and the steps' results are `step` lines: `run` prints the one result.
    let part = rep.step();
    let o = reconstruct_cmd(&s, None, &part)?;
    finished(&s, &o)?;
    for step in &steps {
        // Checked again now that the fit has written into the folder, and the step's
        // folders (`views/` of "views/front.png") made inside it, link by link.
        let outs: Vec<(&Path, bool)> = match step {
            Step::Render(r) => r.out.iter().map(|o| (o.as_path(), false)).collect(),
            Step::Export(e) => vec![(e.out.as_path(), true)],
        };
        for (o, dir_ok) in outs {
            let o = crate::io::paths::inside(&s.out, o, dir_ok)
                .map_err(|e| anyhow!("{}: {e:#}", a.pipeline.display()))?;
            crate::io::paths::create_parents(&s.out, &o)?;
        }
        match step {
            Step::Render(r) => super::render::render(r, &part)?,
            Step::Export(e) => super::export::export_cmd(e, &part)?,
        }
    }
    rep.json(serde_json::json!({
        "command": "run",
        "pipeline": a.pipeline,
        "out": s.out,
        "complete": o.complete,
        "n": o.volume_file.volume.nx,
        "relative_rms": o.relative_rms,
        "star_luminosity": o.luminosity,
        "steps": steps.len(),
    }));
    Ok(())
}

enum Step {
    Render(Box<super::render::RenderArgs>),
    Export(super::export::ExportArgs),
}

/// The pipeline's renders and exports of `out/volume.h5`, parsed by the commands' own
/// definitions; paths other than `out` are relative to the pipeline file's folder.
fn pipeline_steps(
    file: &PipelineFile,
    out: &Path,
    rel: &dyn Fn(&Path) -> PathBuf,
) -> Result<Vec<Step>> {
    use super::args::{parse_step, step_argv};
    let volume = out.join("volume.h5").to_string_lossy().into_owned();
    let mut steps = Vec::new();
    let with_paths = |t: &toml::Table| -> toml::Table {
        let mut t = t.clone();
        if let Some(toml::Value::String(p)) = t.get("dust") {
            let p = rel(Path::new(p)).to_string_lossy().into_owned();
            t.insert("dust".into(), toml::Value::String(p));
        }
        t
    };
    for t in &file.render {
        let mut argv = vec![volume.clone()];
        argv.extend(step_argv(&with_paths(t), out)?);
        let r: super::render::RenderArgs = parse_step("render", argv)?;
        // What can be checked without the fitted volume is checked now.
        r.check_outputs().map_err(|e| anyhow!("[render]: {e:#}"))?;
        for o in &r.out {
            crate::io::paths::inside(out, o, false).map_err(|e| anyhow!("[render] out: {e:#}"))?;
        }
        steps.push(Step::Render(Box::new(r)));
    }
    for t in &file.export {
        let mut argv = vec![volume.clone()];
        argv.extend(step_argv(&with_paths(t), out)?);
        let e: super::export::ExportArgs = parse_step("export", argv)?;
        super::export::check_out(e.format, &e.out).map_err(|e| anyhow!("[export]: {e:#}"))?;
        crate::io::paths::inside(out, &e.out, true).map_err(|e| anyhow!("[export] out: {e:#}"))?;
        if let Some(p) = &e.opts.dust {
            crate::model::catalog::DustModel::load(p).map_err(|e| anyhow!("[export]: {e:#}"))?;
        }
        steps.push(Step::Export(e));
    }
    Ok(steps)
}

/// `nebula3d resume DIR`: continues from DIR/checkpoint.h5.
pub fn resume_cmd(a: &ResumeCmd, rep: &Reporter) -> Result<()> {
    if a.dir.is_file() {
        bail!(
            "{}: is a file; resume takes the run's output folder (which holds checkpoint.h5)",
            a.dir.display()
        );
    }
    if !a.dir.is_dir() {
        bail!("{}: no such folder", a.dir.display());
    }
    let _lock = lock_out(&a.dir)?;
    let (s, c) = resume_settings(a)?;
    if c.finished && a.dir.join("volume.h5").exists() {
        rep.say(format!(
            "{}: the run had finished; writing its outputs again",
            a.dir.display()
        ));
    }
    if let Some(b) = c.bands.clone() {
        // The first file is the settings' input (found again above); the others
        // where they were, as given or absolute.
        let mut inputs = vec![s.input.clone()];
        for (p, abs) in b.inputs.iter().zip(&b.absolute).skip(1) {
            inputs.push(match abs {
                Some(abs) if !p.exists() => abs.clone(),
                _ => p.clone(),
            });
        }
        return bands_run(&s, &inputs, b.names.as_deref(), b.flux, Some(c), rep);
    }
    let o = reconstruct_cmd(&s, Some(c), rep)?;
    finished(&s, &o)
}

/// `nebula3d reconstruct INPUT --out DIR`: a new fit from flags alone.
pub fn fit_cmd(a: &ReconstructCmd, rep: &Reporter) -> Result<()> {
    let s = settings(
        &a.input[0],
        &a.out,
        &a.prep,
        &a.rec,
        &PipelineFile::default(),
    )?;
    if a.input.len() > 1 && a.bands.is_none() {
        return Err(super::invalid(anyhow!(
            "{} input files: several files are several bands; add --bands auto (each file's \
             band from its FILTER) or --bands B,V,R (in the files' order)",
            a.input.len()
        )));
    }
    if let Some(b) = &a.bands {
        return bands_cmd(&s, a, b, rep);
    }
    let _lock = lock_out(&s.out)?;
    refuse_unfinished(&s.out, a.force)?;
    let o = reconstruct_cmd(&s, None, rep)?;
    finished(&s, &o)
}

/// `--band-flux`: how a multi-band fit scales each band's brightness.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BandFlux {
    Given,
    Shared,
    PerBand,
}

/// `reconstruct --bands`: one density fitted to every band (`fit::bands::reconstruct`),
/// always with the gradient strategy (Powell's line searches fit one band), through
/// the level driver: checkpoints, `--max-time` and `resume` as one band has them.
fn bands_cmd(
    s: &crate::fit::Settings,
    a: &ReconstructCmd,
    bands: &str,
    rep: &Reporter,
) -> Result<()> {
    use crate::fit::strategy::OptimizerKind;
    if a.rec.optimizer == Some(OptimizerKind::Powell) {
        return Err(super::invalid(anyhow!(
            "several bands need --optimizer gradient (Powell's per-voxel line searches fit one band)"
        )));
    }
    if s.uncertainty != crate::fit::uncertainty::Mode::Off {
        return Err(super::invalid(anyhow!(
            "--uncertainty is not available with --bands yet"
        )));
    }
    let names: Option<Vec<String>> = (!bands.trim().eq_ignore_ascii_case("auto"))
        .then(|| bands.split(',').map(|b| b.trim().to_string()).collect());
    // A band set that cannot be fitted is refused before anything is written.
    crate::fit::bands::check_input(s, &a.input, names.as_deref()).map_err(super::invalid)?;
    let _lock = lock_out(&s.out)?;
    refuse_unfinished(&s.out, a.force)?;
    let flux = a.band_flux.map(|f| match f {
        BandFlux::Given => crate::fit::bands::FluxScale::Fixed,
        BandFlux::Shared => crate::fit::bands::FluxScale::Common,
        BandFlux::PerBand => crate::fit::bands::FluxScale::PerBand,
    });
    bands_run(s, &a.input, names.as_deref(), flux, None, rep)
}

/// A multi-band fit (new, or resumed from `resume`) and what it prints.
fn bands_run(
    s: &crate::fit::Settings,
    inputs: &[PathBuf],
    names: Option<&[String]>,
    flux: Option<crate::fit::bands::FluxScale>,
    resume: Option<crate::fit::Checkpoint>,
    rep: &Reporter,
) -> Result<()> {
    crate::fit::interrupt::install().context("cannot install the signal handlers")?;
    let t0 = Instant::now();
    let mut progress = TermProgress { rep, bar: None };
    let o = crate::fit::bands::reconstruct_files(s, inputs, names, flux, resume, &mut progress)?;
    for note in &o.notes {
        rep.say(note.clone());
    }
    let per_band: Vec<String> = o
        .terms
        .bands
        .iter()
        .zip(&o.named_by)
        .map(|(b, by)| {
            format!(
                "{} ({by}) chi² per pixel {:.3}",
                b.name,
                b.chi2 / b.pixels.max(1) as f64
            )
        })
        .collect();
    rep.say(format!(
        "{} {}-band {}³ reconstruction (gradient optimizer) in {:.1} s: {}; star luminosity {:.4e} in {} ({}); outputs in {}: volume.h5 (with /bands), targets.fits, fronts.fits, report.json, log.jsonl, checkpoint.h5",
        if o.complete { "finished the" } else { "stopped (--max-time) the" },
        per_band.len(),
        o.volume_file.volume.nx,
        t0.elapsed().as_secs_f64(),
        per_band.join(", "),
        o.luminosity,
        crate::model::catalog::DustModel::default_model().reference_band,
        o.luminosity_route,
        s.out.display()
    ));
    rep.json(serde_json::json!({
        "command": "reconstruct",
        "complete": o.complete,
        "n": o.volume_file.volume.nx,
        "chi2_per_pixel": o.quality.chi2_per_pixel,
        "star_luminosity": o.luminosity,
        "luminosity_route": o.luminosity_route,
        "quality": o.quality,
        "out": s.out,
    }));
    // A stopped fit is graded once it has finished.
    stopped_unless(s, o.complete)?;
    rep.say(o.quality.summary());
    // As the one-band run (`check_explains_something`): a poor fit is not a result.
    let v = &o.volume_file.volume;
    if !o.quality.relative_rms.is_finite() || v.density.iter().any(|d| !d.is_finite()) {
        return Err(anyhow::Error::new(super::Coded {
            code: super::EXIT_POOR_FIT,
            error: anyhow!(
                "{}: the fit is meaningless: its densities or its image are not finite \
                 numbers; check --kappa, --cube-side and --star-luminosity",
                s.out.display()
            ),
        }));
    }
    if o.quality.grade == crate::fit::quality::Grade::Poor {
        return Err(anyhow::Error::new(super::Coded {
            code: super::EXIT_POOR_FIT,
            error: anyhow!(
                "{}: poor fit, not a result: {} (relative rms {:.3}, where 1 is an empty volume); the outputs are written for inspection (report.json, fronts.fits)",
                s.out.display(),
                o.quality.summary(),
                o.quality.relative_rms
            ),
        }));
    }
    Ok(())
}
