//! The noise model of the target's weights. A calibrated frame's errors are its sky's
//! pixel-to-pixel sigma (plus photon noise where the gain is known). A processed
//! picture (a photo format, a colour cube, 8-bit data, a clipped black point, an
//! 8-bit range stored as floats) does not obey its sky's sigma where the nebula is
//! bright: its stretch, sharpening and compression make errors that grow with the
//! signal. There the variance of a target pixel is the sky's plus a level error and a
//! fractional floor, `sigma_sky² / b² + e² + (f I)²` at the fit's resolution (`b`
//! frame pixels per target pixel), `f` measured from the scatter of the nebula's own target pixels
//! about the local quadratic through their eight neighbours (a smooth version at that
//! resolution that follows the nebula's gradients and curvature). A picture's sky level is uncertain too (an uneven black, a dark lane against the
//! background glow): its error `e` at the fit's resolution, measured on the target
//! pixels below zero, which no nebula makes, adds `e²` to every pixel's variance.

use super::stats::median_f64;
use crate::ingest::Frame;
use serde::{Deserialize, Serialize};

/// Which noise model the weights follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoiseModel {
    /// The picture model for processed pictures (see `picture_reason`), else the sky's.
    Auto,
    /// The sky's pixel-to-pixel sigma (and photon noise with a GAIN).
    Sky,
    /// The sky's sigma plus a fractional floor measured on the nebula.
    Picture,
}

crate::keywords!(NoiseModel {
    Auto => "auto",
    Sky => "sky",
    Picture => "picture",
});

/// The noise model a run used, for the user and report.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NoiseNumbers {
    /// "sky" or "picture".
    pub model: String,
    /// Why that model.
    pub why: String,
    /// The sky's sigma per frame pixel (frame units).
    pub sky_sigma: f64,
    /// The fractional floor f (0 for the sky model).
    pub fraction: f64,
    /// The sky level's error per target pixel at the fit's resolution (frame units; 0
    /// for the sky model), and the target pixels below zero it was measured on.
    #[serde(default)]
    pub sky_level: f64,
    #[serde(default)]
    pub level_pixels: usize,
    /// Target pixels f was measured on, and their side (the fit's resolution).
    pub pixels: usize,
    pub resolution: usize,
}

impl NoiseNumbers {
    /// One sentence for the run's log.
    pub fn note(&self) -> String {
        if self.model == "picture" {
            format!(
                "noise model: picture ({}): sigma² = sky {:.4e}² / b² + level {:.4e}² + ({:.4} x signal)² at {}x{} (the level's error from the {} target pixels below zero, the fraction from the scatter of {} nebula pixels about their neighbours)",
                self.why,
                self.sky_sigma,
                self.sky_level,
                self.fraction,
                self.resolution,
                self.resolution,
                self.level_pixels,
                self.pixels
            )
        } else {
            format!(
                "noise model: sky ({}): sigma {:.4e} per pixel",
                self.why, self.sky_sigma
            )
        }
    }
}

/// Why the frame is a processed picture, if it is one: a photo format, a colour cube,
/// 8-bit data, a clipped black point (0.1% or more of the pixels at exactly the
/// minimum), or values confined to an 8-bit range (0..255, reaching 250) without a
/// GAIN.
pub fn picture_reason(frame: &Frame, gain: Option<f64>) -> Option<String> {
    let o = &frame.origin;
    if o.contains("picture") {
        return Some("a photo format".into());
    }
    if o.contains("R, G, B") {
        return Some("a colour cube read as luminance".into());
    }
    if gain.is_some() {
        return None;
    }
    if o.contains("BITPIX 8") {
        return Some("8-bit integer data without GAIN".into());
    }
    if let Some((lo, share)) = black_point(frame) {
        return Some(format!(
            "clipped values: {:.1}% of the pixels at the minimum {lo}",
            100.0 * share
        ));
    }
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in frame.data.iter().filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if lo >= 0.0 && (250.0..=255.0).contains(&hi) {
        return Some(format!(
            "values in an 8-bit range (0..255, up to {hi}) without GAIN"
        ));
    }
    None
}

/// A clipped black point: the frame's minimum when 0.1% or more of its finite
/// pixels (20 at least) sit exactly at it, with that share.
pub fn black_point(frame: &Frame) -> Option<(f32, f64)> {
    let (mut lo, mut n) = (f32::INFINITY, 0usize);
    for &v in frame.data.iter().filter(|v| v.is_finite()) {
        lo = lo.min(v);
        n += 1;
    }
    let at_min = frame.data.iter().filter(|&&v| v == lo).count();
    (n > 0 && at_min as f64 >= 1e-3 * n as f64 && at_min >= 20)
        .then(|| (lo, at_min as f64 / n as f64))
}

/// Where a picture clipped its sky to the black point `lo`, the sky there lies at or
/// below it: a clipped pixel's sky is lowered to `lo` where the model puts it above
/// (a sky interpolated from brighter surroundings would leave the pixel below any
/// nebula, by many of the sky's sigmas), and the frame without the sky (`data`, and
/// `work` without the stars too) follows. Returns the pixels changed.
pub fn sky_below_black_point(
    raw: &[f32],
    lo: f32,
    sky: &mut [f32],
    data: &mut [f32],
    work: &mut [f32],
) -> usize {
    let mut changed = 0;
    for i in 0..raw.len() {
        if raw[i] == lo && sky[i] > lo {
            let d = sky[i] - lo;
            sky[i] = lo;
            data[i] += d;
            work[i] += d;
            changed += 1;
        }
    }
    changed
}

/// The crop (`value`, `ok` where unmasked, side `side`) averaged to `n × n` target
/// pixels; NaN where fewer than half of a target pixel's frame pixels count. Returns
/// the means and b, the frame pixels per target pixel along a side.
fn binned(value: &[f32], ok: &[bool], side: usize, n: usize) -> (Vec<f64>, f64) {
    let n = n.clamp(1, side);
    let f = side as f64 / n as f64;
    let (mut sum, mut cnt) = (vec![0f64; n * n], vec![0f64; n * n]);
    for y in 0..side {
        let cy = ((y as f64 / f) as usize).min(n - 1);
        for x in 0..side {
            let i = y * side + x;
            if ok[i] && value[i].is_finite() {
                let cx = ((x as f64 / f) as usize).min(n - 1);
                sum[cy * n + cx] += value[i] as f64;
                cnt[cy * n + cx] += 1.0;
            }
        }
    }
    let full = f * f;
    let c = (0..n * n)
        .map(|k| {
            if cnt[k] >= 0.5 * full {
                sum[k] / cnt[k]
            } else {
                f64::NAN
            }
        })
        .collect();
    (c, f)
}

/// A processed picture's measured errors at the fit's resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PictureErrors {
    /// The fractional floor f, and the target pixels it was measured on.
    pub fraction: f64,
    pub pixels: usize,
    /// The sky level's error per target pixel, and the target pixels below zero it
    /// was measured on.
    pub level: f64,
    pub below: usize,
}

/// Both of a picture's error measures, on one averaging of the sky-subtracted crop
/// (`value`, `ok` where unmasked, side `side`) to `n × n`, `sky` the sky's sigma per
/// frame pixel (its share, sky / b with b = side / n, is removed from each).
pub fn picture_errors(
    value: &[f32],
    ok: &[bool],
    side: usize,
    n: usize,
    sky: f64,
) -> PictureErrors {
    let n = n.clamp(1, side);
    let (c, b) = binned(value, ok, side, n);
    let sb = sky / b;
    let (fraction, pixels) = fraction_of(&c, n, sb);
    let (level, below) = level_of(&c, sb);
    PictureErrors {
        fraction,
        pixels,
        level,
        below,
    }
}

/// The fractional floor f of a picture's errors from the target pixels `c` (`n × n`,
/// NaN where unmeasured): each pixel with all eight neighbours valid is predicted by
/// the local quadratic through them (half the four edge neighbours' sum less a quarter
/// of the four corners': exact for any quadratic, the least-variance such weights),
/// so the nebula's gradients and curvature at the fit's resolution do not pass for
/// errors as they did about the neighbours' mean; the difference is the error times
/// 1.5 (1 + 4/4 + 4/16 = 2.25 in variance). f is the robust scatter of those errors
/// over the signal (the neighbours' mean), the sky's part `sb` removed, among pixels
/// of at least 10 `sb`. Returns (f, pixels used); f is 0 with fewer than 20.
fn fraction_of(c: &[f64], n: usize, sb: f64) -> (f64, usize) {
    let (mut rel, mut sky_rel) = (vec![], vec![]);
    for y in 1..n.saturating_sub(1) {
        for x in 1..n - 1 {
            let v = c[y * n + x];
            let at = |dx: isize, dy: isize| {
                c[(y as isize + dy) as usize * n + (x as isize + dx) as usize]
            };
            let edges = at(-1, 0) + at(1, 0) + at(0, -1) + at(0, 1);
            let corners = at(-1, -1) + at(1, -1) + at(-1, 1) + at(1, 1);
            if !(v.is_finite() && edges.is_finite() && corners.is_finite()) {
                continue;
            }
            let smooth = (edges + corners) / 8.0;
            if smooth < 10.0 * sb {
                continue;
            }
            let e = (v - (0.5 * edges - 0.25 * corners)) / 1.5;
            rel.push(e.abs() / smooth);
            sky_rel.push(sb / smooth);
        }
    }
    if rel.len() < 20 {
        return (0.0, rel.len());
    }
    let m = 1.4826 * median_f64(&mut rel);
    let s = median_f64(&mut sky_rel);
    ((m * m - s * s).max(0.0).sqrt().clamp(0.0, 1.0), rel.len())
}

/// The error of a picture's sky level from the target pixels `c`: no nebula's light
/// is negative, so a target pixel below zero measures the sky's error there (a
/// stretch's uneven black, a gradient the sky mesh does not follow, a dark lane
/// against the background glow) plus its noise: the robust scatter of the pixels
/// below zero (a half-normal's: 1.4826 times their median depth), less the sky's
/// part `sb` in quadrature. Returns (error per target pixel, pixels below zero); 0
/// with fewer than 20 such pixels.
fn level_of(c: &[f64], sb: f64) -> (f64, usize) {
    let mut depth: Vec<f64> = c.iter().filter(|v| **v < 0.0).map(|v| -v).collect();
    if depth.len() < 20 {
        return (0.0, depth.len());
    }
    let s = 1.4826 * median_f64(&mut depth);
    ((s * s - sb * sb).max(0.0).sqrt(), depth.len())
}

/// Adds a sky level's error `e` per target pixel at `n × n` to the fine crop's
/// variances: (b e)² per fine pixel, so a target pixel's variance gains e².
pub fn add_level(fine: &mut super::WeightedImage, n: usize, e: f64) {
    if e <= 0.0 {
        return;
    }
    let b = fine.side as f64 / n.clamp(1, fine.side) as f64;
    let v = (b * e).powi(2) as f32;
    for var in fine.variance.iter_mut().filter(|v| v.is_finite()) {
        *var += v;
    }
}

/// Adds the fractional floor to the fine crop's variances: (b f c)² per fine pixel,
/// c the mean of `signal` (the picture's light before star models were subtracted,
/// crop-sized) over the unmasked fine pixels of its target pixel at `n × n`
/// (positive part), so that a target pixel's variance becomes sigma² / b² + (f c)².
pub fn add_fraction(fine: &mut super::WeightedImage, signal: &[f32], n: usize, f: f64) {
    if f <= 0.0 {
        return;
    }
    let side = fine.side;
    let n = n.clamp(1, side);
    let b = side as f64 / n as f64;
    let (mut sum, mut cnt) = (vec![0f64; n * n], vec![0f64; n * n]);
    let bin = |x: usize, y: usize| {
        let cx = ((x as f64 / b) as usize).min(n - 1);
        let cy = ((y as f64 / b) as usize).min(n - 1);
        cy * n + cx
    };
    for y in 0..side {
        for x in 0..side {
            let i = y * side + x;
            if fine.variance[i].is_finite() {
                sum[bin(x, y)] += signal[i] as f64;
                cnt[bin(x, y)] += 1.0;
            }
        }
    }
    for y in 0..side {
        for x in 0..side {
            let i = y * side + x;
            let k = bin(x, y);
            if fine.variance[i].is_finite() && cnt[k] > 0.0 {
                let c = (sum[k] / cnt[k]).max(0.0);
                fine.variance[i] += ((b * f * c).powi(2)) as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clipped_sky_lies_at_or_below_the_black_point() {
        // Pixels at the black point 0 under a sky of 1 are lowered to it; one under a
        // sky already below it, and one above the clip, keep their sky.
        let raw = [0.0f32, 0.0, 5.0, 0.0];
        let mut sky = [1.0f32, -0.5, 1.0, 2.0];
        let mut data: Vec<f32> = raw.iter().zip(&sky).map(|(r, s)| r - s).collect();
        let mut work: Vec<f32> = data.iter().map(|d| d - 0.25).collect();
        let n = sky_below_black_point(&raw, 0.0, &mut sky, &mut data, &mut work);
        assert_eq!(n, 2);
        assert_eq!(sky, [0.0, -0.5, 1.0, 0.0]);
        assert_eq!(data, [0.0, 0.5, 4.0, 0.0]);
        assert_eq!(work, [-0.25, 0.25, 3.75, -0.25]);
    }

    /// A flat sky-subtracted picture whose level is off by a smooth pattern of rms
    /// 0.5 at the target's resolution, over fine noise of 0.4 per frame pixel (0.1
    /// per target pixel): the level's error is measured back from the pixels below
    /// zero; with the noise alone it is about 0, and a nebula's light above zero does
    /// not raise it.
    #[test]
    fn a_pictures_sky_level_error_is_measured_on_the_pixels_below_zero() {
        let (side, n) = (256, 64);
        let mut rng = crate::model::synth::Rng::new(99);
        let mut g = || rng.normal();
        let level: Vec<f64> = (0..n * n).map(|_| 0.5 * g()).collect();
        let frame = |with_level: bool, nebula: f64, g: &mut dyn FnMut() -> f64| -> Vec<f32> {
            (0..side * side)
                .map(|i| {
                    let (x, y) = (i % side, i / side);
                    let l = if with_level {
                        level[(y / 4) * n + x / 4]
                    } else {
                        0.0
                    };
                    let neb = if x < side / 2 { nebula } else { 0.0 };
                    (l + neb + 0.4 * g()) as f32
                })
                .collect()
        };
        let ok = vec![true; side * side];
        let level = |v: &[f32], n| {
            let p = picture_errors(v, &ok, side, n, 0.4);
            (p.level, p.below)
        };
        let (e, k) = level(&frame(true, 0.0, &mut g), n);
        assert!(k > 1500, "{k} pixels below zero");
        assert!((e / 0.5 - 1.0).abs() < 0.1, "level error {e}");
        let (e0, _) = level(&frame(false, 0.0, &mut g), n);
        assert!(e0 < 0.05, "noise alone: {e0}");
        let (e1, k1) = level(&frame(true, 50.0, &mut g), n);
        assert!(
            k1 < k && (e1 / 0.5 - 1.0).abs() < 0.1,
            "with a nebula: {e1} ({k1})"
        );
        // Fewer than 20 pixels below zero say nothing.
        let (e2, k2) = level(&frame(false, 50.0, &mut g), 4);
        assert_eq!((e2, k2 < 20), (0.0, true));
    }

    #[test]
    fn the_fraction_of_a_picture_is_measured_back() {
        // A smooth ramp of signal with errors of 8% of it, and a faint sky noise.
        let (side, n) = (128, 64);
        let mut rng = crate::model::synth::Rng::new(4242);
        let mut g = || rng.normal();
        // Errors at the target's resolution: one per 2x2 block.
        let err: Vec<f64> = (0..n * n).map(|_| g()).collect();
        let value: Vec<f32> = (0..side * side)
            .map(|i| {
                let (x, y) = (i % side, i / side);
                let signal = 100.0 + 2.0 * x as f64 + y as f64;
                (signal * (1.0 + 0.08 * err[(y / 2) * n + x / 2]) + 0.01 * g()) as f32
            })
            .collect();
        let ok = vec![true; side * side];
        let p = picture_errors(&value, &ok, side, n, 0.01);
        let (f, k) = (p.fraction, p.pixels);
        assert!(k > 3000, "{k} pixels");
        assert!((f - 0.08).abs() < 0.01, "fraction {f}");
    }
}
