//! The one table of ranges for every numeric option and pipeline value: checked where
//! a value is parsed (clap for flags, `check` for pipeline files), appended to each
//! option's `--help`, and printed in the README (`markdown`, kept equal by a test).
//! A value outside its range is refused with exit status 2, never run into a panic,
//! an overflow or an hour of work.

use anyhow::{Result, bail};

/// A closed range of an option's values and why it ends where it does.
#[derive(Debug, Clone, Copy)]
pub struct Range {
    /// The long option name (the pipeline key is the same with underscores).
    pub option: &'static str,
    pub min: f64,
    pub max: f64,
    /// Whole numbers only.
    pub integer: bool,
    pub unit: &'static str,
    pub why: &'static str,
}

const fn real(
    option: &'static str,
    min: f64,
    max: f64,
    unit: &'static str,
    why: &'static str,
) -> Range {
    Range {
        option,
        min,
        max,
        integer: false,
        unit,
        why,
    }
}

const fn int(
    option: &'static str,
    min: f64,
    max: f64,
    unit: &'static str,
    why: &'static str,
) -> Range {
    Range {
        option,
        min,
        max,
        integer: true,
        unit,
        why,
    }
}

/// Every ranged option of every command, by long name (an option of the same name
/// means the same quantity in every command).
pub const RANGES: &[Range] = &[
    int(
        "resolution",
        1.0,
        4096.0,
        "px or voxels",
        "a side; memory is checked too",
    ),
    int("crop", 1.0, 100_000.0, "px", "a frame side"),
    int("plane", 1.0, 100_000.0, "", "a plane of the cube"),
    real(
        "psf-fwhm",
        0.5,
        200.0,
        "px",
        "star models and masks grow with it",
    ),
    real(
        "mask-radius-scale",
        0.0,
        20.0,
        "",
        "mask radii grow with it (and their memory)",
    ),
    real(
        "detect-sigma",
        0.5,
        1000.0,
        "sigma",
        "a detection threshold",
    ),
    int(
        "levels",
        1.0,
        12.0,
        "",
        "levels halve the side down to 8 voxels",
    ),
    int("sweeps", 0.0, 100_000.0, "", "sweeps per level"),
    real(
        "star-luminosity",
        1e-30,
        1e60,
        "image units x length^2",
        "finite renders in float32",
    ),
    real(
        "star-mag",
        -30.0,
        40.0,
        "mag",
        "the brightest to the faintest star",
    ),
    real("zero-point", -10.0, 50.0, "mag", "magnitude of one count"),
    real("prior-weight", 0.0, 1e12, "", "weight against chi^2"),
    real(
        "albedo",
        1e-3,
        1.0,
        "",
        "a fraction; dust that scatters nothing shows nothing",
    ),
    real(
        "g",
        -0.99,
        0.99,
        "",
        "Henyey-Greenstein needs |g| < 1; dust has about 0.6",
    ),
    real(
        "kappa",
        1e-20,
        1e20,
        "per density and length",
        "kappa x cube side must also be in [1e-12, 1e12]",
    ),
    real(
        "cube-side",
        1e-12,
        1e17,
        "length units",
        "voxels must be in [1e-15, 1e15] length units",
    ),
    real(
        "max-time",
        1e-3,
        1e9,
        "s",
        "up to about 30 years; a checkpoint resumes",
    ),
    real("checkpoint-every", 0.0, 1e9, "s", "0 = every sweep"),
    real("smooth", 0.0, 10.0, "voxels", "a Gaussian sigma"),
    real(
        "masked-weight",
        0.0,
        1.0,
        "",
        "a fraction of the median weight",
    ),
    real("teff", 1000.0, 1e6, "K", "stellar temperatures"),
    int("size", 1.0, 16384.0, "px", "an image side"),
    int(
        "oversample",
        1.0,
        64.0,
        "rays per pixel side",
        "cost grows as its square",
    ),
    int("turntable", 1.0, 10_000.0, "frames", ""),
    int("starfield", 0.0, 1_000_000.0, "stars", ""),
    real(
        "tau",
        0.0,
        100.0,
        "",
        "optical depth; beyond 100 no light escapes",
    ),
    real(
        "opacity",
        1e-3,
        1e8,
        "cm^2/g",
        "dust opacities are 1e2 to 1e5",
    ),
    real("star-radius", 1e-3, 1e4, "R_sun", "stellar radii"),
    real(
        "distance",
        1e-3,
        1e10,
        "pc",
        "from the solar system to the edge of the universe",
    ),
    int("runs", 1.0, 1000.0, "", "timed runs per case"),
    int("sizes", 1.0, 4096.0, "voxels", "a cube side"),
    int("jobs", 1.0, 10_000.0, "", "targets at a time"),
    int("time-limit", 1.0, 525_600.0, "min", "up to a year"),
    int(
        "signal-lead",
        1.0,
        86_400.0,
        "s",
        "up to a day before the limit",
    ),
];

/// The length units a fit or an export may be in.
pub const LENGTH_UNITS: &[&str] = &["cube", "pc", "au", "ly", "km", "m", "cm"];

pub fn find(option: &str) -> Option<&'static Range> {
    RANGES.iter().find(|r| r.option == option)
}

fn fmt_num(x: f64) -> String {
    if x == 0.0 || (1e-3..1e6).contains(&x.abs()) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

impl Range {
    pub fn text(&self) -> String {
        format!(
            "[{}, {}]{}",
            fmt_num(self.min),
            fmt_num(self.max),
            if self.unit.is_empty() {
                String::new()
            } else {
                format!(" {}", self.unit)
            }
        )
    }

    /// Why `value` is outside the range, or None when it is inside.
    pub fn problem(&self, value: f64) -> Option<String> {
        let whole = !self.integer || value.fract() == 0.0;
        if value.is_finite() && (self.min..=self.max).contains(&value) && whole {
            return None;
        }
        Some(format!(
            "must be {}within {}{}",
            if self.integer { "a whole number " } else { "" },
            self.text(),
            if self.why.is_empty() {
                String::new()
            } else {
                format!(" ({})", self.why)
            }
        ))
    }

    /// `value` if it is inside the range; the refusal names the option, the value,
    /// the range and why.
    pub fn check(&self, value: f64) -> Result<f64> {
        match self.problem(value) {
            Some(p) => bail!("--{} {}: {p}", self.option, fmt_num(value)),
            None => Ok(value),
        }
    }
}

/// Checks `value` of `option` against the table (a pipeline file's value, or one
/// computed from flags); options without a row pass.
pub fn check(option: &str, value: f64) -> Result<f64> {
    match find(option) {
        Some(r) => r.check(value),
        None => Ok(value),
    }
}

pub fn check_opt(option: &str, value: Option<f64>) -> Result<Option<f64>> {
    value.map(|v| check(option, v)).transpose()
}

/// The range of a whole-number option given as an integer.
pub fn check_int<T: Copy + TryInto<i64>>(option: &str, value: Option<T>) -> Result<Option<T>> {
    if let Some(v) = value {
        let x = v.try_into().map(|i| i as f64).unwrap_or(f64::INFINITY);
        check(option, x)?;
    }
    Ok(value)
}

fn range_of(option: &'static str) -> &'static Range {
    find(option).unwrap_or_else(|| panic!("no range for --{option} in cli::ranges::RANGES"))
}

/// A clap value parser of a real number in `option`'s range.
pub fn real_in(option: &'static str) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync {
    move |s: &str| {
        let r = range_of(option);
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("'{s}' is not a number (--{option} is within {})", r.text()))?;
        r.problem(v).map_or(Ok(v), Err)
    }
}

/// A clap value parser of a whole number in `option`'s range.
pub fn int_in<T: TryFrom<i64> + Clone + Send + Sync + 'static>(
    option: &'static str,
) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync {
    move |s: &str| {
        let r = range_of(option);
        let bad = || {
            format!(
                "'{s}' is not a whole number (--{option} is within {})",
                r.text()
            )
        };
        let v: i64 = s.trim().parse().map_err(|_| bad())?;
        if let Some(p) = r.problem(v as f64) {
            return Err(p);
        }
        T::try_from(v).map_err(|_| bad())
    }
}

/// A clap value parser of a length unit name.
pub fn length_unit(s: &str) -> Result<String, String> {
    check_length_unit(s).map_err(|e| e.to_string())
}

pub fn check_length_unit(s: &str) -> Result<String> {
    let t = s.trim();
    match LENGTH_UNITS.iter().find(|u| u.eq_ignore_ascii_case(t)) {
        Some(u) => Ok(u.to_string()),
        None if t.eq_ignore_ascii_case("lyr") => Ok("ly".into()),
        None => bail!(
            "--length-unit '{s}' is not one of {}",
            LENGTH_UNITS.join(", ")
        ),
    }
}

/// Appends the option's range to its help (every command's, one table).
pub fn annotate(a: clap::Arg) -> clap::Arg {
    let Some(r) = a.get_long().and_then(find) else {
        return a;
    };
    let help = a.get_help().map(|h| h.to_string()).unwrap_or_default();
    let sep = if help.is_empty() { "" } else { " " };
    a.help(format!("{help}{sep}[range {}]", r.text()))
}

/// The table as the README shows it.
pub fn markdown() -> String {
    let mut s = String::from("| option | range | why |\n|---|---|---|\n");
    for r in RANGES {
        s += &format!(
            "| `--{}` | {}{} | {} |\n",
            r.option,
            r.text(),
            if r.integer { ", whole" } else { "" },
            r.why
        );
    }
    s += &format!(
        "| `--length-unit` | {} | named units only |\n",
        LENGTH_UNITS.join(", ")
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_range_is_ordered_and_refuses_its_edges_outside() {
        for r in RANGES {
            assert!(r.min < r.max, "{}", r.option);
            assert!(
                r.check(r.min).is_ok() && r.check(r.max).is_ok(),
                "{}",
                r.option
            );
            for bad in [f64::NAN, f64::INFINITY, r.max * 2.0 + 1.0, r.min - 1.0] {
                assert!(r.check(bad).is_err(), "--{} {bad}", r.option);
            }
        }
        assert!(check("kappa", 1e-300).is_err() && check("max-time", 1e30).is_err());
        assert!(check("crop", 2.5).is_err() && check("crop", 3.0).is_ok());
        assert!(length_unit("furlong").is_err() && length_unit("PC").unwrap() == "pc");
    }

    #[test]
    fn the_readme_shows_this_table() {
        let readme = include_str!("../../README.md");
        assert!(
            readme.contains(&markdown()),
            "README.md's ranges table differs from cli::ranges::markdown():\n{}",
            markdown()
        );
    }
}
