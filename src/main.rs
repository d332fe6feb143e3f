use std::process::ExitCode;

fn main() -> ExitCode {
    match nebula3d::cli::main() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: each context layer joined by ": ".
            eprintln!("nebula3d: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
