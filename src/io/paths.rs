//! Paths the program reads and writes: inputs that are regular files (a FIFO with no
//! writer would block the open for ever), and outputs that stay inside a run's folder
//! without following a symbolic link out of it.

use anyhow::{Result, anyhow};
use std::path::{Component, Path, PathBuf};

/// What a file that is not a regular file is, for a message.
pub fn kind_of(t: std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_dir() {
        "a folder"
    } else if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_symlink() {
        "a symbolic link"
    } else {
        "not a regular file"
    }
}

/// `path` is a regular file (a link to one included), or the error says what it is,
/// in one line naming it, without opening it: opening a FIFO that no one writes blocks
/// for ever. A missing file passes (the caller says "no such file" its own way).
/// Refused input: exit status 2.
pub fn input_file(path: &Path, what: &str) -> Result<()> {
    match std::fs::metadata(path) {
        Ok(m) if !m.file_type().is_file() => Err(crate::error::refused(anyhow!(
            "{}: is {}, not a file; {what} must be a regular file",
            path.display(),
            kind_of(m.file_type())
        ))),
        _ => Ok(()),
    }
}

/// Opens `path` for reading after [`input_file`]'s check, with `O_NONBLOCK` besides
/// (a FIFO put in its place after the check still cannot block), then back to blocking
/// reads.
pub fn open_input(path: &Path, what: &str) -> Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    input_file(path, what)?;
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(|e| anyhow!("{}: cannot read {what}: {e}", path.display()))?;
    let m = f
        .metadata()
        .map_err(|e| anyhow!("{}: cannot read {what}: {e}", path.display()))?;
    if !m.file_type().is_file() {
        return Err(crate::error::refused(anyhow!(
            "{}: is {}, not a file; {what} must be a regular file",
            path.display(),
            kind_of(m.file_type())
        )));
    }
    unsafe {
        use std::os::fd::AsRawFd;
        let fd = f.as_raw_fd();
        let flags = libc::fcntl(fd, libc::F_GETFL);
        libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK);
    }
    Ok(f)
}

/// Reads a text input (a pipeline or a TOML file) after [`open_input`].
pub fn read_text(path: &Path, what: &str) -> Result<String> {
    use std::io::Read;
    let mut f = open_input(path, what)?;
    let mut s = String::new();
    f.read_to_string(&mut s)
        .map_err(|e| anyhow!("{}: cannot read {what}: {e}", path.display()))?;
    Ok(s)
}

/// The place of `p` (an output named by a pipeline, a catalog or a flag) inside the run
/// folder `root`: a relative path without `..`, or an absolute one that lies under
/// `root` as the folder is spelled or canonically. Every component that exists below
/// `root` is checked: a symbolic link, or a file where a folder is needed, is refused,
/// so nothing is written through a link out of the folder. The final component may not
/// be a link, a folder (unless `dir_ok`) or a special file. Returns `root/p`.
/// Refused input: exit status 2.
pub fn inside(root: &Path, p: &Path, dir_ok: bool) -> Result<PathBuf> {
    let refuse = |why: String| {
        crate::error::refused(anyhow!(
            "{}: {why}; outputs stay inside the run's folder {}",
            p.display(),
            root.display()
        ))
    };
    let rel: PathBuf = if let Ok(r) = p.strip_prefix(root) {
        r.to_path_buf()
    } else if p.is_absolute() {
        let canon = std::fs::canonicalize(root).unwrap_or_else(|_| root.to_path_buf());
        let abs_root = std::path::absolute(root).unwrap_or_else(|_| root.to_path_buf());
        let stripped = p
            .strip_prefix(&abs_root)
            .or_else(|_| p.strip_prefix(&canon))
            .or_else(|_| p.strip_prefix(root))
            .map_err(|_| refuse("an absolute path outside the run's folder".into()))?;
        stripped.to_path_buf()
    } else {
        p.to_path_buf()
    };
    let mut parts = vec![];
    for c in rel.components() {
        match c {
            Component::Normal(s) => parts.push(s.to_owned()),
            Component::CurDir => {}
            _ => return Err(refuse("climbs out of the run's folder (`..`)".into())),
        }
    }
    if parts.is_empty() {
        return Err(refuse(
            "names the run's folder itself, not a file in it".into(),
        ));
    }
    let mut here = root.to_path_buf();
    let last = parts.len() - 1;
    for (i, part) in parts.iter().enumerate() {
        here.push(part);
        match std::fs::symlink_metadata(&here) {
            Err(_) => break,
            Ok(m) if m.file_type().is_symlink() => {
                return Err(refuse(format!(
                    "{} is a symbolic link; nebula3d does not follow links out of the run's folder",
                    here.display()
                )));
            }
            Ok(m) if i < last && !m.is_dir() => {
                return Err(refuse(format!("{} is not a folder", here.display())));
            }
            Ok(m) if i == last && !(m.is_file() || (dir_ok && m.is_dir())) => {
                return Err(refuse(format!(
                    "{} is {}",
                    here.display(),
                    kind_of(m.file_type())
                )));
            }
            Ok(_) => {}
        }
    }
    let mut full = root.to_path_buf();
    full.extend(&parts);
    Ok(full)
}

/// Creates the folders between `root` and `file` (checked by [`inside`]), one at a time,
/// refusing any that is a link.
pub fn create_parents(root: &Path, file: &Path) -> Result<()> {
    let Ok(rel) = file.strip_prefix(root) else {
        return Ok(());
    };
    let mut here = root.to_path_buf();
    let comps: Vec<_> = rel.components().collect();
    for c in comps.iter().take(comps.len().saturating_sub(1)) {
        here.push(c);
        match std::fs::symlink_metadata(&here) {
            Ok(m) if m.is_dir() => {}
            Ok(_) => {
                return Err(crate::error::refused(anyhow!(
                    "{}: is not a folder (a link or a file); outputs stay inside the run's folder",
                    here.display()
                )));
            }
            Err(_) => std::fs::create_dir(&here)
                .map_err(|e| anyhow!("{}: cannot create the folder: {e}", here.display()))?,
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_stay_inside_and_links_are_not_followed() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("run");
        std::fs::create_dir(&root).unwrap();
        assert_eq!(
            inside(&root, Path::new("views/a.png"), false).unwrap(),
            root.join("views/a.png")
        );
        assert!(inside(&root, Path::new("../x.png"), false).is_err());
        assert!(inside(&root, Path::new("/etc/x.png"), false).is_err());
        assert!(inside(&root, &root.join("y.png"), false).is_ok());
        std::os::unix::fs::symlink(d.path(), root.join("link")).unwrap();
        let e = inside(&root, Path::new("link/x.png"), false).unwrap_err();
        assert!(crate::error::is_refused(&e), "{e:#}");
        assert!(inside(&root, Path::new("link"), true).is_err());
        create_parents(&root, &root.join("views/deep/a.png")).unwrap();
        assert!(root.join("views/deep").is_dir());
        assert!(create_parents(&root, &root.join("link/a.png")).is_err());
    }

    #[test]
    fn a_fifo_is_refused_without_blocking() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("f.fits");
        let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = open_input(&p, "a frame").unwrap_err();
        assert!(format!("{e:#}").contains("FIFO"), "{e:#}");
        assert!(input_file(&d.path().join("none"), "x").is_ok());
    }
}
