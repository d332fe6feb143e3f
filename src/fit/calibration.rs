//! `nebula3d bench coverage`: the honest test of `--uncertainty` under `--prior field`.
//! Nebulae are drawn from the prior itself (ξ ~ N(0, 1) through the field's own
//! spectrum, on a plausible envelope about the star), rendered by the CPU renderer
//! into an ideal frame with noise (`bench::ideal_frame`), fitted by `fit::run`
//! as `reconstruct --prior field --uncertainty MODE` would, and the truth is compared
//! with the intervals written to volume.h5. If the prior is right the coverage must
//! be: 68% of the voxels inside the 68% interval, 95% inside the 95% one.

use crate::fit::field::{Hyper, Spectrum, padded};
use crate::fit::optimize::TAU_MAX;
use crate::fit::uncertainty::{Mode, Sampler};
use crate::model::synth::Rng;
use crate::model::volume::Volume;
use anyhow::{Context, Result};
use hdf5_metno as hdf5;
use std::path::Path;

/// Noise of the frames: this share of the median lit pixel (as `bench depth`).
pub const NOISE: f64 = 1e-2;

/// A nebula drawn from the field's prior at side `n` (box side 1, the star at its
/// centre, κ = 1 as `Dust::default`): ln optical depth per voxel = c0 + c1 r + A ξ
/// with ξ ~ N(0, 1) on the padded grid, c0 so that the mean column through the star
/// is about 1 (jittered by 0.5 in ln), c1 uniform in [-4, -1] per cube side (dust
/// thinning away from the star), at the ceiling `TAU_MAX` at most.
pub fn prior_draw(n: usize, seed: u64, hyper: &Hyper) -> Result<Volume> {
    let spectrum = Spectrum::new(n, n, hyper)?;
    let mut rng = Rng::new(seed ^ 0x0C0F_EE28);
    let np = padded(n);
    let xi: Vec<f64> = (0..np * np * np).map(|_| rng.normal()).collect();
    let field = spectrum.to_box(&xi);
    let mean_voxel = (-0.5 * hyper.sigma * hyper.sigma).exp() / n as f64;
    let c0 = mean_voxel.ln() + 0.5 * rng.normal();
    let c1 = rng.range(-4.0, -1.0);
    let h = 1.0 / n as f64;
    let kappa = crate::model::dust::Dust::default().kappa;
    let centre = n as f64 / 2.0;
    let density = field
        .iter()
        .enumerate()
        .map(|(v, s)| {
            let (x, y, z) = (v % n, (v / n) % n, v / (n * n));
            let r = [x, y, z]
                .map(|c| (c as f64 + 0.5 - centre).powi(2))
                .iter()
                .sum::<f64>()
                .sqrt()
                / n as f64;
            let tau = (c0 + c1 * r + s).exp().min(TAU_MAX);
            (tau / (kappa * h)) as f32
        })
        .collect();
    Volume::from_density(n, n, n, h, density)
}

/// Shares of voxels whose truth lies in the 68% and 95% intervals, over all voxels
/// and over the denser half (truth above its median).
#[derive(Debug, Clone, Copy, Default)]
pub struct Coverage {
    pub all68: f64,
    pub all95: f64,
    pub dense68: f64,
    pub dense95: f64,
}

/// The coverage of the intervals `(lo, hi)` of each level for `truth`.
pub fn coverage(truth: &[f32], p68: (&[f32], &[f32]), p95: (&[f32], &[f32])) -> Coverage {
    let mut sorted = truth.to_vec();
    sorted.sort_by(f32::total_cmp);
    let median = sorted[sorted.len() / 2];
    let share = |(lo, hi): (&[f32], &[f32]), dense: bool| {
        let (mut inside, mut count) = (0usize, 0usize);
        for ((t, l), h) in truth.iter().zip(lo).zip(hi) {
            if !dense || *t > median {
                count += 1;
                inside += (l <= t && t <= h) as usize;
            }
        }
        inside as f64 / count.max(1) as f64
    };
    Coverage {
        all68: share(p68, false),
        all95: share(p95, false),
        dense68: share(p68, true),
        dense95: share(p95, true),
    }
}

/// Reads dataset `name` of a volume file.
fn read(path: &Path, name: &str) -> Result<Vec<f32>> {
    let f = hdf5::File::open(path).with_context(|| format!("{}", path.display()))?;
    Ok(f.dataset(name)
        .with_context(|| format!("{}: no /{name}", path.display()))?
        .read_raw::<f32>()?)
}

/// The coverage of a fitted volume file's intervals for `truth`.
pub fn coverage_of(volume: &Path, truth: &[f32]) -> Result<Coverage> {
    let [_, lo, hi, lo95, hi95, _] = crate::io::volume::INTERVALS;
    let [lo, hi, lo95, hi95] = [lo, hi, lo95, hi95].map(|d| read(volume, d));
    Ok(coverage(truth, (&lo?, &hi?), (&lo95?, &hi95?)))
}

/// What one seed gives.
pub struct Seed {
    pub coverage: Coverage,
    pub fit_seconds: f64,
    pub ensemble_seconds: f64,
    /// chi² per pixel of the main fit and the members' median.
    pub fit_chi2: f64,
    pub member_chi2: f64,
}

/// One seed: a prior draw of side `n`, its ideal frame, the fit with `mode`.
pub fn one(dir: &Path, n: usize, seed: u64, mode: Mode, sampler: Sampler) -> Result<Seed> {
    let truth = prior_draw(n, seed, &Hyper::default())?;
    let frame = dir.join(format!("prior{n}_{seed}.fits"));
    crate::bench::ideal_frame(&frame, &truth, NOISE, seed)?;
    let out = dir.join(format!("prior{n}_{seed}"));
    let mut s = crate::bench::ideal_settings(&frame, &out, n, crate::fit::Preset::Balanced)?;
    s.prior = crate::fit::optimize::Prior::Field;
    s.optimizer = crate::fit::strategy::OptimizerKind::Gradient;
    s.uncertainty = mode;
    s.sampler = sampler;
    let _ = std::fs::remove_dir_all(&out);
    let t0 = std::time::Instant::now();
    let o = crate::fit::run(&s, None, &mut crate::fit::Silent)?;
    let total = t0.elapsed().as_secs_f64();
    let u = crate::fit::report::Numbers::read(&out.join(crate::fit::report::REPORT_JSON))
        .and_then(|r| r.uncertainty)
        .context("the fit wrote no uncertainty to report.json")?;
    let mut chi2 = u.member_chi2_per_pixel.clone();
    chi2.sort_by(f64::total_cmp);
    Ok(Seed {
        coverage: coverage_of(&out.join("volume.h5"), &truth.density)?,
        fit_seconds: total - u.seconds,
        ensemble_seconds: u.seconds,
        fit_chi2: o.log.last().map_or(f64::NAN, |l| l.chi2_per_pixel),
        member_chi2: chi2.get(chi2.len() / 2).copied().unwrap_or(f64::NAN),
    })
}

/// `nebula3d bench coverage`: `seeds` prior draws at each size, one table line each
/// and the mean over the seeds, through `line`.
pub fn run(
    sizes: &[usize],
    seeds: u64,
    mode: Mode,
    sampler: Sampler,
    mut line: impl FnMut(&str),
) -> Result<()> {
    if mode == Mode::Off {
        return Err(crate::error::refused(anyhow::anyhow!(
            "bench coverage scores the intervals of --uncertainty fast or full, not off"
        )));
    }
    let tmp = tempfile::tempdir()?;
    // NEBULA3D_BENCH_KEEP=DIR keeps the frames and fits (as `bench reconstruct`).
    let dir = match std::env::var("NEBULA3D_BENCH_KEEP") {
        Ok(d) => std::path::PathBuf::from(d),
        Err(_) => tmp.path().to_path_buf(),
    };
    std::fs::create_dir_all(&dir)?;
    line(&format!(
        "| grid | seed | all in 68% | all in 95% | denser half in 68% | denser half in 95% | fit chi²/px | members' chi²/px | fit s | {mode} s |"
    ));
    line("|---|---|---|---|---|---|---|---|---|---|");
    for &n in sizes {
        let mut sum = Coverage::default();
        for seed in 1..=seeds {
            let r = one(&dir, n, seed, mode, sampler)?;
            let c = r.coverage;
            line(&format!(
                "| {n}³ | {seed} | {:.1}% | {:.1}% | {:.1}% | {:.1}% | {:.2} | {:.2} | {:.1} | {:.1} |",
                100.0 * c.all68,
                100.0 * c.all95,
                100.0 * c.dense68,
                100.0 * c.dense95,
                r.fit_chi2,
                r.member_chi2,
                r.fit_seconds,
                r.ensemble_seconds
            ));
            sum.all68 += c.all68 / seeds as f64;
            sum.all95 += c.all95 / seeds as f64;
            sum.dense68 += c.dense68 / seeds as f64;
            sum.dense95 += c.dense95 / seeds as f64;
        }
        line(&format!(
            "| {n}³ | mean | {:.1}% | {:.1}% | {:.1}% | {:.1}% | | | | |",
            100.0 * sum.all68,
            100.0 * sum.all95,
            100.0 * sum.dense68,
            100.0 * sum.dense95
        ));
    }
    Ok(())
}
