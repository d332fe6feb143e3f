//! The star-modelling stage: every star (saturated ones, point sources, the central
//! star) modelled with the PSF and subtracted; stars hidden by brighter neighbours
//! are found again on the residual, and neighbours are refitted together (each with
//! the others' current models subtracted) until the blend settles.

use super::psf::Psf;
use super::stars::{self, FitKind, Saturation, StarModel};
use super::{MASK_GLARE, MASK_SATURATED, MASK_STAR};

/// A modelled star on its way to the mask.
#[derive(Debug, Clone, Copy)]
pub(super) struct Entry {
    pub model: Option<StarModel>,
    pub kind: u8,
    /// Saturated part it came from (index into the saturation's parts).
    pub part: Option<usize>,
    pub r_core: f64,
    pub fit: FitKind,
    /// Relative uncertainty of the model (the PSF's, more for blends).
    pub eps: f64,
}

/// What the stage leaves: the frame without the star models, and the models.
#[derive(Clone)]
pub(super) struct Modelled {
    pub entries: Vec<Entry>,
    /// Sky-subtracted frame minus every model (blanks filled).
    pub work: Vec<f32>,
    /// Sum of the models subtracted.
    pub subtracted: Vec<f32>,
}

/// The fixed inputs of the stage.
pub(super) struct Scene<'a> {
    pub w: usize,
    pub h: usize,
    pub psf: &'a Psf,
    pub sigma: f64,
    /// Pixels no fit uses (saturated cores, blanks).
    pub skip: &'a [bool],
    /// Saturated cores only (a candidate there belongs to the saturated star).
    pub sat_skip: &'a [bool],
    /// The central star, 0-based.
    pub star: (f64, f64),
    pub sky_level: f64,
    /// A processed picture (its stars' profiles are stretched).
    pub picture: bool,
}

/// Passes of detection on the residual after the first (stars hidden in blends).
const REDETECT_PASSES: usize = 2;
/// Refits of every star with its neighbours' models subtracted, per pass.
const REFITS: usize = 2;

impl Modelled {
    fn apply(&mut self, m: &StarModel, sign: f32, floor: f64, w: usize, h: usize) {
        m.add_to_both(&mut self.work, &mut self.subtracted, w, h, -sign, floor);
    }
}

/// Candidates: (x, y, filtered value, peak), brightest first.
pub(super) type Candidates = Vec<(usize, usize, f64, f64)>;

/// How thoroughly `model_stars` works: the full modelling, or a quick one (no search
/// of the residual, one refit) for a provisional profile's trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Depth {
    Full,
    Quick,
}

/// Models and subtracts every star: `cands` found on the frame first, then what
/// `detect` finds on the residual.
pub(super) fn model_stars(
    sc: &Scene,
    filled: &[f32],
    sat: &Saturation,
    cands: Candidates,
    detect: impl Fn(&[f32]) -> Candidates,
    depth: Depth,
) -> Modelled {
    let (passes, refits) = match depth {
        Depth::Full => (REDETECT_PASSES, REFITS),
        Depth::Quick => (0, 1),
    };
    let (w, h) = (sc.w, sc.h);
    let psf = sc.psf;
    let floor = 0.01 * sc.sigma;
    let mut st = Modelled {
        entries: vec![],
        work: filled.to_vec(),
        subtracted: vec![0f32; w * h],
    };
    let (s0x, s0y) = sc.star;
    saturated_stars(sc, sat, &mut st);
    let glare_done = st.entries.iter().any(|e| e.kind == MASK_GLARE);
    let central_tol = (0.5 * psf.fwhm).max(1.5);
    let mut first = Some(cands);
    for pass in 0..=passes {
        let cands = first.take().unwrap_or_else(|| detect(&st.work));
        let before = st.entries.len();
        let mut taken = Taken::new(sc, &st.entries);
        let mut glare_taken = st.entries.iter().any(|e| e.kind == MASK_GLARE);
        for (x, y, _, _) in cands {
            if sc.sat_skip[y * w + x] {
                continue;
            }
            // A second peak of a star already modelled.
            if taken.hit(x, y) {
                continue;
            }
            let Some((m, fits_psf)) = point_source(sc, &st.work, x, y) else {
                continue;
            };
            let central =
                !glare_done && !glare_taken && (m.x - s0x).hypot(m.y - s0y) <= central_tol;
            // At the star's place the nebula itself peaks: not a star there unless
            // its light falls as a star's does.
            if central && !starlike_wings(sc, &st.work, &m) {
                continue;
            }
            st.apply(&m, 1.0, floor, w, h);
            let e = Entry {
                model: Some(m),
                kind: if central { MASK_GLARE } else { MASK_STAR },
                part: None,
                r_core: 0.0,
                fit: FitKind::Fixed,
                eps: if fits_psf {
                    psf.epsilon
                } else {
                    psf.epsilon.max(0.5)
                },
            };
            taken.insert(sc, &e);
            glare_taken |= central;
            st.entries.push(e);
        }
        let new = st.entries.len() > before;
        if new || pass == 0 {
            // After the first pass only the new stars and their neighbours (whose
            // stamps or light they reach) are refitted: the rest did not change.
            let only = (pass > 0).then(|| near_new(sc, &st, before));
            for _ in 0..refits {
                refit_all(sc, &mut st, only.as_deref());
            }
        }
        if !new && pass > 0 {
            break;
        }
    }
    if !st.entries.iter().any(|e| e.kind == MASK_GLARE) {
        central_at_position(sc, &mut st);
    }
    st
}

/// The models taken so far, by where they lie, for the test of a candidate against
/// every one of them (a second peak of a star already modelled): those whose reach
/// is at most a cell in cells of the frame, the wider ones (saturated cores) apart.
struct Taken {
    cell: f64,
    gx: usize,
    gy: usize,
    /// Per cell: centre x, centre y and reach of each model in it.
    cells: Vec<Vec<(f64, f64, f64)>>,
    wide: Vec<(f64, f64, f64)>,
}

impl Taken {
    fn new(sc: &Scene, entries: &[Entry]) -> Self {
        let cell = (2.0 * sc.psf.fwhm).max(8.0);
        let (gx, gy) = (
            (sc.w as f64 / cell).ceil() as usize + 1,
            (sc.h as f64 / cell).ceil() as usize + 1,
        );
        let mut t = Self {
            cell,
            gx,
            gy,
            cells: vec![vec![]; gx * gy],
            wide: vec![],
        };
        for e in entries {
            t.insert(sc, e);
        }
        t
    }

    fn at(&self, v: f64, g: usize) -> usize {
        ((v / self.cell).floor().max(0.0) as usize).min(g - 1)
    }

    fn insert(&mut self, sc: &Scene, e: &Entry) {
        let Some(m) = e.model else { return };
        let r = (0.6 * sc.psf.fwhm).max(e.r_core + 0.5 * sc.psf.fwhm);
        if r <= self.cell {
            let k = self.at(m.y, self.gy) * self.gx + self.at(m.x, self.gx);
            self.cells[k].push((m.x, m.y, r));
        } else {
            self.wide.push((m.x, m.y, r));
        }
    }

    /// Whether a model taken lies within its reach of (x, y).
    fn hit(&self, x: usize, y: usize) -> bool {
        let near = |&(mx, my, r): &(f64, f64, f64)| {
            (mx - x as f64).powi(2) + (my - y as f64).powi(2) < r * r
        };
        let (cx, cy) = (self.at(x as f64, self.gx), self.at(y as f64, self.gy));
        self.wide.iter().any(near)
            || (cy.saturating_sub(1)..=(cy + 1).min(self.gy - 1)).any(|yy| {
                (cx.saturating_sub(1)..=(cx + 1).min(self.gx - 1))
                    .any(|xx| self.cells[yy * self.gx + xx].iter().any(near))
            })
    }
}

/// Saturated parts, largest first: the PSF's profile on their unsaturated wings.
fn saturated_stars(sc: &Scene, sat: &Saturation, st: &mut Modelled) {
    let (w, h, psf) = (sc.w, sc.h, sc.psf);
    let (s0x, s0y) = sc.star;
    let sat_level = sat.level.unwrap_or(0.0);
    let mut parts: Vec<(usize, f64, f64, f64)> = sat
        .parts
        .iter()
        .enumerate()
        .map(|(k, c)| {
            let (x, y, r) = stars::part_centre(c, w);
            (k, x, y, r)
        })
        .collect();
    parts.sort_by(|a, b| b.3.total_cmp(&a.3));
    for (k, cx, cy, r_eq) in parts {
        let contains = sat.parts[k]
            .iter()
            .any(|&i| ((i % w) as f64 - s0x).abs() <= 1.5 && ((i / w) as f64 - s0y).abs() <= 1.5)
            || (cx - s0x).hypot(cy - s0y) <= r_eq + 1.5;
        let amp0 = (sat_level - sc.sky_level).max(sc.sigma)
            * (1.0 + (r_eq / psf.alpha()).powi(2)).powf(psf.beta);
        let fit = FitKind::Wings { r_core: r_eq };
        let model = stars::fit_star(&st.work, w, h, sc.skip, cx, cy, amp0, psf, sc.sigma, fit)
            .map(|(m, _)| m)
            .filter(|m| m.amp > 0.0);
        if let Some(m) = &model {
            st.apply(m, 1.0, 0.01 * sc.sigma, w, h);
        }
        st.entries.push(Entry {
            model,
            kind: if contains { MASK_GLARE } else { MASK_SATURATED },
            part: Some(k),
            r_core: r_eq,
            fit,
            eps: psf.epsilon,
        });
    }
}

/// A candidate's model if it is a point source (width test with a free width, then
/// photometry with the PSF), and whether its width is the PSF's.
fn point_source(sc: &Scene, work: &[f32], x: usize, y: usize) -> Option<(StarModel, bool)> {
    let (w, h, psf) = (sc.w, sc.h, sc.psf);
    let amp0 = stars::start_amp(work, w, h, x, y, psf.fwhm);
    if amp0.is_nan() || amp0 <= 0.0 {
        return None;
    }
    let (xf, yf) = (x as f64, y as f64);
    let (shape, sf) = stars::fit_star(
        work,
        w,
        h,
        sc.skip,
        xf,
        yf,
        amp0,
        psf,
        sc.sigma,
        FitKind::Shape,
    )?;
    if !stars::is_point_source(&sf, psf) {
        return None;
    }
    let (m, _) = stars::fit_star(
        work,
        w,
        h,
        sc.skip,
        shape.x,
        shape.y,
        shape.amp,
        psf,
        sc.sigma,
        FitKind::Fixed,
    )?;
    (m.amp > 0.0).then_some((m, stars::fits_psf(&sf, psf)))
}

/// Whether a source's light falls with distance as a star's does: a Moffat with
/// every parameter free (on a plane, out to 3 FWHM, at least 6 px) has a beta of at
/// least 1.6 (stars' PSFs: 2-5). The peak of a nebula at its illuminating star falls as 1/r or
/// slower (a fitted beta near 0.5-1.2) and is not a star. Not judged on a processed
/// picture (its stretch flattens a star's wings) nor where the fit fails.
fn starlike_wings(sc: &Scene, work: &[f32], m: &StarModel) -> bool {
    if sc.picture {
        return true;
    }
    let r = (3.0 * sc.psf.fwhm).max(6.0);
    let s = super::psf::stamp(work, sc.w, sc.h, m.x, m.y, r, Some(sc.skip));
    let mut free = [true; super::psf::NP];
    for f in free.iter_mut().skip(8) {
        *f = false;
    }
    let init = [
        m.amp, m.x, m.y, m.alpha, m.beta, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    ];
    match super::psf::fit_moffat(&s, init, free, sc.sigma, (0.2, 60.0, 0.3, 15.0), 2.0) {
        Some(f) => f.p[super::psf::BETA] >= 1.6,
        None => true,
    }
}

/// Which entries lie within reach of those from `first` on: the new ones and every
/// model within 8 FWHM (plus saturated cores) of one.
fn near_new(sc: &Scene, st: &Modelled, first: usize) -> Vec<bool> {
    let new: Vec<(f64, f64)> = st.entries[first..]
        .iter()
        .filter_map(|e| e.model.map(|m| (m.x, m.y)))
        .collect();
    let r_core = st.entries.iter().map(|e| e.r_core).fold(0.0, f64::max);
    let reach = 8.0 * sc.psf.fwhm + r_core;
    // A grid of cells `reach` wide: only the cells around a model are searched.
    let cell = reach.max(1.0);
    let (gx, gy) = (
        (sc.w as f64 / cell).ceil() as usize + 1,
        (sc.h as f64 / cell).ceil() as usize + 1,
    );
    let at = |v: f64, g: usize| ((v / cell).floor().max(0.0) as usize).min(g - 1);
    let mut grid = vec![false; gx * gy];
    for &(x, y) in &new {
        grid[at(y, gy) * gx + at(x, gx)] = true;
    }
    st.entries
        .iter()
        .enumerate()
        .map(|(k, e)| {
            if k >= first {
                return true;
            }
            let Some(m) = e.model else { return false };
            let (cx, cy) = (at(m.x, gx), at(m.y, gy));
            let near_cell = (cy.saturating_sub(1)..=(cy + 1).min(gy - 1)).any(|yy| {
                (cx.saturating_sub(1)..=(cx + 1).min(gx - 1)).any(|xx| grid[yy * gx + xx])
            });
            near_cell
                && new
                    .iter()
                    .any(|&(x, y)| (x - m.x).powi(2) + (y - m.y).powi(2) <= reach * reach)
        })
        .collect()
}

/// Each star (those `only` marks, or all) refitted on the frame with every other
/// model subtracted.
fn refit_all(sc: &Scene, st: &mut Modelled, only: Option<&[bool]>) {
    let (w, h) = (sc.w, sc.h);
    let floor = 0.01 * sc.sigma;
    for k in 0..st.entries.len() {
        if only.is_some_and(|o| !o[k]) {
            continue;
        }
        let e = st.entries[k];
        let Some(old) = e.model else { continue };
        st.apply(&old, -1.0, floor, w, h);
        let new = stars::fit_star(
            &st.work, w, h, sc.skip, old.x, old.y, old.amp, sc.psf, sc.sigma, e.fit,
        )
        .map(|(m, _)| m)
        .filter(|m| m.amp > 0.0 && (m.x - old.x).hypot(m.y - old.y) < sc.psf.fwhm.max(e.r_core))
        .unwrap_or(old);
        st.apply(&new, 1.0, floor, w, h);
        st.entries[k].model = Some(new);
    }
}

/// The central star found neither saturated nor among the point sources: a fit at
/// its place, kept only when it is a point source.
fn central_at_position(sc: &Scene, st: &mut Modelled) {
    let (w, h) = (sc.w, sc.h);
    let (s0x, s0y) = sc.star;
    let (ix, iy) = (
        s0x.round().clamp(0.0, (w - 1) as f64) as usize,
        s0y.round().clamp(0.0, (h - 1) as f64) as usize,
    );
    let model = point_source(sc, &st.work, ix, iy)
        .map(|(m, _)| m)
        .filter(|m| starlike_wings(sc, &st.work, m));
    if let Some(m) = &model {
        st.apply(m, 1.0, 0.01 * sc.sigma, w, h);
    }
    st.entries.push(Entry {
        model,
        kind: MASK_GLARE,
        part: None,
        r_core: 0.0,
        fit: FitKind::Fixed,
        eps: sc.psf.epsilon,
    });
}

/// The PSF measured again on the modelled point sources, each on the residual with
/// only its own model added back (neighbours, blends and faint companions removed),
/// away from saturation (`bad`) and the frame's edge. When too few qualify: the
/// provisional profile of `psf::measure_on_stamps`.
pub(super) fn remeasure_psf(
    sc: &Scene,
    st: &Modelled,
    bad: &[bool],
    given_fwhm: Option<f64>,
) -> Result<Psf, Option<(f64, f64)>> {
    let (w, h) = (sc.w, sc.h);
    let f0 = sc.psf.fwhm;
    let r_fit = (4.0 * f0).clamp(5.0, 30.0);
    let mut models: Vec<StarModel> = st
        .entries
        .iter()
        // Point sources, the central star included when it is not saturated (its
        // core stands far above the nebula under it).
        .filter(|e| e.kind == MASK_STAR || (e.kind == MASK_GLARE && e.part.is_none()))
        .filter_map(|e| e.model)
        .filter(|m| {
            m.x >= r_fit && m.y >= r_fit && m.x < w as f64 - r_fit && m.y < h as f64 - r_fit
        })
        .collect();
    models.sort_by(|a, b| b.amp.total_cmp(&a.amp));
    let stamps: Vec<(super::psf::Stamp, f64)> = models
        .iter()
        .filter_map(|m| {
            let mut s = super::psf::stamp(&st.work, w, h, m.x, m.y, r_fit, Some(sc.skip));
            let a2 = m.alpha * m.alpha;
            let mut touches_bad = false;
            for p in s.px.iter_mut() {
                touches_bad |= bad[p.1 as usize * w + p.0 as usize];
                let d2 = (p.0 - m.x).powi(2) + (p.1 - m.y).powi(2);
                p.2 += m.amp * (1.0 + d2 / a2).powf(-m.beta);
            }
            // A stamp cut by blanks or saturation says too little about the wings.
            let full = std::f64::consts::PI * r_fit * r_fit;
            (!touches_bad && s.px.len() as f64 > 0.9 * full).then_some((s, m.amp))
        })
        // Brightest first: the measurement takes its stars from the first
        // `PSF_STAMPS` (those above its threshold lead), so no further stamp is cut.
        .take(super::psf::PSF_STAMPS)
        .collect();
    let tol = if sc.picture { 0.1 } else { 0.03 };
    super::psf::measure_on_stamps(&stamps, sc.sigma, f0, given_fwhm, tol)
}
