//! Fit quality gates: whether a finished fit explains its target to within the noise,
//! and if not, the likely cause. A fit far above the noise is `poor` (exit status 3,
//! `poor` in a batch), never a quiet "done". The limits are in docs/MODEL.md.

use crate::fit::optimize::Problem;
use crate::model::volume::Volume;
use crate::render::Image;
use serde::{Deserialize, Serialize};

/// chi² per measured pixel at or below which a fit is `good` (residual/noise ≤ 1.41).
pub const GOOD_CHI2: f64 = 2.0;

/// chi² per measured pixel from which a fit is `poor` (residual/noise 3 or more): the
/// model misses the target by three noise sigmas on average, so the stated noise does
/// not describe the misfit. The bundled photograph (chi² 3.3 under the picture noise
/// model) is `fair`; a star 1/3 as luminous as the truth (177) or 11 px from its place
/// (46) is `poor`.
pub const POOR_CHI2: f64 = 9.0;

/// Relative rms at or above which a fit explains almost nothing of its target,
/// whatever its chi² (1 is what an empty volume gives; 0.95 leaves under 10% of the
/// weighted power explained).
pub const EXPLAINS_NOTHING_RMS: f64 = 0.95;

/// Median column optical depth above which a poor fit is put down to a star too
/// faint: the fit piled up dust to make light it cannot make.
pub const OPAQUE_TAU: f64 = 1.0;

/// Distance (pixels of the level) within which the misfit counts as "by the star".
pub const NEAR_STAR_PX: f64 = 3.0;

/// Share of the pixels masked above which a cause of a poor fit is named as the mask.
pub const MASKED_SHARE_NOTED: f64 = 0.8;

/// Sheet ratio (`Plausibility::sheet_ratio`) at or above which the volume holds a
/// sheet: its densest depth plane holds this many times the median of the planes 2-4
/// away. Measured (docs/MODEL.md, "Fit quality"): the truths of the outside frames
/// (../shared/frames, 32³ and 64³) 1.04-1.48; the project's generator's five kinds at
/// 32³ and 64³ 1.0-2.5 (the dense core at 32³ 2.48), at 16³, where a core or a
/// turbulent clump is one or two voxels deep, up to 7.6; the fits: the bundled
/// example 9.9, Powell on the two-star frame 2.3. Issue 25's floor for a plausible fit
/// of the bundled example is 1.5; 3 flags the sheet and no truth resolved by the grid.
pub const SHEET_RATIO: f64 = 3.0;

/// Runaway ratio (`Plausibility::runaway_ratio`) at or above which an optically thick
/// densest voxel (`RUNAWAY_TAU`) is a runaway: its optical depth this many times the
/// median of the voxels 2-4 away from it along its line of sight. Measured: the
/// outside truths 1.1-3.7, the generator's at 32³ and 64³ up to 7.2 (a thin shell seen
/// at its pole: capped, as its line of sight holds nothing else, but it is thin), the
/// gradient fit of the two-star frame 17.9 (optical depth 3.7, 24x the true densest).
pub const RUNAWAY_RATIO: f64 = 10.0;

/// Optical depth across the densest voxel from which it can be a runaway: an opaque
/// voxel takes all the light that reaches it and hides what lies behind, the fit's
/// cheapest way to make light next to a star. Thinner spikes along a line of sight
/// move no light the image could miss (they are the sheet's business).
pub const RUNAWAY_TAU: f64 = 1.0;

/// Planes (voxels along a line of sight) from the densest whose median is its
/// reference: the nearest (1 away) are skipped, so a layer two voxels thick (a smooth
/// surface on a coarse grid) is not called a sheet, and 4 keeps the comparison local.
pub const NEIGHBOUR_PLANES: std::ops::RangeInclusive<usize> = 2..=4;

/// The largest ratio reported: the reference planes are empty (or nearly).
pub const RATIO_CAP: f64 = 1e3;

/// Whether the fitted volume looks like a nebula: a fit can reproduce the image with
/// dust no nebula has (a sheet at one depth, all of a column's dust in one voxel), as
/// the image alone cannot tell depth. Written with the quality (report.json).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Plausibility {
    /// The densest depth plane's mass (Σ ρ over the plane) over the median mass of the
    /// planes 2-4 away from it on either side (those inside the box); 0 for an empty
    /// volume, 1 where no plane is that far, at most `RATIO_CAP`.
    pub sheet_ratio: f64,
    /// That plane's z index (0 farthest from the front-view observer).
    pub sheet_plane: usize,
    /// The densest voxel's optical depth over the median optical depth of the voxels
    /// 2-4 away from it along its line of sight (its column, either side); 0 for an
    /// empty volume, 1 where no voxel is that far, at most `RATIO_CAP`.
    pub runaway_ratio: f64,
    /// The densest voxel's optical depth κ ρ h and its place (x, y, z).
    pub runaway_tau: f64,
    pub runaway_voxel: [usize; 3],
}

/// Median of a few values (the mean of the middle two for an even count); None if empty.
fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    })
}

/// `peak` over the median of the values `at(k)` for k at `NEIGHBOUR_PLANES` from
/// `centre` in `0..len`, as `Plausibility` defines its ratios.
fn ratio_to_neighbours(peak: f64, centre: usize, len: usize, at: impl Fn(usize) -> f64) -> f64 {
    if peak <= 0.0 {
        return 0.0;
    }
    let near: Vec<f64> = NEIGHBOUR_PLANES
        .flat_map(|d| [centre.checked_sub(d), Some(centre + d).filter(|&k| k < len)])
        .flatten()
        .map(at)
        .collect();
    match median(near) {
        None => 1.0,
        Some(m) if m * RATIO_CAP <= peak => RATIO_CAP,
        Some(m) => peak / m,
    }
}

/// The mass per depth plane, Σ ρ over each plane z (density units × voxels), z = 0
/// first (farthest from the front-view observer).
pub fn plane_mass(v: &Volume) -> Vec<f64> {
    let nxy = v.nx * v.ny;
    (0..v.nz)
        .map(|z| {
            v.density[z * nxy..(z + 1) * nxy]
                .iter()
                .map(|&d| d as f64)
                .sum()
        })
        .collect()
}

impl Plausibility {
    /// The volume's sheet and runaway numbers; `kh` = κ h (optical depth per unit
    /// density across a voxel).
    pub fn of(v: &Volume, kh: f64) -> Self {
        let mass = plane_mass(v);
        let (sheet_plane, top) = mass
            .iter()
            .copied()
            .enumerate()
            .fold((0, 0.0), |a, (z, m)| if m > a.1 { (z, m) } else { a });
        let sheet_ratio = ratio_to_neighbours(top, sheet_plane, v.nz, |z| mass[z]);
        let (peak_i, peak) = v
            .density
            .iter()
            .enumerate()
            .fold((0, 0f32), |a, (i, &d)| if d > a.1 { (i, d) } else { a });
        let nxy = v.nx * v.ny;
        let (px, z) = (peak_i % nxy, peak_i / nxy);
        let runaway_ratio =
            ratio_to_neighbours(peak as f64, z, v.nz, |k| v.density[k * nxy + px] as f64);
        Self {
            sheet_ratio,
            sheet_plane,
            runaway_ratio,
            runaway_tau: peak as f64 * kh,
            runaway_voxel: [px % v.nx, px / v.nx, z],
        }
    }

    pub fn sheet(&self) -> bool {
        self.sheet_ratio >= SHEET_RATIO
    }

    pub fn runaway(&self) -> bool {
        self.runaway_ratio >= RUNAWAY_RATIO && self.runaway_tau >= RUNAWAY_TAU
    }

    /// What makes the volume implausible, in words (None when nothing does).
    pub fn verdict(&self) -> Option<String> {
        let mut what = vec![];
        if self.sheet() {
            what.push(format!(
                "a sheet: its densest depth plane (z = {}) holds {:.1}x the median of the \
                 planes 2-4 away (a sheet from {SHEET_RATIO}x)",
                self.sheet_plane, self.sheet_ratio
            ));
        }
        if self.runaway() {
            let [x, y, z] = self.runaway_voxel;
            what.push(format!(
                "a runaway voxel: the densest ({x}, {y}, {z}), optical depth {:.3}, is \
                 {:.1}x the median of its line of sight 2-4 voxels away (a runaway from \
                 {RUNAWAY_RATIO}x at optical depth {RUNAWAY_TAU})",
                self.runaway_tau, self.runaway_ratio
            ));
        }
        (!what.is_empty()).then(|| {
            format!(
                "the volume is not a plausible nebula, it holds {}: one image does not fix \
                 the depth, and this depth is the prior's (with --prior smooth a larger \
                 --prior-weight may keep it out; read the side and top views with care)",
                what.join(" and ")
            )
        })
    }
}

/// Ordered from best to worst.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Grade {
    /// Residuals at the noise (chi² per pixel ≤ GOOD_CHI2).
    Good,
    /// Above the noise, not far above it: usable, with the numbers to judge it.
    Fair,
    /// Far above the noise, or explaining almost nothing: not a result.
    Poor,
}

impl Grade {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Good => "good",
            Self::Fair => "fair",
            Self::Poor => "poor",
        }
    }
}

/// How well a fit explains its target (written as DIR/quality.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Quality {
    pub grade: Grade,
    /// Σ w (model − target)² over the measured pixels, per measured pixel.
    pub chi2_per_pixel: f64,
    /// sqrt(chi² per pixel): the typical residual in noise sigmas.
    pub residual_over_noise: f64,
    pub relative_rms: f64,
    /// Share of the crop's pixels (at the frame's resolution) without a measurement:
    /// masked or blank.
    pub masked_share: f64,
    /// Mean of (model − target)/sigma: negative where the model is too faint overall.
    pub mean_residual: f64,
    /// Share of chi² in the worst 5% of the measured pixels (1: all in few pixels).
    pub worst_share: f64,
    /// Where the worst pixels lie: their chi²-weighted centre minus the star's pixel,
    /// in pixels of the fitted level.
    pub worst_offset: (f64, f64),
    pub empty_volume: bool,
    /// Median optical depth of the front view's columns.
    pub column_tau_median: f64,
    /// Voxels at the optical-depth ceiling after the last sweep.
    #[serde(default)]
    pub at_ceiling: u64,
    /// Why the fit is not good (empty when it is).
    pub cause: String,
    /// Sheet and runaway numbers of the fitted volume (reports from before have zeros).
    #[serde(default)]
    pub plausibility: Plausibility,
}

/// The cause that blames the star's luminosity (a fit that chose the luminosity
/// itself says something else in its place: `fit::bands`).
pub const LOW_LUMINOSITY: &str = "the star's luminosity is likely too low (--star-luminosity)";

/// Grades a finished fit: `front` is the final front view of the volume, `masked`
/// the pixels of the target that carry no measurement (their filled-in values and
/// weights are guesses, so they count in neither chi² nor the verdict), `star_px`
/// the star's pixel on the level (x, y, row 0 at the bottom), `column_tau_median`
/// the volume's median column optical depth (opaque everywhere: a star too faint),
/// `masked_share` the share of the crop masked at the frame's resolution,
/// `at_ceiling` the voxels at the optical-depth ceiling, `volume` the fitted densities
/// (a sheet or a runaway voxel caps a fit at the noise at `fair`: `Plausibility`).
#[allow(clippy::too_many_arguments)]
pub fn assess(
    p: &Problem,
    front: &Image,
    masked: &[bool],
    masked_share: f64,
    relative_rms: f64,
    empty_volume: bool,
    star_px: (f64, f64),
    column_tau_median: f64,
    at_ceiling: u64,
    volume: &Volume,
) -> Quality {
    let n = p.n;
    let mut chi = vec![];
    let (mut sum, mut mean) = (0.0, 0.0);
    let (mut cx, mut cy) = (0.0, 0.0);
    for i in 0..n * n {
        if masked.get(i).copied().unwrap_or(true) || p.weight[i] <= 0.0 {
            continue;
        }
        let r = (front.data[i] as f64 - p.target[i]) * p.weight[i].sqrt();
        chi.push((r * r, i));
        sum += r * r;
        mean += r;
    }
    let m = chi.len();
    let chi2 = if m > 0 { sum / m as f64 } else { f64::NAN };
    chi.sort_by(|a, b| b.0.total_cmp(&a.0));
    let top = &chi[..(m / 20).max(1).min(m)];
    let top_sum: f64 = top.iter().map(|c| c.0).sum();
    for (c, i) in top {
        cx += c * (i % n) as f64;
        cy += c * (i / n) as f64;
    }
    let worst_offset = if top_sum > 0.0 {
        (cx / top_sum - star_px.0, cy / top_sum - star_px.1)
    } else {
        (0.0, 0.0)
    };
    let mean_residual = if m > 0 { mean / m as f64 } else { 0.0 };
    let worst_share = if sum > 0.0 { top_sum / sum } else { 0.0 };
    let plausibility = Plausibility::of(volume, p.dust.kappa * p.h);
    let verdict = plausibility.verdict();
    let image_grade = grade_of(m, chi2, relative_rms, empty_volume);
    // An implausible volume is at best fair; poor keeps its meaning (the image).
    let grade = if verdict.is_some() {
        image_grade.max(Grade::Fair)
    } else {
        image_grade
    };
    let mut q = Quality {
        grade,
        chi2_per_pixel: chi2,
        residual_over_noise: chi2.sqrt(),
        relative_rms,
        masked_share,
        mean_residual,
        worst_share,
        worst_offset,
        empty_volume,
        column_tau_median,
        at_ceiling,
        cause: String::new(),
        plausibility,
    };
    // A poor fit's volume is no result either way: its cause stays the image's (the
    // dust a misfit piles up is its symptom, not a second cause).
    q.cause = match (image_grade, verdict) {
        (Grade::Good, None) => String::new(),
        (Grade::Good, Some(v)) => v,
        (Grade::Fair, Some(v)) => format!("{}; and {v}", likely_cause(&q)),
        (_, _) => likely_cause(&q),
    };
    q
}

/// The grade of chi² per pixel `chi2` over `m` measured pixels.
fn grade_of(m: usize, chi2: f64, relative_rms: f64, empty_volume: bool) -> Grade {
    if m == 0
        || !chi2.is_finite()
        || chi2 >= POOR_CHI2
        || relative_rms >= EXPLAINS_NOTHING_RMS
        || empty_volume
    {
        Grade::Poor
    } else if chi2 > GOOD_CHI2 {
        Grade::Fair
    } else {
        Grade::Good
    }
}

/// One band's grade in a multi-band fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BandQuality {
    pub name: String,
    /// Measured pixels of the band (the bands share their masks).
    pub pixels: usize,
    #[serde(flatten)]
    pub quality: Quality,
}

/// How well a multi-band fit explains its bands: the bands together on their
/// combined chi² per pixel, and each band as a one-band fit (`assess`). The fit's
/// grade is the worst of these: a band far off its target tells a wrong colour, and
/// the colour is what the bands add about depth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BandsQuality {
    pub grade: Grade,
    /// Σ over bands of Σ w (model − target)², per measured pixel of all bands.
    pub chi2_per_pixel: f64,
    pub residual_over_noise: f64,
    pub relative_rms: f64,
    /// The largest band's share of the crop without a measurement.
    pub masked_share: f64,
    pub bands: Vec<BandQuality>,
    /// Why the fit is not good (the worst bands' causes; empty when it is good).
    pub cause: String,
    /// The volume's sheet and runaway numbers (the bands share one volume).
    #[serde(default)]
    pub plausibility: Plausibility,
}

/// Grades a multi-band fit from its bands' grades (`assess` of each, which caps an
/// implausible volume at `fair`) and the bands' combined relative rms,
/// `sqrt(Σ chi² / Σ w t²)` over all bands.
pub fn assess_bands(bands: Vec<BandQuality>, relative_rms: f64) -> BandsQuality {
    let m: usize = bands.iter().map(|b| b.pixels).sum();
    let sum: f64 = bands
        .iter()
        .map(|b| b.quality.chi2_per_pixel * b.pixels as f64)
        .sum();
    let chi2 = if m > 0 { sum / m as f64 } else { f64::NAN };
    let empty = bands.iter().any(|b| b.quality.empty_volume);
    let plausibility = bands
        .first()
        .map(|b| b.quality.plausibility)
        .unwrap_or_default();
    let mut together = grade_of(m, chi2, relative_rms, empty);
    if plausibility.verdict().is_some() {
        together = together.max(Grade::Fair);
    }
    let grade = bands
        .iter()
        .map(|b| b.quality.grade)
        .chain([together])
        .max()
        .unwrap_or(Grade::Poor);
    // The cause of the band furthest off (with the bands that share it word for
    // word), and which other bands have that grade: one short line, not a cause per
    // band that differ in a number.
    let of_grade: Vec<&BandQuality> = bands
        .iter()
        .filter(|b| b.quality.grade == grade && !b.quality.cause.is_empty())
        .collect();
    let cause = match of_grade.iter().max_by(|a, b| {
        a.quality
            .chi2_per_pixel
            .total_cmp(&b.quality.chi2_per_pixel)
    }) {
        _ if grade == Grade::Good => String::new(),
        // The bands together worse than each alone (cannot happen with these limits,
        // as the combined chi² is the bands' mean; kept honest regardless).
        None => {
            format!("the bands together: chi² per pixel {chi2:.3}, relative rms {relative_rms:.3}")
        }
        Some(w) => {
            let (same, other): (Vec<&str>, Vec<&str>) = {
                let (a, b): (Vec<&&BandQuality>, Vec<&&BandQuality>) = of_grade
                    .iter()
                    .partition(|b| b.quality.cause == w.quality.cause);
                (
                    a.iter().map(|b| b.name.as_str()).collect(),
                    b.iter().map(|b| b.name.as_str()).collect(),
                )
            };
            let s = if same.len() > 1 { "s" } else { "" };
            let also = if other.is_empty() {
                String::new()
            } else {
                format!(" (also {}: {})", grade.name(), other.join(", "))
            };
            format!("band{s} {}: {}{also}", same.join(", "), w.quality.cause)
        }
    };
    BandsQuality {
        grade,
        chi2_per_pixel: chi2,
        residual_over_noise: chi2.sqrt(),
        relative_rms,
        masked_share: bands
            .iter()
            .map(|b| b.quality.masked_share)
            .fold(0.0, f64::max),
        bands,
        cause,
        plausibility,
    }
}

impl BandsQuality {
    /// One line for the terminal, like `Quality::summary`, with each band's grade.
    pub fn summary(&self) -> String {
        format!(
            "fit quality {}: chi² per pixel {:.3} (residual/noise {:.2}) over {} bands ({}), {:.1}% of pixels masked{}",
            self.grade.name(),
            self.chi2_per_pixel,
            self.residual_over_noise,
            self.bands.len(),
            self.bands
                .iter()
                .map(|b| format!(
                    "{} {} {:.3}",
                    b.name,
                    b.quality.grade.name(),
                    b.quality.chi2_per_pixel
                ))
                .collect::<Vec<_>>()
                .join(", "),
            100.0 * self.masked_share,
            if self.cause.is_empty() {
                String::new()
            } else {
                format!("; likely cause: {}", self.cause)
            }
        )
    }
}

/// The likeliest reason a fit misses its target, from the pattern of its residuals.
fn likely_cause(q: &Quality) -> String {
    let (dx, dy) = q.worst_offset;
    if q.chi2_per_pixel.is_nan() {
        "no pixel of the target is measured (all masked or blank)".into()
    } else if q.empty_volume {
        "the volume is empty: the star is far too luminous for this image, or the image \
         holds no nebula (--star-luminosity)"
            .into()
    } else if q.masked_share > MASKED_SHARE_NOTED {
        format!(
            "{:.0}% of the target is masked (mask.png): too little is measured to fit",
            100.0 * q.masked_share
        )
    } else if q.mean_residual < -0.5 * q.residual_over_noise || q.column_tau_median > OPAQUE_TAU {
        format!(
            "the model stays fainter than the target{}: {LOW_LUMINOSITY}, or the albedo",
            if q.column_tau_median > OPAQUE_TAU {
                format!(
                    " though half its columns are opaque (median optical depth {:.1})",
                    q.column_tau_median
                )
            } else {
                " over the whole image".into()
            }
        )
    } else if q.at_ceiling > 0 && dx.hypot(dy) < NEAR_STAR_PX {
        format!(
            "the misfit sits by the star, where {} voxels reached the optical-depth \
             ceiling: the dust cannot make that much light, so {LOW_LUMINOSITY}",
            q.at_ceiling
        )
    } else if q.worst_share > 0.8 {
        format!(
            "the misfit sits in few pixels, centred ({dx:+.1}, {dy:+.1}) px from the star: \
             a wrong star position (--star-pixel, --star-radec), an unmasked star, or \
             light single scattering cannot make there"
        )
    } else {
        "the misfit is spread over the image: a noise estimate too low, or an image \
         stretched non-linearly (a processed photograph) that the model cannot follow"
            .into()
    }
}

impl Quality {
    /// One line for the terminal and the batch summary.
    pub fn summary(&self) -> String {
        format!(
            "fit quality {}: chi² per pixel {:.3} (residual/noise {:.2}), {:.1}% of pixels masked{}",
            self.grade.name(),
            self.chi2_per_pixel,
            self.residual_over_noise,
            100.0 * self.masked_share,
            if self.cause.is_empty() {
                String::new()
            } else {
                format!("; likely cause: {}", self.cause)
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::dust::Dust;
    use crate::model::scene::Star;

    fn problem(n: usize, target: Vec<f64>, sigma: f64) -> Problem {
        Problem {
            n,
            h: 1.0 / n as f64,
            dust: Dust::new(0.6, 0.6, 1.0).unwrap(),
            stars: vec![Star::new(glam::DVec3::ZERO, 1.0).unwrap()],
            weight: vec![1.0 / (sigma * sigma); target.len()],
            target,
        }
    }

    /// A cube of side 1 whose density at voxel (x, y, z) is `f`.
    fn volume(n: usize, f: impl Fn(usize, usize, usize) -> f64) -> Volume {
        let mut v = Volume::new(n, n, n, 1.0 / n as f64).unwrap();
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let i = v.index(x, y, z);
                    v.density[i] = f(x, y, z) as f32;
                }
            }
        }
        v
    }

    /// A plausible nebula: a haze and a broad cloud (sigma a third of the box).
    fn smooth(n: usize) -> Volume {
        let c = (n as f64 - 1.0) / 2.0;
        let s2 = 2.0 * (n as f64 / 3.0).powi(2);
        volume(n, |x, y, z| {
            let d2 = (x as f64 - c).powi(2) + (y as f64 - c).powi(2) + (z as f64 - c).powi(2);
            0.2 + (-d2 / s2).exp()
        })
    }

    fn image(n: usize, data: Vec<f32>) -> Image {
        Image {
            width: n,
            height: n,
            data,
        }
    }

    #[test]
    fn a_fit_at_the_noise_is_good_and_one_far_above_it_poor() {
        let n = 8;
        let t: Vec<f64> = (0..n * n).map(|i| 1.0 + (i % 3) as f64).collect();
        let p = problem(n, t.clone(), 0.1);
        let masked = vec![false; n * n];
        // Residuals of ±1 sigma: chi² 1 exactly.
        let at_noise: Vec<f32> = t
            .iter()
            .enumerate()
            .map(|(i, v)| (v + if i % 2 == 0 { 0.1 } else { -0.1 }) as f32)
            .collect();
        let q = assess(
            &p,
            &image(n, at_noise),
            &masked,
            0.0,
            0.05,
            false,
            (4.0, 4.0),
            0.1,
            0,
            &smooth(n),
        );
        assert!(
            (q.chi2_per_pixel - 1.0).abs() < 1e-6,
            "{}",
            q.chi2_per_pixel
        );
        assert_eq!(q.grade, Grade::Good);
        assert!(q.cause.is_empty());
        // Residuals of ±3 sigma are poor, of ±2.75 sigma fair (issue 26's floor); a
        // sigma of 1/8 keeps every value exact in float32, so chi² is 9 exactly.
        let p8 = problem(n, t.clone(), 0.125);
        for (k, want) in [(3.0, Grade::Poor), (2.75, Grade::Fair)] {
            let off: Vec<f32> = t
                .iter()
                .enumerate()
                .map(|(i, v)| (v + if i % 2 == 0 { 0.125 * k } else { -0.125 * k }) as f32)
                .collect();
            let q = assess(
                &p8,
                &image(n, off),
                &masked,
                0.0,
                0.05 * k,
                false,
                (4.0, 4.0),
                0.1,
                0,
                &smooth(n),
            );
            assert_eq!(q.grade, want, "{k} sigma: chi² {}", q.chi2_per_pixel);
        }
        // Half the brightness everywhere: far above the noise, too faint overall.
        let faint: Vec<f32> = t.iter().map(|v| (0.5 * v) as f32).collect();
        let q = assess(
            &p,
            &image(n, faint),
            &masked,
            0.0,
            0.5,
            false,
            (4.0, 4.0),
            0.1,
            0,
            &smooth(n),
        );
        assert_eq!(q.grade, Grade::Poor);
        assert!(q.chi2_per_pixel >= POOR_CHI2);
        assert!(q.cause.contains("luminosity"), "{}", q.cause);
    }

    #[test]
    fn masked_pixels_count_in_neither_chi2_nor_the_verdict() {
        let n = 4;
        let t = vec![1.0; n * n];
        let p = problem(n, t, 0.1);
        let mut front = vec![1.0f32; n * n];
        let mut masked = vec![false; n * n];
        // A masked pixel 100 sigma off does not make the fit poor.
        front[5] = 11.0;
        masked[5] = true;
        let q = assess(
            &p,
            &image(n, front.clone()),
            &masked,
            1.0 / 16.0,
            0.0,
            false,
            (0.0, 0.0),
            0.1,
            0,
            &smooth(n),
        );
        assert_eq!(q.chi2_per_pixel, 0.0);
        assert_eq!(q.grade, Grade::Good);
        // Unmasked, the same pixel is all the misfit, and its place is named.
        masked[5] = false;
        let q = assess(
            &p,
            &image(n, front),
            &masked,
            0.0,
            0.0,
            false,
            (0.0, 0.0),
            0.1,
            0,
            &smooth(n),
        );
        assert_eq!(q.grade, Grade::Poor);
        assert_eq!(q.worst_share, 1.0);
        assert_eq!(q.worst_offset, (1.0, 1.0));
        assert!(q.cause.contains("star position"), "{}", q.cause);
    }

    /// The bands together are the pixel-weighted mean of the bands' chi²; the worst
    /// band's grade is the fit's, its cause named once for the bands that share it.
    #[test]
    fn a_band_fit_takes_its_worst_bands_grade() {
        let n = 4;
        let t = vec![1.0; n * n];
        let p = problem(n, t, 0.1);
        let masked = vec![false; n * n];
        let band = |name: &str, off: f32| {
            let q = assess(
                &p,
                &image(n, vec![1.0 + off; n * n]),
                &masked,
                0.0,
                0.1,
                false,
                (0.0, 0.0),
                0.1,
                0,
                &smooth(n),
            );
            BandQuality {
                name: name.into(),
                pixels: n * n,
                quality: q,
            }
        };
        // Residuals of 1, 2 and 0.5 sigma: chi² 1, 4, 0.25.
        let q = assess_bands(vec![band("B", 0.1), band("V", 0.2), band("R", 0.05)], 0.1);
        assert!(
            (q.chi2_per_pixel - 5.25 / 3.0).abs() < 1e-5,
            "{}",
            q.chi2_per_pixel
        );
        // Good together (1.75), fair in V: fair.
        assert_eq!(q.grade, Grade::Fair);
        assert!(q.cause.starts_with("band V: "), "{}", q.cause);
        assert!(q.summary().contains("V fair 4.000"), "{}", q.summary());
        // Two bands 5 sigma off: poor, their shared cause once.
        let q = assess_bands(vec![band("B", 0.5), band("V", 0.5), band("R", 0.0)], 0.5);
        assert_eq!(q.grade, Grade::Poor);
        assert!(q.cause.starts_with("bands B, V: "), "{}", q.cause);
        assert_eq!(q.cause.matches("likely").count(), 0, "{}", q.cause);
        assert_eq!(q.cause.split("; ").count(), 1, "{}", q.cause);
        // Poor in all three for different reasons: the worst band's, the others named.
        let mut r = band("R", -0.8);
        r.quality.cause = "another cause".into();
        let q = assess_bands(vec![band("B", 0.5), band("V", 0.6), r], 0.5);
        assert_eq!(q.grade, Grade::Poor);
        assert!(
            q.cause.starts_with("band R: another cause (also poor: "),
            "{}",
            q.cause
        );
        assert!(q.cause.ends_with("B, V)"), "{}", q.cause);
    }

    #[test]
    fn an_empty_volume_or_all_masked_target_is_poor() {
        let n = 4;
        let p = problem(n, vec![1.0; n * n], 0.1);
        let q = assess(
            &p,
            &image(n, vec![1.0; n * n]),
            &vec![false; n * n],
            0.0,
            0.0,
            true,
            (0.0, 0.0),
            0.0,
            0,
            &smooth(n),
        );
        assert_eq!(q.grade, Grade::Poor);
        let q = assess(
            &p,
            &image(n, vec![1.0; n * n]),
            &vec![true; n * n],
            1.0,
            0.0,
            false,
            (0.0, 0.0),
            0.0,
            0,
            &smooth(n),
        );
        assert_eq!(q.grade, Grade::Poor);
        assert!(q.cause.contains("masked"), "{}", q.cause);
    }

    /// A fit at the noise whose volume holds a sheet or a runaway voxel is `fair`, the
    /// cause says which, and the numbers follow their definitions exactly; a smooth
    /// nebula and a resolved core stay `good`.
    #[test]
    fn a_sheet_or_a_runaway_voxel_caps_a_fit_at_the_noise_at_fair() {
        let n = 16;
        let t: Vec<f64> = (0..n * n).map(|i| 1.0 + (i % 3) as f64).collect();
        let p = problem(n, t.clone(), 0.1);
        let kh = p.dust.kappa * p.h;
        let masked = vec![false; n * n];
        let at_noise: Vec<f32> = t
            .iter()
            .enumerate()
            .map(|(i, v)| (v + if i % 2 == 0 { 0.1 } else { -0.1 }) as f32)
            .collect();
        let grade = |v: &Volume| {
            assess(
                &p,
                &image(n, at_noise.clone()),
                &masked,
                0.0,
                0.05,
                false,
                (8.0, 8.0),
                0.1,
                0,
                v,
            )
        };
        // Haze 0.1 and the plane z = 9 at 0.5 more: 0.6 / 0.1 in every column, so the
        // plane's mass and its voxels are 6x their neighbours 2-4 away: a sheet, not
        // a runaway.
        let sheet = volume(n, |_, _, z| 0.1 + if z == 9 { 0.5 } else { 0.0 });
        let q = grade(&sheet);
        let pl = q.plausibility;
        assert!((pl.sheet_ratio - 6.0).abs() < 1e-5, "{pl:?}");
        assert_eq!(pl.sheet_plane, 9);
        assert!((pl.runaway_ratio - 6.0).abs() < 1e-5, "{pl:?}");
        assert!((pl.runaway_tau - 0.6 * kh).abs() < 1e-7, "{pl:?}");
        assert_eq!(pl.runaway_voxel[2], 9);
        assert_eq!(q.grade, Grade::Fair);
        assert!(
            q.cause.contains("a sheet") && q.cause.contains("z = 9"),
            "{}",
            q.cause
        );
        assert!(!q.cause.contains("runaway"), "{}", q.cause);
        assert!(q.summary().contains("fit quality fair"), "{}", q.summary());
        // One voxel of density 30 in the haze: 300x its line of sight, while its plane
        // holds (255 · 0.1 + 30) / 25.6 = 2.17x the others: a runaway, not a sheet.
        let runaway = volume(n, |x, y, z| if (x, y, z) == (5, 6, 7) { 30.0 } else { 0.1 });
        let q = grade(&runaway);
        let pl = q.plausibility;
        assert!((pl.runaway_ratio - 300.0).abs() < 1e-3, "{pl:?}");
        assert_eq!(pl.runaway_voxel, [5, 6, 7]);
        assert!((pl.sheet_ratio - 55.5 / 25.6).abs() < 1e-5, "{pl:?}");
        assert_eq!(q.grade, Grade::Fair);
        assert!(
            q.cause.contains("runaway voxel: the densest (5, 6, 7)"),
            "{}",
            q.cause
        );
        assert!(!q.cause.contains("sheet"), "{}", q.cause);
        // The same spike optically thin (optical depth 0.5): 80x, but no runaway.
        let thin = volume(n, |x, y, z| if (x, y, z) == (5, 6, 7) { 8.0 } else { 0.1 });
        let q = grade(&thin);
        assert!((q.plausibility.runaway_ratio - 80.0).abs() < 1e-3);
        assert!(!q.plausibility.runaway() && !q.plausibility.sheet());
        assert_eq!(q.grade, Grade::Good, "{}", q.cause);
        // Empty neighbours: the ratio is capped, not infinite (report.json holds it).
        let alone = volume(n, |x, y, z| if (x, y, z) == (5, 6, 7) { 1.0 } else { 0.0 });
        let pl = Plausibility::of(&alone, kh);
        assert_eq!((pl.sheet_ratio, pl.runaway_ratio), (RATIO_CAP, RATIO_CAP));
        assert!(
            serde_json::to_string(&pl)
                .unwrap()
                .contains("\"sheet_ratio\":1000.0")
        );
        // A smooth nebula and a core resolved by the grid (sigma 2.5 voxels, on a
        // haze): good, no cause.
        for (what, v) in [
            ("smooth", smooth(n)),
            (
                "core",
                volume(n, |x, y, z| {
                    let d2 = (x as f64 - 6.0).powi(2)
                        + (y as f64 - 9.0).powi(2)
                        + (z as f64 - 8.0).powi(2);
                    0.05 + 5.0 * (-d2 / (2.0 * 2.5 * 2.5)).exp()
                }),
            ),
        ] {
            let q = grade(&v);
            let pl = q.plausibility;
            assert!(
                pl.sheet_ratio > 1.0 && pl.sheet_ratio < SHEET_RATIO,
                "{what} {pl:?}"
            );
            assert!(
                pl.runaway_ratio > 1.0 && pl.runaway_ratio < RUNAWAY_RATIO,
                "{what} {pl:?}"
            );
            assert_eq!(q.grade, Grade::Good, "{what} {pl:?}");
            assert!(q.cause.is_empty(), "{what}: {}", q.cause);
        }
        // A fit far off the noise stays poor, its cause the image's; an empty volume
        // has ratios 0.
        let q = assess(
            &p,
            &image(n, t.iter().map(|v| (0.5 * v) as f32).collect()),
            &masked,
            0.0,
            0.5,
            false,
            (8.0, 8.0),
            0.1,
            0,
            &sheet,
        );
        assert_eq!(q.grade, Grade::Poor);
        assert!(q.cause.contains("luminosity"), "{}", q.cause);
        assert!(!q.cause.contains("plausible"), "{}", q.cause);
        assert!(q.plausibility.sheet(), "{:?}", q.plausibility);
        // A fair fit (chi² 4) with the sheet: fair, both causes.
        let q = assess(
            &p,
            &image(n, t.iter().map(|v| (v + 0.2) as f32).collect()),
            &masked,
            0.0,
            0.1,
            false,
            (8.0, 8.0),
            0.1,
            0,
            &sheet,
        );
        assert_eq!(q.grade, Grade::Fair);
        assert!(
            q.cause
                .contains("; and the volume is not a plausible nebula"),
            "{}",
            q.cause
        );
        let pl = Plausibility::of(&volume(n, |_, _, _| 0.0), kh);
        assert_eq!((pl.sheet_ratio, pl.runaway_ratio), (0.0, 0.0));
    }

    /// The band fit's grade is capped too: the bands share one volume, and its numbers
    /// are the fit's.
    #[test]
    fn a_band_fit_with_a_sheet_is_fair() {
        let n = 8;
        let t = vec![1.0; n * n];
        let p = problem(n, t, 0.1);
        let masked = vec![false; n * n];
        let sheet = volume(n, |_, _, z| 0.1 + if z == 3 { 1.0 } else { 0.0 });
        let band = |name: &str, v: &Volume| BandQuality {
            name: name.into(),
            pixels: n * n,
            quality: assess(
                &p,
                &image(n, vec![1.05; n * n]),
                &masked,
                0.0,
                0.05,
                false,
                (4.0, 4.0),
                0.1,
                0,
                v,
            ),
        };
        let good = assess_bands(vec![band("B", &smooth(n)), band("V", &smooth(n))], 0.05);
        assert_eq!(good.grade, Grade::Good, "{}", good.cause);
        let q = assess_bands(vec![band("B", &sheet), band("V", &sheet)], 0.05);
        assert_eq!(q.grade, Grade::Fair);
        assert!(
            (q.plausibility.sheet_ratio - 11.0).abs() < 1e-5,
            "{:?}",
            q.plausibility
        );
        assert!(
            q.cause.starts_with("bands B, V: the volume is not"),
            "{}",
            q.cause
        );
    }
}
