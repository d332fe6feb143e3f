use nebula3d::fit::interrupt::EXIT_INTERRUPTED;
use std::process::ExitCode;

/// One line: every context layer joined by ": ", and any line breaks a library put in
/// its message (HDF5, clap) folded into spaces.
fn one_line(text: &str) -> String {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
}

/// Errors go to standard error as one line; with --json also to standard output as
/// `{"type": "error", "message": ..., "exit_code": ...}`, like every other result.
fn fail(message: &str, code: u8, json: bool) -> ExitCode {
    let message = one_line(message);
    eprintln!("nebula3d: error: {message}");
    if json {
        println!(
            "{}",
            serde_json::json!({"type": "error", "message": message, "exit_code": code})
        );
    }
    ExitCode::from(code)
}

fn main() -> ExitCode {
    // First, before any thread starts: every thread inherits the blocked signals, and
    // one thread of ours takes them (fit/interrupt.rs).
    if let Err(e) = nebula3d::fit::interrupt::start_signal_thread() {
        return fail(
            &format!("cannot start the signal thread: {e}"),
            1,
            std::env::args().any(|a| a == "--json"),
        );
    }
    // --json is global; it is looked for by hand so a command line clap refuses still
    // gets its error as JSON.
    let json = std::env::args().skip(1).any(|a| a == "--json");
    let cli = match nebula3d::cli::parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            return match e.kind() {
                ErrorKind::DisplayHelp | ErrorKind::DisplayVersion => {
                    let _ = e.print();
                    ExitCode::SUCCESS
                }
                ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
                    let _ = e.print();
                    ExitCode::from(nebula3d::cli::EXIT_INVALID_VALUE)
                }
                _ => fail(
                    &nebula3d::cli::clap_error_line(&e),
                    nebula3d::cli::EXIT_INVALID_VALUE,
                    json,
                ),
            };
        }
    };
    match nebula3d::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e)
            if nebula3d::fit::interrupt::is_stop(&e)
                || nebula3d::cli::exit_code(&e) == EXIT_INTERRUPTED =>
        {
            // Not a failure: the checkpoint is written and `resume` continues.
            eprintln!("nebula3d: {e:#}");
            if json {
                println!(
                    "{}",
                    serde_json::json!({"type": "interrupted", "message": format!("{e:#}"), "exit_code": EXIT_INTERRUPTED})
                );
            }
            ExitCode::from(EXIT_INTERRUPTED)
        }
        Err(e) => fail(&format!("{e:#}"), nebula3d::cli::exit_code(&e), json),
    }
}
