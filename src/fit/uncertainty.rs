//! Per-voxel uncertainty (`--uncertainty off|fast|full`): an ensemble of fits of the
//! last level, each to the target with a fresh noise realisation drawn from its
//! weights (σ = 1/√w per pixel) and with the prior's weight λ drawn log-normally
//! around the main fit's, started from the main fit's columns with part of each
//! column's dust moved in depth (`redistribute`). The spread of
//! the members is the uncertainty: per voxel their standard deviation, and a 68%
//! interval around the main fit's density (docs/MODEL.md says what it does and does
//! not cover). `off` runs nothing and writes nothing.

use crate::fit::optimize::{Optimizer, Order, Prior, Problem, Rules};
use crate::fit::report::column_tau;
use crate::io::atomic;
use crate::io::volume::VolumeFile;
use crate::model::scene::{Camera, Scene, ViewSpec};
use crate::model::synth::Rng;
use crate::render::{Backend, Image};
use anyhow::{Context, Result};
use hdf5_metno as hdf5;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// No ensemble: nothing is run or written.
    #[default]
    Off,
    /// `FAST_MEMBERS` members of `FAST_SWEEPS` sweeps each.
    Fast,
    /// `FULL_MEMBERS` members of the preset's sweeps per level each (at least
    /// `FAST_SWEEPS`).
    Full,
}

crate::keywords!(Mode { Off => "off", Fast => "fast", Full => "full" });

pub const FAST_MEMBERS: usize = 3;
pub const FAST_SWEEPS: usize = 1;
pub const FULL_MEMBERS: usize = 12;

/// Spread of ln λ over the members: λ varies by a factor of about 1.6 (1σ), as
/// widely as the discrepancy principle's λ moves between comparable fits.
pub const LN_LAMBDA_SIGMA: f64 = 0.5;

/// The half-width of the 68% interval in units of the members' standard deviation:
/// Student's t (0.84 quantile, K−1 degrees of freedom) times √(1 + 1/K), the
/// prediction interval of a new draw from K samples of a normal distribution.
pub fn half_width_factor(k: usize) -> f64 {
    // t quantiles at 0.8413 for 1..=15 degrees of freedom, then the normal's 1.
    const T: [f64; 15] = [
        1.837, 1.321, 1.197, 1.142, 1.111, 1.091, 1.077, 1.067, 1.059, 1.053, 1.048, 1.043, 1.040,
        1.037, 1.034,
    ];
    let t = if k >= 2 && k - 1 <= T.len() {
        T[k - 2]
    } else {
        1.0
    };
    t * (1.0 + 1.0 / k.max(1) as f64).sqrt()
}

/// What the ensemble gives.
#[derive(Debug, Clone)]
pub struct Ensemble {
    pub mode: Mode,
    pub members: usize,
    pub sweeps: usize,
    /// Per voxel, (nz, ny, nx) order as `/density`.
    pub std: Vec<f32>,
    pub lo: Vec<f32>,
    pub hi: Vec<f32>,
    /// Per front-view pixel: the 68% interval of the column optical depth.
    pub column_tau_lo: Vec<f64>,
    pub column_tau_hi: Vec<f64>,
    /// κ·M of every member, and its 68% interval around the main fit's.
    pub extinction_area: Vec<f64>,
    pub extinction_area_interval: (f64, f64),
    /// Per side-view pixel: the members' standard deviation of the side view.
    pub side_std: Image,
    pub seconds: f64,
}

/// Knobs of the main fit the members reuse.
pub struct Knobs {
    pub order: Order,
    pub rho_step: f64,
    pub line_tol: f64,
    pub prior: Prior,
    pub prior_weight: f64,
    pub preset_sweeps: usize,
}

/// Runs the ensemble for `mode` around the main fit (`problem`, the last level's,
/// and its densities `rho`); None for `off`. `seed` makes it reproducible (the
/// input's checksum). The members run the per-voxel line searches whichever
/// strategy made the main fit.
pub fn estimate(
    mode: Mode,
    p: &Problem,
    rho: &[f32],
    k: &Knobs,
    seed: u64,
    backend: &mut dyn Backend,
    vf: &VolumeFile,
) -> Result<Option<Ensemble>> {
    let (members, sweeps) = match mode {
        Mode::Off => return Ok(None),
        Mode::Fast => (FAST_MEMBERS, FAST_SWEEPS),
        Mode::Full => (FULL_MEMBERS, k.preset_sweeps.max(FAST_SWEEPS)),
    };
    let t0 = Instant::now();
    let nv = rho.len();
    let (mut mean, mut m2) = (vec![0.0f64; nv], vec![0.0f64; nv]);
    let mut cols: Vec<Vec<f64>> = vec![];
    let mut areas = vec![];
    let mut sides: Vec<Image> = vec![];
    let mut rng = Rng::new(seed ^ 0x5EED_0021);
    let stopped = |m: usize| -> Result<()> {
        match super::interrupt::requested() {
            Some(signal) => Err(super::interrupt::Stopped {
                signal,
                during: format!("the uncertainty ensemble (member {} of {members})", m + 1),
            }
            .into()),
            None => Ok(()),
        }
    };
    for m in 0..members {
        stopped(m)?;
        let target: Vec<f64> = p
            .target
            .iter()
            .zip(&p.weight)
            .map(|(t, w)| {
                if *w > 0.0 {
                    t + rng.normal() / w.sqrt()
                } else {
                    *t
                }
            })
            .collect();
        let problem = Problem {
            target,
            ..p.clone()
        };
        let start = redistribute(rho, p.n, &mut rng);
        let mut opt = Optimizer::new(problem, start, k.order, k.rho_step, k.line_tol)?;
        let lambda = if k.prior == Prior::None {
            0.0
        } else {
            k.prior_weight * (LN_LAMBDA_SIGMA * rng.normal()).exp()
        };
        opt.set_rules(Rules {
            prior: k.prior,
            prior_weight: lambda,
            ..Rules::default()
        });
        for _ in 0..sweeps {
            stopped(m)?;
            opt.sweep(None);
        }
        // Welford's running mean and sum of squares, in float64.
        for (i, &r) in opt.rho.iter().enumerate() {
            let d = r as f64 - mean[i];
            mean[i] += d / (m + 1) as f64;
            m2[i] += d * (r as f64 - mean[i]);
        }
        let v = opt.volume();
        cols.push(column_tau(&v, p.dust.kappa));
        areas.push(
            p.dust.kappa * v.density.iter().map(|&d| d as f64).sum::<f64>() * v.voxel_size.powi(3),
        );
        let stars = vf.scene_stars()?;
        let scene = Scene::new(&v, vf.dust, &stars)?;
        sides.push(backend.render(&scene, &Camera::new(ViewSpec::Side, &v, None, Some(1))?)?);
    }
    let c = half_width_factor(members);
    let denom = (members.max(2) - 1) as f64;
    let std: Vec<f32> = m2.iter().map(|s| (s / denom).sqrt() as f32).collect();
    let centre = &vf.volume.density;
    let lo = centre
        .iter()
        .zip(&std)
        .map(|(r, s)| (r - c as f32 * s).max(0.0))
        .collect();
    let hi = centre
        .iter()
        .zip(&std)
        .map(|(r, s)| r + c as f32 * s)
        .collect();
    let spread = |xs: &[f64], centre: f64| {
        let n = xs.len() as f64;
        let m = xs.iter().sum::<f64>() / n;
        let s = (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
        ((centre - c * s).max(0.0), centre + c * s)
    };
    let main_cols = column_tau(&vf.volume, p.dust.kappa);
    let (mut column_tau_lo, mut column_tau_hi) = (vec![], vec![]);
    for (px, &c0) in main_cols.iter().enumerate() {
        let xs: Vec<f64> = cols.iter().map(|c| c[px]).collect();
        let (a, b) = spread(&xs, c0);
        column_tau_lo.push(a);
        column_tau_hi.push(b);
    }
    let v = &vf.volume;
    let main_area =
        p.dust.kappa * v.density.iter().map(|&d| d as f64).sum::<f64>() * v.voxel_size.powi(3);
    let extinction_area_interval = spread(&areas, main_area);
    let side_std = {
        let (w, h) = (sides[0].width, sides[0].height);
        let data = (0..w * h)
            .map(|i| {
                let xs: Vec<f64> = sides.iter().map(|s| s.data[i] as f64).collect();
                let m = xs.iter().sum::<f64>() / xs.len() as f64;
                (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / denom).sqrt() as f32
            })
            .collect();
        Image {
            width: w,
            height: h,
            data,
        }
    };
    Ok(Some(Ensemble {
        mode,
        members,
        sweeps,
        std,
        lo,
        hi,
        column_tau_lo,
        column_tau_hi,
        extinction_area: areas,
        extinction_area_interval,
        side_std,
        seconds: t0.elapsed().as_secs_f64(),
    }))
}

/// Share of each column's dust that a member's start moves along the line of sight:
/// drawn uniformly in this range per member.
pub const MOVED_SHARE: (f64, f64) = (0.3, 1.0);

/// A start with the main fit's columns (each column's sum kept, so its image is
/// close) and their depth profiles mixed with a random one: a Gaussian in z whose
/// centre is a smooth random field over the sky (three random plane waves) and whose
/// width is drawn per member. The single image barely constrains depth, so the
/// members' sweeps explore what it leaves open instead of staying at the main fit.
fn redistribute(rho: &[f32], n: usize, rng: &mut Rng) -> Vec<f32> {
    let beta = rng.range(MOVED_SHARE.0, MOVED_SHARE.1);
    let width = rng.range(0.1, 0.3) * n as f64;
    let waves: Vec<(f64, f64, f64)> = (0..3)
        .map(|_| {
            (
                rng.range(-2.0, 2.0) * std::f64::consts::TAU / n as f64,
                rng.range(-2.0, 2.0) * std::f64::consts::TAU / n as f64,
                rng.range(0.0, std::f64::consts::TAU),
            )
        })
        .collect();
    let mut out = vec![0f32; rho.len()];
    let plane = n * n;
    for y in 0..n {
        for x in 0..n {
            let c = y * n + x;
            let sum: f64 = (0..n).map(|z| rho[z * plane + c] as f64).sum();
            if sum <= 0.0 {
                continue;
            }
            let field: f64 = waves
                .iter()
                .map(|(kx, ky, ph)| (kx * x as f64 + ky * y as f64 + ph).cos())
                .sum::<f64>()
                / 3.0;
            let zc = (n as f64 - 1.0) / 2.0 + 0.4 * n as f64 * field;
            let prof: Vec<f64> = (0..n)
                .map(|z| (-0.5 * ((z as f64 - zc) / width).powi(2)).exp())
                .collect();
            let norm: f64 = prof.iter().sum::<f64>().max(1e-300);
            for (z, p) in prof.iter().enumerate() {
                let i = z * plane + c;
                let mixed = (1.0 - beta) * rho[i] as f64 + beta * sum * p / norm;
                out[i] = mixed as f32;
            }
        }
    }
    out
}

impl Ensemble {
    /// Adds /density_lo, /density_hi and /density_std (shaped, chunked and
    /// compressed as /density) to the volume file, atomically (a copy is written and
    /// renamed over it); and writes density_lo.fits, density_hi.fits and
    /// density_std.fits beside it, in the units `nebula3d export --format fits` uses.
    pub fn write(&self, out: &Path, vf: &VolumeFile) -> Result<()> {
        let path = out.join("volume.h5");
        let v = &vf.volume;
        atomic::write_with(&path, |tmp| {
            std::fs::copy(&path, tmp)?;
            let file = crate::io::h5::open_rw(tmp)?;
            for (name, data) in [
                ("density_lo", &self.lo),
                ("density_hi", &self.hi),
                ("density_std", &self.std),
            ] {
                let arr = ndarray::Array3::from_shape_vec((v.nz, v.ny, v.nx), data.clone())?;
                let ds = file
                    .new_dataset_builder()
                    .chunk((v.nz.min(32), v.ny.min(32), v.nx.min(32)))
                    .shuffle()
                    .deflate(4)
                    .with_data(&arr)
                    .create(name)?;
                let what = match name {
                    "density_std" => "standard deviation of the density over the ensemble",
                    _ => "68% interval of the density (main fit ± t·std of the ensemble)",
                };
                ds.new_attr::<hdf5::types::VarLenUnicode>()
                    .create("description")?
                    .write_scalar(&what.parse::<hdf5::types::VarLenUnicode>()?)?;
                ds.new_attr::<i64>()
                    .create("members")?
                    .write_scalar(&(self.members as i64))?;
                ds.new_attr::<hdf5::types::VarLenUnicode>()
                    .create("method")?
                    .write_scalar(&self.method().parse::<hdf5::types::VarLenUnicode>()?)?;
            }
            file.flush()?;
            Ok(())
        })
        .with_context(|| format!("{}: cannot add the uncertainty", path.display()))?;
        for (name, data) in [
            ("density_lo.fits", &self.lo),
            ("density_hi.fits", &self.hi),
            ("density_std.fits", &self.std),
        ] {
            let mut part = vf.clone();
            part.volume.density = data.clone();
            crate::io::export::write_fits(&part, &out.join(name), crate::fit::report::OPACITY_CGS)?;
        }
        Ok(())
    }

    pub fn method(&self) -> String {
        format!(
            "ensemble of {} fits of the last level ({} sweeps each, started from the main fit's \
             columns with part of their dust moved in depth) to noise realisations drawn from the \
             target's weights, lambda drawn log-normally (sigma {LN_LAMBDA_SIGMA} in ln)",
            self.members, self.sweeps
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interval_factor_is_the_normal_prediction_interval() {
        // Large K: the normal's 1σ; K = 4: t(3) = 1.197 times √1.25.
        assert!((half_width_factor(4) - 1.197 * 1.25f64.sqrt()).abs() < 1e-12);
        assert!((half_width_factor(1000) - 1.0005).abs() < 1e-3);
        for k in 2..40 {
            assert!(half_width_factor(k) >= half_width_factor(k + 1));
        }
    }
}
