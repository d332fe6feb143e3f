//! FITS header cards that several outputs share: those of a rendered image (the
//! model, the view, provenance) and the crop's WCS stored as text in the volume file.

use crate::io::output::{Card, Header, card};
use crate::io::volume::VolumeFile;
use crate::model::scene::{Camera, Star, ViewSpec};
use std::path::Path;

/// Header cards of a rendered image: units, the model, the view and provenance.
pub fn image_header(
    vf: &VolumeFile,
    star: &Star,
    camera: &Camera,
    volume_path: &Path,
    backend: &str,
) -> Header {
    let v = &vf.volume;
    let mut h: Header = vec![
        card(
            "BUNIT",
            Card::Text(vf.image_unit.clone()),
            "surface brightness unit",
        ),
        card(
            "VIEW",
            Card::Text(camera.view.to_string()),
            "front, side or AZ,EL (deg)",
        ),
        card(
            "ALBEDO",
            Card::Real(vf.dust.albedo),
            "dust single-scattering albedo",
        ),
        card(
            "HG_G",
            Card::Real(vf.dust.g()),
            "Henyey-Greenstein asymmetry",
        ),
        card(
            "KAPPA",
            Card::Real(vf.dust.kappa),
            "extinction per density per length",
        ),
        card(
            "LSTAR",
            Card::Real(star.luminosity),
            "star luminosity, BUNIT * length^2",
        ),
        card(
            "STARX",
            Card::Real(star.position.x),
            "star x, length units from centre",
        ),
        card("STARY", Card::Real(star.position.y), "star y"),
        card(
            "STARZ",
            Card::Real(star.position.z),
            "star z (toward observer)",
        ),
        card(
            "VOXSIZE",
            Card::Real(v.voxel_size),
            "voxel edge, length units",
        ),
        card("LUNIT", Card::Text(vf.length_unit.clone()), "length unit"),
        card("VOLNX", Card::Int(v.nx as i64), "volume voxels along x"),
        card("VOLNY", Card::Int(v.ny as i64), "volume voxels along y"),
        card("VOLNZ", Card::Int(v.nz as i64), "volume voxels along z"),
        card(
            "PIXSIZE",
            Card::Real(camera.pixel_grid * v.voxel_size),
            "pixel edge, length units",
        ),
        card(
            "NRAYS",
            Card::Int((camera.oversample * camera.oversample) as i64),
            "rays averaged per pixel",
        ),
        card("BACKEND", Card::Text(backend.to_string()), "renderer"),
        card("PROGRAM", Card::Text(crate::version_string()), "software"),
        card(
            "VOLUME",
            Card::Text(
                volume_path
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
            ),
            "volume file",
        ),
    ];
    // The crop's WCS applies to the front view: as stored at the volume's own pixel
    // grid, resampled to the view's pixels otherwise (the view is centred on the box).
    if camera.view == ViewSpec::Front {
        if camera.pixel_grid == 1.0 && camera.width == v.nx && camera.height == v.ny {
            h.extend(wcs_cards(&vf.provenance.wcs));
        } else if let Some(w) = crate::io::export::sky_wcs(vf) {
            let f = camera.pixel_grid;
            let x0 = (v.nx as f64 - camera.width as f64 * f) / 2.0;
            let y0 = (v.ny as f64 - camera.height as f64 * f) / 2.0;
            h.extend(w.crop_resample(x0, y0, f).cards());
        }
    }
    h.extend(physical_cards(vf));
    h.extend(provenance_cards(
        &vf.provenance,
        &[format!(
            "rendered {} view of {} on {backend}",
            camera.view,
            volume_path.display()
        )],
    ));
    h
}

/// The time now, ISO 8601 UTC to the second (the FITS DATE format).
pub fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64);
    utc_iso(secs)
}

/// Seconds since 1970 as "YYYY-MM-DDThh:mm:ss" (Hinnant's civil-from-days).
pub fn utc_iso(secs: i64) -> String {
    let (days, rem) = (secs.div_euclid(86400), secs.rem_euclid(86400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// The provenance every FITS output carries: DATE (when written), ORIGIN, OBJECT
/// (when known), and HISTORY lines: the program's version, the input and its checksum,
/// the volume's date, and `settings` (the command's own, e.g. the fit's settings).
pub fn provenance_cards(p: &crate::io::volume::Provenance, settings: &[String]) -> Header {
    let mut h = vec![
        card(
            "DATE",
            Card::Text(utc_now()),
            "UTC date this file was written",
        ),
        card(
            "ORIGIN",
            Card::Text("nebula3d".into()),
            "software that wrote this file",
        ),
    ];
    if !p.object.is_empty() {
        h.push(card("OBJECT", Card::Text(p.object.clone()), "target"));
    }
    let mut history = vec![format!("written by {}", crate::version_string())];
    if !p.input_file.is_empty() {
        history.push(format!("input {} ({})", p.input_file, p.input_checksum));
    }
    if !p.date.is_empty() {
        history.push(format!(
            "volume by {} on {}",
            if p.program_version.is_empty() {
                "an unknown program"
            } else {
                &p.program_version
            },
            p.date
        ));
    }
    history.extend(settings.iter().cloned());
    h.extend(
        history
            .into_iter()
            .map(|t| card("HISTORY", Card::Text(t), "")),
    );
    h
}

/// The frame's OBJECT card, trimmed; None when absent or blank.
pub fn object_of(cards: &[String]) -> Option<String> {
    crate::ingest::header_value(cards, "OBJECT")
        .map(|o| o.trim().trim_matches('\'').trim().to_string())
        .filter(|o| !o.is_empty())
}

/// Cards of the volume's physical units, where its calibration gives them: distance,
/// voxel size in pc and au, the star in L_sun, the image unit in cgs, the dust's
/// conversion to g cm^-3 and its mass; `RELATIVE` comments name what stays relative.
pub fn physical_cards(vf: &VolumeFile) -> Header {
    let q = vf.quantities();
    let c = &vf.calibration;
    let mut h = Header::new();
    let mut real = |k: &str, v: Option<f64>, note: &str| {
        if let Some(v) = v {
            h.push(card(k, Card::Real(v), note));
        }
    };
    real("DISTANCE", c.distance_pc, "pc");
    real("VOXPC", q.voxel_pc, "voxel edge, pc");
    real("VOXAU", q.voxel_au, "voxel edge, AU");
    real(
        "ZEROPT",
        c.zero_point,
        "mag of one image unit per frame pixel",
    );
    real(
        "LSUNBAND",
        q.star_band_lsun,
        "star luminosity in the band, solLum",
    );
    real("LSUNBOL", q.star_bol_lsun, "blackbody at TEFF, solLum");
    real("RSTAR", q.star_radius_rsun, "blackbody radius, solRad");
    real(
        "INTCGS",
        q.intensity_cgs,
        "erg s-1 cm-2 Hz-1 sr-1 per BUNIT",
    );
    real(
        "OPACITY",
        (c.opacity_cm2_per_g > 0.0).then_some(c.opacity_cm2_per_g),
        "cm2 g-1",
    );
    real("RHOCGS", q.density_g_cm3, "g cm-3 per unit of density");
    real("DUSTMASS", q.dust_mass_msun, "dust mass, solMass");
    if let Some(b) = &c.band {
        h.push(card("BAND", Card::Text(b.clone()), "photometric band"));
    }
    for r in &q.relative {
        h.push(card("HISTORY", Card::Text(format!("relative: {r}")), ""));
    }
    h
}

/// Parses stored WCS header cards ("KEY = value / comment" lines) back into cards.
pub fn wcs_cards(text: &str) -> Header {
    let mut out = Header::new();
    for line in text.lines() {
        let Some((key, rest)) = line.split_once('=') else {
            continue;
        };
        let key = key.trim();
        if key.is_empty() || key.len() > 8 {
            continue;
        }
        let value = rest.split(" /").next().unwrap_or("").trim();
        let parsed = if let Some(s) = value.strip_prefix('\'') {
            Card::Text(s.trim_end_matches('\'').trim().to_string())
        } else if let Ok(i) = value.parse::<i64>() {
            Card::Int(i)
        } else if let Ok(f) = value.parse::<f64>() {
            Card::Real(f)
        } else {
            continue;
        };
        out.push(card(key, parsed, ""));
    }
    out
}

/// Cards as the 80-character records a FITS header holds (what `ingest` reads), for
/// tests and for headers kept as text.
pub fn card_lines(header: &Header) -> Vec<String> {
    header
        .iter()
        .map(|(k, v, _)| {
            let value = match v {
                // Upper-case exponent: FITS does not allow "1.6e1".
                Card::Real(x) => format!("{x:E}"),
                Card::Int(i) => i.to_string(),
                Card::Text(s) => format!("'{}'", s.replace('\'', "''")),
            };
            format!("{k:<8}= {value:>20}")
        })
        .collect()
}

/// SI prefixes the FITS standard allows (Table 7), longest first so "da" wins over "d".
const PREFIXES: [&str; 20] = [
    "da", "Y", "Z", "E", "P", "T", "G", "M", "k", "h", "d", "c", "m", "u", "n", "p", "f", "a", "z",
    "y",
];
/// Units that take SI prefixes (FITS standard, Tables 4 and 5).
const PREFIXABLE: [&str; 26] = [
    "m", "g", "s", "rad", "sr", "K", "A", "mol", "cd", "Hz", "J", "W", "V", "N", "Pa", "C", "Ohm",
    "S", "F", "Wb", "T", "H", "lm", "lx", "Jy", "eV",
];
/// Units without prefixes, in the spelling astropy's FITS parser accepts.
const PLAIN: [&str; 31] = [
    "deg", "arcmin", "arcsec", "mas", "min", "h", "d", "yr", "a", "AU", "lyr", "pc", "erg",
    "Angstrom", "adu", "count", "ct", "photon", "ph", "pixel", "pix", "voxel", "chan", "bin",
    "beam", "mag", "solMass", "solLum", "solRad", "barn", "bit",
];

/// One unit name in FITS spelling: exact names first (so "mJy" stays milli), then the
/// spellings people and other programs write ("ADU", "counts", "au", "ly", "um").
fn fits_unit_name(name: &str) -> Option<String> {
    if PLAIN.contains(&name) || PREFIXABLE.contains(&name) {
        return Some(name.to_string());
    }
    for p in PREFIXES {
        if let Some(base) = name.strip_prefix(p)
            && PREFIXABLE.contains(&base)
        {
            return Some(name.to_string());
        }
    }
    let alias = match name.to_ascii_lowercase().as_str() {
        "adu" | "adus" | "dn" => "adu",
        "count" | "counts" | "cts" => "count",
        "photons" => "photon",
        "pixels" => "pixel",
        "au" => "AU",
        "ly" | "lyr" => "lyr",
        "parsec" => "pc",
        "kpc" => "kpc",
        "micron" | "microns" | "um" => "um",
        "angstrom" => "Angstrom",
        "sec" => "s",
        "degree" | "degrees" => "deg",
        "jy" => "Jy",
        _ => return None,
    };
    Some(alias.to_string())
}

/// A unit string in the FITS standard's syntax (section 4.3) that astropy's FITS unit
/// parser takes without a warning: "ADU" -> "adu", "1/(ADU)^2" -> "adu-2",
/// "erg/s/cm^2" -> "erg s-1 cm-2". `None` when a part is no FITS unit (e.g. "cube",
/// "density"): the caller then leaves BUNIT/CUNIT out instead of writing an invalid one.
pub fn fits_unit(text: &str) -> Option<String> {
    let mut p = UnitParser {
        s: text.trim().as_bytes(),
        i: 0,
    };
    let factors = p.product()?;
    if p.i != p.s.len() {
        return None;
    }
    let mut merged: Vec<(String, i32)> = Vec::new();
    for (n, e) in factors {
        match merged.iter_mut().find(|(m, _)| *m == n) {
            Some(m) => m.1 += e,
            None => merged.push((n, e)),
        }
    }
    merged.retain(|(_, e)| *e != 0);
    if merged.is_empty() {
        return None;
    }
    let parts: Vec<String> = merged
        .into_iter()
        .map(|(n, e)| if e == 1 { n } else { format!("{n}{e}") })
        .collect();
    Some(parts.join(" "))
}

struct UnitParser<'a> {
    s: &'a [u8],
    i: usize,
}

impl UnitParser<'_> {
    fn peek(&self) -> Option<u8> {
        self.s.get(self.i).copied()
    }

    fn skip_spaces(&mut self) {
        while self.peek() == Some(b' ') {
            self.i += 1;
        }
    }

    /// A signed integer, optionally in parentheses: "2", "-2", "(-2)".
    fn int(&mut self) -> Option<i32> {
        let paren = self.peek() == Some(b'(');
        if paren {
            self.i += 1;
        }
        let start = self.i;
        if matches!(self.peek(), Some(b'+' | b'-')) {
            self.i += 1;
        }
        while self.peek().is_some_and(|c| c.is_ascii_digit()) {
            self.i += 1;
        }
        let v = std::str::from_utf8(&self.s[start..self.i])
            .ok()?
            .parse()
            .ok()?;
        if paren {
            (self.peek() == Some(b')')).then(|| self.i += 1)?;
        }
        Some(v)
    }

    /// Factors separated by spaces, '.' or '*'; '/' divides by the next factor.
    fn product(&mut self) -> Option<Vec<(String, i32)>> {
        let mut out = Vec::new();
        loop {
            self.skip_spaces();
            let sign = if self.peek() == Some(b'/') {
                self.i += 1;
                self.skip_spaces();
                -1
            } else {
                1
            };
            let factor = self.factor()?;
            let power = self.power()?;
            out.extend(factor.into_iter().map(|(n, e)| (n, e * power * sign)));
            self.skip_spaces();
            match self.peek() {
                None | Some(b')') => return Some(out),
                Some(b'.' | b'*') if self.s.get(self.i + 1) != Some(&b'*') => self.i += 1,
                _ => {}
            }
        }
    }

    /// "^N", "**N" or digits written straight after a name ("m2", "s-1"); else 1.
    fn power(&mut self) -> Option<i32> {
        if self.s[self.i..].starts_with(b"**") {
            self.i += 2;
            return self.int();
        }
        if self.peek() == Some(b'^') {
            self.i += 1;
            return self.int();
        }
        if matches!(self.peek(), Some(c) if c.is_ascii_digit() || c == b'-' || c == b'+') {
            return self.int();
        }
        Some(1)
    }

    fn factor(&mut self) -> Option<Vec<(String, i32)>> {
        match self.peek()? {
            b'(' => {
                self.i += 1;
                let inner = self.product()?;
                (self.peek() == Some(b')')).then(|| self.i += 1)?;
                Some(inner)
            }
            c if c.is_ascii_digit() => {
                // Only the "1" of "1/unit"; a scale factor is not a unit.
                (self.int()? == 1).then(Vec::new)
            }
            c if c.is_ascii_alphabetic() => {
                let start = self.i;
                while self.peek().is_some_and(|c| c.is_ascii_alphabetic()) {
                    self.i += 1;
                }
                let name = std::str::from_utf8(&self.s[start..self.i]).ok()?;
                Some(vec![(fits_unit_name(name)?, 1)])
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fits_unit;

    #[test]
    fn dates_are_iso_utc() {
        assert_eq!(super::utc_iso(0), "1970-01-01T00:00:00");
        assert_eq!(super::utc_iso(951_782_400), "2000-02-29T00:00:00");
        assert_eq!(super::utc_iso(1_798_761_599), "2026-12-31T23:59:59");
    }

    #[test]
    fn units_follow_the_fits_standard() {
        let cases = [
            ("ADU", Some("adu")),
            ("adu", Some("adu")),
            ("1/(ADU)^2", Some("adu-2")),
            ("1/(adu)**2", Some("adu-2")),
            ("counts", Some("count")),
            ("erg/s/cm^2", Some("erg s-1 cm-2")),
            ("W m-2 Hz-1", Some("W m-2 Hz-1")),
            ("mJy/beam", Some("mJy beam-1")),
            ("MJy/sr", Some("MJy sr-1")),
            ("au", Some("AU")),
            ("ly", Some("lyr")),
            ("pc", Some("pc")),
            ("cm", Some("cm")),
            ("1/(e-)^2", None),
            ("cube", None),
            ("density", None),
            ("arbitrary", None),
            ("", None),
            ("10**-17 erg", None),
            ("adu adu-1", None),
        ];
        for (input, want) in cases {
            assert_eq!(fits_unit(input).as_deref(), want, "{input:?}");
        }
    }
}
