//! The run's report: `report.png` (the main figure), a self-contained `report.html`
//! (every image inlined as a data: URI, no script, nothing fetched), `report.json`
//! (the numbers, read back by the batch summary) and `thumb.png` (for a batch's
//! index). Drawn with `plotters` (src/fit/figure.rs).

use crate::fit::figure::{self, ColourBar, ImagePanel, LinePanel, Panel, Raster};
use crate::fit::luminosity::Route;
use crate::fit::optimize::{Prior, Problem};
use crate::fit::quality::Quality;
use crate::fit::uncertainty::Ensemble;
use crate::fit::{LogLine, Outcome, Settings};
use crate::io::atomic;
use crate::io::output::Stretch;
use crate::model::scene::{Camera, Scene, ViewSpec};
use crate::prepare::Prepared;
use crate::render::{Backend, Image};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const REPORT_HTML: &str = "report.html";
pub const REPORT_PNG: &str = "report.png";
pub const REPORT_JSON: &str = "report.json";
pub const THUMB_PNG: &str = "thumb.png";

/// One star of the run: where, how bright, and how its luminosity was set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StarNumbers {
    /// Position in length units (box centred on the origin).
    pub position: [f64; 3],
    pub luminosity: f64,
    pub route: String,
}

impl StarNumbers {
    pub fn list(o: &Outcome) -> Vec<Self> {
        o.stars
            .iter()
            .map(|(s, r)| Self {
                position: s.position.to_array(),
                luminosity: s.luminosity,
                route: r.clone(),
            })
            .collect()
    }
}

/// The numbers that matter, as report.json has them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Numbers {
    pub name: String,
    pub n: usize,
    pub complete: bool,
    pub quality: Quality,
    pub star_luminosity: f64,
    pub luminosity_route: String,
    /// Every star, the primary first (reports from before stars were a list have none).
    #[serde(default)]
    pub stars: Vec<StarNumbers>,
    pub column_tau_median: f64,
    pub column_tau_p99: f64,
    pub voxel_tau_max: f64,
    /// κ·M = κ Σ ρ h³: the dust's extinction cross-section, in length unit².
    pub extinction_area: f64,
    /// M in solar masses where the length unit is physical, for `OPACITY_CGS`.
    pub mass_msun: Option<f64>,
    pub length_unit: String,
    pub seconds: f64,
    pub sweeps: usize,
    /// The ensemble's numbers, with `--uncertainty fast|full`.
    #[serde(default)]
    pub uncertainty: Option<UncertaintyNumbers>,
    /// The noise model of the target's weights (reports from before it have none).
    #[serde(default)]
    pub noise: Option<crate::prepare::NoiseNumbers>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UncertaintyNumbers {
    pub mode: String,
    pub method: String,
    pub members: usize,
    pub seconds: f64,
    /// 68% interval of κ·M.
    pub extinction_area_lo: f64,
    pub extinction_area_hi: f64,
    /// Median over the lit front-view pixels of the column optical depth's 68%
    /// interval width over its value.
    pub column_tau_relative_width: f64,
    /// Each member's chi² per pixel against its own noisy target (a member far above
    /// the main fit's has not converged).
    #[serde(default)]
    pub member_chi2_per_pixel: Vec<f64>,
    /// Whether the members are posterior samples (`--prior field`).
    #[serde(default)]
    pub posterior: bool,
    /// Members a stopped run had finished, which the resumed run took as they were
    /// (`seconds` counts only the resumed run's work).
    #[serde(default)]
    pub members_resumed: usize,
}

/// The report's uncertainty line: what the ensemble gave and what it covers.
fn uncertainty_text(u: Option<&UncertaintyNumbers>, lu: &str) -> String {
    let Some(u) = u else {
        return "off (--uncertainty fast|full gives per-voxel 68% and 95% intervals)".into();
    };
    let covers = if u.posterior {
        "Posterior samples of the random-field model: on nebulae drawn from the prior the intervals are calibrated (docs/BENCHMARKS.md, \"Uncertainty under the random-field prior\"); they hold only as far as the prior and the physics fit the nebula"
    } else {
        "It covers the noise, the prior's weight and some of the depth the image leaves open, not the fit's systematic bias: on frames with known truth far fewer than 68% of the true densities fall inside (docs/BENCHMARKS.md, docs/MODEL.md); --prior field gives posterior samples"
    };
    format!(
        "{} ({}; {:.1} s): κ·M 68% interval {:.4e} to {:.4e} {lu}²; column optical depth's 68% interval, median width over value {:.1}%; per voxel /density_lo, /density_hi (68%), /density_lo95, /density_hi95, /density_median, /density_std in volume.h5. {covers}",
        escape(&u.mode),
        escape(&u.method),
        u.seconds,
        u.extinction_area_lo,
        u.extinction_area_hi,
        100.0 * u.column_tau_relative_width
    )
}

/// Dust opacity (cm²/g) the mass is given for: Draine's Milky Way dust at V, as
/// `nebula3d export` assumes by default.
pub const OPACITY_CGS: f64 = 2.1e4;
const MSUN_G: f64 = 1.988_92e33;

impl Numbers {
    pub fn read(path: &Path) -> Option<Self> {
        serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
    }
}

/// How the luminosity was found, in words.
pub fn route_text(r: &Route) -> String {
    match r {
        Route::Given => "given (--star-luminosity)".into(),
        Route::StarCounts { counts } => format!("from the star's counts ({counts:.4e})"),
        Route::Magnitude {
            mag,
            zero_point,
            from,
        } => format!("from magnitude {mag} and zero point {zero_point} ({from})"),
        Route::Reachable { least } => {
            format!("a guess: the least that lights the image ({least:.3e}) times a factor")
        }
    }
}

/// Optical depths of a volume seen from the front: the median and 99th percentile of
/// the columns' optical depth, and the largest single voxel's (kappa rho h).
pub fn optical_depths(v: &crate::model::volume::Volume, kappa: f64) -> (f64, f64, f64) {
    let mut cols = column_tau(v, kappa);
    cols.sort_by(f64::total_cmp);
    let q = |f: f64| cols[((cols.len() as f64 * f) as usize).min(cols.len() - 1)];
    let peak = v.density.iter().fold(0f32, |a, &b| a.max(b)) as f64 * kappa * v.voxel_size;
    (q(0.5), q(0.99), peak)
}

/// The front view's column optical depth per pixel (row 0 at the bottom).
pub fn column_tau(v: &crate::model::volume::Volume, kappa: f64) -> Vec<f64> {
    let (nx, ny, nz) = (v.nx, v.ny, v.nz);
    let kh = kappa * v.voxel_size;
    (0..nx * ny)
        .map(|p| {
            (0..nz)
                .map(|z| v.density[z * nx * ny + p] as f64)
                .sum::<f64>()
                * kh
        })
        .collect()
}

fn percentile(mut v: Vec<f64>, f: f64) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * f).round() as usize]
}

/// Brightness panel through `stretch`, with a colour bar in the image's unit.
#[allow(clippy::too_many_arguments)]
fn brightness(
    title: &str,
    img: &[f64],
    n: usize,
    masked: Option<&[bool]>,
    stretch: Stretch,
    unit: &str,
    half: f64,
    axes: (&str, &str),
) -> Panel {
    let raster = Raster::from_field(
        n,
        n,
        |x, y| {
            let i = y * n + x;
            (!masked.is_some_and(|m| m[i])).then(|| img[i])
        },
        &|v| figure::grey(stretch.apply(v as f32)),
        [150, 0, 150],
    );
    Panel::Image(ImagePanel {
        title: title.into(),
        raster,
        x: -half..half,
        y: -half..half,
        x_label: axes.0.into(),
        y_label: axes.1.into(),
        bar: Some(ColourBar {
            lo: 0.0,
            hi: stretch.white,
            label: format!("surface brightness ({unit}, asinh)"),
            colour: Box::new(move |v| figure::grey(stretch.apply(v as f32))),
        }),
        marker: None,
    })
}

/// The convergence plot: chi² per pixel and λ of the prior per sweep, levels marked.
fn convergence(log: &[LogLine], prior: Prior) -> Panel {
    let mut marks = vec![];
    let mut last_level = usize::MAX;
    let (mut chi, mut lam) = (vec![], vec![]);
    for (k, l) in log.iter().enumerate() {
        let x = (k + 1) as f64;
        if l.level != last_level {
            marks.push((x - 0.5, format!("{}³", l.n)));
            last_level = l.level;
        }
        chi.push((x, l.chi2_per_pixel));
        if l.stage != "uniform-depth" {
            lam.push((x, l.prior_weight));
        }
    }
    Panel::Line(LinePanel {
        title: "convergence: chi² per pixel and prior weight per sweep".into(),
        x_label: "sweep (all levels; the first of a level may be uniform-depth)".into(),
        left: ("chi² per pixel".into(), chi),
        right: (prior != Prior::None && lam.iter().any(|p| p.1 > 0.0))
            .then(|| (format!("λ ({prior})"), lam)),
        marks,
        reference: Some((1.0, "chi² = 1 (the noise)".into())),
    })
}

/// The crop at the frame's resolution as the fit sees it: the frame less its sky,
/// each pixel without a measurement tinted by why (mask.png's colours), and the
/// masked share (`masked_share`). Crops wider than 1024 px are shown shrunk.
pub fn input_raster(p: &Prepared) -> (Raster, f64) {
    let (x0, y0) = p.crop_origin;
    let (s, w) = (p.fine.side, p.frame.width);
    let shown = |x: usize, y: usize| {
        let i = (y + y0) * w + x + x0;
        p.frame.data[i] - p.sky_model[i]
    };
    let values: Vec<f32> = (0..s * s)
        .map(|o| shown(o % s, o / s))
        .filter(|v| v.is_finite())
        .collect();
    let stretch = Stretch::for_values(values.iter());
    let step = s.div_ceil(1024).max(1);
    let n = s.div_ceil(step);
    let mut rgb = Vec::with_capacity(n * n);
    for row in 0..n {
        let y = (n - 1 - row) * step;
        for x in (0..n).map(|k| k * step) {
            let o = y * s + x;
            let v = shown(x, y);
            let g = if v.is_finite() {
                figure::grey(stretch.apply(v))[0]
            } else {
                0
            };
            let tint = (!p.fine.variance[o].is_finite())
                .then(|| crate::prepare::mask_tint(p.fine.mask[o]).unwrap_or([255, 0, 255]));
            rgb.push(crate::prepare::tinted(g, tint));
        }
    }
    (
        Raster {
            width: n,
            height: n,
            rgb,
        },
        masked_share(p),
    )
}

/// The input panel: `input_raster` in frame coordinates, the star marked.
fn input_panel(p: &Prepared) -> Panel {
    let (raster, share) = input_raster(p);
    let (x0, y0) = (p.crop_origin.0 as f64, p.crop_origin.1 as f64);
    let s = p.fine.side as f64;
    Panel::Image(ImagePanel {
        title: format!("input crop, {:.1}% masked", 100.0 * share),
        raster,
        x: x0 + 0.5..x0 + s + 0.5,
        y: y0 + 0.5..y0 + s + 0.5,
        x_label: "frame x (px)".into(),
        y_label: "frame y (px)".into(),
        bar: None,
        marker: Some(p.star_frame),
    })
}

/// A view's standard deviation over the uncertainty ensemble, in its own stretch.
fn spread_panel(
    what: &str,
    sd: &Image,
    unit: &str,
    half: f64,
    (x_label, y_label): (&str, &str),
) -> Panel {
    let s_hi = percentile(sd.data.iter().map(|&x| x as f64).collect(), 0.995).max(1e-30);
    Panel::Image(ImagePanel {
        title: format!("{what} view: standard deviation over the ensemble"),
        raster: Raster::from_field(
            sd.width,
            sd.height,
            |x, y| Some(sd.data[y * sd.width + x] as f64),
            &|t| figure::viridis(t / s_hi),
            [0, 0, 0],
        ),
        x: -half..half,
        y: -half..half,
        x_label: x_label.into(),
        y_label: y_label.into(),
        bar: Some(ColourBar {
            lo: 0.0,
            hi: s_hi,
            label: format!("σ of surface brightness ({unit})"),
            colour: Box::new(move |t| figure::viridis(t / s_hi)),
        }),
        marker: None,
    })
}

/// A view of the fitted volume in its own stretch.
fn view_panel(title: &str, v: &Image, unit: &str, half: f64, axes: (&str, &str)) -> Panel {
    let data: Vec<f64> = v.data.iter().map(|&x| x as f64).collect();
    let stretch = Stretch::for_values(v.data.iter());
    brightness(title, &data, v.width, None, stretch, unit, half, axes)
}

/// The pixels of the level-`n` target that carry no measurement (masked or blank).
pub fn masked_pixels(prepared: &Prepared, n: usize) -> Result<Vec<bool>> {
    let (target, _) = prepared.at_resolution(n)?;
    Ok(target.variance.iter().map(|v| !v.is_finite()).collect())
}

/// Share of the crop (at the frame's resolution) with no measurement.
pub fn masked_share(prepared: &Prepared) -> f64 {
    let v = &prepared.fine.variance;
    v.iter().filter(|x| !x.is_finite()).count() as f64 / v.len().max(1) as f64
}

/// Writes report.png, report.html, report.json and thumb.png into `out`.
#[allow(clippy::too_many_arguments)]
pub fn write_all(
    out: &Path,
    settings: &Settings,
    prepared: &Prepared,
    problem: &Problem,
    o: &Outcome,
    ens: Option<&Ensemble>,
    backend: &mut dyn Backend,
) -> Result<Numbers> {
    let vf = &o.volume_file;
    let v = &vf.volume;
    let n = problem.n;
    let masked = &masked_pixels(prepared, n)?;
    let half = settings.cube_side / 2.0;
    let lu = &settings.length_unit;
    let unit = &prepared.unit;
    let stars = vf.scene_stars()?;
    let scene = Scene::new(v, vf.dust, &stars)?;
    let side = backend.render(&scene, &Camera::new(ViewSpec::Side, v, None, Some(1))?)?;
    let top = backend.render(
        &scene,
        &Camera::new(crate::fit::uncertainty::TOP, v, None, Some(1))?,
    )?;
    let (tau_med, tau_p99, tau_voxel) = optical_depths(v, vf.dust.kappa);
    let h3 = v.voxel_size.powi(3);
    let sum_rho: f64 = v.density.iter().map(|&d| d as f64).sum();
    let extinction_area = vf.dust.kappa * sum_rho * h3;
    let mass_msun = crate::io::export::cm_per_unit(lu)
        .map(|cm| extinction_area * cm * cm / OPACITY_CGS / MSUN_G);
    let q = &o.quality;
    let numbers = Numbers {
        name: settings
            .target_name
            .clone()
            .unwrap_or_else(|| settings.input.display().to_string()),
        n,
        complete: o.complete,
        quality: q.clone(),
        star_luminosity: o.luminosity,
        luminosity_route: route_text(&o.luminosity_route),
        stars: StarNumbers::list(o),
        column_tau_median: tau_med,
        column_tau_p99: tau_p99,
        voxel_tau_max: tau_voxel,
        extinction_area,
        mass_msun,
        length_unit: lu.clone(),
        seconds: o.log.last().map(|l| l.elapsed).unwrap_or(0.0),
        sweeps: o.log.len(),
        noise: Some(prepared.noise.clone()),
        uncertainty: ens.map(|e| {
            let cols = column_tau(v, vf.dust.kappa);
            let lit = percentile(cols.clone(), 0.5) * 0.1;
            let widths: Vec<f64> = cols
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > lit && **c > 0.0)
                .map(|(i, c)| (e.column_tau_hi[i] - e.column_tau_lo[i]) / c)
                .collect();
            UncertaintyNumbers {
                mode: e.mode.to_string(),
                method: e.method(),
                members: e.members,
                seconds: e.seconds,
                extinction_area_lo: e.extinction_area_interval.0,
                extinction_area_hi: e.extinction_area_interval.1,
                column_tau_relative_width: percentile(widths, 0.5),
                member_chi2_per_pixel: e.member_chi2.clone(),
                posterior: e.route == crate::fit::uncertainty::Route::Posterior,
                members_resumed: e.resumed,
            }
        }),
    };

    let target_f32: Vec<f32> = problem
        .target
        .iter()
        .zip(masked)
        .filter(|(_, m)| !**m)
        .map(|(t, _)| *t as f32)
        .collect();
    let stretch = Stretch::for_values(target_f32.iter());
    let xy = (format!("x ({lu}, star at the centre)"), format!("y ({lu})"));
    let xy = (xy.0.as_str(), xy.1.as_str());
    let front: Vec<f64> = o.front.data.iter().map(|&x| x as f64).collect();
    let resid: Vec<Option<f64>> = (0..n * n)
        .map(|i| {
            (!masked[i] && problem.weight[i] > 0.0)
                .then(|| (front[i] - problem.target[i]) * problem.weight[i].sqrt())
        })
        .collect();
    let rscale = percentile(resid.iter().flatten().map(|r| r.abs()).collect(), 0.99)
        .max(3.0)
        .ceil();
    let tau = column_tau(v, vf.dust.kappa);
    let tau_hi = percentile(tau.clone(), 0.995).max(1e-6);
    let depth = "−z, depth (away from the front-view observer)";
    let mut panels = vec![];
    panels.push(input_panel(prepared));
    panels.push(brightness(
        &format!("prepared target at {n}² (masked magenta)"),
        &problem.target,
        n,
        Some(masked),
        stretch,
        unit,
        half,
        xy,
    ));
    panels.push(brightness(
        "fitted front view (same stretch)",
        &front,
        n,
        None,
        stretch,
        unit,
        half,
        xy,
    ));
    panels.push(Panel::Image(ImagePanel {
        title: "residual / noise: (model − target)/σ".into(),
        raster: Raster::from_field(
            n,
            n,
            |x, y| resid[y * n + x],
            &|r| figure::diverging(r / rscale),
            [128, 128, 128],
        ),
        x: -half..half,
        y: -half..half,
        x_label: xy.0.into(),
        y_label: xy.1.into(),
        bar: Some(ColourBar {
            lo: -rscale,
            hi: rscale,
            label: "σ (grey: masked)".into(),
            colour: Box::new(move |r| figure::diverging(r / rscale)),
        }),
        marker: None,
    }));
    panels.push(Panel::Image(ImagePanel {
        title: "column optical depth, front view".into(),
        raster: Raster::from_field(
            n,
            n,
            |x, y| Some(tau[y * n + x]),
            &|t| figure::viridis(t / tau_hi),
            [0, 0, 0],
        ),
        x: -half..half,
        y: -half..half,
        x_label: xy.0.into(),
        y_label: xy.1.into(),
        bar: Some(ColourBar {
            lo: 0.0,
            hi: tau_hi,
            label: "τ (κ Σ ρ h)".into(),
            colour: Box::new(move |t| figure::viridis(t / tau_hi)),
        }),
        marker: None,
    }));
    panels.push(view_panel(
        "side view (observer at +x)",
        &side,
        unit,
        half,
        (depth, xy.1),
    ));
    panels.push(view_panel(
        "top view (observer at +y)",
        &top,
        unit,
        half,
        (xy.0, depth),
    ));
    panels.push(convergence(&o.log, settings.prior));
    if let Some(e) = ens {
        let width: Vec<f64> = e
            .column_tau_hi
            .iter()
            .zip(&e.column_tau_lo)
            .map(|(h, l)| h - l)
            .collect();
        let w_hi = percentile(width.clone(), 0.995).max(1e-9);
        panels.push(Panel::Image(ImagePanel {
            title: format!("column τ: 68% interval width ({} members)", e.members),
            raster: Raster::from_field(
                n,
                n,
                |x, y| Some(width[y * n + x]),
                &|t| figure::viridis(t / w_hi),
                [0, 0, 0],
            ),
            x: -half..half,
            y: -half..half,
            x_label: xy.0.into(),
            y_label: xy.1.into(),
            bar: Some(ColourBar {
                lo: 0.0,
                hi: w_hi,
                label: "Δτ (84th − 16th)".into(),
                colour: Box::new(move |t| figure::viridis(t / w_hi)),
            }),
            marker: None,
        }));
        for (what, sd, axes) in [
            ("side", &e.side_std, (depth, xy.1)),
            ("top", &e.top_std, (xy.0, depth)),
        ] {
            panels.push(spread_panel(what, sd, unit, half, axes));
        }
    }
    let heading = format!(
        "nebula3d: {} — {n}³, fit {} (chi² per pixel {:.2}), L = {:.4e}",
        numbers.name,
        q.grade.name(),
        q.chi2_per_pixel,
        o.luminosity
    );
    let cols = if panels.len() > 8 { 5 } else { 4 };
    let fig = figure::draw(&heading, &panels, cols, (440, 400))?;
    let png = out.join(REPORT_PNG);
    atomic::write_png(&png, &image::DynamicImage::ImageRgb8(fig.clone()))
        .with_context(|| format!("{}: cannot write the report figure", png.display()))?;
    let thumb = thumbnail(problem, &front, masked, stretch);
    atomic::write_png(&out.join(THUMB_PNG), &image::DynamicImage::ImageRgb8(thumb))
        .with_context(|| format!("{}: cannot write", out.join(THUMB_PNG).display()))?;
    let depth_fig = depth_figure(v, vf.dust.kappa, &q.plausibility, lu)?;
    let html = html(settings, &numbers, &fig, &depth_fig, &o.log)?;
    let path = out.join(REPORT_HTML);
    atomic::write_bytes(&path, html.as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))?;
    let path = out.join(REPORT_JSON);
    atomic::write_bytes(&path, serde_json::to_string_pretty(&numbers)?.as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(numbers)
}

/// The mass per depth plane (κ Σ ρ h³ over each plane z, in length unit²), the
/// densest plane in red and the median of the planes 2-4 away from it as a line: a
/// sheet stands out as one bar (`quality::Plausibility`).
pub fn depth_figure(
    v: &crate::model::volume::Volume,
    kappa: f64,
    p: &crate::fit::quality::Plausibility,
    lu: &str,
) -> Result<image::RgbImage> {
    let k = kappa * v.voxel_size.powi(3);
    let bars: Vec<f64> = crate::fit::quality::plane_mass(v)
        .iter()
        .map(|m| m * k)
        .collect();
    let top = bars.get(p.sheet_plane).copied().unwrap_or(0.0);
    let reference =
        (p.sheet_ratio > 0.0 && p.sheet_ratio < crate::fit::quality::RATIO_CAP).then(|| {
            (
                top / p.sheet_ratio,
                format!(
                    "median of the planes 2-4 from z = {} (densest: {:.2}x)",
                    p.sheet_plane, p.sheet_ratio
                ),
            )
        });
    let panel = Panel::Bars(figure::BarPanel {
        title: "mass per depth plane".into(),
        x_label: "plane z (0: farthest from the front-view observer)".into(),
        y_label: format!("κ·M of the plane ({lu}²)"),
        bars,
        marked: Some(p.sheet_plane),
        reference,
    });
    figure::draw(
        "where along the line of sight the dust lies",
        &[panel],
        1,
        (640, 300),
    )
}

/// Target and fit side by side, 96 px each, for a batch's index.
fn thumbnail(p: &Problem, front: &[f64], masked: &[bool], s: Stretch) -> image::RgbImage {
    let (n, side, gap) = (p.n, 96u32, 4u32);
    let mut img = image::RgbImage::from_pixel(2 * side + gap, side, image::Rgb([255; 3]));
    for py in 0..side {
        for px in 0..side {
            let (x, y) = (
                px as usize * n / side as usize,
                n - 1 - py as usize * n / side as usize,
            );
            let i = y * n + x;
            let t = if masked[i] {
                [150, 0, 150]
            } else {
                figure::grey(s.apply(p.target[i] as f32))
            };
            img.put_pixel(px, py, image::Rgb(t));
            img.put_pixel(
                px + side + gap,
                py,
                image::Rgb(figure::grey(s.apply(front[i] as f32))),
            );
        }
    }
    img
}

/// Text for HTML: &, <, > and quotes escaped.
pub fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The style both pages share.
pub const CSS: &str = "body{font-family:'DejaVu Sans',Helvetica,Arial,sans-serif;margin:1.5em;color:#222;max-width:1800px}\
h1{font-size:1.4em}h2{font-size:1.15em;margin-top:1.4em}\
table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;vertical-align:top}\
th{background:#f2f2f2}img{max-width:100%;height:auto}\
.good{background:#e3f4e3}.fair{background:#fff4d6}.poor{background:#fbe0e0}\
.verdict{padding:8px 12px;border:1px solid #bbb;display:inline-block}\
pre{background:#f6f6f6;padding:8px;overflow-x:auto;font-size:0.85em}";

fn html(
    s: &Settings,
    x: &Numbers,
    fig: &image::RgbImage,
    depth_fig: &image::RgbImage,
    log: &[LogLine],
) -> Result<String> {
    let q = &x.quality;
    let grade = q.grade.name();
    let mut levels = String::new();
    let mut seen = std::collections::BTreeMap::new();
    for l in log {
        seen.insert(l.level, l);
    }
    for (level, l) in &seen {
        let sweeps = log.iter().filter(|m| m.level == *level).count();
        levels += &format!(
            "<tr><td>{}³</td><td>{sweeps}</td><td>{:.3}</td><td>{:.3e}</td><td>{:.3e}</td><td>{:.1}</td></tr>",
            l.n, l.chi2_per_pixel, l.relative_rms, l.prior_weight, l.elapsed
        );
    }
    let row = |k: &str, v: String| format!("<tr><th>{}</th><td>{}</td></tr>", escape(k), v);
    let lu = escape(&x.length_unit);
    let rows = [
        row(
            "fit quality",
            format!(
                "<b>{grade}</b>: chi² per measured pixel {:.3} (residual/noise {:.2}); good ≤ {}, poor ≥ {}",
                q.chi2_per_pixel,
                q.residual_over_noise,
                crate::fit::quality::GOOD_CHI2,
                crate::fit::quality::POOR_CHI2
            ),
        ),
        row("masked share of the target", format!("{:.1}%", 100.0 * q.masked_share)),
        row(
            "noise model",
            x.noise
                .as_ref()
                .map_or("not recorded".into(), |n| escape(&n.note())),
        ),
        row("image relative rms", format!("{:.4e}", q.relative_rms)),
        row(
            "star luminosity L",
            format!("{:.4e} ({})", x.star_luminosity, escape(&x.luminosity_route)),
        ),
        row(
            "dust: κ·M (extinction cross-section)",
            format!(
                "{:.4e} {lu}²{}",
                x.extinction_area,
                x.mass_msun
                    .map(|m| format!("; M = {m:.3e} M☉ for an opacity of {OPACITY_CGS:e} cm²/g"))
                    .unwrap_or_default()
            ),
        ),
        row(
            "column optical depth (front)",
            format!("median {:.3}, 99th percentile {:.3}", x.column_tau_median, x.column_tau_p99),
        ),
        row("densest voxel optical depth", format!("{:.3}", x.voxel_tau_max)),
        row(
            "volume plausibility",
            {
                let p = &q.plausibility;
                let [vx, vy, vz] = p.runaway_voxel;
                format!(
                    "sheet ratio {:.2} (the densest depth plane, z = {}, over the median of the planes 2–4 away; a sheet from {}); runaway ratio {:.2} (the densest voxel, ({vx}, {vy}, {vz}), optical depth {:.3}, over the median of its line of sight 2–4 voxels away; a runaway from {})",
                    p.sheet_ratio,
                    p.sheet_plane,
                    crate::fit::quality::SHEET_RATIO,
                    p.runaway_ratio,
                    p.runaway_tau,
                    crate::fit::quality::RUNAWAY_RATIO
                )
            },
        ),
        row(
            "uncertainty",
            uncertainty_text(x.uncertainty.as_ref(), &lu),
        ),
        row(
            "grid, sweeps, time",
            format!("{}³, {} sweeps, {:.1} s{}", x.n, x.sweeps, x.seconds,
                if x.complete { "" } else { " (stopped by --max-time: not finished)" }),
        ),
        row(
            "physics",
            format!(
                "albedo {}, g {}, κ {}, cube side {} {lu}; prior {}; preset {}",
                s.albedo,
                s.g,
                s.kappa,
                s.cube_side,
                s.prior,
                escape(&serde_json::to_string(&s.preset)?.replace('"', ""))
            ),
        ),
    ]
    .join("\n");
    let cause = if q.cause.is_empty() {
        String::new()
    } else {
        format!("<br>likely cause: {}", escape(&q.cause))
    };
    let spread = if x.uncertainty.is_some() {
        " Last: the uncertainty ensemble's column optical depth 68% interval width, and the standard deviation of the side and top views over its members, beside the volume's own views."
    } else {
        ""
    };
    Ok(format!(
        r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>nebula3d report: {name}</title>
<link rel="icon" href="data:,"><style>{CSS}</style></head><body>
<h1>nebula3d report: {name}</h1>
<p>Input <code>{input}</code>, program {version}.</p>
<p class="verdict {grade}">Fit quality <b>{grade}</b>: chi² per measured pixel {chi2:.3} (residual/noise {ron:.2}), {masked:.1}% of the target masked.{cause}</p>
<h2>Main figure</h2>
<figure><img id="main" src="{fig}" alt="input crop with its masks, prepared target, fitted front view, residual over noise, column optical depth, side and top views, convergence" width="{fw}" height="{fh}">
<figcaption>Top: the input crop at the frame's resolution, its masked pixels tinted (red: stars, yellow: saturated, cyan: the central star's glare, magenta: blank or your mask) and their share in its title, the prepared target, the fit's front view in the same stretch, and the residual over the noise (blue: model too faint, red: too bright). Bottom: column optical depth, side and top views of the fitted volume (each in its own stretch), and chi² and the prior's weight per sweep.{spread} Also in <code>report.png</code>.</figcaption></figure>
<h2>Depth</h2>
<figure><img id="depth" src="{depth}" alt="mass per depth plane" width="{dw}" height="{dh}">
<figcaption>The dust's mass per depth plane (κ·M of each plane z). One image does not fix the depth: a single tall bar is a sheet at one depth, a fit's artefact rather than a nebula (a fit at the noise with a sheet or a runaway voxel is graded at best fair).</figcaption></figure>
<h2>Numbers</h2>
<table>{rows}</table>
<h2>Levels</h2>
<table><tr><th>grid</th><th>sweeps</th><th>chi² per pixel (last sweep)</th><th>relative rms</th><th>prior weight λ</th><th>elapsed (s)</th></tr>{levels}</table>
<h2>Settings</h2>
<pre>{settings}</pre>
</body></html>
"#,
        name = escape(&x.name),
        input = escape(&s.input.display().to_string()),
        version = escape(&crate::version_string()),
        chi2 = q.chi2_per_pixel,
        ron = q.residual_over_noise,
        masked = 100.0 * q.masked_share,
        fig = figure::png_data_uri(fig)?,
        fw = fig.width(),
        fh = fig.height(),
        depth = figure::png_data_uri(depth_fig)?,
        dw = depth_fig.width(),
        dh = depth_fig.height(),
        settings = escape(&serde_json::to_string_pretty(s)?),
    ))
}
