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
///
/// Where the noise is as large as the signal (a picture noise model's fractional floor
/// of tens of percent), 3 sigma below the target is at or under 0 for most pixels, and
/// the few left above it (faint ones a noise spike lifted) set a luminosity thousands
/// of times too low: unless a tenth of the weighted pixels stand 3 sigma above 0, the
/// target's own values set the least instead.
pub fn least_reachable(problem: &Problem) -> Result<f64> {
    let bound = brightness_bound(problem)?;
    let lit = |shift: f64| -> Vec<f64> {
        let mut ratios: Vec<f64> = vec![];
        for ((t, w), b) in problem.target.iter().zip(&problem.weight).zip(&bound) {
            if *w > 0.0 {
                ratios.push(((t - shift / w.sqrt()) / b.max(1e-300)).max(0.0));
            }
        }
        ratios.sort_by(f64::total_cmp);
        ratios
    };
    let percentile = |ratios: &[f64]| {
        let k = ((ratios.len() as f64 * 0.99) as usize).min(ratios.len() - 1);
        ratios[k]
    };
    let noisy = lit(3.0);
    if noisy.is_empty() {
        return Ok(problem.star().luminosity);
    }
    let significant = noisy.iter().filter(|r| **r > 0.0).count();
    let ratio = if significant * 10 >= noisy.len() {
        percentile(&noisy)
    } else {
        percentile(&lit(0.0))
    };
    Ok(problem.star().luminosity * ratio.max(1e-300))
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

/// A route in a few words (the per-star list of a run with several stars).
pub fn route_words(r: &Route) -> String {
    match r {
        Route::Given => "given".into(),
        Route::StarCounts { counts } => format!("from the star's counts ({counts:.4e})"),
        Route::Magnitude {
            mag, zero_point, ..
        } => {
            format!("from magnitude {mag} and zero point {zero_point}")
        }
        Route::Reachable { .. } => "a guess (4 x the least reachable)".into(),
    }
}

/// How one star's luminosity is set in a fit with several stars.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StarLuminosity {
    /// A number (`--star-luminosity L`; for the primary also `auto`, by the routes above).
    Given(f64),
    /// Fitted with the density: the image is linear in each star's luminosity at
    /// fixed densities, so the luminosities are solved exactly (non-negative least
    /// squares) for the densities at every sweep boundary (variable projection).
    Fit,
    /// `dmag` magnitudes fainter than star `to` (0-based): L = L_to 10^(-0.4 dmag).
    Tied { to: usize, dmag: f64 },
    /// From the star's own counts in the frame (`--star-luminosity auto` for a
    /// further star): L = 4π a² C, with C from prepare's model of it; resolved to
    /// `Given` before the fit (`counts_of_others`).
    Counts,
}

/// Resolves the further stars' `Counts` specs to `Given` from prepare's photometry,
/// with a note per star; refuses a star prepare could not measure.
pub fn counts_of_others(s: &Settings, p: &Prepared) -> Result<(Vec<StarLuminosity>, Vec<String>)> {
    let a = s.cube_side / p.fine.side as f64;
    let mut notes = vec![];
    let specs = s
        .star_luminosities
        .iter()
        .enumerate()
        .map(|(k, spec)| match spec {
            StarLuminosity::Counts if k > 0 => {
                let c = p.other_stars_flux.get(k - 1).copied().flatten().ok_or_else(|| {
                    anyhow::anyhow!(
                        "star {}: prepare fitted no unsaturated model of it to measure its counts \
                         (--star-luminosity auto); give its luminosity, fit, or --star-dmag {}=D",
                        k + 1,
                        k + 1
                    )
                })?;
                let l = luminosity_from_counts(c, a);
                notes.push(format!(
                    "star {}: luminosity {l:.4e} from its counts ({c:.4e} {}; L = 4 pi a^2 C)",
                    k + 1,
                    p.unit
                ));
                Ok(StarLuminosity::Given(l))
            }
            other => Ok(*other),
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((specs, notes))
}

/// The stars whose luminosities move together: per free parameter, its stars and
/// each one's factor (1 for the fitted star, 10^(-0.4 dmag) for those tied to it).
pub type FreeGroups = Vec<Vec<(usize, f64)>>;

/// What fits the luminosities: the groups, and per star its own image in the target
/// at unit luminosity where the target keeps the star's light (its PSF times
/// 1/(4π h²), MODEL.md's L = 4π a² C per level pixel of side h). Dust alone hardly
/// tells a star's luminosity (a brighter star lights less dust the same), its own
/// light does; a star's light in the target is taken out of the density's target.
#[derive(Debug, Clone, Default)]
pub struct Free {
    pub groups: FreeGroups,
    pub points: Vec<Option<Vec<f64>>>,
}

impl Free {
    pub fn is_empty(&self) -> bool {
        self.groups.is_empty()
    }

    /// The unit images of the stars with their own light added where it is kept.
    fn with_points(&self, mut unit: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
        for (u, p) in unit.iter_mut().zip(&self.points) {
            if let Some(p) = p {
                u.iter_mut().zip(p).for_each(|(a, b)| *a += b);
            }
        }
        unit
    }

    /// `target` less the stars' own light at luminosities `lums`.
    pub fn dust_target(&self, target: &[f64], lums: &[f64]) -> Vec<f64> {
        let mut t = target.to_vec();
        for (p, l) in self.points.iter().zip(lums) {
            if let Some(p) = p {
                t.iter_mut().zip(p).for_each(|(a, b)| *a -= l * b);
            }
        }
        t
    }

    /// The luminosities that best fit `target` (the target with the stars' light) for
    /// the dust's images `unit` of each star at unit luminosity (`project`).
    pub fn solve(
        &self,
        unit: Vec<Vec<f64>>,
        lums: &[f64],
        target: &[f64],
        weight: &[f64],
    ) -> Vec<f64> {
        project(&self.with_points(unit), lums, &self.groups, target, weight)
    }
}

/// Resolves every star's starting luminosity and the free groups from the specs:
/// `primary` is star 0's luminosity as `resolve` found it (also the start of fitted
/// stars); ties may chain but not loop.
pub fn star_luminosities(specs: &[StarLuminosity], primary: f64) -> Result<(Vec<f64>, FreeGroups)> {
    let n = specs.len().max(1);
    // Each star's root (a given or fitted star) and its factor relative to it.
    let root = |k: usize| -> Result<(usize, f64)> {
        let (mut i, mut f, mut hops) = (k, 1.0, 0);
        while let Some(StarLuminosity::Tied { to, dmag }) = specs.get(i).copied() {
            if to >= n {
                anyhow::bail!(
                    "star {} is tied to star {} by --star-dmag, and there are only {n} stars",
                    i + 1,
                    to + 1
                );
            }
            if !dmag.is_finite() {
                anyhow::bail!("--star-dmag for star {}: {dmag} is not a magnitude", i + 1);
            }
            f *= 10f64.powf(-0.4 * dmag);
            i = to;
            hops += 1;
            if hops > n {
                anyhow::bail!("--star-dmag ties star {} to itself (through a loop)", k + 1);
            }
        }
        Ok((i, f))
    };
    let mut lums = Vec::with_capacity(n);
    let mut groups: FreeGroups = vec![];
    let mut group_of = vec![usize::MAX; n];
    for k in 0..n {
        let (r, f) = root(k)?;
        let base = match specs.get(r).copied() {
            Some(StarLuminosity::Given(l)) if r > 0 => l,
            _ => primary,
        };
        let l = base * f;
        crate::model::volume::check_luminosity(l)
            .map_err(|e| anyhow::anyhow!("star {}: {e}", k + 1))?;
        lums.push(l);
        if specs.get(r) == Some(&StarLuminosity::Fit) {
            if group_of[r] == usize::MAX {
                group_of[r] = groups.len();
                groups.push(vec![]);
            }
            groups[group_of[r]].push((k, f));
        }
    }
    Ok((lums, groups))
}

/// How each star's luminosity was set, in words (log line, report).
pub fn star_routes(specs: &[StarLuminosity], n: usize, primary: &str) -> Vec<String> {
    (0..n)
        .map(|k| match specs.get(k) {
            Some(StarLuminosity::Fit) => {
                "fitted (non-negative least squares at fixed densities)".into()
            }
            Some(StarLuminosity::Tied { to, dmag }) => {
                format!("tied: {dmag} mag fainter than star {}", to + 1)
            }
            Some(StarLuminosity::Counts) if k > 0 => "from the star's counts".into(),
            _ if k == 0 => primary.to_string(),
            _ => "given".into(),
        })
        .collect()
}

/// Luminosities that best fit `target` for images `unit[k]` of each star at unit
/// luminosity: stars outside `groups` keep `lums`, each group's scale is found by
/// non-negative weighted least squares (every support tried; groups are few). A
/// group whose best scale is 0 keeps a trace (1e-9 of the brightest star), since a
/// star needs a positive luminosity.
pub fn project(
    unit: &[Vec<f64>],
    lums: &[f64],
    groups: &FreeGroups,
    target: &[f64],
    weight: &[f64],
) -> Vec<f64> {
    let m = groups.len();
    if m == 0 || m > 12 {
        return lums.to_vec();
    }
    let free: Vec<bool> = (0..lums.len())
        .map(|k| groups.iter().any(|g| g.iter().any(|e| e.0 == k)))
        .collect();
    let npx = target.len();
    // The residual the free stars must explain, and their columns.
    let rest: Vec<f64> = (0..npx)
        .map(|p| {
            target[p]
                - (0..lums.len())
                    .filter(|&k| !free[k])
                    .map(|k| lums[k] * unit[k][p])
                    .sum::<f64>()
        })
        .collect();
    let cols: Vec<Vec<f64>> = groups
        .iter()
        .map(|g| {
            (0..npx)
                .map(|p| g.iter().map(|&(k, f)| f * unit[k][p]).sum())
                .collect()
        })
        .collect();
    let dot = |a: &[f64], b: &[f64]| -> f64 {
        a.iter()
            .zip(b)
            .zip(weight)
            .map(|((x, y), w)| w * x * y)
            .sum()
    };
    let ata: Vec<Vec<f64>> = cols
        .iter()
        .map(|a| cols.iter().map(|b| dot(a, b)).collect())
        .collect();
    let atb: Vec<f64> = cols.iter().map(|a| dot(a, &rest)).collect();
    // Err(a) - Σ w rest² = aᵀ AᵀA a - 2 aᵀ Aᵀb.
    let value = |a: &[f64]| -> f64 {
        let mut v = 0.0;
        for i in 0..m {
            v -= 2.0 * a[i] * atb[i];
            for j in 0..m {
                v += a[i] * ata[i][j] * a[j];
            }
        }
        v
    };
    let mut best = vec![0.0; m];
    let mut best_v = 0.0;
    for mask in 1u32..(1 << m) {
        let idx: Vec<usize> = (0..m).filter(|&i| mask & (1 << i) != 0).collect();
        let Some(x) = solve(
            idx.iter()
                .map(|&i| idx.iter().map(|&j| ata[i][j]).collect())
                .collect(),
            idx.iter().map(|&i| atb[i]).collect(),
        ) else {
            continue;
        };
        if x.iter().any(|&v| !(v >= 0.0 && v.is_finite())) {
            continue;
        }
        let mut a = vec![0.0; m];
        for (&i, &v) in idx.iter().zip(&x) {
            a[i] = v;
        }
        let v = value(&a);
        if v < best_v {
            (best, best_v) = (a, v);
        }
    }
    let floor = 1e-9 * lums.iter().fold(0.0f64, |a, &b| a.max(b));
    let mut out = lums.to_vec();
    for (g, &a) in groups.iter().zip(&best) {
        for &(k, f) in g {
            out[k] = (a * f).max(floor);
        }
    }
    out
}

/// Gaussian elimination with partial pivoting; None where the system is singular.
fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Option<Vec<f64>> {
    let m = b.len();
    let scale = a.iter().flatten().fold(0.0f64, |s, v| s.max(v.abs()));
    for c in 0..m {
        let p = (c..m).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() <= 1e-13 * scale || !a[p][c].is_finite() {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        let (top, rest) = a.split_at_mut(c + 1);
        let pivot = &top[c];
        for (i, row) in rest.iter_mut().enumerate() {
            let f = row[c] / pivot[c];
            for (x, p) in row[c..].iter_mut().zip(&pivot[c..]) {
                *x -= f * p;
            }
            b[c + 1 + i] -= f * b[c];
        }
    }
    let mut x = vec![0.0; m];
    for c in (0..m).rev() {
        let s: f64 = (c + 1..m).map(|k| a[c][k] * x[k]).sum();
        x[c] = (b[c] - s) / a[c][c];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::dust::Dust;
    use crate::model::scene::Star;

    fn problem(sigma_over_signal: f64) -> Problem {
        let n = 8;
        let target: Vec<f64> = (0..n * n).map(|i| 1.0 + (i % 5) as f64).collect();
        let weight = target
            .iter()
            .map(|t| 1.0 / (sigma_over_signal * t).powi(2))
            .collect();
        Problem {
            n,
            h: 1.0 / n as f64,
            dust: Dust::new(0.6, 0.6, 1.0).unwrap(),
            stars: vec![Star::new(glam::DVec3::ZERO, 1.0).unwrap()],
            target,
            weight,
        }
    }

    /// With noise as large as the signal (a picture's fractional floor of 40%), the
    /// least luminosity comes from the target's values, not from 3 sigma below them
    /// (which is under 0 everywhere and gave 1e-300); with small noise it is 3 sigma
    /// below, so a little lower than the noise-free one.
    #[test]
    fn the_least_luminosity_survives_noise_as_large_as_the_signal() {
        let noise_free = least_reachable(&problem(1e-12)).unwrap();
        let large = least_reachable(&problem(0.4)).unwrap();
        let small = least_reachable(&problem(0.01)).unwrap();
        assert!(noise_free > 1e-6, "{noise_free}");
        assert!(
            (large / noise_free - 1.0).abs() < 1e-9,
            "{large} vs {noise_free}"
        );
        assert!(small < noise_free && small > 0.9 * noise_free, "{small}");
        // Three faint pixels of 64 lifted 3 sigma above 0 by their noise do not set it.
        let mut p = problem(0.4);
        for k in [3, 17, 40] {
            p.weight[k] = 1.0 / (0.1 * p.target[k]).powi(2);
        }
        let few = least_reachable(&p).unwrap();
        assert!(
            (few / noise_free - 1.0).abs() < 1e-9,
            "{few} vs {noise_free}"
        );
    }
}
