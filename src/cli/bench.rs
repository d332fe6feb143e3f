//! `nebula3d bench render`: times the forward model on both backends, front and side
//! views, cubes of several sizes; medians of several runs. `bench adjoint`: the
//! gradient's cost against one render. `bench depth`: how well
//! each prior recovers known nebulae in 3D. `bench presets`: time against error per
//! preset. Not tests. The frames, settings, scores and fits are `crate::bench`'s;
//! here are the arguments, the timings and the tables.

use crate::prepare::stats::median_f64;
use clap::Args;

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// What to time: render, illumination, adjoint, reconstruct, depth, stars (two
    /// stars given, issue 25's floors), presets or coverage (the intervals of
    /// `--uncertainty` under `--prior field`).
    pub what: String,
    /// Cube sizes.
    #[arg(long, default_value = "32,64,128,256", value_delimiter = ',', value_parser = super::ranges::int_in::<usize>("sizes"))]
    pub sizes: Vec<usize>,
    /// Timed runs per case (the median is reported).
    #[arg(long, default_value_t = 5, value_parser = super::ranges::int_in::<usize>("runs"))]
    pub runs: usize,
    /// cpu, opencl or both.
    #[arg(long, default_value = "both")]
    pub backends: String,
    #[arg(long)]
    pub device: Option<usize>,
    /// Illumination modes to time (render) against exact: exact, fast, auto.
    #[arg(long, default_value = "exact,fast", value_delimiter = ',', value_parser = clap::value_parser!(crate::render::Illumination))]
    pub illumination: Vec<crate::render::Illumination>,
    /// bench depth and stars: nebula kinds (clumpy, turbulent, core, shell, cavity).
    #[arg(
        long,
        default_value = "clumpy,turbulent,core,shell,cavity",
        value_delimiter = ','
    )]
    pub kinds: Vec<String>,
    /// bench depth: fits to compare (none, smooth, tv, mass: from the flat start;
    /// prior@init, e.g. smooth@uniform-depth; uniform-depth; default; field; each
    /// with +gradient or +powell for the strategy, e.g. default+gradient, and
    /// field+newton).
    #[arg(
        long,
        default_value = "none,smooth,uniform-depth,default",
        value_delimiter = ','
    )]
    pub variants: Vec<String>,
    /// bench depth: nebulae per kind (seeds 7, 8, ...); with more than one, each
    /// (kind, fit) also gets a line of medians over the seeds.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub seeds: u64,
    /// bench coverage: the ensemble whose intervals are scored (fast or full).
    #[arg(long, default_value = "fast", value_parser = clap::value_parser!(crate::fit::uncertainty::Mode))]
    pub uncertainty: crate::fit::uncertainty::Mode,
    /// bench coverage: how the posterior is sampled: rto (what reconstruct does) or
    /// mgvi (the Gaussian of the Fisher metric plus the prior at the fit, measured
    /// against it and not calibrated: docs/BENCHMARKS.md).
    #[arg(long, default_value = "rto", value_parser = clap::value_parser!(crate::fit::uncertainty::Sampler))]
    pub sampler: crate::fit::uncertainty::Sampler,
}

use super::Reporter;
pub use crate::bench::{
    BANDS_TEFF_K, BandsRun, DepthScore, fit_bands_ideal, fit_ideal, ideal_bands_frame, ideal_frame,
    ideal_settings, score, synthetic_frame,
};
use crate::bench::{band_variant, synthetic_settings};

/// A table line: on standard output, or on standard error with --json (so that
/// standard output stays JSON lines, ending with the one result).
macro_rules! table {
    ($rep:expr, $($t:tt)*) => {
        if $rep.is_json() {
            eprintln!($($t)*)
        } else {
            println!($($t)*)
        }
    };
}
use crate::model::dust::Dust;
use crate::model::memory;
use crate::model::scene::{Camera, Scene, Star, ViewSpec};
use crate::model::synth;
use crate::model::volume::Volume;
use crate::render::cpu::column_to;
use crate::render::{
    Backend, BackendChoice, Illumination, Plan, Precision, open_backend, relative_l2,
};
use anyhow::{Result, bail};
use glam::DVec3;
use rayon::prelude::*;
use std::time::Instant;

/// Voxels visited by the star-to-voxel traversals (cells crossed + 1 per voxel).
fn traversal_cells(v: &Volume, star_grid: DVec3) -> u64 {
    let mut total = 0u64;
    for z in 0..v.nz {
        for y in 0..v.ny {
            for x in 0..v.nx {
                let c = [x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5];
                let mut cells = 1u64;
                for a in 0..3 {
                    cells += (c[a].floor() - star_grid[a].floor()).abs() as u64;
                }
                total += cells;
            }
        }
    }
    total
}

/// The floor the issue asks us to compare with: one bare pass over every voxel's
/// traversal from the star (sum of densities, no physics), on the CPU.
fn bare_traversal_pass(v: &Volume, star_grid: DVec3) -> f64 {
    let n = [v.nx, v.ny, v.nz];
    let t0 = Instant::now();
    let s: f64 = (0..v.len())
        .into_par_iter()
        .map(|i| {
            let (x, y, z) = (i % v.nx, (i / v.nx) % v.ny, i / (v.nx * v.ny));
            let c = DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5);
            column_to(&v.density, n, star_grid, c - star_grid)
        })
        .sum();
    std::hint::black_box(s);
    t0.elapsed().as_secs_f64()
}

fn open_backends(
    backends: &str,
    device: Option<usize>,
    rep: &Reporter,
) -> Result<Vec<Box<dyn Backend>>> {
    let choices: Vec<BackendChoice> = match backends {
        "both" => vec![BackendChoice::Cpu, BackendChoice::Opencl],
        "cpu" => vec![BackendChoice::Cpu],
        "opencl" => vec![BackendChoice::Opencl],
        other => bail!("--backends '{other}' is not cpu, opencl or both"),
    };
    let mut opened: Vec<Box<dyn Backend>> = Vec::new();
    for c in choices {
        match open_backend(c, device, Precision::F32) {
            Ok((b, _)) => opened.push(b),
            Err(e) => rep.say(format!("skipping {c}: {e:#}")),
        }
    }
    Ok(opened)
}

/// CPU time (user + system) of this process so far, in seconds, from
/// /proc/self/stat (0 where unavailable): robust to other load on the machine.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the command name in parentheses; utime and stime are 14 and 15.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn peak_mib() -> String {
    memory::peak_bytes()
        .map(|b| format!("{:.0}", b as f64 / 1048576.0))
        .unwrap_or_else(|| "?".into())
}

pub fn render(
    sizes: &[usize],
    runs: usize,
    backends: &str,
    device: Option<usize>,
    illuminations: &[Illumination],
    rep: &Reporter,
) -> Result<()> {
    if runs == 0 {
        bail!("--runs must be at least 1");
    }
    let mut opened = open_backends(backends, device, rep)?;
    rep.say(format!(
        "timings exclude the one-time OpenCL program build (one warm-up render per case); \
         peak MiB is VmHWM{} during each case",
        if memory::reset_peak() {
            ", reset before"
        } else {
            " of the whole process (no reset)"
        }
    ));
    table!(
        rep,
        "| n | backend | illumination | view | median ms | min ms | CPU ms | rel. L2 vs exact | peak MiB | traversal cells (M) | ns/cell | bare pass ms | ratio |"
    );
    table!(rep, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let dust = Dust::default();
    for &n in sizes {
        let volume = synth::nebula(n, n, n, 1, 1.0, dust.kappa)?;
        let stars = [Star::new(DVec3::ZERO, 1.0)?];
        let scene = Scene::new(&volume, dust, &stars)?;
        let sg = volume.to_grid(stars[0].position);
        let cells = traversal_cells(&volume, sg) + (n * n * n) as u64;
        // The exact traversal's floor, only when the exact mode is timed.
        let bare = if illuminations
            .iter()
            .any(|i| i.resolve(n, n, n) == Illumination::Exact)
        {
            median_f64(
                &mut (0..runs.min(3))
                    .map(|_| bare_traversal_pass(&volume, sg))
                    .collect::<Vec<_>>(),
            )
        } else {
            f64::NAN
        };
        for backend in opened.iter_mut() {
            for view in [ViewSpec::Front, ViewSpec::Side] {
                let cam = Camera::new(view, &volume, None, None)?;
                let mut exact_image = None;
                for &ill in illuminations {
                    backend.set_illumination(ill);
                    memory::reset_peak();
                    let first = backend.render(&scene, &cam)?; // warm-up: kernel build, caches
                    let cpu0 = cpu_seconds();
                    let times: Vec<f64> = (0..runs)
                        .map(|_| {
                            let t0 = Instant::now();
                            let img = backend.render(&scene, &cam);
                            let dt = t0.elapsed().as_secs_f64();
                            img.map(|_| dt)
                        })
                        .collect::<Result<_>>()?;
                    let cpu_ms = (cpu_seconds() - cpu0) * 1e3 / runs as f64;
                    let peak = peak_mib();
                    let resolved = ill.choose(&scene, &cam);
                    if resolved == Illumination::Exact && exact_image.is_none() {
                        exact_image = Some(first.clone());
                    }
                    let err = match (&exact_image, resolved) {
                        (_, Illumination::Exact) => "0".to_string(),
                        (Some(e), _) => format!("{:.2e}", relative_l2(&first, e)),
                        (None, _) => "-".to_string(),
                    };
                    let min = times.iter().copied().fold(f64::INFINITY, f64::min);
                    let med = median_f64(&mut times.clone());
                    table!(
                        rep,
                        "| {n}³ | {} | {} | {view} | {:.2} | {:.2} | {cpu_ms:.0} | {err} | {peak} | {:.1} | {:.2} | {} | {} |",
                        backend.describe(),
                        if ill == Illumination::Auto {
                            format!("auto → {resolved}")
                        } else {
                            ill.to_string()
                        },
                        med * 1e3,
                        min * 1e3,
                        cells as f64 / 1e6,
                        med * 1e9 / cells as f64,
                        // The bare pass is timed only where an exact mode is asked for.
                        if bare.is_nan() {
                            "-".into()
                        } else {
                            format!("{:.2}", bare * 1e3)
                        },
                        if bare.is_nan() {
                            "-".into()
                        } else {
                            format!("{:.2}", med / bare)
                        },
                    );
                }
            }
        }
    }
    Ok(())
}

/// Relative L2 difference of two fields, in float64.
fn field_l2(a: &[f64], b: &[f64]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        num += (x - y) * (x - y);
        den += y * y;
    }
    if den == 0.0 {
        num.sqrt()
    } else {
        (num / den).sqrt()
    }
}

/// `nebula3d bench illumination`: the fast sweep against the exact traversal on
/// every bench volume (`render::cases`): relative L2 of the `tau_star` field, of
/// `exp(-tau_star)`, and of the front view, per backend, with the times.
pub fn illumination(
    sizes: &[usize],
    backends: &str,
    device: Option<usize>,
    rep: &Reporter,
) -> Result<()> {
    let mut opened = open_backends(backends, device, rep)?;
    table!(
        rep,
        "| n | volume | tau_star rel. L2 | exp(-tau_star) rel. L2 | max abs. exp(-tau) diff | backend | front view rel. L2 | exact ms | fast ms |"
    );
    table!(rep, "|---|---|---|---|---|---|---|---|---|");
    for &n in sizes {
        for case in crate::render::cases::illumination_cases(n)? {
            let scene = Scene::new(&case.volume, case.dust, &case.stars)?;
            let cam = Camera::new(ViewSpec::Front, &case.volume, None, None)?;
            let plan = Plan::new(&scene, &cam, true);
            let s = case.volume.to_grid(case.stars[0].position);
            let d = &case.volume.density;
            let exact = crate::render::cpu::tau_field(
                &plan.clone().with_illumination(Illumination::Exact),
                d,
                s,
            );
            let fast = crate::render::cpu::tau_field(
                &plan.clone().with_illumination(Illumination::Fast),
                d,
                s,
            );
            let att = |t: &[f64]| t.iter().map(|v| (-v).exp()).collect::<Vec<f64>>();
            let (ae, af) = (att(&exact), att(&fast));
            let max_att = ae
                .iter()
                .zip(&af)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let (e_tau, e_att) = (field_l2(&fast, &exact), field_l2(&af, &ae));
            for backend in opened.iter_mut() {
                let mut time = |ill| -> Result<(crate::render::Image, f64)> {
                    backend.set_illumination(ill);
                    let t0 = Instant::now();
                    let img = backend.render(&scene, &cam)?;
                    Ok((img, t0.elapsed().as_secs_f64()))
                };
                let _ = time(Illumination::Fast)?; // warm-up: kernel build
                let (ie, te) = time(Illumination::Exact)?;
                let (i_f, tf) = time(Illumination::Fast)?;
                table!(
                    rep,
                    "| {n}³ | {} | {e_tau:.2e} | {e_att:.2e} | {max_att:.2e} | {} | {:.2e} | {:.1} | {:.1} |",
                    case.name,
                    backend.describe(),
                    relative_l2(&i_f, &ie),
                    te * 1e3,
                    tf * 1e3
                );
            }
        }
    }
    Ok(())
}

/// `nebula3d bench reconstruct`: time and image error per level and per variant.
pub fn reconstruct(sizes: &[usize], rep: &Reporter) -> Result<()> {
    use crate::fit::{Preset, Silent, run};
    let dir = tempfile::tempdir()?;
    let frame = dir.path().join("synthetic.fits");
    let side = 512;
    let (truth, sigma) = synthetic_frame(&frame, side, 7)?;
    if let Ok(d) = std::env::var("NEBULA3D_BENCH_KEEP") {
        std::fs::copy(&frame, std::path::Path::new(&d).join("synthetic.fits"))?;
        crate::io::volume::VolumeFile {
            volume: truth.clone(),
            length_unit: "cube".into(),
            dust: Dust::default(),
            star_position: DVec3::ZERO,
            star_luminosity: 1.0,
            image_unit: "unit".into(),
            star_teff: None,
            provenance: Default::default(),
            bands: vec![],
            calibration: Default::default(),
            frame_pixel: None,
            stars: vec![],
        }
        .write(&std::path::Path::new(&d).join("truth.h5"))?;
    }
    let dust = Dust::default();
    let stars = [Star::new(DVec3::ZERO, 1.0)?];
    let scene = Scene::new(&truth, dust, &stars)?;
    table!(
        rep,
        "synthetic nebula 64³, frame {side}² with {} sky noise per pixel and foreground stars",
        sigma
    );
    table!(
        rep,
        "| n | levels | order | preset | seconds | sweeps | fit rms (vs target) | rms vs noise-free, all px | rms vs noise-free, unmasked px | target vs noise-free, unmasked px |"
    );
    table!(rep, "|---|---|---|---|---|---|---|---|---|---|");
    let mut per_level: Vec<(usize, Vec<crate::fit::LogLine>)> = vec![];
    for &n in sizes {
        let clean_cam = Camera::new(ViewSpec::Front, &truth, Some(n), None)?;
        let clean = crate::render::cpu::CpuBackend::new().render(&scene, &clean_cam)?;
        use crate::fit::optimize::Order::{Scanline, Shells};
        let mut variants = vec![(None, Shells, Preset::Balanced, 0.75)];
        if n <= 64 {
            variants.push((Some(1), Shells, Preset::Balanced, 0.75));
            variants.push((None, Shells, Preset::Balanced, 0.0));
            variants.push((None, Scanline, Preset::Balanced, 0.75));
            variants.push((None, Shells, Preset::Fast, 0.75));
            variants.push((None, Shells, Preset::Accurate, 0.75));
        }
        for (levels, order, preset, smooth) in variants {
            let out = match std::env::var("NEBULA3D_BENCH_KEEP") {
                Ok(d) => std::path::PathBuf::from(d)
                    .join(format!("run{n}-{levels:?}-{order:?}-{preset:?}")),
                Err(_) => dir.path().join(format!("run{n}")),
            };
            let _ = std::fs::remove_dir_all(&out);
            let prep = crate::prepare::PrepareOptions {
                star: crate::prepare::StarLocator::Pixel(
                    side as f64 / 2.0 + 0.5,
                    side as f64 / 2.0 + 0.5,
                ),
                ..Default::default()
            };
            // The bench of the paper's schedule: the plain fit, no prior.
            let settings = crate::fit::Settings {
                prepare: prep,
                levels: crate::fit::level_sizes(n, levels)?,
                order,
                smooth,
                prior: crate::fit::optimize::Prior::None,
                init: crate::fit::Init::Flat,
                ..synthetic_settings(&frame, &out, n, dust, preset)?
            };
            let t0 = Instant::now();
            let o = run(&settings, None, &mut Silent)?;
            let secs = t0.elapsed().as_secs_f64();
            if levels.is_none() && order == Shells && preset == Preset::Balanced && smooth > 0.0 {
                per_level.push((n, o.log.clone()));
            }
            let prepared = crate::prepare::prepare(&frame, &settings.prepare_options()?)?;
            // Pixels none of whose frame pixels is masked: there the target is the
            // noise-free image plus noise, so the comparison is fair.
            let valid = crate::prepare::WeightedImage {
                side: prepared.fine.side,
                value: prepared
                    .fine
                    .variance
                    .iter()
                    .map(|v| if v.is_finite() { 1.0 } else { 0.0 })
                    .collect(),
                variance: vec![1.0; prepared.fine.variance.len()],
                mask: vec![0; prepared.fine.variance.len()],
            }
            .resample(n)?;
            let target = prepared.target;
            let (mut num, mut den, mut numk, mut denk, mut numt) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for i in 0..n * n {
                if valid.value[i] > 0.999 && target.variance[i].is_finite() {
                    numt += (target.value[i] as f64 - clean.data[i] as f64).powi(2);
                }
                let (a, b) = (o.front.data[i] as f64, clean.data[i] as f64);
                num += (a - b).powi(2);
                den += b * b;
                if valid.value[i] > 0.999 {
                    numk += (a - b).powi(2);
                    denk += b * b;
                }
            }
            table!(
                rep,
                "| {n}³ | {}{} | {:?} | {:?} | {secs:.1} | {} | {:.4} | {:.4} | {:.4} | {:.4} |",
                settings
                    .levels
                    .iter()
                    .map(|l| l.to_string())
                    .collect::<Vec<_>>()
                    .join("→"),
                if smooth > 0.0 {
                    format!(" (smooth {smooth})")
                } else {
                    String::new()
                },
                order,
                preset,
                o.log.len(),
                o.relative_rms,
                (num / den).sqrt(),
                (numk / denk).sqrt(),
                (numt / denk).sqrt()
            );
        }
    }
    table!(
        rep,
        "\nPer level, default settings (multiresolution, shells, balanced):\n"
    );
    table!(
        rep,
        "| final n | level | sweeps | seconds in sweeps | fit rms at end of level |"
    );
    table!(rep, "|---|---|---|---|---|");
    for (n, log) in &per_level {
        for level in log
            .iter()
            .map(|l| l.level)
            .collect::<std::collections::BTreeSet<_>>()
        {
            let lines: Vec<_> = log.iter().filter(|l| l.level == level).collect();
            let secs: f64 = lines.iter().map(|l| l.seconds).sum();
            let last = lines.last().expect("non-empty");
            table!(
                rep,
                "| {n}³ | {}³ | {} | {secs:.2} | {:.4e} |",
                last.n,
                lines.len(),
                last.relative_rms
            );
        }
    }
    let _ = rep;
    Ok(())
}

/// Where a bench writes its frames and runs: a temporary folder (kept alive by the
/// first value), or NEBULA3D_BENCH_KEEP=DIR to keep them for a look.
fn bench_dir() -> Result<(tempfile::TempDir, std::path::PathBuf)> {
    let tmp = tempfile::tempdir()?;
    let dir = std::env::var("NEBULA3D_BENCH_KEEP")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|_| tmp.path().to_path_buf());
    Ok((tmp, dir))
}

/// `nebula3d bench depth`: known nebulae of several kinds, ideal frames with noise
/// (1% of the median pixel), fitted with the true physics by each prior and by
/// the uniform-depth fit; scores against the truth.
pub fn depth(
    sizes: &[usize],
    kinds: &[String],
    variants: &[String],
    seeds: u64,
    rep: &Reporter,
) -> Result<()> {
    let (_tmp, dir) = bench_dir()?;
    table!(
        rep,
        "| n | kind | fit | 3D error | side-view error | mass ratio | peak ratio | front residual/noise | seconds | peak MiB{} |",
        if memory::reset_peak() {
            ""
        } else {
            " (of the whole bench: VmHWM could not be reset)"
        }
    );
    table!(rep, "|---|---|---|---|---|---|---|---|---|---|");
    for &n in sizes {
        for kind in kinds {
            // (variant, [3D, side, mass, peak]) per seed, for the medians.
            let mut scores: Vec<(String, [f64; 4])> = vec![];
            for seed in 7..7 + seeds {
                let truth = crate::model::nebulae::kind(kind, n, seed, Dust::default().kappa)?;
                let frame = dir.join(format!("{kind}{n}-{seed}.fits"));
                ideal_frame(&frame, &truth, 1e-2, seed)?;
                // Side-view errors of the multi-band variants, to compare with V's.
                let mut sides: Vec<(String, f64)> = vec![];
                for variant in variants {
                    if let Some(bands) = band_variant(variant) {
                        memory::reset_peak();
                        let r = fit_bands_ideal(
                            &truth,
                            &bands,
                            variant.starts_with("lum-"),
                            variant.ends_with("@flat"),
                        )?;
                        table!(
                            rep,
                            "| {n}³ | {kind} | {variant} | {:.3} | {:.3} | {:.2} | {:.2} | {:.2} | {:.1} | {} |",
                            r.score.error_3d,
                            r.score.side_error,
                            r.score.mass_ratio,
                            r.score.peak_ratio,
                            r.score.residual_over_noise,
                            r.seconds,
                            peak_mib()
                        );
                        table!(rep, "|   | {kind} | {variant}: {} |", r.note);
                        sides.push((variant.clone(), r.score.side_error));
                        continue;
                    }
                    let out = dir.join(format!("{kind}{n}-{seed}-{variant}"));
                    memory::reset_peak();
                    let (o, ron, secs) =
                        fit_ideal(&frame, &out, n, variant, crate::fit::Preset::Balanced)?;
                    let sc = score(&truth, &o.volume_file.volume, ron)?;
                    scores.push((
                        variant.clone(),
                        [sc.error_3d, sc.side_error, sc.mass_ratio, sc.peak_ratio],
                    ));
                    table!(
                        rep,
                        "| {n}³ | {kind} seed {seed} | {variant} | {:.3} | {:.3} | {:.2} | {:.2} | {:.2} | {secs:.1} | {} |",
                        sc.error_3d,
                        sc.side_error,
                        sc.mass_ratio,
                        sc.peak_ratio,
                        sc.residual_over_noise,
                        peak_mib()
                    );
                }
                // The floor: several bands at least 10% below one band's side view.
                for (v, side) in &sides {
                    let one = v.replace("BVR", "V");
                    if let Some((_, base)) = sides.iter().find(|(w, _)| *w == one && w != v) {
                        let change = side / base - 1.0;
                        table!(
                            rep,
                            "|   | {kind} | {v} against {one}: side-view error {:+.0}% ({}) |",
                            100.0 * change,
                            if change <= -0.1 {
                                "at least 10% lower, as issue 22 asks"
                            } else {
                                "NOT 10% lower, as issue 22 asks: docs/MODEL.md (Several bands) says why"
                            }
                        );
                    }
                }
            }
            if seeds > 1 {
                for variant in variants {
                    let of: Vec<&[f64; 4]> = scores
                        .iter()
                        .filter(|(v, _)| v == variant)
                        .map(|(_, s)| s)
                        .collect();
                    if of.is_empty() {
                        continue;
                    }
                    let med =
                        |k: usize| median_f64(&mut of.iter().map(|s| s[k]).collect::<Vec<_>>());
                    table!(
                        rep,
                        "| {n}³ | {kind}, median of {} | {variant} | {:.3} | {:.3} | {:.2} | {:.2} | | | |",
                        of.len(),
                        med(0),
                        med(1),
                        med(2),
                        med(3)
                    );
                }
            }
        }
    }
    let _ = rep;
    Ok(())
}

/// `nebula3d bench stars`: issue 25's two-star scenes on the project's generator. A
/// nebula of each kind lit by the primary (L = 1, the box's centre) and a second star in
/// the mid-plane (`bench::STAR_LAYOUTS`), both given exactly; an ideal frame (noise
/// 0.5% of the 90th-percentile lit pixel) fitted by each variant; scored against the
/// truth, the front view against the true clean view, and the grade.
pub fn stars(
    sizes: &[usize],
    kinds: &[String],
    variants: &[String],
    seeds: u64,
    rep: &Reporter,
) -> Result<()> {
    use crate::fit::luminosity::StarLuminosity;
    let (_tmp, dir) = bench_dir()?;
    table!(
        rep,
        "| n | kind | layout (dx, dy, L2) | seed | fit | 3D error | side-view error | mass ratio | peak ratio | front vs truth (noise rms) | grade | seconds |"
    );
    table!(rep, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for &n in sizes {
        for kind in kinds {
            // (variant, [3D, side, mass, peak, front], meets the floors) per frame.
            let mut all: Vec<(String, [f64; 5], bool)> = vec![];
            for &(dx, dy, l2) in &crate::bench::STAR_LAYOUTS {
                for seed in 7..7 + seeds {
                    let truth = crate::model::nebulae::kind(kind, n, seed, Dust::default().kappa)?;
                    let stars = [
                        Star::new(DVec3::ZERO, 1.0)?,
                        Star::new(DVec3::new(dx, dy, 0.0), l2)?,
                    ];
                    let frame = dir.join(format!("stars{kind}{n}-{dx}-{dy}-{seed}.fits"));
                    let (sigma, clean) =
                        crate::bench::ideal_frame_stars(&frame, &truth, &stars, 5e-3, seed)?;
                    for variant in variants {
                        let out = dir.join(format!("stars{kind}{n}-{dx}-{dy}-{seed}-{variant}"));
                        let mut s = crate::bench::ideal_settings(
                            &frame,
                            &out,
                            n,
                            crate::fit::Preset::Balanced,
                        )?;
                        // FITS 1-based: the box's centre is (n + 0.5, n + 0.5).
                        s.prepare.other_stars = vec![crate::prepare::StarLocator::Pixel(
                            n as f64 + 0.5 + dx * n as f64,
                            n as f64 + 0.5 + dy * n as f64,
                        )];
                        s.star_luminosities =
                            vec![StarLuminosity::Given(1.0), StarLuminosity::Given(l2)];
                        let (o, _, secs) = crate::bench::fit_variant(s, variant)?;
                        let v = &o.volume_file.volume;
                        let sc = score(&truth, v, 0.0)?;
                        let front = crate::bench::front_against_truth(v, &stars, &clean, sigma)?;
                        let meets = (0.1..=10.0).contains(&sc.peak_ratio)
                            && (0.5..=2.0).contains(&sc.mass_ratio)
                            && front <= 1.5;
                        all.push((
                            variant.clone(),
                            [
                                sc.error_3d,
                                sc.side_error,
                                sc.mass_ratio,
                                sc.peak_ratio,
                                front,
                            ],
                            meets,
                        ));
                        table!(
                            rep,
                            "| {n}³ | {kind} | ({dx}, {dy}, {l2}) | {seed} | {variant} | {:.3} | {:.3} | {:.2} | {:.2} | {front:.2} | {} | {secs:.1} |",
                            sc.error_3d,
                            sc.side_error,
                            sc.mass_ratio,
                            sc.peak_ratio,
                            o.quality.grade.name()
                        );
                    }
                }
            }
            for variant in variants {
                let of: Vec<([f64; 5], bool)> = all
                    .iter()
                    .filter(|(v, _, _)| v == variant)
                    .map(|(_, s, m)| (*s, *m))
                    .collect();
                if of.is_empty() {
                    continue;
                }
                let med = |k: usize| median_f64(&mut of.iter().map(|s| s.0[k]).collect::<Vec<_>>());
                table!(
                    rep,
                    "| {n}³ | {kind} | median of {} | | {variant} | {:.3} | {:.3} | {:.2} | {:.2} | {:.2} | floors met on {} of {} | |",
                    of.len(),
                    med(0),
                    med(1),
                    med(2),
                    med(3),
                    med(4),
                    of.iter().filter(|s| s.1).count(),
                    of.len()
                );
            }
        }
    }
    let _ = rep;
    Ok(())
}

/// `nebula3d bench presets`: time against front-view and 3D error per preset, on the
/// clumpy nebula's ideal frame.
pub fn presets(sizes: &[usize], rep: &Reporter) -> Result<()> {
    use crate::fit::Preset;
    let dir = tempfile::tempdir()?;
    table!(
        rep,
        "| n | preset | levels | sweeps | seconds | front residual/noise | 3D error | side-view error |"
    );
    table!(rep, "|---|---|---|---|---|---|---|---|");
    for &n in sizes {
        let truth = crate::model::nebulae::kind("clumpy", n, 7, Dust::default().kappa)?;
        let frame = dir.path().join(format!("clumpy{n}.fits"));
        ideal_frame(&frame, &truth, 1e-2, 7)?;
        for preset in [Preset::Fast, Preset::Balanced, Preset::Accurate] {
            let out = dir.path().join(format!("p{n}"));
            let (o, ron, secs) = fit_ideal(&frame, &out, n, "smooth", preset)?;
            let sc = score(&truth, &o.volume_file.volume, ron)?;
            let levels = crate::fit::level_sizes_from(n, None, preset.coarsest())?;
            table!(
                rep,
                "| {n}³ | {preset:?} | {} | {} | {secs:.1} | {ron:.2} | {:.3} | {:.3} |",
                levels
                    .iter()
                    .map(|l| l.to_string())
                    .collect::<Vec<_>>()
                    .join("→"),
                o.log.len(),
                sc.error_3d,
                sc.side_error
            );
        }
    }
    let _ = rep;
    Ok(())
}

/// `nebula3d bench adjoint`: what the gradient fit's exact adjoint costs, as
/// multiples of one front render on the same backend: the forward pass alone, and
/// forward + adjoint (one `FrontModel` gradient), on the CPU (float64) and OpenCL
/// (float32 and float64 kernels); medians of `runs`.
pub fn adjoint(
    sizes: &[usize],
    runs: usize,
    backends: &str,
    device: Option<usize>,
    illuminations: &[Illumination],
    rep: &Reporter,
) -> Result<()> {
    use crate::render::adjoint::FrontModel;
    use crate::render::opencl::OpenClBackend;
    if runs == 0 {
        bail!("--runs must be at least 1");
    }
    let (cpu, opencl) = match backends {
        "both" => (true, true),
        "cpu" => (true, false),
        "opencl" => (false, true),
        other => bail!("--backends '{other}' is not cpu, opencl or both"),
    };
    let mut devices: Vec<OpenClBackend> = vec![];
    if opencl {
        for p in [Precision::F32, Precision::F64] {
            match OpenClBackend::new(device, p) {
                Ok(b) => devices.push(b),
                Err(e) => rep.say(format!("skipping OpenCL {p}: {e:#}")),
            }
        }
    }
    // Wall times on a shared machine scale with its load; the ratios much less.
    let load = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|l| l.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "?".into());
    rep.say(format!(
        "front view, one pixel per voxel, one star at the centre; medians of {runs} after one \
         warm-up (program builds excluded); peak MiB is VmHWM{}; load average {load} at the start",
        if memory::reset_peak() {
            ", reset per row"
        } else {
            " of the whole process"
        }
    ));
    println!(
        "| n | backend | illumination | render ms | forward ms | forward + adjoint ms | forward / render | gradient / render | peak MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let dust = Dust::default();
    let median = |f: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
        f()?; // warm-up
        let mut t = (0..runs)
            .map(|_| {
                let t0 = Instant::now();
                f().map(|_| t0.elapsed().as_secs_f64())
            })
            .collect::<Result<Vec<f64>>>()?;
        Ok(median_f64(&mut t))
    };
    for &n in sizes {
        let volume = synth::nebula(n, n, n, 1, 1.0, dust.kappa)?;
        let stars = [Star::new(DVec3::ZERO, 1.0)?];
        let scene = Scene::new(&volume, dust, &stars)?;
        let cam = Camera::new(ViewSpec::Front, &volume, None, Some(1))?;
        let kh = dust.kappa * volume.voxel_size;
        let x: Vec<f64> = volume.density.iter().map(|&d| d as f64 * kh).collect();
        // A data term's ∂E/∂I of both signs.
        let dimage: Vec<f64> = (0..n * n).map(|p| (p % 7) as f64 - 3.0).collect();
        for &ill in illuminations {
            let model = FrontModel::new(n, volume.voxel_size, dust, &stars, ill)?;
            let label = if ill == Illumination::Auto {
                format!("auto → {}", model.illumination)
            } else {
                ill.to_string()
            };
            let row = |name: String, render: f64, fwd: f64, grad: f64| {
                println!(
                    "| {n}³ | {name} | {label} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {} |",
                    render * 1e3,
                    fwd * 1e3,
                    grad * 1e3,
                    fwd / render,
                    grad / render,
                    peak_mib()
                );
            };
            if cpu {
                memory::reset_peak();
                let mut b = crate::render::cpu::CpuBackend::new();
                b.set_illumination(ill);
                let render = median(&mut || b.render(&scene, &cam).map(|_| ()))?;
                let fwd = median(&mut || {
                    std::hint::black_box(model.forward(&x));
                    Ok(())
                })?;
                let grad = median(&mut || {
                    let f = model.forward(&x);
                    std::hint::black_box(model.gradient(&x, &f, &dimage));
                    Ok(())
                })?;
                row(b.describe(), render, fwd, grad);
            }
            for b in devices.iter_mut() {
                memory::reset_peak();
                b.set_illumination(ill);
                let render = median(&mut || b.render(&scene, &cam).map(|_| ()))?;
                let mut dev = b.front_upload(&model)?;
                let fwd = median(&mut || b.front_forward(&mut dev, &x).map(|_| ()))?;
                let grad = median(&mut || b.front_gradient(&mut dev, &x, &dimage).map(|_| ()))?;
                let name = format!(
                    "OpenCL ({}, {}, {})",
                    b.info().name,
                    b.info().kind,
                    if b.is_double() { "float64" } else { "float32" }
                );
                row(name, render, fwd, grad);
            }
        }
    }
    Ok(())
}
