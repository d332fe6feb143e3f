//! Lock files: one run at a time in a folder. The lock is an flock(2) on
//! `DIR/.nebula3d.lock`, so the kernel releases it when the process ends, however it
//! ends (kill -9 included): a stale lock file never keeps anyone out.

use anyhow::{Context, Result, bail};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

pub const LOCK_FILE: &str = ".nebula3d.lock";

/// Held while a run writes into its folder; released on drop.
#[derive(Debug)]
pub struct DirLock {
    _file: std::fs::File,
    pub path: PathBuf,
    /// The folder did not exist before: a run refused before writing anything leaves
    /// no empty folder behind.
    created: bool,
}

impl Drop for DirLock {
    fn drop(&mut self) {
        let Some(dir) = self.path.parent() else {
            return;
        };
        let only_lock = std::fs::read_dir(dir)
            .map(|mut it| it.all(|e| e.is_ok_and(|e| e.file_name() == LOCK_FILE)))
            .unwrap_or(false);
        if self.created && only_lock {
            let _ = std::fs::remove_file(&self.path);
            let _ = std::fs::remove_dir(dir);
        }
    }
}

/// Opens the lock file without following a symbolic link (a link would have the
/// run write "pid N on HOST" over the file it points at) and without blocking on a
/// FIFO; anything but a regular file is refused by name.
fn open(dir: &Path) -> Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    let path = dir.join(LOCK_FILE);
    let not_a_file = |what: &str| {
        crate::error::refused(anyhow::anyhow!(
            "{}: the lock file is {what}, not a file; remove it (nebula3d writes a plain file there)",
            path.display()
        ))
    };
    if let Ok(m) = std::fs::symlink_metadata(&path)
        && !m.is_file()
    {
        return Err(not_a_file(super::paths::kind_of(m.file_type())));
    }
    let f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(&path)
        .map_err(|e| match e.raw_os_error() {
            Some(libc::ELOOP) => not_a_file("a symbolic link"),
            _ => anyhow::Error::new(e)
                .context(format!("{}: cannot open the lock file", path.display())),
        })?;
    let m = f
        .metadata()
        .with_context(|| format!("{}: cannot open the lock file", path.display()))?;
    if !m.is_file() {
        return Err(not_a_file(super::paths::kind_of(m.file_type())));
    }
    Ok(f)
}

fn try_flock(f: &std::fs::File) -> bool {
    unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) == 0 }
}

impl DirLock {
    /// Creates the folder if needed and takes its lock, or says which process holds it.
    pub fn acquire(dir: &Path) -> Result<Self> {
        let created = !dir.exists();
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create the folder", dir.display()))?;
        let mut f = open(dir)?;
        if !try_flock(&f) {
            let mut who = String::new();
            let _ = f.read_to_string(&mut who);
            bail!(
                "{}: another nebula3d run is writing into this folder ({}); wait for it to end or choose another --out",
                dir.display(),
                who.trim()
            );
        }
        // Who holds it, for the message above (the lock itself is the flock).
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
        f.set_len(0)?;
        f.rewind()?;
        write!(f, "pid {} on {}", std::process::id(), host.trim())?;
        Ok(Self {
            _file: f,
            path: dir.join(LOCK_FILE),
            created,
        })
    }

    /// True when a live process holds the lock of `dir` (its run is going on).
    pub fn is_held(dir: &Path) -> bool {
        if !dir.join(LOCK_FILE).exists() {
            return false;
        }
        match open(dir) {
            // Taking it and dropping it at once releases it again.
            Ok(f) => !try_flock(&f),
            Err(_) => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_is_refused_until_the_first_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let a = DirLock::acquire(dir.path()).unwrap();
        // flock locks belong to the open file description: a second open conflicts
        // even in the same process, as a second process would.
        let e = DirLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(e.contains("another nebula3d run"), "{e}");
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        assert!(DirLock::is_held(dir.path()));
        drop(a);
        assert!(!DirLock::is_held(dir.path()));
        DirLock::acquire(dir.path()).unwrap();
    }
}
