//! The point-spread function: one Moffat helper, a Levenberg–Marquardt fit of a
//! Moffat star on a plane, and the PSF measured on isolated, unsaturated stars.

use super::stats::{annulus_median, median_f64};
use rayon::prelude::*;
use std::collections::HashMap;

/// Stated defaults when too few stars qualify for a measurement.
pub const DEFAULT_FWHM: f64 = 3.0;
pub const DEFAULT_BETA: f64 = 2.5;
/// Fewest isolated, unsaturated, well-fitted stars a measurement rests on; with
/// fewer the stated defaults are used (one star is no measurement).
/// (Three or four suffice when they agree within 10%.)
pub const MIN_PSF_STARS: usize = 5;
/// The widest PSF (FWHM, px) believed without a measurement: a star field's PSF that
/// wide would hold stars bright and broad enough to measure it (the outside frames'
/// widest is 5.2 px, the project's generator's 6). Wider half-maximum widths of
/// unmeasured peaks are the nebula's knots, which would then pass for stars.
pub const MAX_UNMEASURED_FWHM: f64 = 8.0;

/// Moffat alpha of a profile with this FWHM and beta (the one place it is computed).
pub fn moffat_alpha(fwhm: f64, beta: f64) -> f64 {
    fwhm / (2.0 * (2f64.powf(1.0 / beta) - 1.0).sqrt())
}

/// FWHM of a Moffat profile.
pub fn moffat_fwhm(alpha: f64, beta: f64) -> f64 {
    2.0 * alpha * (2f64.powf(1.0 / beta) - 1.0).sqrt()
}

/// Total flux of a Moffat profile of peak `amp`.
pub fn moffat_flux(amp: f64, alpha: f64, beta: f64) -> f64 {
    amp * std::f64::consts::PI * alpha * alpha / (beta - 1.0)
}

/// Radius at which a Moffat star of the given peak falls to `floor`.
pub fn moffat_radius(peak: f64, floor: f64, alpha: f64, beta: f64) -> f64 {
    if peak <= floor || floor <= 0.0 {
        return 0.0;
    }
    alpha * ((peak / floor).powf(1.0 / beta) - 1.0).max(0.0).sqrt()
}

/// Steps per unit of t = r²/alpha² and the reach of `MoffatTable` (beyond it the
/// profile is computed).
const TABLE_STEPS: f64 = 512.0;
const TABLE_REACH: f64 = 64.0;

/// The Moffat profile (1 + t)^-beta of one beta, tabulated in t = r²/alpha² and
/// read by linear interpolation (relative error below 5e-6): star fits and models
/// evaluate it millions of times, always with the PSF's beta.
#[derive(Debug, Clone)]
pub struct MoffatTable {
    beta: f64,
    tab: std::rc::Rc<[f32]>,
}

thread_local! {
    static TABLES: std::cell::RefCell<Vec<MoffatTable>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl MoffatTable {
    /// The table of this beta (made once per thread).
    pub fn of(beta: f64) -> Self {
        TABLES.with(|t| {
            let mut t = t.borrow_mut();
            if let Some(m) = t.iter().find(|m| m.beta.to_bits() == beta.to_bits()) {
                return m.clone();
            }
            let n = (TABLE_REACH * TABLE_STEPS) as usize + 2;
            let tab: Vec<f32> = (0..n)
                .map(|i| (1.0 + i as f64 / TABLE_STEPS).powf(-beta) as f32)
                .collect();
            let m = Self {
                beta,
                tab: tab.into(),
            };
            if t.len() >= 8 {
                t.remove(0);
            }
            t.push(m.clone());
            m
        })
    }

    /// (1 + t)^-beta.
    #[inline]
    pub fn at(&self, t: f64) -> f64 {
        let x = t * TABLE_STEPS;
        if x < (self.tab.len() - 2) as f64 {
            let i = x as usize;
            let f = x - i as f64;
            let (a, b) = (self.tab[i] as f64, self.tab[i + 1] as f64);
            a + (b - a) * f
        } else {
            (1.0 + t).powf(-self.beta)
        }
    }
}

/// The measured (or stated default) PSF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Psf {
    pub fwhm: f64,
    pub beta: f64,
    /// Stars the measurement rests on (0 = the default).
    pub stars: usize,
    /// With `stars` = 0: the well-fitted stars (fewer than `MIN_PSF_STARS`) whose
    /// median FWHM is used with the default beta.
    pub provisional: usize,
    /// Relative error of the model in a star's core (from the measured stars'
    /// residuals): what the masks allow for.
    pub epsilon: f64,
}

impl Psf {
    pub fn alpha(&self) -> f64 {
        moffat_alpha(self.fwhm, self.beta)
    }
}

/// Pixels around a point: (x, y, value), 0-based.
pub struct Stamp {
    pub px: Vec<(f64, f64, f64)>,
    pub cx: f64,
    pub cy: f64,
}

/// Finite pixels within `r` of (cx, cy), except those `skip` marks.
pub fn stamp(
    data: &[f32],
    w: usize,
    h: usize,
    cx: f64,
    cy: f64,
    r: f64,
    skip: Option<&[bool]>,
) -> Stamp {
    let (x0, x1) = (
        (cx - r).floor().max(0.0) as usize,
        ((cx + r).ceil().max(0.0) as usize).min(w - 1),
    );
    let (y0, y1) = (
        (cy - r).floor().max(0.0) as usize,
        ((cy + r).ceil().max(0.0) as usize).min(h - 1),
    );
    let mut px = vec![];
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            let i = y * w + x;
            if dx * dx + dy * dy <= r * r && data[i].is_finite() && !skip.is_some_and(|s| s[i]) {
                px.push((x as f64, y as f64, data[i] as f64));
            }
        }
    }
    Stamp { px, cx, cy }
}

/// Parameters: amplitude, x0, y0, alpha, beta, background, its x and y slopes, and
/// its curvature (x², xy, y²: nebulosity under a star is rarely a plane).
pub const NP: usize = 11;
pub const A: usize = 0;
pub const X: usize = 1;
pub const Y: usize = 2;
pub const ALPHA: usize = 3;
pub const BETA: usize = 4;

#[derive(Debug, Clone, Copy)]
pub struct Fit {
    pub p: [f64; NP],
    pub err: [f64; NP],
    /// Reduced chi² with the stamp's noise sigma.
    pub chi2: f64,
    pub n: usize,
}

#[allow(clippy::too_many_arguments)]
fn eval(
    p: &[f64; NP],
    cx: f64,
    cy: f64,
    x: f64,
    y: f64,
    jac: Option<&mut [f64; NP]>,
    tab: Option<&MoffatTable>,
) -> f64 {
    let (dx, dy) = (x - p[X], y - p[Y]);
    let a2 = p[ALPHA] * p[ALPHA];
    let r2 = dx * dx + dy * dy;
    let u = 1.0 + r2 / a2;
    let ub = match tab {
        Some(t) => t.at(r2 / a2),
        None => u.powf(-p[BETA]),
    };
    if let Some(j) = jac {
        let q = p[A] * p[BETA] * ub / u * 2.0 / a2;
        j[A] = ub;
        j[X] = q * dx;
        j[Y] = q * dy;
        j[ALPHA] = q * r2 / p[ALPHA];
        // The logarithm only where beta is fitted (NaN marks it unused).
        j[BETA] = if j[BETA].is_nan() {
            f64::NAN
        } else {
            -p[A] * ub * u.ln()
        };
        j[5] = 1.0;
        j[6] = x - cx;
        j[7] = y - cy;
        j[8] = (x - cx) * (x - cx);
        j[9] = (x - cx) * (y - cy);
        j[10] = (y - cy) * (y - cy);
    }
    let (u, v) = (x - cx, y - cy);
    p[A] * ub + p[5] + p[6] * u + p[7] * v + p[8] * u * u + p[9] * u * v + p[10] * v * v
}

/// Levenberg–Marquardt fit of the free parameters; alpha and beta are kept within
/// `bounds` (alpha_lo, alpha_hi, beta_lo, beta_hi) and the centre within `max_shift`
/// of its start. None when the stamp is too small or the fit goes nowhere.
pub fn fit_moffat(
    s: &Stamp,
    init: [f64; NP],
    free: [bool; NP],
    sigma: f64,
    bounds: (f64, f64, f64, f64),
    max_shift: f64,
) -> Option<Fit> {
    let mut idx = [0usize; NP];
    let mut k = 0;
    for (i, _) in free.iter().enumerate().filter(|f| *f.1) {
        idx[k] = i;
        k += 1;
    }
    if s.px.len() < k + 3 {
        return None;
    }
    // Without curvature (its terms fixed at 0) the model skips them: they add only
    // zeros, which change no sum they enter.
    let curved = (8..NP).any(|i| free[i] || init[i] != 0.0);
    // The number of free parameters as a constant: the normal equations live on the
    // stack and their loops unroll (a star's fit is millions of pixel visits).
    // The free parameters of the common fits as a constant too (a star's photometry,
    // its width test, a profile's measurement): the Jacobian's unused columns are
    // then never computed.
    let mask = free
        .iter()
        .enumerate()
        .fold(0u16, |m, (i, &f)| if f { m | 1 << i } else { m });
    const PHOT: u16 = 0b000_1110_0111;
    const SHAPE: u16 = 0b000_1110_1111;
    const PROFILE: u16 = 0b000_1111_1111;
    macro_rules! fit {
        ($($n:literal)*) => {
            match (k, curved, mask) {
                (6, false, PHOT) => fit_free::<6, false, PHOT>(s, init, free, idx[..6].try_into().unwrap(), sigma, bounds, max_shift),
                (7, false, SHAPE) => fit_free::<7, false, SHAPE>(s, init, free, idx[..7].try_into().unwrap(), sigma, bounds, max_shift),
                (8, false, PROFILE) => fit_free::<8, false, PROFILE>(s, init, free, idx[..8].try_into().unwrap(), sigma, bounds, max_shift),
                $(($n, true, _) => fit_free::<$n, true, 0>(s, init, free, idx[..$n].try_into().unwrap(), sigma, bounds, max_shift),
                ($n, false, _) => fit_free::<$n, false, 0>(s, init, free, idx[..$n].try_into().unwrap(), sigma, bounds, max_shift),)*
                _ => None,
            }
        };
    }
    fit!(1 2 3 4 5 6 7 8 9 10 11)
}

/// The indices of the set bits of `mask`, lowest first (`K` of them; the rest 0).
const fn mask_idx<const K: usize>(mask: u16) -> [usize; K] {
    let mut idx = [0usize; K];
    let (mut i, mut k) = (0, 0);
    while i < NP && k < K {
        if mask & (1 << i) != 0 {
            idx[k] = i;
            k += 1;
        }
        i += 1;
    }
    idx
}

/// A stamp pixel with the factors of the background terms that do not depend on the
/// parameters: x, y, value, then x - cx, y - cy and their products (the Jacobian's
/// columns of the slopes and curvatures).
type Pixel = [f64; 8];

/// A pixel's model terms at some parameters: the model, dx, dy, r², 1 + r²/alpha² and
/// the profile.
type Terms = [f64; 6];

/// `fit_moffat` with `K` free parameters, `idx` their indices (the bits of `MASK`
/// where it is not 0); the curvature terms only where `CURVED`. (Index loops: the
/// matrix arithmetic in `solve_linear`'s order.)
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
fn fit_free<const K: usize, const CURVED: bool, const MASK: u16>(
    s: &Stamp,
    init: [f64; NP],
    free: [bool; NP],
    idx: [usize; K],
    sigma: f64,
    bounds: (f64, f64, f64, f64),
    max_shift: f64,
) -> Option<Fit> {
    // With beta fixed (and within bounds) the profile comes from its table.
    let tab = (!free[BETA] && (bounds.2..=bounds.3).contains(&init[BETA]))
        .then(|| MoffatTable::of(init[BETA]));
    let tab = tab.as_ref().map(|t| (&t.tab[..], (t.tab.len() - 2) as f64));
    let idx = if MASK != 0 {
        const { mask_idx::<K>(MASK) }
    } else {
        idx
    };
    let px: Vec<Pixel> =
        s.px.iter()
            .map(|&(x, y, v)| {
                let (u, w) = (x - s.cx, y - s.cy);
                [x, y, v, u, w, u * u, u * w, w * w]
            })
            .collect();
    // A sum of squares from +0 (as `Sum` from -0: the same for any pixel), each
    // pixel's model terms kept in `terms` for `normal` (the same at the same
    // parameters); None once the partial sum reaches `limit` (its terms are never
    // negative, so the whole sum could not fall below it; NaN: no limit).
    let chi = |p: &[f64; NP], limit: f64, terms: &mut [Terms]| -> Option<f64> {
        let mut c = 0.0;
        for (q, t) in px.iter().zip(terms.iter_mut()) {
            let (m, dx, dy, _, r2, u, ub) = model_terms::<CURVED>(p, q, tab);
            *t = [m, dx, dy, r2, u, ub];
            let r = q[2] - m;
            c += r * r;
            if c >= limit {
                return None;
            }
        }
        Some(c)
    };
    let clamp = |p: &mut [f64; NP]| {
        p[ALPHA] = p[ALPHA].clamp(bounds.0, bounds.1);
        p[BETA] = p[BETA].clamp(bounds.2, bounds.3);
        let (dx, dy) = (p[X] - init[X], p[Y] - init[Y]);
        // Well within the shift (the distance is at most |dx| + |dy|) it needs no
        // `hypot`.
        if dx.abs() + dy.abs() <= 0.5 * max_shift {
            return;
        }
        let d = dx.hypot(dy);
        if d > max_shift {
            p[X] = init[X] + dx * max_shift / d;
            p[Y] = init[Y] + dy * max_shift / d;
        }
    };
    let mut p = init;
    clamp(&mut p);
    let mut cur: Vec<Terms> = vec![[0.0; 6]; px.len()];
    let mut next = cur.clone();
    let mut c = chi(&p, f64::NAN, &mut cur).expect("no limit");
    let mut lambda = 1e-3;
    // The normal equations at `p`, from its model terms `terms` (`chi`'s).
    let normal = |p: &[f64; NP], terms: &[Terms]| {
        let mut jtj = [[0.0; K]; K];
        let mut jtr = [0.0; K];
        // NaN marks beta fixed (and, as in `eval`, stays once a pixel made it NaN).
        let beta_free = free[BETA];
        let mut jb = if beta_free { 0.0 } else { f64::NAN };
        let a2 = p[ALPHA] * p[ALPHA];
        for (q, &[m, dx, dy, r2, u, ub]) in px.iter().zip(terms) {
            let r = q[2] - m;
            let g = p[A] * p[BETA] * ub / u * 2.0 / a2;
            if beta_free {
                jb = if jb.is_nan() {
                    f64::NAN
                } else {
                    -p[A] * ub * u.ln()
                };
            }
            // The free parameters' columns only (`eval`'s Jacobian; the
            // background's factors are the pixel's).
            let jj: [f64; K] = std::array::from_fn(|a| match idx[a] {
                A => ub,
                X => g * dx,
                Y => g * dy,
                ALPHA => g * r2 / p[ALPHA],
                BETA => jb,
                5 => 1.0,
                i => q[i - 3],
            });
            for a in 0..K {
                jtr[a] += jj[a] * r;
                for b in a..K {
                    jtj[a][b] += jj[a] * jj[b];
                }
            }
        }
        for a in 0..K {
            for b in 0..a {
                jtj[a][b] = jtj[b][a];
            }
        }
        (jtj, jtr)
    };
    // The normal matrix at the final `p` where the last iteration took no step.
    let mut jtj_final = None;
    for _ in 0..60 {
        let (jtj, jtr) = normal(&p, &cur);
        let mut improved = false;
        let mut stepped = false;
        for _ in 0..12 {
            let mut m = jtj;
            for (a, row) in m.iter_mut().enumerate() {
                row[a] *= 1.0 + lambda;
                row[a] += 1e-12;
            }
            let Some(d) = solve_small(m, jtr) else {
                lambda *= 10.0;
                continue;
            };
            let mut t = p;
            for (a, &ia) in idx.iter().enumerate() {
                t[ia] += d[a];
            }
            clamp(&mut t);
            let Some(ct) = chi(&t, c, &mut next) else {
                lambda *= 4.0;
                continue;
            };
            if ct.is_finite() && ct < c {
                stepped = true;
                let gain = (c - ct) / c.max(1e-300);
                p = t;
                c = ct;
                std::mem::swap(&mut cur, &mut next);
                lambda = (lambda / 3.0).max(1e-9);
                // Converged when chi² falls by less than 1e-7 of itself (1e-9 where
                // beta is free: a profile's measurement creeps along alpha and beta).
                improved = gain > if free[BETA] { 1e-9 } else { 1e-7 };
                break;
            }
            lambda *= 4.0;
        }
        if !improved {
            if !stepped {
                jtj_final = Some(jtj);
            }
            break;
        }
    }
    let dof = (s.px.len() - K) as f64;
    let chi2 = c / dof / (sigma * sigma).max(1e-300);
    let jtj = jtj_final.unwrap_or_else(|| normal(&p, &cur).0);
    let mut err = [0.0; NP];
    let diag = super::stats::inverse_diagonal(jtj.concat(), K)?;
    for (a, &ia) in idx.iter().enumerate() {
        err[ia] = (diag[a].max(0.0) * c / dof).sqrt();
    }
    p.iter().all(|v| v.is_finite()).then_some(Fit {
        p,
        err,
        chi2,
        n: s.px.len(),
    })
}

/// The model at a pixel as `eval` computes it, with the profile's terms: (model,
/// dx, dy, alpha², r², 1 + r²/alpha², profile); the profile from its table
/// `tab` (values, reach in steps) where there is one. (A function of its own so that
/// it is inlined into the loops over the pixels.)
#[inline(always)]
fn model_terms<const CURVED: bool>(
    p: &[f64; NP],
    q: &Pixel,
    tab: Option<(&[f32], f64)>,
) -> (f64, f64, f64, f64, f64, f64, f64) {
    let (dx, dy) = (q[0] - p[X], q[1] - p[Y]);
    let a2 = p[ALPHA] * p[ALPHA];
    let r2 = dx * dx + dy * dy;
    let t = r2 / a2;
    let u = 1.0 + t;
    let ub = match tab {
        // `MoffatTable::at`.
        Some((tb, end)) => {
            let x = t * TABLE_STEPS;
            if x < end {
                let i = x as usize;
                let f = x - i as f64;
                let (a, b) = (tb[i] as f64, tb[i + 1] as f64);
                a + (b - a) * f
            } else {
                u.powf(-p[BETA])
            }
        }
        None => u.powf(-p[BETA]),
    };
    let (cu, cv) = (q[3], q[4]);
    let m = if CURVED {
        p[A] * ub + p[5] + p[6] * cu + p[7] * cv + p[8] * cu * cu + p[9] * cu * cv + p[10] * cv * cv
    } else {
        p[A] * ub + p[5] + p[6] * cu + p[7] * cv
    };
    (m, dx, dy, a2, r2, u, ub)
}

/// `stats::solve_linear` on a `K × K` system on the stack (the same operations in the
/// same order, so the same solution to the bit).
#[allow(clippy::needless_range_loop)]
fn solve_small<const K: usize>(mut a: [[f64; K]; K], mut b: [f64; K]) -> Option<[f64; K]> {
    let scale = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    for c in 0..K {
        let p = (c..K).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() <= 1e-14 * scale {
            return None;
        }
        if p != c {
            a.swap(p, c);
            b.swap(p, c);
        }
        for r in c + 1..K {
            let f = a[r][c] / a[c][c];
            if f != 0.0 {
                for k in c..K {
                    a[r][k] -= f * a[c][k];
                }
                b[r] -= f * b[c];
            }
        }
    }
    let mut x = [0.0; K];
    for r in (0..K).rev() {
        let s: f64 = (r + 1..K).map(|k| a[r][k] * x[k]).sum();
        x[r] = (b[r] - s) / a[r][r];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// FWHM from the half-maximum area of the brightest unsaturated peaks: the start of
/// the measurement.
pub fn half_max_fwhm(
    hp: &[f32],
    w: usize,
    h: usize,
    peaks: &[(usize, usize, f64, f64)],
    saturated: &[bool],
) -> Option<f64> {
    let mut cands: Vec<&(usize, usize, f64, f64)> =
        peaks.iter().filter(|p| !saturated[p.1 * w + p.0]).collect();
    cands.sort_by(|a, b| b.3.total_cmp(&a.3));
    let mut fwhms = vec![];
    for &&(x, y, _, peak) in cands.iter().take(30) {
        if peak <= 0.0 {
            continue;
        }
        let mut area = 0usize;
        for dy in -10isize..=10 {
            for dx in -10isize..=10 {
                let (xx, yy) = (x as isize + dx, y as isize + dy);
                if xx < 0
                    || yy < 0
                    || xx >= w as isize
                    || yy >= h as isize
                    || dx * dx + dy * dy > 100
                {
                    continue;
                }
                if hp[yy as usize * w + xx as usize] as f64 >= 0.5 * peak {
                    area += 1;
                }
            }
        }
        fwhms.push(2.0 * (area as f64 / std::f64::consts::PI).sqrt());
    }
    if fwhms.is_empty() {
        return None;
    }
    fwhms.sort_by(f64::total_cmp);
    Some(fwhms[fwhms.len() / 2].clamp(1.0, 20.0))
}

/// Whether the pixel is the top of a flat plateau (three or more of its eight
/// neighbours equal to it within 0.5%): a processed photograph's clipped star.
pub fn flat_top(data: &[f32], w: usize, h: usize, x: usize, y: usize) -> bool {
    let v = data[y * w + x] as f64;
    let tol = 0.005 * v.abs().max(1e-30);
    let mut same = 0;
    for dy in -1isize..=1 {
        for dx in -1isize..=1 {
            let (xx, yy) = (x as isize + dx, y as isize + dy);
            if (dx, dy) == (0, 0) || xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                continue;
            }
            if (data[yy as usize * w + xx as usize] as f64 - v).abs() <= tol {
                same += 1;
            }
        }
    }
    same >= 3
}

/// Whether the fits make a measurement: at least `MIN_PSF_STARS`, or three or four
/// whose FWHMs and betas agree within 10% (robust: median absolute deviation over
/// the median).
fn enough(fits: &[Fit]) -> bool {
    if fits.len() >= MIN_PSF_STARS {
        return true;
    }
    if fits.len() < 3 {
        return false;
    }
    let spread = |mut v: Vec<f64>| {
        let m = median_f64(&mut v);
        let mut d: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
        median_f64(&mut d) / m.abs().max(1e-30)
    };
    let fw = fits
        .iter()
        .map(|f| moffat_fwhm(f.p[ALPHA], f.p[BETA]))
        .collect();
    let be = fits.iter().map(|f| f.p[BETA]).collect();
    spread(fw) <= 0.1 && spread(be) <= 0.1
}

/// Moffat fits (all parameters free) to the isolated, unsaturated peaks above
/// `snr` sigma with no neighbour brighter than `rel` of them within 5 FWHM. A peak's
/// fit depends on `f0` but not on `snr` and `rel`: `memo` keeps those made with this
/// `f0` (by the peak's index), so a looser choice fits only the peaks it adds.
#[allow(clippy::too_many_arguments)]
fn fit_stars(
    data: &[f32],
    w: usize,
    h: usize,
    peaks: &[(usize, usize, f64, f64)],
    bad: &[bool],
    clipped: &[bool],
    sigma: f64,
    f0: f64,
    given_fwhm: Option<f64>,
    snr: f64,
    rel: f64,
    tol: f64,
    memo: &mut HashMap<usize, Option<Fit>>,
) -> Vec<Fit> {
    let r_iso = 5.0 * f0;
    let r_fit = (4.0 * f0).clamp(5.0, 30.0);
    let mut cands: Vec<usize> = (0..peaks.len())
        .filter(|&i| {
            let p = &peaks[i];
            p.3 > snr * sigma
                && p.0 as f64 >= r_fit
                && p.1 as f64 >= r_fit
                && (p.0 as f64) < w as f64 - r_fit
                && (p.1 as f64) < h as f64 - r_fit
        })
        .collect();
    cands.sort_by(|&a, &b| peaks[b].3.total_cmp(&peaks[a].3));
    let isolated = |p: &(usize, usize, f64, f64)| {
        peaks.iter().all(|q| {
            (q.0 == p.0 && q.1 == p.1)
                || ((q.0 as f64 - p.0 as f64).powi(2) + (q.1 as f64 - p.1 as f64).powi(2)
                    > r_iso * r_iso)
                || q.3 < rel * p.3
        })
    };
    let chosen: Vec<usize> = cands
        .into_iter()
        .filter(|&i| isolated(&peaks[i]))
        .take(80)
        .collect();
    // The fits not made yet, in parallel (each on its own stamp), kept in order.
    let todo: Vec<usize> = chosen
        .iter()
        .copied()
        .filter(|i| !memo.contains_key(i))
        .collect();
    let got: Vec<Option<Fit>> = todo
        .par_iter()
        .map(|&i| {
            fit_peak(
                data, w, h, &peaks[i], bad, clipped, sigma, f0, given_fwhm, r_fit,
            )
        })
        .collect();
    memo.extend(todo.into_iter().zip(got));
    chosen
        .iter()
        .filter_map(|i| memo[i])
        .filter(|f| accept(f, snr, sigma, tol))
        .collect()
}

/// A peak's Moffat fit (all parameters free) on its stamp of radius `r_fit`, the
/// `clipped` pixels (bounds, not values) left out; None where the stamp touches
/// `bad` pixels, the peak is a flat top not known to be clipped (a knot, or a clip
/// below the frame's) or the fit fails.
#[allow(clippy::too_many_arguments)]
fn fit_peak(
    data: &[f32],
    w: usize,
    h: usize,
    p: &(usize, usize, f64, f64),
    bad: &[bool],
    clipped: &[bool],
    sigma: f64,
    f0: f64,
    given_fwhm: Option<f64>,
    r_fit: f64,
) -> Option<Fit> {
    let (x, y) = (p.0 as f64, p.1 as f64);
    let ri = r_fit.ceil() as isize;
    let touches_bad = (-ri..=ri).any(|dy| {
        (-ri..=ri).any(|dx| {
            let (xx, yy) = (p.0 as isize + dx, p.1 as isize + dy);
            xx >= 0
                && yy >= 0
                && (xx as usize) < w
                && (yy as usize) < h
                && bad[yy as usize * w + xx as usize]
        })
    });
    let peak_clipped = clipped[p.1 * w + p.0];
    if touches_bad || (!peak_clipped && flat_top(data, w, h, p.0, p.1)) {
        return None;
    }
    let s = stamp(data, w, h, x, y, r_fit, Some(clipped));
    let bg = annulus_median(data, w, h, p.0, p.1, 0.8 * r_fit, r_fit);
    let amp = data[p.1 * w + p.0] as f64 - bg;
    fit_profile(&s, [amp, x, y, bg], f0, given_fwhm, sigma)
}

/// A Moffat profile fitted to stamp `s` from (amplitude, x, y, background), β = 3 and
/// the width `f0`, with a plane under the star (no curvature: on a stamp this small it
/// trades against the wings' β); the width held where `given_fwhm` is.
fn fit_profile(
    s: &Stamp,
    [amp, x, y, bg]: [f64; 4],
    f0: f64,
    given_fwhm: Option<f64>,
    sigma: f64,
) -> Option<Fit> {
    let b0 = 3.0;
    let init = [
        amp,
        x,
        y,
        moffat_alpha(f0, b0),
        b0,
        bg,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    let mut free = [true; NP];
    for f in free.iter_mut().skip(8) {
        *f = false;
    }
    if given_fwhm.is_some() {
        free[ALPHA] = false;
    }
    fit_moffat(s, init, free, sigma, (0.2, 60.0, 1.05, 15.0), 2.0)
}

/// Plausible profiles only, and a fit that describes the star: its residual rms
/// within the noise or `tol` of the peak (a few per cent; a knot on structured
/// nebulosity is neither; a processed picture's stars are allowed 10%).
fn accept(f: &Fit, snr: f64, sigma: f64, tol: f64) -> bool {
    let fw = moffat_fwhm(f.p[ALPHA], f.p[BETA]);
    let rms = f.chi2.max(0.0).sqrt() * sigma;
    f.p[A] > 0.8 * snr * sigma
        && (1.0..30.0).contains(&fw)
        && (1.5..=10.0).contains(&f.p[BETA])
        && f.err[BETA] < 0.5 * f.p[BETA]
        && (f.chi2 < 4.0 || rms < tol * f.p[A])
}

/// Most stars `measure_on_stamps` fits at a threshold (the brightest).
pub const PSF_STAMPS: usize = 80;

/// The PSF from stars already modelled, each on its stamp of the frame with every
/// other star's model subtracted (so neighbours and blends no longer disturb it):
/// (stamp, peak, x, y). Stars of 25 sigma first, 10 sigma when too few qualify; None
/// when still too few, with the median profile of the plausible fits that did not
/// describe their stars well enough (a provisional profile to model the neighbours
/// with before measuring again, not a measurement).
pub fn measure_on_stamps(
    stamps: &[(Stamp, f64)],
    sigma: f64,
    f0: f64,
    given_fwhm: Option<f64>,
    tol: f64,
) -> Result<Psf, Option<(f64, f64)>> {
    let fit_on =
        |(s, amp): &(Stamp, f64)| fit_profile(s, [*amp, s.cx, s.cy, 0.0], f0, given_fwhm, sigma);
    // Each stamp's fit (the same at either threshold), made once, in parallel.
    let mut memo: Vec<Option<Option<Fit>>> = vec![None; stamps.len()];
    let mut rough = (vec![], vec![]);
    for snr in [25.0, 10.0] {
        let mut fits = vec![];
        let mut used = vec![];
        rough = (vec![], vec![]);
        let chosen: Vec<usize> = (0..stamps.len())
            .filter(|&k| stamps[k].1 > snr * sigma)
            .take(PSF_STAMPS)
            .collect();
        let todo: Vec<usize> = chosen
            .iter()
            .copied()
            .filter(|&k| memo[k].is_none())
            .collect();
        let got: Vec<Option<Fit>> = todo.par_iter().map(|&k| fit_on(&stamps[k])).collect();
        for (k, f) in todo.into_iter().zip(got) {
            memo[k] = Some(f);
        }
        for k in chosen {
            let s = &stamps[k].0;
            let fit = memo[k].expect("fitted above");
            if let Some(f) = fit {
                let fw = moffat_fwhm(f.p[ALPHA], f.p[BETA]);
                if (1.0..30.0).contains(&fw)
                    && (1.5..=10.0).contains(&f.p[BETA])
                    && f.err[BETA] < 0.5 * f.p[BETA]
                {
                    rough.0.push(fw);
                    rough.1.push(f.p[BETA]);
                }
                if accept(&f, snr, sigma, tol) {
                    fits.push(f);
                    used.push(s);
                }
            }
        }
        if enough(&fits) {
            return Ok(summarize(&fits, &used, sigma, given_fwhm));
        }
    }
    Err((rough.0.len() >= 2).then(|| (median_f64(&mut rough.0), median_f64(&mut rough.1))))
}

/// Medians of the fits' FWHM and beta, and the common profile's relative error in
/// each star's core (the stars refitted with it on their stamps).
fn summarize(fits: &[Fit], stamps: &[&Stamp], sigma: f64, given_fwhm: Option<f64>) -> Psf {
    let mut fw: Vec<f64> = fits
        .iter()
        .map(|f| moffat_fwhm(f.p[ALPHA], f.p[BETA]))
        .collect();
    let mut be: Vec<f64> = fits.iter().map(|f| f.p[BETA]).collect();
    let fwhm = given_fwhm.unwrap_or_else(|| median_f64(&mut fw));
    let beta = median_f64(&mut be);
    let alpha = moffat_alpha(fwhm, beta);
    // Each star refitted with the common profile (in parallel, kept in order).
    let mut eps: Vec<f64> = fits
        .par_iter()
        .zip(stamps)
        .filter_map(|(f, s)| {
            let mut init = f.p;
            init[ALPHA] = alpha;
            init[BETA] = beta;
            let free = [
                true, true, true, false, false, true, true, true, false, false, false,
            ];
            let g = fit_moffat(s, init, free, sigma, (alpha, alpha, beta, beta), 1.0)?;
            let core = (1.5 * fwhm).max(2.0);
            let (mut s2, mut n) = (0.0, 0);
            for &(x, y, v) in &s.px {
                if (x - g.p[X]).hypot(y - g.p[Y]) <= core {
                    s2 += (v - eval(&g.p, s.cx, s.cy, x, y, None, None)).powi(2);
                    n += 1;
                }
            }
            (n > 0 && g.p[A] > 0.0)
                .then(|| (s2 / n as f64 - sigma * sigma).max(0.0).sqrt() / g.p[A])
        })
        .collect();
    let epsilon = if eps.is_empty() {
        0.1
    } else {
        median_f64(&mut eps).clamp(0.02, 0.5)
    };
    Psf {
        fwhm,
        beta,
        stars: fits.len(),
        provisional: 0,
        epsilon,
    }
}

/// Measures FWHM and beta by fitting Moffat profiles (all eight parameters free) to
/// isolated, unsaturated stars well above the noise; the model's relative error in
/// the core comes from the same stars refitted with the common profile. Falls back
/// to the half-maximum width (or the stated default FWHM) and the default beta when
/// no star qualifies.
#[allow(clippy::too_many_arguments)]
pub fn measure(
    data: &[f32],
    w: usize,
    h: usize,
    peaks: &[(usize, usize, f64, f64)],
    bad: &[bool],
    clipped: &[bool],
    sigma: f64,
    start_fwhm: Option<f64>,
    given_fwhm: Option<f64>,
    tol: f64,
) -> Psf {
    let mut f0 = given_fwhm.or(start_fwhm).unwrap_or(DEFAULT_FWHM);
    // Strict choice first (25 sigma, no neighbour above 1% within 5 FWHM), then a
    // looser one (10 sigma, 10%) when fewer than three stars pass; again when the
    // measured width differs much from the start (it sets isolation and stamps).
    let mut fits: Vec<Fit> = vec![];
    for _ in 0..2 {
        fits.clear();
        let mut memo = HashMap::new();
        for (snr, rel) in [(25.0, 0.01), (10.0, 0.1), (10.0, 0.3)] {
            let f = fit_stars(
                data, w, h, peaks, bad, clipped, sigma, f0, given_fwhm, snr, rel, tol, &mut memo,
            );
            if f.len() > fits.len() {
                fits = f;
            }
            if enough(&fits) {
                break;
            }
        }
        if !enough(&fits) || given_fwhm.is_some() {
            break;
        }
        let mut fw: Vec<f64> = fits
            .iter()
            .map(|f| moffat_fwhm(f.p[ALPHA], f.p[BETA]))
            .collect();
        let m = median_f64(&mut fw);
        if (m / f0 - 1.0).abs() < 0.3 {
            break;
        }
        f0 = m;
    }
    if !enough(&fits) {
        // Not a measurement: the FWHM is the median of the few well-fitted stars
        // when 1.5 to MAX_UNMEASURED_FWHM px (else the half-maximum width, at least
        // 1.5 px and at most MAX_UNMEASURED_FWHM, else the default), the beta the
        // default.
        let mut fw: Vec<f64> = fits
            .iter()
            .map(|f| moffat_fwhm(f.p[ALPHA], f.p[BETA]))
            .collect();
        // A single undersampled fit (below 1.5 px) is not told from texture.
        let few = (!fw.is_empty())
            .then(|| median_f64(&mut fw))
            .filter(|f| (1.5..=MAX_UNMEASURED_FWHM).contains(f));
        return Psf {
            fwhm: given_fwhm
                .or(few)
                .or(start_fwhm
                    .map(|f| f.max(1.5))
                    .filter(|f| *f <= MAX_UNMEASURED_FWHM))
                .unwrap_or(DEFAULT_FWHM),
            beta: DEFAULT_BETA,
            stars: 0,
            provisional: if few.is_some() { fits.len() } else { 0 },
            epsilon: 0.1,
        };
    }
    let r_fit = (4.0 * f0).clamp(5.0, 30.0);
    let stamps: Vec<Stamp> = fits
        .iter()
        .map(|f| stamp(data, w, h, f.p[X], f.p[Y], r_fit, Some(clipped)))
        .collect();
    summarize(&fits, &stamps.iter().collect::<Vec<_>>(), sigma, given_fwhm)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moffat_helpers_agree() {
        let (f, b) = (3.2, 2.7);
        let a = moffat_alpha(f, b);
        assert!((moffat_fwhm(a, b) - f).abs() < 1e-12);
        // Half maximum at half the FWHM.
        assert!(((1.0 + (f / 2.0 / a).powi(2)).powf(-b) - 0.5).abs() < 1e-12);
        let r = moffat_radius(100.0, 1.0, a, b);
        assert!(((1.0 + (r / a).powi(2)).powf(-b) * 100.0 - 1.0).abs() < 1e-9);
    }

    #[test]
    fn a_moffat_star_is_fitted_back() {
        let (w, h) = (41, 41);
        let (a, b) = (moffat_alpha(3.5, 3.2), 3.2);
        let data: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                let r2 = (x - 20.3).powi(2) + (y - 19.6).powi(2);
                (500.0 * (1.0 + r2 / (a * a)).powf(-b) + 10.0 + 0.1 * x) as f32
            })
            .collect();
        let s = stamp(&data, w, h, 20.0, 20.0, 15.0, None);
        let f = fit_moffat(
            &s,
            [400.0, 20.0, 20.0, 2.0, 2.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [true; NP],
            1.0,
            (0.2, 60.0, 1.05, 15.0),
            3.0,
        )
        .unwrap();
        assert!(
            (f.p[X] - 20.3).abs() < 1e-3 && (f.p[Y] - 19.6).abs() < 1e-3,
            "{:?}",
            f.p
        );
        assert!(
            (moffat_fwhm(f.p[ALPHA], f.p[BETA]) - 3.5).abs() < 1e-3
                && (f.p[BETA] - 3.2).abs() < 1e-3
        );
        assert!((f.p[A] - 500.0).abs() < 0.1 && (f.p[6] - 0.1).abs() < 1e-4);
    }

    /// A star clipped below its top, fitted with its clipped pixels left out (they
    /// are bounds), gives back the profile; with them in, it does not.
    #[test]
    fn a_clipped_star_is_fitted_on_its_unclipped_pixels() {
        let (w, h) = (41, 41);
        let (a, b) = (moffat_alpha(2.2, 3.0), 3.0);
        let data: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                let r2 = (x - 20.3).powi(2) + (y - 19.6).powi(2);
                (500.0 * (1.0 + r2 / (a * a)).powf(-b) + 10.0).min(250.0) as f32
            })
            .collect();
        let clipped: Vec<bool> = data.iter().map(|&v| v >= 250.0).collect();
        assert!(clipped.iter().filter(|c| **c).count() >= 2);
        let fwhm = |skip: Option<&[bool]>| {
            let s = stamp(&data, w, h, 20.0, 20.0, 10.0, skip);
            let f = fit_profile(&s, [240.0, 20.0, 20.0, 10.0], 2.5, None, 1.0).unwrap();
            moffat_fwhm(f.p[ALPHA], f.p[BETA])
        };
        assert!((fwhm(Some(&clipped)) - 2.2).abs() < 0.01);
        assert!((fwhm(None) - 2.2).abs() > 0.1);
    }
}
