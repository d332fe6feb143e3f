//! Files: FITS headers and writers, PNG, the HDF5 volume file, exports for simulation
//! codes, and atomic writes (temporary file, then rename) that every writer uses.

pub mod atomic;
pub mod export;
pub mod headers;
pub mod lock;
pub mod output;
pub mod paths;
pub mod volume;

/// Runs `f`, turning a panic into `Err` without the panic message on stderr: for the
/// few library calls that panic on a damaged file instead of returning an error. The
/// message is silenced for this thread only (a hook installed once, which defers to
/// the previous hook everywhere else).
pub fn catch_quietly<T>(f: impl FnOnce() -> T) -> std::thread::Result<T> {
    use std::cell::Cell;
    thread_local!(static QUIET: Cell<bool> = const { Cell::new(false) });
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !QUIET.with(Cell::get) {
                previous(info)
            }
        }));
    });
    let was = QUIET.with(|q| q.replace(true));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    QUIET.with(|q| q.set(was));
    r
}

/// Opens HDF5 files without HDF5's own file locks. Our writes are atomic (a temporary
/// file, then a rename) and run folders have their own lock (`io::lock`), so the locks
/// protect nothing here, and they do harm: HDF5 opens files without close-on-exec, so
/// a child process started while a file is open inherits its lock, and a later open of
/// that file, in any process, fails until the child ends.
pub mod h5 {
    use hdf5_metno as hdf5;
    use std::path::Path;

    fn builder() -> hdf5::FileBuilder {
        let mut b = hdf5::File::with_options();
        b.with_fapl(|p| p.file_locking(false));
        b
    }

    pub fn open(path: &Path) -> hdf5::Result<hdf5::File> {
        builder().open(path)
    }

    pub fn open_rw(path: &Path) -> hdf5::Result<hdf5::File> {
        builder().open_rw(path)
    }

    pub fn create(path: &Path) -> hdf5::Result<hdf5::File> {
        builder().create(path)
    }
}
