//! Errors the library gives for input it refuses: the command line maps [`Refused`] to
//! exit status 2 (README, "One contract for every command"), as it does its own
//! `cli::invalid`, without the library knowing about the command line.

/// Input that cannot be used (a star off the frame, a star too faint to light the
/// image, files that disagree): not a failure of the run. Its message names the file
/// or the option.
#[derive(Debug)]
pub struct Refused(pub anyhow::Error);

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#}", self.0)
    }
}

impl std::error::Error for Refused {}

/// Marks `error` as refused input (exit status 2 at the command line).
pub fn refused(error: impl Into<anyhow::Error>) -> anyhow::Error {
    anyhow::Error::new(Refused(error.into()))
}

/// Whether `e`, or an error it wraps, is refused input.
pub fn is_refused(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<Refused>().is_some())
}

/// A number for a message: short whatever its size (1e308 is not 309 digits).
pub fn num(x: f64) -> String {
    if x.is_finite() && x != 0.0 && (x.abs() >= 1e6 || x.abs() < 1e-3) {
        format!("{x:.4e}")
    } else if x.is_finite() {
        let s = format!("{x:.3}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        if s.is_empty() || s == "-" {
            "0".into()
        } else {
            s.into()
        }
    } else {
        format!("{x}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_stay_short() {
        assert_eq!(num(1e308), "1.0000e308");
        assert_eq!(num(200.0), "200");
        assert_eq!(num(-5.25), "-5.25");
        assert_eq!(num(0.0), "0");
        assert!(num(f64::NAN) == "NaN");
        let e = refused(anyhow::anyhow!("x"));
        assert!(is_refused(&e.context("file")));
    }
}
