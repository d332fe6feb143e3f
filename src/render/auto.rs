//! `--illumination auto`: the fast sweep only where its error stays below
//! `AUTO_FAST_TOLERANCE` of the view, else the exact traversal (issue 25).
//!
//! The fast sweep's error grows with the optical depth it interpolates across and
//! falls slowly with resolution (docs/BENCHMARKS.md, "auto"), so no rule on the grid's
//! size alone keeps it below a bound: a 64³ view of dust of optical depth 1 is 0.3-2%
//! off. `auto` measures it on the scene instead, computing only what the scene needs:
//!
//! 1. below `AUTO_FAST_VOXELS` the exact traversal is cheap: exact;
//! 2. where no path through the box reaches an optical depth whose attenuation the
//!    fast sweep could get wrong by the tolerance (`|Δ e^{-τ}| ≤ e^{|Δτ|} - 1` with
//!    `|Δτ| ≤ 2 τ_max`), fast, with nothing rendered;
//! 3. else the fast field in full (what the fast render costs anyway) and the exact
//!    optical depth on about `PROBE_LINES²` lines of sight only, both views rendered
//!    along those lines, and fast where their relative L2 is below the tolerance over
//!    `AUTO_SAFETY`. The lines run along the box axis nearest the camera's (exact for
//!    the front, side and top views; with every line, the estimate is the full
//!    render's error to three digits).

use super::cpu::{MIN_R2_GRID, column_to, tau_field};
use super::{AUTO_FAST_VOXELS, Illumination, Plan};
use crate::model::dust::HenyeyGreenstein;
use crate::model::scene::{Camera, Scene};
use glam::DVec3;
use rayon::prelude::*;
use std::f64::consts::PI;

/// The relative L2 of a view, fast against exact, that `auto` accepts.
pub const AUTO_FAST_TOLERANCE: f64 = 1e-3;

/// `auto` takes fast where the estimate is below `AUTO_FAST_TOLERANCE / AUTO_SAFETY`:
/// the estimate sees one line of sight in (n / PROBE_LINES)². Measured against full
/// renders on the bench volumes at 64³ and 2% to 100% of their optical depth
/// (docs/BENCHMARKS.md): within 1.15x where the error is near the tolerance, and at
/// most 1.9x under it anywhere (the slab's shadow edge at 2%, 9.1e-3 for 1.7e-2).
pub const AUTO_SAFETY: f64 = 2.0;

/// Lines of sight sampled per transverse axis of the box: 16² on a skewed lattice
/// (every row and column of lines sampled) cost 1/16 of an exact render at 64³, 1/256
/// at 256³, beside the fast field itself. `NEBULA3D_PROBE_LINES` overrides it for
/// measurements.
pub const PROBE_LINES: usize = 16;

/// What `auto` found for a scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Choice {
    /// Exact or Fast.
    pub illumination: Illumination,
    /// The estimated relative L2 of the view, fast against exact (0 below 64³ or
    /// without extinction, where nothing was estimated; the bound in step 2).
    pub estimate: f64,
    /// How it was decided.
    pub how: &'static str,
}

/// `auto`'s choice for rendering `scene` through `camera` (`module docs`).
pub fn choose(scene: &Scene, camera: &Camera) -> Choice {
    let v = scene.volume;
    let plan = Plan::new(scene, camera, true);
    if v.nx * v.ny * v.nz < AUTO_FAST_VOXELS {
        return Choice {
            illumination: Illumination::Exact,
            estimate: 0.0,
            how: "below 64³ voxels, where exact is cheap",
        };
    }
    if !plan.spec.extinction {
        return Choice {
            illumination: Illumination::Fast,
            estimate: 0.0,
            how: "no extinction: fast and exact agree",
        };
    }
    let s = &plan.spec;
    let diag = ((s.nx * s.nx + s.ny * s.ny + s.nz * s.nz) as f64).sqrt();
    let bound = (2.0 * s.kh * v.max_density() as f64 * diag).exp_m1();
    let limit = AUTO_FAST_TOLERANCE / AUTO_SAFETY;
    if bound <= limit {
        return Choice {
            illumination: Illumination::Fast,
            estimate: bound,
            how: "optically thin: the bound on the error is below the tolerance",
        };
    }
    let estimate = fast_error(&plan, &v.density);
    Choice {
        illumination: if estimate <= limit {
            Illumination::Fast
        } else {
            Illumination::Exact
        },
        estimate,
        how: "estimated on sampled lines of sight",
    }
}

/// The relative L2 of `plan`'s view, fast against exact, on every k-th line of sight
/// along the box axis nearest the camera's direction (both views computed on those
/// lines as the renderer does: sources lit through `tau_star`, attenuated toward the
/// observer along the line).
pub fn fast_error(plan: &Plan, density: &[f32]) -> f64 {
    let spec = &plan.spec;
    let n = [spec.nx, spec.ny, spec.nz];
    let fast_plan = {
        let mut p = plan.clone();
        p.spec.illumination = Illumination::Fast;
        p
    };
    let stars: Vec<DVec3> = plan
        .stars
        .iter()
        .map(|s| DVec3::new(s[0], s[1], s[2]))
        .collect();
    let fast: Vec<Vec<f64>> = stars
        .iter()
        .map(|&s| tau_field(&fast_plan, density, s))
        .collect();
    let w_out = plan.camera.toward_observer;
    let a = (0..3)
        .max_by(|&i, &j| w_out[i].abs().total_cmp(&w_out[j].abs()))
        .expect("three axes");
    let (b, c) = ((a + 1) % 3, (a + 2) % 3);
    let toward_plus = w_out[a] >= 0.0;
    let per_axis = std::env::var("NEBULA3D_PROBE_LINES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(PROBE_LINES)
        .max(1);
    // One line in `period` on a skewed lattice: every row and every column of lines
    // is sampled (a thin feature along either transverse axis is not missed), the
    // samples spread evenly (the skew is about the square root of the period).
    let period = (n[b] * n[c]).div_ceil(per_axis * per_axis).max(1);
    let skew = (period as f64).sqrt().round() as usize + 1;
    let skew = (skew..period + skew)
        .find(|&m| gcd(m, period) == 1)
        .unwrap_or(1);
    let lines: Vec<(usize, usize)> = (0..n[b])
        .flat_map(|ib| (0..n[c]).map(move |ic| (ib, ic)))
        .filter(|&(ib, ic)| (ib + skew * ic) % period == period / 2)
        .collect();
    let phase = HenyeyGreenstein::new(spec.g).expect("validated in Dust");
    let index = |i: [usize; 3]| i[0] + n[0] * (i[1] + n[1] * i[2]);
    let sums: Vec<(f64, f64)> = lines
        .par_iter()
        .map(|&(ib, ic)| {
            let (mut ie, mut i_f, mut trans) = (0.0, 0.0, 1.0);
            for step in 0..n[a] {
                // From the observer's side of the box inward.
                let ia = if toward_plus { n[a] - 1 - step } else { step };
                let mut cell = [0usize; 3];
                (cell[a], cell[b], cell[c]) = (ia, ib, ic);
                let v = index(cell);
                let centre = DVec3::new(
                    cell[0] as f64 + 0.5,
                    cell[1] as f64 + 0.5,
                    cell[2] as f64 + 0.5,
                );
                let (mut je, mut jf) = (0.0, 0.0);
                for (k, (&s, st)) in stars.iter().zip(&plan.stars).enumerate() {
                    let d = centre - s;
                    let r2 = d.length_squared();
                    let exact = if r2 > 0.0 {
                        spec.kh * column_to(density, n, s, d)
                    } else {
                        0.0
                    };
                    let p = if spec.isotropic || r2 == 0.0 {
                        1.0 / (4.0 * PI)
                    } else {
                        phase.eval_dirs(d / r2.sqrt(), w_out)
                    };
                    let s0 = st[3] * p / (4.0 * PI * r2.max(MIN_R2_GRID));
                    je += s0 * (-exact).exp();
                    jf += s0 * (-fast[k][v]).exp();
                }
                let tau_self = spec.kh * density[v] as f64;
                let interact = -(-tau_self).exp_m1();
                ie += trans * je * interact;
                i_f += trans * jf * interact;
                trans *= (-tau_self).exp();
            }
            (ie, i_f)
        })
        .collect();
    let (num, den) = sums.iter().fold((0.0, 0.0), |(n, d), (e, f)| {
        (n + (f - e) * (f - e), d + e * e)
    });
    if den > 0.0 { (num / den).sqrt() } else { 0.0 }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}
