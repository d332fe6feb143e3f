//! SIGTERM, SIGINT and SIGUSR1 (what a batch queue sends before a time limit or a
//! pre-emption) ask the run to stop: the handler only records the signal, and the run
//! loop writes a checkpoint at the next sweep boundary, the last state from which a
//! resume is exact, and ends with [`Interrupted`] (exit status [`EXIT_INTERRUPTED`]).

use std::sync::atomic::{AtomicI32, Ordering};

/// Exit status of a run stopped by a signal after writing its checkpoint:
/// EX_TEMPFAIL of sysexits.h, "try again later": `nebula3d resume DIR` continues.
pub const EXIT_INTERRUPTED: u8 = 75;

static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn record(sig: libc::c_int) {
    // Only an atomic store: nothing else is async-signal-safe.
    SIGNAL.store(sig, Ordering::SeqCst);
}

/// Installs the handlers (the command line does, for commands that fit).
pub fn install() -> std::io::Result<()> {
    for sig in [libc::SIGTERM, libc::SIGINT, libc::SIGUSR1] {
        unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = record as *const () as libc::sighandler_t;
            // SA_RESTART: a signal does not make reads and writes fail with EINTR.
            sa.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut sa.sa_mask);
            if libc::sigaction(sig, &sa, std::ptr::null_mut()) != 0 {
                return Err(std::io::Error::last_os_error());
            }
        }
    }
    // Slurm's `--signal=B:USR1@N` signals the batch shell only. A script that runs
    // nebula3d without `exec` and without a trap dies of it, and its child would run
    // on into the time limit: under Slurm the death of the parent is the warning.
    if std::env::var_os("SLURM_JOB_ID").is_some() {
        unsafe {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGUSR1 as libc::c_ulong);
        }
    }
    Ok(())
}

/// The signal received, if any.
pub fn requested() -> Option<i32> {
    match SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// Records `sig` as if it had arrived (a batch engine that stops its own work).
pub fn request(sig: i32) {
    SIGNAL.store(sig, Ordering::SeqCst);
}

pub fn signal_name(sig: i32) -> String {
    match sig {
        libc::SIGTERM => "SIGTERM".into(),
        libc::SIGINT => "SIGINT".into(),
        libc::SIGUSR1 => "SIGUSR1".into(),
        s => format!("signal {s}"),
    }
}

/// The error a run returns once it has checkpointed after a signal.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Interrupted {
    pub signal: i32,
    pub level: usize,
    pub sweep: usize,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "stopped by {}: checkpoint written at level {} sweep {}; `nebula3d resume` continues",
            signal_name(self.signal),
            self.level + 1,
            self.sweep
        )
    }
}

impl std::error::Error for Interrupted {}
