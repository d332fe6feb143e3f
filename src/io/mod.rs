//! Files: FITS headers and writers, PNG, the HDF5 volume file, exports for simulation
//! codes, and atomic writes (temporary file, then rename) that every writer uses.

pub mod atomic;
pub mod export;
pub mod headers;
pub mod lock;
pub mod output;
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
