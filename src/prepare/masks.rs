//! The masking stages: the central star's glare by the chosen policy, each star's
//! uncertain core, saturated parts, blanks and the user's mask, then masks grown where
//! a subtracted star still leaves a residual above the noise.

use super::psf::{Psf, moffat_radius};
use super::stars::{Saturation, high_pass};
use super::stats::{self, gaussian};
use super::subtract::{Entry, Modelled};
use super::{CentralMode, MASK_BLANK, MASK_GLARE, Source};

/// The central star's entry after the glare policy: its model is added back to the
/// frame where the policy keeps its light. Returns the entry's index.
pub(super) fn central_policy(
    mode: CentralMode,
    st: &mut Modelled,
    w: usize,
    h: usize,
    floor: f64,
) -> Option<usize> {
    let k = st.entries.iter().position(|e| e.kind == MASK_GLARE)?;
    if mode == CentralMode::Keep
        && let Some(m) = st.entries[k].model
    {
        // The same reach as its subtraction, so the frame gets back exactly its light.
        m.add_to(&mut st.work, w, h, 1.0, floor);
        m.add_to(&mut st.subtracted, w, h, -1.0, floor);
    }
    Some(k)
}

/// The fixed inputs of the masks.
pub(super) struct MaskScene<'a> {
    pub w: usize,
    pub h: usize,
    pub psf: &'a Psf,
    pub sat: &'a Saturation,
    /// The noise of a target pixel, in frame units: what a model's error must stay under.
    pub floor: f64,
    /// Frame pixels across a target pixel (`floor` times it is the sky's pixel noise).
    pub binning: f64,
    /// The local pixel noise over the sky's (`stats::local_noise`, at least 1).
    pub noise_factor: &'a [f32],
    pub scale: f64,
    pub central: CentralMode,
    /// The central star, 0-based (where no model was fitted).
    pub star: (f64, f64),
    /// The crop's side, frame pixels.
    pub crop: usize,
    /// The picture noise model's fraction of the signal (0 for the sky model), and
    /// the frame without the star models (its signal).
    pub fraction: f64,
    /// The picture's sky level error per target pixel (0 for the sky model).
    pub level: f64,
    pub signal: &'a [f32],
    /// The star models subtracted (the picture's errors follow its light too).
    pub stars: &'a [f32],
}

/// Out to where a star's model is uncertain by more than the noise: the sky's
/// (`StarModel::uncertain_radius`), or under the picture noise model the sky's and
/// the fraction f of the light there, the star's own (A p(r), p the profile) and the
/// nebula's under it (S, the median of the frame without stars 2-4 FWHM out): an
/// uncertainty U p(r) exceeds sqrt(floor² + e² + (f A p(r))² + (f S)²) (e the sky
/// level's error) only where p(r)² (U² - f² A²) > floor² + e² + (f S)², none where
/// U <= f A (the model is as good as the picture). The cross term 2 f² A p S is left
/// out: the mask is the larger.
fn picture_uncertain_radius(
    sc: &MaskScene,
    m: &super::stars::StarModel,
    eps: f64,
    floor: f64,
) -> f64 {
    if sc.fraction <= 0.0 {
        return m.uncertain_radius(eps, floor);
    }
    let u = eps * m.amp + 2.0 * m.amp_err;
    let fa = sc.fraction * m.amp;
    if u <= fa {
        return 0.0;
    }
    let (ix, iy) = (
        m.x.round().clamp(0.0, (sc.w - 1) as f64) as usize,
        m.y.round().clamp(0.0, (sc.h - 1) as f64) as usize,
    );
    let fwhm = sc.psf.fwhm.max(1.0);
    let ring: Vec<f32> = stats::annulus(sc.w, sc.h, ix, iy, 2.0 * fwhm, 4.0 * fwhm)
        .map(|i| sc.signal[i])
        .filter(|v| v.is_finite())
        .collect();
    let fs = sc.fraction * stats::median(&ring).unwrap_or(0.0).max(0.0);
    let noise = (floor * floor + sc.level * sc.level + fs * fs).sqrt();
    moffat_radius((u * u - fa * fa).sqrt(), noise, m.alpha, m.beta)
}

/// Where the central star's light falls below the noise of a target pixel: the
/// sky's (`floor`) or, under the picture noise model, sqrt(floor² + e² + (f S)²) with S
/// the median of the star-free frame in the ring at that distance (the nebula's
/// own light there).
fn light_radius(sc: &MaskScene, m: &super::stars::StarModel, floor: f64) -> f64 {
    let sky = moffat_radius(m.amp, floor, m.alpha, m.beta);
    if sc.fraction <= 0.0 {
        return sky;
    }
    let reach = sky.min(sc.crop as f64 / 4.0);
    let (cx, cy) = (
        m.x.round().clamp(0.0, (sc.w - 1) as f64) as usize,
        m.y.round().clamp(0.0, (sc.h - 1) as f64) as usize,
    );
    let a2 = m.alpha * m.alpha;
    let mut r = 1.0;
    while r < reach {
        let ring: Vec<f32> = stats::annulus(sc.w, sc.h, cx, cy, r, r + 1.0)
            .map(|i| sc.signal[i])
            .collect();
        let s = stats::median(&ring).unwrap_or(0.0).max(0.0);
        let noise = (floor * floor + sc.level * sc.level + (sc.fraction * s).powi(2)).sqrt();
        if m.amp * (1.0 + r * r / a2).powf(-m.beta) < noise {
            return r;
        }
        r += 1.0;
    }
    sky
}

/// Where no star measured the PSF its error in a star's core (`Psf::epsilon`) is a
/// guess: each foreground star's own is measured instead, the rms of the residual in
/// its core (1.5 FWHM, at least 2 px) about the ring just outside, less the local
/// pixel noise, over its peak. It only lowers the guess, and not below 2%: a star
/// whose model leaves little is masked only where that little stands above the
/// noise, and what a mask then misses the grown masks still take.
pub(super) fn measured_errors(sc: &MaskScene, skip: &[bool], work: &[f32], entries: &mut [Entry]) {
    if sc.psf.stars > 0 {
        return;
    }
    let (w, h) = (sc.w, sc.h);
    let r_core = (1.5 * sc.psf.fwhm).max(2.0);
    for e in entries
        .iter_mut()
        .filter(|e| e.kind != MASK_GLARE && e.part.is_none())
    {
        let Some(m) = e.model.filter(|m| m.amp > 0.0) else {
            continue;
        };
        let (ix, iy) = (
            m.x.round().clamp(0.0, (w - 1) as f64) as usize,
            m.y.round().clamp(0.0, (h - 1) as f64) as usize,
        );
        let ring: Vec<f32> = stats::annulus(w, h, ix, iy, r_core, r_core + 2.0)
            .filter(|&i| !skip[i] && work[i].is_finite())
            .map(|i| work[i])
            .collect();
        let Some(bg) = stats::median(&ring) else {
            continue;
        };
        let (mut s2, mut n) = (0.0, 0usize);
        for i in stats::annulus(w, h, ix, iy, 0.0, r_core) {
            if !skip[i] && work[i].is_finite() {
                s2 += (work[i] as f64 - bg).powi(2);
                n += 1;
            }
        }
        if n < 5 {
            continue;
        }
        let noise = sc.floor * sc.binning * sc.noise_factor[iy * w + ix] as f64;
        let rms = (s2 / n as f64 - noise * noise).max(0.0).sqrt();
        e.eps = (rms / m.amp).clamp(0.02, e.eps.max(0.02));
    }
}

/// Paints every entry's mask, returns the sources in the order of the entries.
pub(super) fn star_masks(sc: &MaskScene, entries: &[Entry], mask: &mut [u8]) -> Vec<Source> {
    let (w, h, fwhm) = (sc.w, sc.h, sc.psf.fwhm);
    let mut sources = vec![];
    for e in entries {
        let glare = e.kind == MASK_GLARE;
        // The noise where a foreground star sits (the central star's own light
        // raises the local estimate around it: the sky's there).
        let floor = e.model.filter(|_| !glare).map_or(sc.floor, |m| {
            let (ix, iy) = (
                m.x.round().clamp(0.0, (w - 1) as f64) as usize,
                m.y.round().clamp(0.0, (h - 1) as f64) as usize,
            );
            sc.floor * sc.noise_factor[iy * w + ix] as f64
        });
        let mut r = match (e.model, glare, sc.central) {
            // Subtracted, and masked out to where its light falls below the noise (so
            // what is left of it beyond is a model error on light below the noise),
            // but no farther than a quarter of the crop: a small crop around a bright
            // star would be masked whole.
            (Some(m), true, CentralMode::Mask) => light_radius(sc, &m, floor)
                .min(sc.crop as f64 / 4.0)
                .max(m.uncertain_radius(e.eps, floor)),
            // Left in the frame for the fit to model: only the clipped core is masked.
            (_, true, CentralMode::Keep) => 0.0,
            (Some(m), _, _) => picture_uncertain_radius(sc, &m, e.eps, floor),
            (None, _, _) => 0.0,
        };
        if let Some(k) = e.part {
            let mut on = vec![false; w * h];
            for &i in &sc.sat.parts[k] {
                on[i] = true;
            }
            let grown = stats::dilate(&on, w, h, (1.0 + 0.5 * fwhm) * sc.scale);
            for (m, g) in mask.iter_mut().zip(&grown) {
                if *g {
                    *m |= e.kind;
                }
            }
            if !(glare && sc.central == CentralMode::Keep) {
                r = r.max(e.r_core + fwhm);
            }
        }
        // A central star that was modelled (or clipped) is masked over its FWHM at
        // least; where none was found there is nothing to mask.
        if glare && sc.central != CentralMode::Keep && (e.model.is_some() || e.part.is_some()) {
            r = r.max(fwhm);
        }
        r *= sc.scale;
        let (cx, cy) = match (e.model, e.part) {
            (Some(m), _) => (m.x, m.y),
            (None, Some(k)) => {
                let (x, y, _) = super::stars::part_centre(&sc.sat.parts[k], w);
                (x, y)
            }
            (None, None) => sc.star,
        };
        if r > 0.0 {
            stats::paint_disc(mask, w, h, cx, cy, r, e.kind);
        }
        let subtracted = e.model.is_some() && !(glare && sc.central == CentralMode::Keep);
        sources.push(Source {
            x: cx + 1.0,
            y: cy + 1.0,
            peak: e.model.map(|m| m.amp).unwrap_or(0.0),
            radius: r,
            kind: e.kind,
            flux: e.model.map(|m| m.flux).unwrap_or(0.0),
            subtracted,
        });
    }
    sources
}

/// Blank pixels.
pub(super) fn blank_mask(data: &[f32], mask: &mut [u8]) {
    for (m, v) in mask.iter_mut().zip(data) {
        if !v.is_finite() {
            *m |= MASK_BLANK;
        }
    }
}

/// Grows each subtracted star's mask over the pixels around it where the residual,
/// filtered at the PSF's scale and freed of the nebula's smooth light, stands above
/// 3 times its noise (a star model that is off by more than the noise; under the
/// picture noise model, plus 3 times its fraction of the light there, the star's
/// included, as the weights have it), out to 2 FWHM beyond its mask. Returns the
/// pixels added.
pub(super) fn grow_masks(
    sc: &MaskScene,
    work: &[f32],
    sigma: f64,
    sources: &[Source],
    mask: &mut [u8],
) -> usize {
    let (w, h, fwhm) = (sc.w, sc.h, sc.psf.fwhm);
    let r_hp = ((3.0 * fwhm).ceil() as usize).max(8);
    let s = fwhm / 2.3548;
    let filt = gaussian(&high_pass(work, w, h, r_hp, sigma), w, h, s);
    // The noise through the kernel (sum of k² = 1/(4 pi s²)).
    let thresh = 3.0 * sigma / (2.0 * s * std::f64::consts::PI.sqrt());
    let mut added = 0;
    // Not the central star: around it the nebula's own structure at the PSF's
    // scale stands above the noise.
    for src in sources
        .iter()
        .filter(|s| s.subtracted && s.kind != MASK_GLARE)
    {
        let (cx, cy) = (src.x - 1.0, src.y - 1.0);
        // No farther than the star's light reaches above the noise.
        let (ix, iy) = (
            cx.round().clamp(0.0, (w - 1) as f64) as usize,
            cy.round().clamp(0.0, (h - 1) as f64) as usize,
        );
        let floor = sc.floor * sc.noise_factor[iy * w + ix] as f64;
        let light = moffat_radius(src.peak, floor, sc.psf.alpha(), sc.psf.beta);
        let reach = (src.radius + 2.0 * fwhm + 1.0).min(light.max(src.radius));
        let (x0, x1) = (
            (cx - reach).floor().max(0.0) as usize,
            ((cx + reach).ceil().max(0.0) as usize).min(w - 1),
        );
        let (y0, y1) = (
            (cy - reach).floor().max(0.0) as usize,
            ((cy + reach).ceil().max(0.0) as usize).min(h - 1),
        );
        // Breadth-first from the star's own mask (or its centre) over significant pixels.
        let mut queue: Vec<(usize, usize)> = vec![];
        let mut seen = std::collections::HashSet::new();
        for y in y0..=y1 {
            for x in x0..=x1 {
                let d = (x as f64 - cx).hypot(y as f64 - cy);
                if d <= src.radius.max(0.5) {
                    queue.push((x, y));
                    seen.insert((x, y));
                }
            }
        }
        while let Some((x, y)) = queue.pop() {
            for (dx, dy) in [(-1isize, 0isize), (1, 0), (0, -1), (0, 1)] {
                let (nx, ny) = (x as isize + dx, y as isize + dy);
                if nx < x0 as isize || ny < y0 as isize || nx > x1 as isize || ny > y1 as isize {
                    continue;
                }
                let (nx, ny) = (nx as usize, ny as usize);
                if (nx as f64 - cx).hypot(ny as f64 - cy) > reach || !seen.insert((nx, ny)) {
                    continue;
                }
                let i = ny * w + nx;
                if filt[i].is_finite()
                    && (filt[i] as f64).abs()
                        > thresh * sc.noise_factor[i] as f64
                            + 3.0 * sc.fraction * (sc.signal[i] as f64 + sc.stars[i] as f64).abs()
                {
                    if mask[i] & src.kind == 0 {
                        added += 1;
                    }
                    mask[i] |= src.kind;
                    queue.push((nx, ny));
                }
            }
        }
    }
    added
}
