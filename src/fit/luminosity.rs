//! The star's luminosity from the data (`--star-luminosity auto`), by MODEL.md's
//! units: a star whose total counts in the frame are C has L = 4π a² C, with `a` the
//! side of one frame pixel in the run's length unit.

use super::settings::{REACHABLE_FACTOR, Settings};
use crate::fit::optimize::{Problem, brightness_bound};
use crate::prepare::Prepared;
use anyhow::Result;

/// L = 4π a² C: the star's total counts `counts` (frame units, over its whole PSF)
/// and the side `pixel_side` of one frame pixel in length units.
pub fn luminosity_from_counts(counts: f64, pixel_side: f64) -> f64 {
    4.0 * std::f64::consts::PI * pixel_side * pixel_side * counts
}

/// Counts of a star of magnitude `mag` with zero point `zp` (magnitude of one count).
pub fn counts_from_magnitude(mag: f64, zp: f64) -> f64 {
    10f64.powf(-0.4 * (mag - zp))
}

/// The frame's photometric zero point from its header, and the keyword that gave it.
pub fn header_zero_point(cards: &[String]) -> Option<(f64, &'static str)> {
    ["PHOTZP", "MAGZPT", "MAGZERO"].into_iter().find_map(|k| {
        crate::ingest::header_value(cards, k)
            .and_then(|v| v.trim().parse::<f64>().ok())
            .filter(|v| v.is_finite())
            .map(|v| (v, k))
    })
}

/// The least luminosity at which at most 1% of the weighted pixels are brighter (by
/// 3 sigma) than any dust can make them (see `brightness_bound`), for `problem`'s
/// geometry; the image is linear in L.
pub fn least_reachable(problem: &Problem) -> Result<f64> {
    let bound = brightness_bound(problem)?;
    let mut ratios: Vec<f64> = vec![];
    for ((t, w), b) in problem.target.iter().zip(&problem.weight).zip(&bound) {
        if *w > 0.0 {
            ratios.push(((t - 3.0 / w.sqrt()) / b.max(1e-300)).max(0.0));
        }
    }
    if ratios.is_empty() {
        return Ok(problem.star().luminosity);
    }
    ratios.sort_by(f64::total_cmp);
    let k = ((ratios.len() as f64 * 0.99) as usize).min(ratios.len() - 1);
    Ok(problem.star().luminosity * ratios[k].max(1e-300))
}

/// How the luminosity was found.
#[derive(Debug, Clone, PartialEq)]
pub enum Route {
    Given,
    StarCounts {
        counts: f64,
    },
    Magnitude {
        mag: f64,
        zero_point: f64,
        from: String,
    },
    Reachable {
        least: f64,
    },
}

/// The luminosity a run uses and a one-line note saying which route gave it (a
/// warning for the guess). `problem_l1` is the final level's problem with L = 1.
pub fn resolve(s: &Settings, p: &Prepared, problem_l1: &Problem) -> Result<(f64, Route, String)> {
    if !s.luminosity_auto {
        return Ok((s.star_luminosity, Route::Given, String::new()));
    }
    let a = s.cube_side / p.fine.side as f64;
    if let Some(c) = p.star_counts() {
        let l = luminosity_from_counts(c, a);
        return Ok((
            l,
            Route::StarCounts { counts: c },
            format!(
                "star luminosity {l:.4e} from the star's counts ({c:.4e} {}; L = 4 pi a^2 C, a = {a:.4e} {})",
                p.unit, s.length_unit
            ),
        ));
    }
    let zp = s
        .zero_point
        .map(|z| (z, "--zero-point".to_string()))
        .or_else(|| {
            header_zero_point(&p.frame.cards).map(|(z, k)| (z, format!("the header's {k}")))
        });
    if let (Some(m), Some((zp, from))) = (s.star_mag, zp) {
        let c = counts_from_magnitude(m, zp);
        let l = luminosity_from_counts(c, a);
        return Ok((
            l,
            Route::Magnitude {
                mag: m,
                zero_point: zp,
                from: from.clone(),
            },
            format!(
                "star luminosity {l:.4e} from magnitude {m} and zero point {zp} ({from}): {c:.4e} {} (L = 4 pi a^2 C)",
                p.unit
            ),
        ));
    }
    let least = least_reachable(problem_l1)?;
    let l = REACHABLE_FACTOR * least;
    Ok((
        l,
        Route::Reachable { least },
        format!(
            "warning: nothing measures the star (no unsaturated star counts, {}); star luminosity {l:.4e} = {REACHABLE_FACTOR} x the least that makes the image reachable ({least:.4e}): the absolute dust scale is a guess (give --star-luminosity, or --star-mag with --zero-point)",
            if s.star_mag.is_some() {
                "a magnitude but no zero point"
            } else {
                "no magnitude"
            }
        ),
    ))
}

/// With `--distance`: the run's lengths in pc, the cube's side the crop's angle (its
/// frame pixels times the WCS's pixel scale) at that distance (small angles).
/// Without, the settings as they are.
pub fn with_distance(s: &Settings, p: &Prepared) -> Result<Settings> {
    let Some(d) = s.distance_pc else {
        return Ok(s.clone());
    };
    let w = p.wcs_fine.as_ref().ok_or_else(|| {
        anyhow::anyhow!(
            "{}: --distance needs the frame's sky WCS (its pixel scale), and it has none; \
             give --cube-side S --length-unit pc instead",
            p.frame_path.display()
        )
    })?;
    let side = p.fine.side as f64 * w.pixel_scale().to_radians() * d;
    crate::model::volume::check_voxel_size(side / s.resolution as f64)
        .map_err(|e| anyhow::anyhow!("--distance {d}: {e}"))?;
    Ok(Settings {
        cube_side: side,
        length_unit: "pc".into(),
        ..s.clone()
    })
}

/// The frame's band: `--band`, else its FILTER card when that names a band.
fn band(s: &Settings, p: &Prepared) -> (Option<String>, String) {
    if let Some(b) = &s.band {
        return (Some(b.clone()), "--band".into());
    }
    match crate::ingest::header_value(&p.frame.cards, "FILTER") {
        Some(f) => {
            let f = f.trim().trim_matches('\'').trim().to_string();
            match crate::model::units::phot_band(&f) {
                Some(b) => (
                    Some(b.name.to_string()),
                    format!("the header's FILTER '{f}'"),
                ),
                None => (
                    None,
                    format!("the header's FILTER '{f}' names no band of U..K"),
                ),
            }
        }
        None => (None, "no --band and no FILTER card".into()),
    }
}

/// Records in a fitted volume what relates it to physical units (distance, zero point,
/// band, the dust model's opacity), the frame pixel's size, and its provenance (the
/// absolute input, OBJECT, the star on the sky).
pub fn stamp(vf: &mut crate::io::volume::VolumeFile, s: &Settings, p: &Prepared) {
    let zp = s
        .zero_point
        .map(|z| (z, "--zero-point".to_string()))
        .or_else(|| {
            header_zero_point(&p.frame.cards).map(|(z, k)| (z, format!("the header's {k}")))
        });
    let (band, band_source) = band(s, p);
    let (opacity, opacity_source) = crate::model::catalog::DustModel::default_model().opacity_in(
        band.as_deref()
            .and_then(crate::model::units::phot_band)
            .map(|b| b.name),
    );
    // As `resolve` chose: a guess when nothing measured the star.
    let guess =
        s.luminosity_auto && p.star_counts().is_none() && !(s.star_mag.is_some() && zp.is_some());
    vf.calibration = crate::model::units::Calibration {
        luminosity_guess: guess,
        distance_pc: s.distance_pc,
        zero_point: zp.as_ref().map(|z| z.0),
        zero_point_source: zp.map(|z| z.1).unwrap_or_default(),
        band,
        band_source,
        opacity_cm2_per_g: opacity,
        opacity_source,
    };
    vf.frame_pixel = Some(s.cube_side / p.fine.side as f64);
    let pr = &mut vf.provenance;
    pr.input_as_given = s.input.display().to_string();
    if let Some(a) = s
        .input_absolute
        .clone()
        .or_else(|| std::fs::canonicalize(&s.input).ok())
    {
        pr.input_file = a.display().to_string();
    }
    pr.object = crate::io::headers::object_of(&p.frame.cards)
        .or_else(|| s.target_name.clone())
        .unwrap_or_default();
    if let Ok(Some(w)) = crate::ingest::wcs::Wcs::from_cards(&p.frame.cards) {
        let (lon, lat) = w.pixel_to_world(p.star_frame.0, p.star_frame.1);
        pr.star_sky = Some([lon, lat]);
        pr.star_sky_frame = w
            .frame()
            .map(|f| f.describe().to_string())
            .unwrap_or_else(|_| "unknown".into());
    }
}

/// One line on what the volume means physically: the star in L_sun and the dust's
/// mass where the calibration allows, and which quantities stay relative.
pub fn physical_note(vf: &crate::io::volume::VolumeFile) -> String {
    let q = vf.quantities();
    let c = &vf.calibration;
    let mut parts = vec![];
    if let (Some(d), Some(pc), Some(au)) = (c.distance_pc, q.voxel_pc, q.voxel_au) {
        parts.push(format!("distance {d} pc: voxel {pc:.4e} pc = {au:.4e} au"));
    }
    if let (Some(l), Some(m)) = (q.star_band_lsun, q.star_abs_mag) {
        parts.push(format!(
            "star {l:.4e} L_sun in {} (M = {m:.2}; zero point {} from {}, band from {})",
            c.band.as_deref().unwrap_or("?"),
            c.zero_point.unwrap_or(f64::NAN),
            c.zero_point_source,
            c.band_source
        ));
    }
    if let (Some(lb), Some(r)) = (q.star_bol_lsun, q.star_radius_rsun) {
        parts.push(format!(
            "as a blackbody at {} K: {lb:.4e} L_sun bolometric, R = {r:.3} R_sun",
            vf.star_teff.unwrap_or(f64::NAN)
        ));
    }
    if let (Some(m), Some(g)) = (q.dust_mass_msun, q.density_g_cm3) {
        parts.push(format!(
            "dust mass {m:.4e} M_sun, densest column {:.3e} g cm^-2 (1 unit of density = {g:.4e} g cm^-3 for {} cm^2/g, {}; single scattering, uniform dust)",
            q.max_column_g_cm2.unwrap_or(f64::NAN),
            c.opacity_cm2_per_g,
            c.opacity_source
        ));
    }
    if !q.relative.is_empty() {
        parts.push(format!("relative: {}", q.relative.join("; ")));
    }
    format!("physical units: {}", parts.join("; "))
}
