//! HDF5 files a user gives are read once in a child process first. The system's HDF5
//! library (1.10) can crash (SIGSEGV) or loop forever on a damaged file (the fuzz
//! tests found both, docs/RELIABILITY.md); no Rust code can catch that, but a child
//! can die in our place, and the user gets one line instead of a core dump.

use crate::fit::Checkpoint;
use crate::io::volume::VolumeFile;
use anyhow::{Result, bail};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// What the child reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kind {
    Volume,
    Checkpoint,
}

/// How long the child may take: long enough for a large volume on a slow disk;
/// `NEBULA3D_PROBE_SECONDS` changes it (tests use a short one).
fn limit() -> Duration {
    let s = std::env::var("NEBULA3D_PROBE_SECONDS")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .filter(|v| v.is_finite() && *v > 0.0)
        .unwrap_or(120.0);
    Duration::from_secs_f64(s)
}

/// The hidden `probe-hdf5` command, run in the child: reads the file as `kind`.
/// With NEBULA3D_PROBE_DIGEST=FILE (the fuzzer) it writes a digest of what it read
/// there, so a damaged file read as other numbers can be told from the original.
pub fn probe_cmd(kind: Kind, path: &Path) -> Result<()> {
    let digest = match kind {
        Kind::Volume => {
            let digest = VolumeFile::read(path)?.checksum();
            // A file read without a checksum (another tool's, or one whose checksum
            // attribute was lost) cannot have its numbers vouched for: say so.
            let checked = crate::io::h5::open(path)
                .and_then(|f| f.attr(crate::io::volume::CHECKSUM_ATTR))
                .is_ok();
            if checked {
                digest
            } else {
                format!("{digest} unverified")
            }
        }
        Kind::Checkpoint => {
            let c = Checkpoint::read(path)?;
            crate::io::volume::sha256_parts(&[
                &crate::io::volume::f32_bytes(&c.density),
                serde_json::to_string(&c.settings)?.as_bytes(),
                format!("{} {} {}", c.level, c.sweep, c.elapsed).as_bytes(),
            ])
        }
    };
    if let Some(p) = std::env::var_os("NEBULA3D_PROBE_DIGEST") {
        std::fs::write(p, digest)?;
    }
    Ok(())
}

/// How the child ended.
#[derive(Debug, Clone, PartialEq)]
pub enum ChildEnd {
    /// Exit status 0 (read) or another (refused, with its one-line error on stderr).
    Exited(i32, String),
    /// Killed by a signal: the C library crashed.
    Crashed(String),
    /// Still reading after the time limit, then killed.
    TimedOut(f64),
}

/// Reads `path` as `kind` in a child process running `exe` (`exe probe-hdf5 KIND
/// PATH`), within the time limit.
pub fn run_child(exe: &Path, kind: Kind, path: &Path) -> Result<ChildEnd> {
    let kind_name = match kind {
        Kind::Volume => "volume",
        Kind::Checkpoint => "checkpoint",
    };
    let mut child = Command::new(exe)
        .args(["probe-hdf5", kind_name])
        .arg(path)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()?;
    let (t0, limit) = (Instant::now(), limit());
    loop {
        if let Some(status) = child.try_wait()? {
            let mut bytes = vec![];
            if let Some(mut e) = child.stderr.take() {
                use std::io::Read;
                let _ = e.read_to_end(&mut bytes);
            }
            // A damaged file's bytes may reach the message: not necessarily UTF-8.
            let err = String::from_utf8_lossy(&bytes).into_owned();
            return Ok(match status.code() {
                Some(c) => ChildEnd::Exited(c, err),
                None => ChildEnd::Crashed(status.to_string()),
            });
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return Ok(ChildEnd::TimedOut(limit.as_secs_f64()));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Ok when a child read or refused `path` normally (the caller's own read then
/// gives the same result in process); an error naming the file when the child
/// crashed, hung or panicked.
pub fn check(exe: &Path, kind: Kind, path: &Path) -> Result<()> {
    let end = match run_child(exe, kind, path) {
        Ok(end) => end,
        // Without a child (no process slots) the file is read in process as before.
        Err(_) => return Ok(()),
    };
    match end {
        ChildEnd::Exited(0..=2, _) => Ok(()),
        ChildEnd::Exited(c, _) => bail!(
            "{}: reading this file failed inside nebula3d (exit status {c}); this is a bug, please report it with the file",
            path.display()
        ),
        ChildEnd::Crashed(s) => bail!(
            "{}: the HDF5 library crashed reading this file ({s}); it is damaged",
            path.display()
        ),
        ChildEnd::TimedOut(t) => bail!(
            "{}: the HDF5 library did not finish reading this file in {t:.0} s; it is damaged",
            path.display()
        ),
    }
}

fn this_exe() -> Option<std::path::PathBuf> {
    std::env::current_exe().ok()
}

/// `VolumeFile::read`, after a child has read the file safely.
pub fn read_volume(path: &Path) -> Result<VolumeFile> {
    crate::io::paths::input_file(path, "a volume file")?;
    if let Some(exe) = this_exe() {
        check(&exe, Kind::Volume, path)?;
    }
    VolumeFile::read(path)
}

/// `Checkpoint::read`, after a child has read the file safely.
pub fn read_checkpoint(path: &Path) -> Result<Checkpoint> {
    crate::io::paths::input_file(path, "a checkpoint")?;
    if path.exists()
        && let Some(exe) = this_exe()
    {
        check(&exe, Kind::Checkpoint, path)?;
    }
    Checkpoint::read(path)
}
