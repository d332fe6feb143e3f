//! Point sources: detection on the high-passed frame, saturation (from `SATURATE`
//! or flat-topped compact cores), the shape test that keeps nebular knots and
//! filaments, and each star's model (measured PSF, flux from its unsaturated
//! wings), subtracted from the frame.

use super::psf::{
    A, ALPHA, BETA, Fit, NP, Psf, X, Y, fit_moffat, moffat_flux, moffat_radius, stamp,
};
use super::stats::{
    annulus_median, annulus_medians, box_mean, centroid, components, dilate, gaussian, mad_sigma,
    median,
};

/// Peaks of `filt` above `thresh` (3×3 local maxima, ties to the first in scan
/// order): (x, y) 0-based, filtered value, `hp` at the peak.
pub fn find_peaks(
    hp: &[f32],
    filt: &[f32],
    w: usize,
    h: usize,
    thresh: f64,
) -> Vec<(usize, usize, f64, f64)> {
    let mut peaks = vec![];
    for y in 0..h {
        for x in 0..w {
            let v = filt[y * w + x];
            if !(v.is_finite() && v as f64 > thresh) {
                continue;
            }
            // Edge pixels count too: a star cut by the frame's edge peaks there.
            let mut is_max = true;
            'n: for dy in -1isize..=1 {
                for dx in -1isize..=1 {
                    let (nx, ny) = (x as isize + dx, y as isize + dy);
                    if (dx == 0 && dy == 0)
                        || nx < 0
                        || ny < 0
                        || nx >= w as isize
                        || ny >= h as isize
                    {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    let u = filt[j];
                    if u > v || (u == v && j < y * w + x) {
                        is_max = false;
                        break 'n;
                    }
                }
            }
            if is_max {
                peaks.push((x, y, v as f64, hp[y * w + x] as f64));
            }
        }
    }
    peaks
}

/// The frame minus its structure at scales of many PSFs (clipped box means), so
/// nebulosity neither hides nor fakes point sources.
pub fn high_pass(data: &[f32], w: usize, h: usize, r: usize, sigma: f64) -> Vec<f32> {
    let b1 = box_mean(data, w, h, r);
    let clipped: Vec<f32> = data
        .iter()
        .zip(&b1)
        .map(|(&v, &b)| {
            if v.is_finite() && b.is_finite() && (v as f64) > b as f64 + 3.0 * sigma {
                b
            } else {
                v
            }
        })
        .collect();
    let coarse = box_mean(&clipped, w, h, r);
    data.iter().zip(&coarse).map(|(&v, &c)| v - c).collect()
}

/// Candidate point sources: peaks of the lightly smoothed high-pass frame whose
/// matched-filter value, measured against an annulus at 2.5–4 FWHM, exceeds
/// `detect_sigma` (and, with `texture_test`, 3 times the local texture's scatter);
/// brightest first.
#[allow(clippy::too_many_arguments)]
pub fn candidates(
    hp: &[f32],
    w: usize,
    h: usize,
    sigma: f64,
    fwhm: f64,
    detect_sigma: f64,
    sky_pixels: &[bool],
    texture_test: bool,
) -> Vec<(usize, usize, f64, f64)> {
    let sig_psf = fwhm / 2.3548;
    let pre = gaussian(hp, w, h, (0.25 * fwhm).max(1.0));
    let filt = gaussian(hp, w, h, sig_psf);
    // The sky noise through the kernel (sum of k² = 1/(4 pi s²)), or more where the
    // filtered sky (correlated noise) says so; a crowded field's filtered frame is
    // all stars, so only source-free pixels speak for the noise.
    let theory = sigma / (2.0 * sig_psf * std::f64::consts::PI.sqrt());
    let sky_filt: Vec<f32> = filt
        .iter()
        .zip(sky_pixels)
        .filter(|(_, s)| **s)
        .map(|(v, _)| *v)
        .collect();
    let measured = if sky_filt.len() >= 1000 {
        mad_sigma(&sky_filt)
    } else {
        theory
    };
    let filt_sigma = theory.max(measured).max(1e-30);
    let (r_in, r_out) = (2.5 * fwhm, 4.0 * fwhm);
    let mut out: Vec<_> = find_peaks(hp, &pre, w, h, 0.0)
        .into_iter()
        .filter_map(|(x, y, _, a)| {
            let f = filt[y * w + x] as f64;
            let thresh = detect_sigma * filt_sigma;
            // First whether either annulus' median could leave the peak above the
            // threshold (the test below, on counts: the median passes where more than
            // half the values do), so that most peaks need no median at all.
            let passes = |v: f64| f - v > thresh;
            let could = |r_in: f64, r_out: f64| {
                let (mut n, mut k) = (0usize, 0usize);
                super::stats::each_in_annulus(w, h, x, y, r_in, r_out, |i| {
                    if filt[i].is_finite() && hp[i].is_finite() {
                        n += 1;
                        k += passes(filt[i] as f64) as usize;
                    }
                });
                if n == 0 { passes(0.0) } else { k > n / 2 }
            };
            if !could(r_in, r_out) && !could(1.5 * fwhm, r_in) {
                return None;
            }
            // The nearer of two annuli where the farther one falls on a brighter
            // neighbour (another star's glare, a knot): a star's own light in the
            // nearer one is a few per cent of its peak.
            let (fb, ab) = {
                let far = annulus_medians(&filt, hp, w, h, x, y, r_in, r_out);
                let near = annulus_medians(&filt, hp, w, h, x, y, 1.5 * fwhm, r_in);
                if near.0 < far.0 { near } else { far }
            };
            let (f, a) = (f - fb, a - ab);
            // A point source filtered at its own width keeps about half its peak;
            // extended nebulosity keeps nearly all of it, a single hot pixel far less.
            // The lower bound is loose: the high-pass and the annulus take a wide
            // star's wings from both (0.15 for a FWHM of 4.6 px beside a bright
            // star); the point-source fit then decides.
            if !(f > thresh && a > 0.0 && (0.1..=0.85).contains(&(f / a))) {
                return None;
            }
            // The peak must also stand above the local texture's scatter (the
            // filtered annulus' robust sigma, where it is twice the sky's or more) by
            // 3 of it, not just above the sky noise: nebular texture at the PSF's
            // scale on structured nebulosity does not. Applied when the PSF is not
            // measured (`texture_test`): a measured profile's width test separates
            // stars from texture, and the local scatter of a crowded field would
            // reject real stars.
            let local = if !texture_test {
                0.0
            } else {
                annulus_sigma(&filt, w, h, x, y, r_in, r_out)
            };
            (!texture_test || local <= 2.0 * filt_sigma || f > 3.0 * local).then_some((x, y, f, a))
        })
        .collect();
    out.sort_by(|a, b| b.2.total_cmp(&a.2));
    out
}

/// Robust (MAD) sigma of `img` in the annulus r_in..r_out around (x, y).
fn annulus_sigma(
    img: &[f32],
    w: usize,
    h: usize,
    x: usize,
    y: usize,
    r_in: f64,
    r_out: f64,
) -> f64 {
    let v = super::stats::annulus_values(img, w, h, (x, y), r_in, r_out);
    if v.len() < 8 { 0.0 } else { mad_sigma(&v) }
}

/// Saturated pixels and their connected parts (stars and bleed trails).
#[derive(Debug, Clone)]
pub struct Saturation {
    pub level: Option<f64>,
    /// The value at and above which a pixel may be clipped (`SATURATE` less 0.1%,
    /// else the maximum less 3%, of the range above the median).
    pub cut: f64,
    pub from_header: bool,
    pub pixels: Vec<bool>,
    pub parts: Vec<Vec<usize>>,
}

/// Candidate saturated pixels: at or above `SATURATE`, else within 3% (of the range
/// above the median) of the frame's maximum when at least two pixels share it.
pub fn saturation_candidates(data: &[f32], w: usize, h: usize, header: Option<f64>) -> Saturation {
    let max = data
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f32::MIN, f32::max) as f64;
    let med = median(data).unwrap_or(0.0);
    // SATURATE itself may not be representable in an integer frame's steps: pixels
    // within 0.1% (of the range above the median) below it count.
    let (cut, level) = match header {
        Some(s) => (s - 1e-3 * (s - med).abs(), Some(s)),
        None => (max - 0.03 * (max - med).abs(), Some(max)),
    };
    let pixels: Vec<bool> = data
        .iter()
        .map(|&v| v.is_finite() && v as f64 >= cut)
        .collect();
    // Without `SATURATE`, a part is a clipped top only if two or more of its pixels
    // share the maximum exactly (clipping makes them equal), or it is wide (9 pixels
    // or more) and flat: two thirds of it within 1% of its own top (a clip after a
    // flat field or a colour mix). An unsaturated star centred on a pixel corner puts
    // four nearly equal pixels within 3% of its peak; a broad knot of the nebula
    // puts many there, spread evenly over the 3% (a third within 1%).
    let exact = 1e-6 * (max - med).abs() + 4.0 * f32::EPSILON as f64 * max.abs();
    let flat = |c: &[usize]| {
        let top = c.iter().map(|&i| data[i] as f64).fold(f64::MIN, f64::max);
        let near = c
            .iter()
            .filter(|&&i| top - data[i] as f64 <= 0.01 * (max - med).abs())
            .count();
        3 * near >= 2 * c.len()
    };
    let parts: Vec<Vec<usize>> = components(&pixels, w, h)
        .into_iter()
        .filter(|c| {
            header.is_some()
                || c.len() >= 9 && flat(c)
                || c.len() >= 2
                    && c.iter()
                        .filter(|&&i| (max - data[i] as f64) <= exact)
                        .count()
                        >= 2
        })
        .collect();
    let mut keep = vec![false; w * h];
    for c in &parts {
        for &i in c {
            keep[i] = true;
        }
    }
    Saturation {
        level: if parts.is_empty() { None } else { level },
        cut,
        from_header: header.is_some(),
        pixels: keep,
        parts,
    }
}

impl Saturation {
    /// Pixels whose value is a bound, not a measurement: where the frame is clipped
    /// (confirmed saturated parts), every pixel at or above the clip's cut (a star's
    /// single clipped peak is no saturated part, yet its value is only a lower
    /// bound). Fits leave them out, so a profile describes what was recorded.
    pub fn clipped(&self, data: &[f32]) -> Vec<bool> {
        if self.level.is_none() {
            return vec![false; data.len()];
        }
        data.iter()
            .map(|&v| v.is_finite() && v as f64 >= self.cut)
            .collect()
    }
}

/// Keeps the saturated parts that look like saturated stars or trails: with
/// `SATURATE` every part; otherwise a compact flat top whose surroundings (2–4 px
/// out) fall well below it, as a star's profile does; a bright nebula is not a star.
pub fn saturation_confirm(s: &mut Saturation, data: &[f32], w: usize, h: usize, sky: f64) {
    if s.from_header || s.level.is_none() {
        return;
    }
    let level = s.level.unwrap();
    let mut kept = vec![];
    for c in std::mem::take(&mut s.parts) {
        let mut on = vec![false; w * h];
        for &i in &c {
            on[i] = true;
        }
        let near = dilate(&on, w, h, 2.0);
        let far = dilate(&on, w, h, 4.0);
        let ring: Vec<f32> = (0..w * h)
            .filter(|&i| far[i] && !near[i])
            .map(|i| data[i])
            .collect();
        let r_eq = (c.len() as f64 / std::f64::consts::PI).sqrt();
        let compact = r_eq <= 40.0;
        if compact && median(&ring).is_some_and(|m| m - sky < 0.8 * (level - sky)) {
            kept.push(c);
        }
    }
    s.pixels = vec![false; w * h];
    for c in &kept {
        for &i in c {
            s.pixels[i] = true;
        }
    }
    if kept.is_empty() {
        s.level = None;
    }
    s.parts = kept;
}

/// A star's model: a Moffat of the fitted amplitude, centre and profile.
#[derive(Debug, Clone, Copy)]
pub struct StarModel {
    /// 0-based centre.
    pub x: f64,
    pub y: f64,
    pub amp: f64,
    pub alpha: f64,
    pub beta: f64,
    pub flux: f64,
    /// Uncertainty of the amplitude.
    pub amp_err: f64,
}

impl StarModel {
    fn from_fit(f: &Fit) -> Self {
        Self {
            x: f.p[X],
            y: f.p[Y],
            amp: f.p[A],
            alpha: f.p[ALPHA],
            beta: f.p[BETA],
            flux: moffat_flux(f.p[A], f.p[ALPHA], f.p[BETA]),
            amp_err: f.err[A],
        }
    }

    /// Adds `sign` × the model to `img` and `-sign` × it to `other` (one evaluation
    /// per pixel), out to where it falls below `floor`.
    pub fn add_to_both(
        &self,
        img: &mut [f32],
        other: &mut [f32],
        w: usize,
        h: usize,
        sign: f32,
        floor: f64,
    ) {
        self.each_pixel(w, h, floor, |i, v| {
            img[i] += sign * v;
            other[i] -= sign * v;
        });
    }

    /// Adds `sign` × the model to `img` out to where it falls below `floor`.
    pub fn add_to(&self, img: &mut [f32], w: usize, h: usize, sign: f32, floor: f64) {
        self.each_pixel(w, h, floor, |i, v| img[i] += sign * v);
    }

    /// The model's value at each pixel of a `w` × `h` frame out to where it falls
    /// below `floor`, with the pixel's index.
    fn each_pixel(&self, w: usize, h: usize, floor: f64, mut at: impl FnMut(usize, f32)) {
        let r = moffat_radius(self.amp.abs(), floor, self.alpha, self.beta).min(600.0) + 1.0;
        let (x0, x1) = (
            (self.x - r).floor().max(0.0) as usize,
            ((self.x + r).ceil().max(0.0) as usize).min(w - 1),
        );
        let (y0, y1) = (
            (self.y - r).floor().max(0.0) as usize,
            ((self.y + r).ceil().max(0.0) as usize).min(h - 1),
        );
        let a2 = self.alpha * self.alpha;
        let tab = super::psf::MoffatTable::of(self.beta);
        let r2 = r * r;
        for y in y0..=y1 {
            let dy2 = (y as f64 - self.y).powi(2);
            // d2 is at least dy2: a row beyond the radius has no pixel within it; in
            // the others only the columns within a pixel of the chord are tested.
            if dy2 > r2 || r2.is_nan() {
                continue;
            }
            let half = (r2 - dy2).sqrt() + 1.0;
            let xa = ((self.x - half).floor().max(x0 as f64) as usize).max(x0);
            let xb = ((self.x + half).ceil().max(0.0) as usize).min(x1);
            for x in xa..=xb {
                let d2 = (x as f64 - self.x).powi(2) + dy2;
                if d2 <= r2 {
                    at(y * w + x, (self.amp * tab.at(d2 / a2)) as f32);
                }
            }
        }
    }

    /// Radius out to which the model is uncertain by more than `floor`: its
    /// relative error `epsilon` plus the amplitude's own error.
    pub fn uncertain_radius(&self, epsilon: f64, floor: f64) -> f64 {
        moffat_radius(
            epsilon * self.amp + 2.0 * self.amp_err,
            floor,
            self.alpha,
            self.beta,
        )
    }
}

/// How a star is fitted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FitKind {
    /// Point-source test: the width is free, the beta the PSF's.
    Shape,
    /// Photometry with the PSF's profile.
    Fixed,
    /// A saturated star: the PSF's profile on its unsaturated wings.
    Wings { r_core: f64 },
}

/// Fits a star at (x, y) on `work` (pixels in `skip` left out).
#[allow(clippy::too_many_arguments)]
pub fn fit_star(
    work: &[f32],
    w: usize,
    h: usize,
    skip: &[bool],
    x: f64,
    y: f64,
    amp0: f64,
    psf: &Psf,
    sigma: f64,
    kind: FitKind,
) -> Option<(StarModel, Fit)> {
    let alpha = psf.alpha();
    let beta = psf.beta;
    // The stamp reaches to where the star falls to a few sigma (wings carry its flux).
    let reach = moffat_radius(amp0.max(sigma), 3.0 * sigma, alpha, beta);
    let (r, shift) = match kind {
        FitKind::Shape => ((1.6 * psf.fwhm).max(3.0), (0.5 * psf.fwhm).max(1.5)),
        FitKind::Fixed => (
            reach.clamp((1.6 * psf.fwhm).max(3.0), (6.0 * psf.fwhm).max(8.0)),
            (0.5 * psf.fwhm).max(1.5),
        ),
        FitKind::Wings { r_core } => (
            (r_core + reach).clamp(r_core + 2.0 * psf.fwhm + 2.0, r_core + 60.0),
            r_core.max(2.0),
        ),
    };
    let s = stamp(work, w, h, x, y, r, Some(skip));
    let (ix, iy) = (
        x.round().clamp(0.0, (w - 1) as f64) as usize,
        y.round().clamp(0.0, (h - 1) as f64) as usize,
    );
    let bg = {
        // The distance's test on its square where that is far from the edge (then
        // `hypot` would say the same); the stamp's values are finite (as `median`
        // would keep them).
        let edge = 0.7 * r;
        let e2 = edge * edge;
        let mut v: Vec<f32> =
            s.px.iter()
                .filter(|p| {
                    let (dx, dy) = (p.0 - x, p.1 - y);
                    let d2 = dx * dx + dy * dy;
                    if d2 > 1.01 * e2 {
                        true
                    } else if d2 < 0.99 * e2 {
                        false
                    } else {
                        dx.hypot(dy) > edge
                    }
                })
                .map(|p| p.2 as f32)
                .collect();
        if v.is_empty() {
            0.0
        } else {
            let m = v.len() / 2;
            *v.select_nth_unstable_by(m, f32::total_cmp).1 as f64
        }
    };
    let _ = (ix, iy);
    let init = [amp0, x, y, alpha, beta, bg, 0.0, 0.0, 0.0, 0.0, 0.0];
    // A plane under small stamps; the wide stamp of a saturated star's wings also
    // gets the curvature of the nebulosity under it.
    let curved = matches!(kind, FitKind::Wings { .. });
    let (mut free, bounds) = match kind {
        FitKind::Shape => (
            [
                true, true, true, true, false, true, true, true, false, false, false,
            ],
            (0.3 * alpha, 4.0 * alpha, beta, beta),
        ),
        _ => (
            [
                true, true, true, false, false, true, true, true, false, false, false,
            ],
            (alpha, alpha, beta, beta),
        ),
    };
    for f in free.iter_mut().skip(8) {
        *f = curved;
    }
    debug_assert_eq!(free.len(), NP);
    let f = fit_moffat(&s, init, free, sigma, bounds, shift)?;
    Some((StarModel::from_fit(&f), f))
}

/// Whether a shape fit describes a point source: positive, and its width that of the
/// PSF within its errors (knots and filaments of nebulosity are wider).
pub fn is_point_source(f: &Fit, psf: &Psf) -> bool {
    let a = psf.alpha();
    let ratio = f.p[ALPHA] / a;
    f.p[A] > 0.0
        && ((0.6..=2.0).contains(&ratio)
            || (f.p[ALPHA] - a).abs() < 3.0 * f.err[ALPHA] && ratio < 2.2)
}

/// Whether a point source's width is the PSF's (a blend or a poorly fitted star is
/// wider or narrower: its model is then less certain).
pub fn fits_psf(f: &Fit, psf: &Psf) -> bool {
    let ratio = f.p[ALPHA] / psf.alpha();
    (0.8..=1.25).contains(&ratio) || (f.p[ALPHA] - psf.alpha()).abs() < 2.0 * f.err[ALPHA]
}

/// Start of a fit: the brightest pixel near (x, y) above the local annulus.
pub fn start_amp(work: &[f32], w: usize, h: usize, x: usize, y: usize, fwhm: f64) -> f64 {
    let bg = annulus_median(work, w, h, x, y, 2.5 * fwhm, 4.0 * fwhm);
    work[y * w + x] as f64 - bg
}

/// A saturated part's centre and equivalent radius (trails: the centroid of the
/// widest rows, where the star is).
pub fn part_centre(c: &[usize], w: usize) -> (f64, f64, f64) {
    let (cx, cy) = centroid(c, w);
    let r_eq = (c.len() as f64 / std::f64::consts::PI).sqrt();
    let mut rows = std::collections::BTreeMap::<usize, usize>::new();
    for &i in c {
        *rows.entry(i / w).or_default() += 1;
    }
    let widest = rows.values().copied().max().unwrap_or(1);
    let wide: Vec<usize> = rows
        .iter()
        .filter(|r| *r.1 * 2 >= widest)
        .map(|r| *r.0)
        .collect();
    let y = wide.iter().sum::<usize>() as f64 / wide.len().max(1) as f64;
    let _ = cy;
    (cx, y, r_eq.max(widest as f64 / 2.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A broad unclipped peak puts many pixels within 3% of the maximum, spread over
    /// that range: not a clipped top. The same peak clipped below its top is one.
    #[test]
    fn a_broad_peak_is_not_a_clipped_top_but_a_clipped_one_is() {
        let (w, h) = (41, 41);
        let peak: Vec<f32> = (0..w * h)
            .map(|i| {
                let (dx, dy) = ((i % w) as f64 - 20.3, (i / w) as f64 - 19.8);
                (1000.0 * (-(dx * dx + dy * dy) / (2.0 * 8.0 * 8.0)).exp()) as f32
            })
            .collect();
        let s = saturation_candidates(&peak, w, h, None);
        assert!(s.parts.is_empty(), "{} parts", s.parts.len());
        let clipped: Vec<f32> = peak.iter().map(|v| v.min(900.0)).collect();
        let s = saturation_candidates(&clipped, w, h, None);
        assert_eq!(s.parts.len(), 1);
    }
}
