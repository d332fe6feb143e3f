//! Atomic output: every file is written under a temporary name in the same folder and
//! renamed into place only when complete, so a crash or an error never leaves a
//! half-written file where a user expects a good one. Writers must report every error
//! up to their last flush (a full disk often shows only there); `write_with` then
//! syncs the file to disk before the rename, so a late error is caught too.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// A temporary path beside `path` (same folder, so the rename is atomic).
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".into());
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = format!(".{name}.tmp-{}-{n}", std::process::id());
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.join(tmp),
        _ => PathBuf::from(tmp),
    }
}

/// Runs `write` on a temporary path, syncs it, then renames it to `path`; on any
/// error the temporary file is removed and `path` is left as it was.
pub fn write_with<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&Path) -> Result<()>,
{
    if let Some(dir) = path.parent()
        && !dir.as_os_str().is_empty()
        && !dir.is_dir()
    {
        if dir.exists() {
            bail!("{} is a file, not a folder", dir.display());
        }
        bail!("folder {} does not exist", dir.display());
    }
    if path.is_dir() {
        bail!("{} is a folder", path.display());
    }
    refuse_special(path)?;
    let tmp = temp_path(path);
    // Try the folder first, so a read-only one gets the system's reason and not a
    // library's status code (cfitsio's 105, HDF5's stack).
    if let Err(e) = std::fs::File::create(&tmp) {
        let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
        bail!(
            "cannot write into folder {}: {e}",
            dir.unwrap_or(Path::new(".")).display()
        );
    }
    let _ = std::fs::remove_file(&tmp);
    let result = write(&tmp).and_then(|()| {
        // Data a writer handed to the kernel can still fail to reach the disk
        // (delayed allocation on a full disk): sync before the rename makes it visible.
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .context("cannot sync to disk")?;
        std::fs::rename(&tmp, path).context("cannot rename the temporary file into place")
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    // Every error names the file ("No space left on device" alone names none).
    let shown = path.display().to_string();
    result.map_err(|e| {
        if format!("{e:#}").contains(&shown) {
            e
        } else {
            e.context(shown)
        }
    })
}

/// What is at `path` (following links) is nothing or a regular file: the rename would
/// put a file in place of a device, a FIFO or a socket (as root, /dev/null itself).
pub fn refuse_special(path: &Path) -> Result<()> {
    use std::os::unix::fs::FileTypeExt;
    let Ok(m) = std::fs::metadata(path) else {
        return Ok(());
    };
    let t = m.file_type();
    let kind = if t.is_file() {
        return Ok(());
    } else if t.is_dir() {
        "a folder"
    } else if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    };
    bail!(
        "{} is {kind}; nebula3d writes only regular files: choose another name",
        path.display()
    )
}

/// `bytes` to `path`, atomically.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_with(path, |tmp| Ok(std::fs::write(tmp, bytes)?))
}

/// A PNG, encoded in memory first: `image`'s own `save` drops the error of its final
/// flush, which on a full disk leaves an empty file and reports success.
pub fn write_png(path: &Path, img: &image::DynamicImage) -> Result<()> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)?;
    write_bytes(path, buf.get_ref())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("x.bin");
        let r = write_with(&out, |tmp| {
            std::fs::write(tmp, b"partial")?;
            bail!("boom")
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        write_with(&out, |tmp| Ok(std::fs::write(tmp, b"ok")?)).unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"ok");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn special_files_are_refused_and_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("pipe.h5");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
        let e = write_bytes(&fifo, b"x").unwrap_err().to_string();
        assert!(e.contains("FIFO") && e.contains("pipe.h5"), "{e}");
        use std::os::unix::fs::FileTypeExt;
        assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo());
        let e = write_bytes(Path::new("/dev/null"), b"x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("character device"), "{e}");
        // A link to a regular file is followed like the file.
        let real = dir.path().join("real.bin");
        std::fs::write(&real, b"old").unwrap();
        let link = dir.path().join("link.bin");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        write_bytes(&link, b"new").unwrap();
    }

    #[test]
    fn errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("z.bin");
        let e = write_with(&out, |_| bail!("No space left on device (os error 28)")).unwrap_err();
        assert!(format!("{e:#}").contains("z.bin"), "{e:#}");
    }

    #[test]
    fn a_writer_that_leaves_no_file_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("y.bin");
        assert!(write_with(&out, |_| Ok(())).is_err());
        assert!(!out.exists());
    }
}
