//! `nebula3d batch`: a survey of targets (a targets file, or frames named after a
//! catalog's nebulae), run here or on Slurm; `batch status`; and `batch task`, the
//! process that runs or resumes one target (what each engine starts).

use super::args::{PipelineFile, PrepareArgs, ReconstructArgs, settings};
use super::reconstruct::{ResumeCmd, lock_out, reconstruct_cmd, resume_settings};
use super::{Reporter, progress_bar};
use crate::batch::{self, Plan, State, Status, Target, slurm};
use crate::fit::interrupt::{self, Interrupted};
use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Subcommand, ValueEnum};
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Engine {
    Local,
    Slurm,
}

#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct BatchCmd {
    #[command(subcommand)]
    pub sub: Option<BatchSub>,
    /// Targets file (TOML: [defaults.prepare], [defaults.reconstruct], [[target]]).
    #[arg(required_unless_present = "catalog")]
    pub targets: Option<PathBuf>,
    /// Batch folder: DIR/<name>/ per target, DIR/summary.csv.
    #[arg(long, short, required = true)]
    pub out: Option<PathBuf>,
    /// Instead of a targets file: a nebula catalog (catalogs/nebulae.toml's format)...
    #[arg(long, conflicts_with = "targets", requires = "frames")]
    pub catalog: Option<PathBuf>,
    /// ...and a folder of frames named after its entries (ngc7023.fits, "NGC 2023.fits").
    #[arg(long, requires = "catalog")]
    pub frames: Option<PathBuf>,
    /// local (this machine, the default) or slurm (one job array).
    #[arg(long, value_enum, default_value = "local")]
    pub engine: Engine,
    /// Targets at a time (local: default 1, each uses every core; slurm: the array's %N).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::int_in::<usize>("jobs"))]
    pub jobs: Option<usize>,
    /// Slurm: block until every target has ended, with a progress bar over targets.
    #[arg(long)]
    pub wait: bool,
    /// Slurm partition.
    #[arg(long)]
    pub partition: Option<String>,
    /// Slurm wall-clock limit per target, minutes.
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::int_in::<u64>("time-limit"))]
    pub time_limit: Option<u64>,
    /// Seconds before the limit at which Slurm sends SIGUSR1 (default 120; the task
    /// checkpoints at the next sweep boundary and requeues itself).
    #[arg(long, default_value_t = 120, allow_hyphen_values = true, value_parser = super::ranges::int_in::<u64>("signal-lead"))]
    pub signal_lead: u64,
    /// Extra argument for sbatch (repeatable), e.g. --sbatch-arg=--account=astro.
    #[arg(long, allow_hyphen_values = true)]
    pub sbatch_arg: Vec<String>,
    /// Options for every target, over the file's (prepare).
    #[command(flatten)]
    pub prep: PrepareArgs,
    /// Options for every target, over the file's (reconstruct).
    #[command(flatten)]
    pub rec: ReconstructArgs,
}

#[derive(Subcommand, Debug)]
pub enum BatchSub {
    /// Where every target of a batch stands (rewrites DIR/summary.csv).
    Status { dir: PathBuf },
    /// Runs or resumes one target of a batch (what the engines start).
    #[command(hide = true)]
    Task {
        dir: PathBuf,
        /// Index or name of the target.
        target: String,
        /// Inside a Slurm array task: requeue this task after a SIGUSR1 checkpoint.
        #[arg(long)]
        slurm: bool,
    },
}

/// Options for every target or for one: a pipeline's [prepare] and [reconstruct].
#[derive(Debug, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Tables {
    prepare: PrepareArgs,
    reconstruct: ReconstructArgs,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetEntry {
    name: String,
    input: PathBuf,
    #[serde(default)]
    prepare: PrepareArgs,
    #[serde(default)]
    reconstruct: ReconstructArgs,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetsFile {
    #[serde(default)]
    defaults: Tables,
    #[serde(default)]
    target: Vec<TargetEntry>,
}

/// The entries of a nebula catalog that name frames and place their stars.
#[derive(Debug, Deserialize)]
struct CatalogEntry {
    name: String,
    #[serde(default)]
    aliases: Vec<String>,
    ra_deg: f64,
    dec_deg: f64,
    teff_k: Option<f64>,
    /// Parsecs; 0 = unknown.
    distance_pc: Option<f64>,
}

#[derive(Debug, Deserialize)]
struct CatalogFile {
    nebula: Vec<CatalogEntry>,
}

fn squash(s: &str) -> String {
    s.chars()
        .filter(|c| c.is_alphanumeric())
        .collect::<String>()
        .to_ascii_lowercase()
}

fn frame_stem(p: &Path) -> Option<String> {
    let name = p.file_name()?.to_str()?.to_ascii_lowercase();
    for ext in [
        ".fits.gz", ".fit.gz", ".fits.fz", ".fits", ".fit", ".fts", ".fz", ".png", ".jpg", ".jpeg",
        ".tif", ".tiff",
    ] {
        if let Some(stem) = name.strip_suffix(ext) {
            return Some(stem.to_string());
        }
    }
    None
}

/// The catalog's frames as targets; every file of the folder it skips is named, with
/// why (a batch that quietly leaves out a frame looks complete).
fn entries_from_catalog(
    catalog: &Path,
    frames: &Path,
    rep: &Reporter,
) -> Result<(Tables, Vec<TargetEntry>)> {
    let text = crate::io::paths::read_text(catalog, "a catalog")?;
    let cat: CatalogFile = toml::from_str(&text).map_err(|e| {
        super::invalid(anyhow!(
            "{}: {}",
            catalog.display(),
            e.to_string().replace('\n', " ")
        ))
    })?;
    let mut files: Vec<PathBuf> = std::fs::read_dir(frames)
        .with_context(|| format!("{}: cannot read the frames folder", frames.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    let mut out = vec![];
    for f in files {
        let Some(stem) = frame_stem(&f) else {
            rep.warn(format!(
                "{}: skipped: not a frame (FITS, PNG, JPEG or TIFF by its name)",
                f.display()
            ));
            continue;
        };
        let key = squash(&stem);
        let found = cat
            .nebula
            .iter()
            .any(|n| squash(&n.name) == key || n.aliases.iter().any(|a| squash(a) == key));
        if !found {
            rep.warn(format!(
                "{}: skipped: no entry of {} is named '{stem}' (name frames after an entry or an alias)",
                f.display(),
                catalog.display()
            ));
        }
        if let Some(n) = cat
            .nebula
            .iter()
            .find(|n| squash(&n.name) == key || n.aliases.iter().any(|a| squash(a) == key))
        {
            out.push(TargetEntry {
                name: squash(&n.name),
                input: f.clone(),
                prepare: PrepareArgs {
                    star_radec: vec![format!("{},{}", n.ra_deg, n.dec_deg)],
                    ..Default::default()
                },
                reconstruct: ReconstructArgs {
                    teff: n.teff_k,
                    distance: n.distance_pc.filter(|d| *d > 0.0),
                    ..Default::default()
                },
            });
        }
    }
    if out.is_empty() {
        bail!(
            "{}: no frame is named after an entry of {}",
            frames.display(),
            catalog.display()
        );
    }
    Ok((Tables::default(), out))
}

/// The batch's plan: every target's options, flags over its table over the defaults,
/// lowered and checked as `run` does; paths relative to the targets file.
fn plan(a: &BatchCmd, dir: &Path, rep: &Reporter) -> Result<Plan> {
    let (origin, base, (defaults, entries)) = match (&a.targets, &a.catalog, &a.frames) {
        (Some(t), _, _) => {
            let text = crate::io::paths::read_text(t, "a targets file")?;
            let f: TargetsFile = toml::from_str(&text).map_err(|e| {
                super::invalid(anyhow!(
                    "{}: {}",
                    t.display(),
                    e.to_string().replace('\n', " ")
                ))
            })?;
            let base = t.parent().unwrap_or(Path::new(".")).to_path_buf();
            (t.clone(), base, (f.defaults, f.target))
        }
        (None, Some(c), Some(fr)) => (
            c.clone(),
            PathBuf::from("."),
            entries_from_catalog(c, fr, rep)?,
        ),
        _ => bail!("give a targets file, or --catalog FILE --frames DIR"),
    };
    let rel = |p: &Path| {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            base.join(p)
        }
    };
    let mut targets = vec![];
    for e in entries {
        let what = || format!("{}: target '{}'", origin.display(), e.name);
        batch::check_name(&e.name)
            .with_context(what)
            .map_err(super::invalid)?;
        // The target's folder lies in the batch's, and is no link out of it.
        crate::io::paths::inside(dir, Path::new(&e.name), true).with_context(what)?;
        let mut file = PipelineFile {
            input: None,
            out: None,
            prepare: e.prepare.over(&defaults.prepare),
            reconstruct: e.reconstruct.over(&defaults.reconstruct),
            ..Default::default()
        };
        if let Some(m) = &file.prepare.mask {
            file.prepare.mask = Some(rel(m));
        }
        let s = settings(&rel(&e.input), &dir.join(&e.name), &a.prep, &a.rec, &file)
            .with_context(what)?;
        targets.push(Target {
            name: e.name,
            settings: s,
        });
    }
    Plan::new(targets)
        .with_context(|| format!("{}", origin.display()))
        .map_err(super::invalid)
}

fn counts(rows: &[Status]) -> String {
    let mut parts = vec![];
    for st in [
        State::Done,
        State::Poor,
        State::Failed,
        State::Interrupted,
        State::Stopped,
        State::Running,
        State::Pending,
    ] {
        let k = rows.iter().filter(|r| r.status == st).count();
        if k > 0 {
            parts.push(format!("{k} {}", st.name()));
        }
    }
    parts.join(", ")
}

/// The end of a batch: the summary, and an exit status that says whether all is done.
fn conclude(dir: &Path, plan: &Plan, rep: &Reporter) -> Result<()> {
    let rows = batch::write_summary(dir, plan)?;
    rep.say(format!(
        "{} targets: {}; {}",
        rows.len(),
        counts(&rows),
        dir.join(batch::SUMMARY_FILE).display()
    ));
    rep.json(serde_json::json!({"command": "batch", "out": dir, "targets": rows}));
    let failed: Vec<String> = rows
        .iter()
        .filter(|r| r.status == State::Failed)
        .map(|r| format!("{} ({})", r.name, r.reason))
        .collect();
    if !failed.is_empty() {
        bail!(
            "{} of {} targets failed: {}",
            failed.len(),
            rows.len(),
            failed.join("; ")
        );
    }
    let poor: Vec<String> = rows
        .iter()
        .filter(|r| r.status == State::Poor)
        .map(|r| r.name.clone())
        .collect();
    if !poor.is_empty() && rows.iter().all(|r| r.status.ended()) {
        return Err(anyhow::Error::new(super::Coded {
            code: super::EXIT_POOR_FIT,
            error: anyhow::anyhow!(
                "{} of {} targets ended with a poor fit (far above the noise): {}; see {} and each target's report.html",
                poor.len(),
                rows.len(),
                poor.join(", "),
                dir.join(batch::index::INDEX_FILE).display()
            ),
        }));
    }
    if let Some(r) = rows.iter().find(|r| !r.status.ended()) {
        // Resumable: the same command continues.
        return Err(Interrupted {
            signal: interrupt::requested().unwrap_or(0),
            level: 0,
            sweep: 0,
        })
        .with_context(|| {
            format!(
                "{}: target '{}' is {}; run the same batch command again to continue",
                dir.display(),
                r.name,
                r.status.name()
            )
        });
    }
    Ok(())
}

pub fn batch_cmd(a: &BatchCmd, rep: &Reporter) -> Result<()> {
    match &a.sub {
        Some(BatchSub::Status { dir }) => return status_cmd(dir, rep),
        Some(BatchSub::Task { dir, target, slurm }) => return task_cmd(dir, target, *slurm, rep),
        None => {}
    }
    let out = a.out.as_ref().context("--out DIR is required")?;
    // Tasks may run elsewhere (Slurm) or from another folder: absolute paths.
    let dir = std::path::absolute(out)
        .with_context(|| format!("{}: not a usable folder", out.display()))?;
    let plan = plan(a, &dir, rep)?;
    let _lock = lock_out(&dir)?;
    let job_file = dir.join("slurm").join("job_id");
    if let Ok(id) = std::fs::read_to_string(&job_file)
        && slurm::active(id.trim()).unwrap_or(false)
    {
        bail!(
            "{}: this batch still runs as Slurm job {}; see `nebula3d batch status {}`",
            dir.display(),
            id.trim(),
            dir.display()
        );
    }
    plan.write(&dir)?;
    let rows = batch::statuses(&dir, &plan);
    let mut todo = vec![];
    for (i, r) in rows.iter().enumerate() {
        if r.status == State::Running {
            rep.say(format!("{}: running elsewhere; left alone", r.name));
        } else if batch::finished(&dir.join(&r.name)) {
            rep.say(format!("{}: done; skipped", r.name));
        } else {
            todo.push((i, r.name.clone()));
        }
    }
    let exe = std::env::current_exe().context("cannot find this program's path")?;
    interrupt::install().context("cannot install the signal handlers")?;
    match a.engine {
        Engine::Local => {
            let bar = progress_bar(rep, todo.len() as u64, "targets");
            let jobs = a.jobs.unwrap_or(1);
            rep.say(format!(
                "{} of {} targets to run here, {jobs} at a time; logs in DIR/<name>/batch.log",
                todo.len(),
                plan.targets.len()
            ));
            batch::local::run(&exe, &dir, &todo, jobs, &mut |i, code| {
                bar.inc(1);
                let name = &plan.targets[i].name;
                let msg = format!(
                    "{name}: {}",
                    match code {
                        Some(0) => "done".to_string(),
                        Some(75) => "interrupted (resumable)".into(),
                        Some(3) => format!("poor fit (exit 3; see {name}/report.html)"),
                        Some(c) => format!("failed (exit {c}; see {name}/batch.log)"),
                        None => "killed".into(),
                    }
                );
                bar.suspend(|| rep.say(msg));
                let _ = batch::write_summary(&dir, &plan);
            })?;
            bar.finish_and_clear();
            conclude(&dir, &plan, rep)
        }
        Engine::Slurm => {
            if todo.is_empty() {
                return conclude(&dir, &plan, rep);
            }
            let o = slurm::SlurmOptions {
                partition: a.partition.clone(),
                time_limit: a.time_limit,
                signal_lead: a.signal_lead,
                jobs: a.jobs,
                extra: a.sbatch_arg.clone(),
            };
            let idx: Vec<usize> = todo.iter().map(|(i, _)| *i).collect();
            let job = slurm::submit(&exe, &dir, &idx, &o)?;
            rep.say(format!(
                "submitted Slurm job array {job} ({} targets); `nebula3d batch status {}` shows where they stand",
                idx.len(),
                dir.display()
            ));
            // With --wait the batch's result comes at its end.
            let kind = if a.wait { "submitted" } else { "result" };
            rep.json(
                serde_json::json!({"type": kind, "command": "batch", "engine": "slurm", "job": job, "out": dir}),
            );
            if !a.wait {
                return Ok(());
            }
            let bar = progress_bar(rep, plan.targets.len() as u64, "targets");
            while slurm::active(&job)? {
                if interrupt::requested().is_some() {
                    bar.finish_and_clear();
                    rep.say(format!(
                        "stopped waiting; job {job} goes on (scancel {job} stops it)"
                    ));
                    return Ok(());
                }
                let rows = batch::statuses(&dir, &plan);
                bar.set_position(rows.iter().filter(|r| r.status.ended()).count() as u64);
                std::thread::sleep(std::time::Duration::from_secs(2));
            }
            bar.finish_and_clear();
            conclude(&dir, &plan, rep)
        }
    }
}

fn status_cmd(dir: &Path, rep: &Reporter) -> Result<()> {
    let plan = Plan::read(dir)?;
    let rows = batch::write_summary(dir, &plan)?;
    for r in &rows {
        rep.say(format!(
            "{:<20} {:<12} level {:>4}³ {:>4} sweeps {:>8.1} s  chi² {:>9}{}",
            r.name,
            r.status.name(),
            r.level,
            r.sweeps,
            r.seconds,
            r.chi2_per_pixel
                .map(|c| format!("{c:.3}"))
                .unwrap_or_else(|| "-".into()),
            if r.reason.is_empty() {
                String::new()
            } else {
                format!("  {}", r.reason)
            }
        ));
    }
    rep.say(format!("{} targets: {}", rows.len(), counts(&rows)));
    rep.json(serde_json::json!({"command": "batch status", "out": dir, "targets": rows}));
    Ok(())
}

/// Runs or resumes one target and records how it ended; fails (non-zero) only for
/// this target.
fn task_cmd(dir: &Path, key: &str, in_slurm: bool, rep: &Reporter) -> Result<()> {
    let plan = Plan::read(dir)?;
    let t = &plan.targets[batch::find(&plan, key)?];
    let tdir = dir.join(&t.name);
    let lock = lock_out(&tdir)?;
    if batch::finished(&tdir) {
        Status::from_files(dir, t, State::Done, String::new()).write(dir)?;
        drop(lock);
        batch::write_summary(dir, &plan)?;
        rep.say(format!("{}: done already", t.name));
        return Ok(());
    }
    Status::from_files(dir, t, State::Running, String::new()).write(dir)?;
    let resumable = tdir.join("checkpoint.h5").exists();
    let result = if resumable {
        rep.say(format!("{}: resuming from its checkpoint", t.name));
        let a = ResumeCmd {
            dir: tdir.clone(),
            ..Default::default()
        };
        resume_settings(&a).and_then(|(s, c)| reconstruct_cmd(&s, Some(c), rep))
    } else {
        reconstruct_cmd(&t.settings, None, rep)
    };
    let (state, reason) = match &result {
        Ok(o) if o.complete => (State::Done, String::new()),
        Ok(_) => (State::Interrupted, "--max-time reached".into()),
        Err(e) => match e.downcast_ref::<Interrupted>() {
            Some(i) => (State::Interrupted, i.to_string()),
            None if interrupt::is_stop(e) => (State::Interrupted, format!("{e:#}")),
            None if super::exit_code(e) == super::EXIT_POOR_FIT => (State::Poor, String::new()),
            None => (State::Failed, format!("{e:#}")),
        },
    };
    Status::from_files(dir, t, state, reason).write(dir)?;
    drop(lock);
    batch::write_summary(dir, &plan)?;
    if let Err(e) = &result
        && in_slurm
        && interrupt::is_stop(e)
        && interrupt::requested() == Some(libc::SIGUSR1)
    {
        // The time-limit warning: run again from the checkpoint in a new allocation.
        slurm::requeue_self()?;
        rep.say(format!("{}: requeued", t.name));
    }
    match result {
        // A --max-time stop is resumable, not done: the engine hears 75.
        Ok(o) if !o.complete => Err(anyhow::Error::new(super::Coded {
            code: interrupt::EXIT_INTERRUPTED,
            error: anyhow!(
                "{}: stopped by --max-time; the next batch resumes it",
                t.name
            ),
        })),
        r => r.map(drop),
    }
}
