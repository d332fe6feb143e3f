//! Survey batches: many targets, each a whole run into `DIR/<name>/`, on this machine
//! (`local`) or as one Slurm job array (`slurm`). The batch folder holds the plan
//! (`batch.json`: every target's validated settings), one `status.json` per target,
//! and `summary.csv`. Each target is run by its own process (`nebula3d batch task`),
//! so one target's failure or crash never stops the others, and a target that was
//! stopped resumes from its checkpoint: the batch is idempotent.

pub mod index;
pub mod local;
pub mod slurm;

use crate::fit::quality::Grade;
use crate::fit::report::Numbers;
use crate::fit::{Checkpoint, Settings};
use crate::io::{atomic, lock::DirLock};
use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const PLAN_FILE: &str = "batch.json";
pub const STATUS_FILE: &str = "status.json";
pub const SUMMARY_FILE: &str = "summary.csv";

/// One target: its name (its folder under the batch folder) and its settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Target {
    pub name: String,
    pub settings: Settings,
}

/// Every target of a batch, written to `DIR/batch.json` before anything runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub targets: Vec<Target>,
}

/// A target name becomes a folder: letters, digits, '-', '_' and '.', not starting with '.'.
pub fn check_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
    if !ok {
        bail!("target name '{name}' must be letters, digits, '-', '_' or '.' (it names a folder)");
    }
    Ok(())
}

impl Plan {
    pub fn new(targets: Vec<Target>) -> Result<Self> {
        if targets.is_empty() {
            bail!("no targets");
        }
        let mut seen = std::collections::HashSet::new();
        for t in &targets {
            check_name(&t.name)?;
            if !seen.insert(t.name.as_str()) {
                bail!("target '{}' appears twice", t.name);
            }
        }
        Ok(Self { targets })
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(PLAN_FILE);
        atomic::write_bytes(&path, serde_json::to_string_pretty(self)?.as_bytes())
            .with_context(|| format!("{}: cannot write", path.display()))
    }

    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(PLAN_FILE);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: not a batch folder (no {PLAN_FILE})", dir.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: unreadable", path.display()))
    }
}

/// Where a target stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum State {
    /// Not started.
    Pending,
    /// A process holds the target's lock now.
    Running,
    /// Stopped by a signal after a checkpoint (or by --max-time): resumes.
    Interrupted,
    /// Its process ended without saying why (killed, node lost): resumes.
    Stopped,
    Done,
    /// Ran to the end, but the fit is far above the noise (exit status 3).
    Poor,
    Failed,
}

impl State {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Pending => "pending",
            Self::Running => "running",
            Self::Interrupted => "interrupted",
            Self::Stopped => "stopped",
            Self::Done => "done",
            Self::Poor => "poor",
            Self::Failed => "failed",
        }
    }

    /// Nothing more will happen to it without a new `batch` command.
    pub fn ended(&self) -> bool {
        matches!(self, Self::Done | Self::Poor | Self::Failed)
    }
}

/// One row of summary.csv (and of `batch status --json`); written by the target's task
/// as `DIR/<name>/status.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub name: String,
    pub status: State,
    /// Why it failed or stopped (empty when done).
    pub reason: String,
    /// Grid size of the level reached (0 before the first checkpoint).
    pub level: usize,
    pub sweeps: usize,
    /// Fitting time over all attempts, from the checkpoint.
    pub seconds: f64,
    pub final_error: Option<f64>,
    /// The star luminosity the fit used (None while `auto` has not resolved it).
    pub luminosity: Option<f64>,
    /// The volume file, once the target is done.
    pub volume: Option<PathBuf>,
    /// chi² per measured pixel of the finished fit (its report.json).
    #[serde(default)]
    pub chi2_per_pixel: Option<f64>,
    /// Share of the target's pixels masked.
    #[serde(default)]
    pub masked_share: Option<f64>,
    /// κ·M, the dust's extinction cross-section, in the run's length unit².
    #[serde(default)]
    pub extinction_area: Option<f64>,
    /// Dust mass in solar masses where the length unit is physical.
    #[serde(default)]
    pub mass_msun: Option<f64>,
}

impl Status {
    /// The numbers as the target's checkpoint and report have them; a finished
    /// target whose report grades the fit poor is `poor`, with the reason.
    pub fn from_files(dir: &Path, t: &Target, status: State, reason: String) -> Self {
        let tdir = dir.join(&t.name);
        let c = Checkpoint::read(&tdir.join("checkpoint.h5")).ok();
        let volume = tdir.join("volume.h5");
        let report = (matches!(status, State::Done | State::Poor))
            .then(|| Numbers::read(&tdir.join(crate::fit::report::REPORT_JSON)))
            .flatten();
        let (status, reason) = match &report {
            Some(r) if r.quality.grade == Grade::Poor => (
                State::Poor,
                if reason.is_empty() {
                    r.quality.summary()
                } else {
                    reason
                },
            ),
            _ => (status, reason),
        };
        let done = matches!(status, State::Done | State::Poor);
        Self {
            name: t.name.clone(),
            status,
            reason,
            level: c
                .as_ref()
                .and_then(|c| c.settings.levels.get(c.level).copied())
                .unwrap_or(0),
            sweeps: c.as_ref().map(|c| c.log.len()).unwrap_or(0),
            seconds: c.as_ref().map(|c| c.elapsed).unwrap_or(0.0),
            final_error: c.as_ref().and_then(|c| c.log.last()).map(|l| l.err),
            // What the fit used: the volume's once it is written, the settings' when
            // given, unknown while `--star-luminosity auto` has not resolved it.
            luminosity: if done && volume.exists() {
                crate::io::volume::VolumeFile::read(&volume)
                    .ok()
                    .map(|v| v.star_luminosity)
            } else {
                (!t.settings.luminosity_auto).then_some(t.settings.star_luminosity)
            },
            volume: (done && volume.exists()).then_some(volume),
            chi2_per_pixel: report.as_ref().map(|r| r.quality.chi2_per_pixel),
            masked_share: report.as_ref().map(|r| r.quality.masked_share),
            extinction_area: report.as_ref().map(|r| r.extinction_area),
            mass_msun: report.as_ref().and_then(|r| r.mass_msun),
        }
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(&self.name).join(STATUS_FILE);
        atomic::write_bytes(&path, serde_json::to_string_pretty(self)?.as_bytes())
            .with_context(|| format!("{}: cannot write", path.display()))
    }
}

/// True when the target's last run finished and wrote its volume.
pub fn finished(tdir: &Path) -> bool {
    tdir.join("volume.h5").exists()
        && Checkpoint::read(&tdir.join("checkpoint.h5"))
            .map(|c| c.finished)
            .unwrap_or(false)
}

/// Where every target stands, from its status file and its lock: a target whose
/// status says running but whose lock nobody holds was killed and is "stopped".
pub fn statuses(dir: &Path, plan: &Plan) -> Vec<Status> {
    plan.targets
        .iter()
        .map(|t| {
            let tdir = dir.join(&t.name);
            let file: Option<Status> = std::fs::read_to_string(tdir.join(STATUS_FILE))
                .ok()
                .and_then(|s| serde_json::from_str(&s).ok());
            let held = DirLock::is_held(&tdir);
            match file {
                _ if held => Status::from_files(dir, t, State::Running, String::new()),
                Some(s) if s.status == State::Running => Status::from_files(
                    dir,
                    t,
                    State::Stopped,
                    "its process ended without a word (killed?); the next batch resumes it".into(),
                ),
                Some(s) => s,
                // A checkpoint and no word of how it ended: stopped, resumable.
                None if tdir.join("checkpoint.h5").exists() => Status::from_files(
                    dir,
                    t,
                    State::Interrupted,
                    "stopped with a checkpoint; the next batch resumes it".into(),
                ),
                None => Status::from_files(dir, t, State::Pending, String::new()),
            }
        })
        .collect()
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\"").replace('\n', " "))
    } else {
        s.to_string()
    }
}

fn opt(v: Option<f64>, f: impl Fn(f64) -> String) -> String {
    v.map(f).unwrap_or_default()
}

/// summary.csv: one line per target, in the plan's order.
pub fn summary_csv(rows: &[Status]) -> String {
    let mut out = String::from(
        "name,status,reason,level,sweeps,seconds,final_error,luminosity,volume,chi2_per_pixel,masked_share,extinction_area,mass_msun\n",
    );
    for r in rows {
        out += &[
            csv_field(&r.name),
            r.status.name().into(),
            csv_field(&r.reason),
            r.level.to_string(),
            r.sweeps.to_string(),
            format!("{:.1}", r.seconds),
            r.final_error
                .map(|e| format!("{e:.6e}"))
                .unwrap_or_default(),
            r.luminosity.map(|l| format!("{l:e}")).unwrap_or_default(),
            csv_field(
                &r.volume
                    .as_ref()
                    .map(|v| v.display().to_string())
                    .unwrap_or_default(),
            ),
            opt(r.chi2_per_pixel, |v| format!("{v:.4}")),
            opt(r.masked_share, |v| format!("{v:.4}")),
            opt(r.extinction_area, |v| format!("{v:.6e}")),
            opt(r.mass_msun, |v| format!("{v:.4e}")),
        ]
        .join(",");
        out.push('\n');
    }
    out
}

/// Rewrites DIR/summary.csv and DIR/index.html from the targets' files; returns
/// the rows.
pub fn write_summary(dir: &Path, plan: &Plan) -> Result<Vec<Status>> {
    let rows = statuses(dir, plan);
    let path = dir.join(SUMMARY_FILE);
    atomic::write_bytes(&path, summary_csv(&rows).as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))?;
    index::write(dir, &rows)?;
    Ok(rows)
}

/// The index of a target by name or number.
pub fn find(plan: &Plan, key: &str) -> Result<usize> {
    if let Ok(i) = key.parse::<usize>()
        && i < plan.targets.len()
    {
        return Ok(i);
    }
    plan.targets
        .iter()
        .position(|t| t.name == key)
        .ok_or_else(|| anyhow!("no target '{key}' in this batch"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_quotes_what_needs_it() {
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("plain"), "plain");
        assert_eq!(csv_field("say \"x\", y"), "\"say \"\"x\"\", y\"");
    }

    #[test]
    fn names_that_are_not_folders_are_refused() {
        for bad in ["", ".", "..", "a/b", "a b", ".hidden"] {
            assert!(check_name(bad).is_err(), "{bad}");
        }
        check_name("ngc7023_r-1.2").unwrap();
    }
}
