//! SIGTERM, SIGINT and SIGUSR1 (what a batch queue sends before a time limit or a
//! pre-emption) ask the run to stop: the signal is only recorded, and the run loop
//! writes a checkpoint at the next sweep boundary, the last state from which a resume
//! is exact, and ends with [`Interrupted`] (exit status [`EXIT_INTERRUPTED`]).
//!
//! The binary blocks the three signals in its first thread before any other starts
//! ([`start_signal_thread`]), so every thread (rayon's, the OpenCL driver's) inherits
//! the mask, and one thread of its own takes them with `sigwait(2)`. A handler
//! installed with `sigaction` is process-wide: PoCL installs its own SIGUSR1 handler
//! when it starts, after ours, and SIGUSR1 was then lost on the OpenCL backend. A
//! blocked signal runs no handler at all, whoever installed one.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

/// Exit status of a run stopped by a signal after writing its checkpoint:
/// EX_TEMPFAIL of sysexits.h, "try again later": `nebula3d resume DIR` continues.
pub const EXIT_INTERRUPTED: u8 = 75;

static SIGNAL: AtomicI32 = AtomicI32::new(0);
/// The signal thread runs (the binary started it).
static THREAD: AtomicBool = AtomicBool::new(false);
/// A command that checkpoints asked for the signals ([`install`]); before that they
/// do what they do by default (end the process).
static ARMED: AtomicBool = AtomicBool::new(false);

const SIGNALS: [libc::c_int; 3] = [libc::SIGTERM, libc::SIGINT, libc::SIGUSR1];

fn signal_set() -> libc::sigset_t {
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for sig in SIGNALS {
            libc::sigaddset(&mut set, sig);
        }
        set
    }
}

extern "C" fn record(sig: libc::c_int) {
    // Only an atomic store: nothing else is async-signal-safe.
    SIGNAL.store(sig, Ordering::SeqCst);
}

/// Blocks SIGTERM, SIGINT and SIGUSR1 in the calling thread and starts the thread
/// that waits for them. Call it first in `main`, before any thread starts: threads
/// inherit the mask. Until [`install`], a signal ends the process as by default.
pub fn start_signal_thread() -> std::io::Result<()> {
    let set = signal_set();
    let rc = unsafe { libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) };
    if rc != 0 {
        return Err(std::io::Error::from_raw_os_error(rc));
    }
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            loop {
                let mut sig: libc::c_int = 0;
                if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
                    continue;
                }
                if ARMED.load(Ordering::SeqCst) {
                    SIGNAL.store(sig, Ordering::SeqCst);
                } else {
                    // Not a command that checkpoints: the default action (the end of
                    // the process, as if no thread had blocked it).
                    unsafe {
                        libc::signal(sig, libc::SIG_DFL);
                        let mut one: libc::sigset_t = std::mem::zeroed();
                        libc::sigemptyset(&mut one);
                        libc::sigaddset(&mut one, sig);
                        libc::pthread_sigmask(libc::SIG_UNBLOCK, &one, std::ptr::null_mut());
                        libc::raise(sig);
                    }
                }
            }
        })?;
    THREAD.store(true, Ordering::SeqCst);
    Ok(())
}

/// Asks for the signals (the command line does, for commands that fit): from now on
/// they are recorded. Where the signal thread runs (the binary) nothing else is
/// needed; else (a library user) handlers record them.
pub fn install() -> std::io::Result<()> {
    ARMED.store(true, Ordering::SeqCst);
    if !THREAD.load(Ordering::SeqCst) {
        for sig in SIGNALS {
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

/// A run stopped by a signal after its last checkpoint, outside the sweeps (the
/// uncertainty ensemble, which runs after the fit's final checkpoint): exit status
/// [`EXIT_INTERRUPTED`]; `resume` rebuilds the fit from that checkpoint and does the
/// rest again.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stopped {
    pub signal: i32,
    /// What was stopped, as "the uncertainty ensemble (member 2 of 8)".
    pub during: String,
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "stopped by {} during {}: the fit's final checkpoint is written; `nebula3d resume` continues",
            signal_name(self.signal),
            self.during
        )
    }
}

impl std::error::Error for Stopped {}

/// Whether `e` is a stop by a signal (exit status [`EXIT_INTERRUPTED`]).
pub fn is_stop(e: &anyhow::Error) -> bool {
    e.chain()
        .any(|c| c.downcast_ref::<Interrupted>().is_some() || c.downcast_ref::<Stopped>().is_some())
}
