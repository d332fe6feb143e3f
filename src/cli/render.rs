//! `nebula3d render`: views, bands, turntables and star fields of a volume file.

use super::args::BackendArgs;
use super::{Reporter, parse_vec3, progress_bar};
use crate::io::headers::image_header;
use crate::io::output::{self, Card, ImageFormat, card};
use crate::model::dust::Dust;
use crate::model::scene::{Camera, Scene, ViewSpec};
use crate::render::{Precision, open_backend};
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Volume file (HDF5, MODEL.md layout).
    pub volume: PathBuf,
    /// Output file(s): .fits or .png; repeat for several.
    #[arg(long, short, required = true)]
    pub out: Vec<PathBuf>,
    /// front, side (turned 90 degrees about the vertical axis), or AZ,EL in degrees.
    #[arg(long, default_value = "front", allow_hyphen_values = true)]
    pub view: ViewSpec,
    /// Longer image side in pixels (default: one pixel per voxel).
    #[arg(long, value_parser = super::ranges::int_in::<usize>("size"), allow_hyphen_values = true)]
    pub size: Option<usize>,
    /// Rays per pixel side (default: enough to sample every voxel under a pixel).
    #[arg(long, value_parser = super::ranges::int_in::<u32>("oversample"), allow_hyphen_values = true)]
    pub oversample: Option<u32>,
    /// Override the file's albedo.
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("albedo"))]
    pub albedo: Option<f64>,
    /// Override the file's Henyey-Greenstein asymmetry g.
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("g"))]
    pub g: Option<f64>,
    /// Override the file's extinction per density and length.
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("kappa"))]
    pub kappa: Option<f64>,
    /// Override the file's star luminosity (the name reconstruct uses; --luminosity
    /// is kept as an alias).
    #[arg(
        long = "star-luminosity",
        alias = "luminosity",
        allow_hyphen_values = true,
        value_parser = super::ranges::real_in("star-luminosity")
    )]
    pub luminosity: Option<f64>,
    /// Override the star position X,Y,Z (length units, box centred on the origin;
    /// --star is kept as an alias).
    #[arg(long = "star-position", alias = "star", allow_hyphen_values = true)]
    pub star: Option<String>,
    /// Render these bands (e.g. B,V,R): a FITS cube and a colour PNG.
    #[arg(long, value_delimiter = ',')]
    pub bands: Vec<String>,
    /// Dust model for --bands (default: the volume's /bands, else catalogs/dust/mw_rv31_d03.toml).
    #[arg(long)]
    pub dust: Option<PathBuf>,
    /// Band the volume was fitted in (its kappa and luminosity are for this band).
    #[arg(long, default_value = "V")]
    pub input_band: String,
    /// Star temperature in kelvin for its colour (default: the volume's star_teff).
    #[arg(long, value_parser = super::ranges::real_in("teff"), allow_hyphen_values = true)]
    pub teff: Option<f64>,
    /// Write the bands' dust into the volume file under /bands/<name>.
    #[arg(long)]
    pub record_bands: bool,
    /// N frames around the vertical axis into the folder given by --out.
    #[arg(long, value_parser = super::ranges::int_in::<usize>("turntable"), allow_hyphen_values = true)]
    pub turntable: Option<usize>,
    /// Add N artificial background stars to PNG pictures (dimmed by the dust in front).
    #[arg(long, default_value_t = 0, value_parser = super::ranges::int_in::<usize>("starfield"), allow_hyphen_values = true)]
    pub starfield: usize,
    /// Seed of the --starfield stars' positions and brightnesses.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// tau_star from the star: exact (ray traversal, O(n⁴)), fast (short
    /// characteristics, O(n³), within 1% of exact on the bench volumes) or auto
    /// (fast only where its error on this scene stays below 1e-3 of the view; the run
    /// says which).
    #[arg(long, default_value = "auto", value_parser = clap::value_parser!(crate::render::Illumination))]
    pub illumination: crate::render::Illumination,
    #[command(flatten)]
    pub backend: BackendArgs,
}

impl RenderArgs {
    /// Outputs, views and the dust file, checked before any work (and by `run` before
    /// its fit): a refusal exits with status 2.
    #[allow(clippy::type_complexity)]
    pub fn check_outputs(&self) -> Result<(Vec<PathBuf>, Vec<ViewSpec>, Vec<ImageFormat>)> {
        let (outs, views) = self.outputs()?;
        let formats: Vec<ImageFormat> = outs
            .iter()
            .map(|p| ImageFormat::from_path(p))
            .collect::<Result<_>>()?;
        if let Some(p) = &self.dust {
            crate::model::catalog::DustModel::load(p)?;
        }
        if !self.bands.is_empty() && formats.contains(&ImageFormat::Png) && self.bands.len() < 3 {
            bail!("a colour PNG needs at least 3 bands (e.g. --bands B,V,R)");
        }
        Ok((outs, views, formats))
    }

    fn outputs(&self) -> Result<(Vec<PathBuf>, Vec<ViewSpec>)> {
        let a = self;
        Ok(match a.turntable {
            Some(0) => bail!("--turntable needs at least 1 frame"),
            Some(n) => {
                if a.out.len() != 1 {
                    bail!("--turntable writes frames into one folder: give a single --out DIR");
                }
                let dir = &a.out[0];
                if dir.exists() && !dir.is_dir() {
                    bail!("{}: --turntable needs a folder", dir.display());
                }
                let el = match a.view {
                    ViewSpec::AzEl(_, el) => el,
                    _ => 0.0,
                };
                let views = (0..n)
                    .map(|k| ViewSpec::AzEl(360.0 * k as f64 / n as f64, el))
                    .collect::<Vec<_>>();
                let outs = (0..n)
                    .map(|k| dir.join(format!("frame_{k:04}.png")))
                    .collect();
                (outs, views)
            }
            None => (a.out.clone(), vec![a.view]),
        })
    }
}

pub fn render(a: &RenderArgs, rep: &Reporter) -> Result<()> {
    use crate::render::spectral::{band_setups, render_bands, rgb_order};
    let (outs, views, formats) = a.check_outputs().map_err(super::invalid)?;
    let mut vf = super::isolate::read_volume(&a.volume)?;
    vf.dust = Dust::new(
        a.albedo.unwrap_or(vf.dust.albedo),
        a.g.unwrap_or(vf.dust.g()),
        a.kappa.unwrap_or(vf.dust.kappa),
    )
    .map_err(|e| super::invalid(e.into()))?;
    // --star-luminosity and --star-position change star 0 (the only one, mostly).
    let mut records = vf.star_records();
    if let Some(l) = a.luminosity {
        records[0].luminosity = l;
    }
    if let Some(s) = &a.star {
        records[0].position = parse_vec3(s, "--star-position")?;
    }
    vf.set_stars(records).map_err(super::invalid)?;
    let stars = vf.scene_stars()?;
    let setups = if a.bands.is_empty() {
        None
    } else {
        let model = match &a.dust {
            Some(p) => crate::model::catalog::DustModel::load(p)?,
            None => crate::model::catalog::DustModel::default_model(),
        };
        // Each star in its own colour: --teff stands in for the stars the file
        // gives no temperature.
        let s: Vec<(glam::DVec3, Vec<_>)> = vf
            .star_records()
            .iter()
            .enumerate()
            .map(|(k, r)| {
                let teff = r.teff.or(a.teff).or(vf.star_teff).ok_or_else(|| {
                    anyhow!("--bands needs star {}'s temperature: give --teff KELVIN (the volume file has none)", k + 1)
                })?;
                let s = band_setups(&model, &a.bands, &a.input_band, vf.dust.kappa, r.luminosity, teff)?;
                Ok((r.position, s))
            })
            .collect::<Result<_>>()?;
        if formats.contains(&ImageFormat::Png) && s[0].1.len() < 3 {
            bail!("a colour PNG needs at least 3 bands (e.g. --bands B,V,R)");
        }
        Some(s)
    };
    let scene = Scene::new(&vf.volume, vf.dust, &stars)?;
    let cpu_only = matches!(a.backend.backend, crate::render::BackendChoice::Cpu);
    super::args::check_device(cpu_only, a.backend.device).map_err(super::invalid)?;
    let (mut backend, note) =
        open_backend(a.backend.backend, a.backend.device, a.backend.precision)?;
    if let Some(n) = note {
        rep.say(n);
    }
    backend.set_illumination(a.illumination);
    let v = &vf.volume;
    let first = Camera::new(views[0], &vf.volume, a.size, a.oversample)?;
    rep.say(format!(
        "illumination: {}",
        a.illumination.describe_for(&scene, &first)
    ));
    if a.turntable.is_some() {
        std::fs::create_dir_all(&a.out[0])
            .with_context(|| format!("{}: cannot create the folder", a.out[0].display()))?;
    }
    let bar = progress_bar(rep, views.len() as u64, "rendering");
    let t0 = Instant::now();
    let mut last = None;
    for (k, view) in views.iter().enumerate() {
        let camera = if a.turntable.is_some() {
            Camera::turntable(*view, &vf.volume, a.size, a.oversample)?
        } else {
            Camera::new(*view, &vf.volume, a.size, a.oversample)?
        };
        if k == 0 {
            let plan =
                crate::render::Plan::new(&scene, &camera, a.backend.precision == Precision::F64)
                    .with_illumination(a.illumination);
            let opencl = backend.describe().starts_with("OpenCL");
            crate::model::memory::check_fits(
                &format!("rendering the {}x{}x{} volume", v.nx, v.ny, v.nz),
                crate::render::memory_estimate(&plan, opencl),
                None,
            )?;
        }
        let images = match &setups {
            Some(s) => render_bands(backend.as_mut(), &vf.volume, s, &camera),
            None => backend.render(&scene, &camera).map(|i| vec![i]),
        }
        .with_context(|| format!("{}: rendering", a.volume.display()))?;
        let mut header = image_header(&vf, &stars[0], &camera, &a.volume, &backend.describe());
        if let Some((_, s)) = setups.as_ref().and_then(|s| s.first()) {
            for (i, b) in s.iter().enumerate() {
                header.push(card(
                    &format!("BAND{}", i + 1),
                    Card::Text(b.name.clone()),
                    &format!("plane {} band", i + 1),
                ));
                header.push(card(
                    &format!("WAVE{}", i + 1),
                    Card::Real(b.wavelength_um),
                    "um",
                ));
                header.push(card(
                    &format!("LSTAR{}", i + 1),
                    Card::Real(b.luminosity),
                    "star luminosity in band",
                ));
            }
        }
        let files: Vec<(&PathBuf, &ImageFormat)> = if a.turntable.is_some() {
            vec![(&outs[k], &formats[k])]
        } else {
            outs.iter().zip(&formats).collect()
        };
        for (path, fmt) in files {
            match fmt {
                ImageFormat::Fits => {
                    let planes: Vec<&crate::render::Image> = images.iter().collect();
                    output::write_fits(path, &planes, &header)?
                }
                ImageFormat::Png => {
                    let mut shown = images.clone();
                    if a.starfield > 0 {
                        let wl: Vec<f64> = match &setups {
                            Some(s) => s[0].1.iter().map(|b| b.wavelength_um).collect(),
                            None => vec![0.55],
                        };
                        add_starfield(&mut shown, &wl, &scene, &camera, a.starfield, a.seed);
                    }
                    if let Some(s) = &setups {
                        let [r, g, b] = rgb_order(&s[0].1);
                        output::write_rgb_png(path, [&shown[r], &shown[g], &shown[b]])?
                    } else {
                        output::write_png(path, &shown[0])?
                    }
                }
            }
        }
        bar.inc(1);
        last = Some((camera, images));
    }
    bar.finish_and_clear();
    let seconds = t0.elapsed().as_secs_f64();
    if a.record_bands
        && let Some(s) = &setups
    {
        vf.bands = s[0]
            .1
            .iter()
            .map(|b| crate::io::volume::BandDust {
                name: b.name.clone(),
                dust: b.dust,
            })
            .collect();
        // The file as read, plus /bands (CLI overrides are not written back).
        let mut original = super::isolate::read_volume(&a.volume)?;
        original.bands = vf.bands.clone();
        original.write(&a.volume)?;
    }
    let (camera, images) = last.expect("at least one view");
    let image = &images[0];
    let v = &vf.volume;
    let what = match &setups {
        Some(s) => format!(
            "bands {}",
            s[0].1
                .iter()
                .map(|b| b.name.as_str())
                .collect::<Vec<_>>()
                .join(",")
        ),
        None => "grayscale".into(),
    };
    rep.say(format!(
        "rendered {} view(s), {what}, {}x{} px, {} ray(s)/px, of the {}x{}x{} volume on {} in {:.1} ms; \
         peak {:.4e} {}; {}; wrote {}",
        views.len(),
        image.width,
        image.height,
        camera.oversample * camera.oversample,
        v.nx,
        v.ny,
        v.nz,
        backend.describe(),
        seconds * 1e3,
        image.max(),
        vf.image_unit,
        crate::model::memory::peak_summary(),
        if a.turntable.is_some() {
            format!("{} frames in {}", views.len(), a.out[0].display())
        } else {
            outs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        }
    ));
    rep.json(serde_json::json!({
        "command": "render",
        "view": camera.view.to_string(),
        "views": views.len(),
        "width": image.width,
        "height": image.height,
        "backend": backend.describe(),
        "illumination": backend.illumination().choose(&scene, &camera).to_string(),
        "peak_memory_bytes": crate::model::memory::peak_bytes(),
        "seconds": seconds,
        "peak": image.max(),
        "sum": image.sum(),
        "outputs": outs,
    }));
    meaningful(&a.volume, &vf.volume, &images)
}

/// A render of dust that holds something is never silently all zeros or non-finite:
/// it ends with exit status 3 (the files are written, for inspection).
fn meaningful(
    path: &std::path::Path,
    v: &crate::model::volume::Volume,
    images: &[crate::render::Image],
) -> Result<()> {
    let bad = images
        .iter()
        .flat_map(|i| i.data.iter())
        .filter(|x| !x.is_finite())
        .count();
    let zero = images.iter().all(|i| i.data.iter().all(|x| *x == 0.0));
    let problem = if bad > 0 {
        format!("{bad} pixels are not finite numbers")
    } else if zero && v.max_density() > 0.0 {
        "every pixel is 0 although the volume holds dust".to_string()
    } else {
        return Ok(());
    };
    Err(anyhow::Error::new(super::Coded {
        code: super::EXIT_POOR_FIT,
        error: anyhow!(
            "{}: the render is meaningless: {problem}; check --albedo, --kappa, --star-position and \
             --star-luminosity (the outputs are written for inspection)",
            path.display()
        ),
    }))
}

/// Artificial background stars for final pictures (as the paper's results had): each
/// is dimmed by exp(-tau) of the whole column in front of it, so dust shows as dark
/// lanes. Only the displayed copies change; FITS outputs stay physical.
pub fn add_starfield(
    images: &mut [crate::render::Image],
    wavelengths: &[f64],
    scene: &Scene,
    camera: &Camera,
    n: usize,
    seed: u64,
) {
    let mut rng = crate::model::synth::Rng::new(seed);
    let plan = crate::render::Plan::new(scene, camera, true);
    let tau = crate::render::cpu::column_depth(&plan, &scene.volume.density);
    let peak = images
        .iter()
        .map(|i| i.max())
        .fold(0.0, f32::max)
        .max(f32::MIN_POSITIVE) as f64;
    let (w, h) = (camera.width, camera.height);
    let v_a = 1.0; // extinction scales with 1/lambda roughly across the optical
    for _ in 0..n {
        let (x, y) = (rng.range(0.0, w as f64), rng.range(0.0, h as f64));
        let amp = peak * 10f64.powf(-3.0 * rng.uniform()) * 0.3;
        let teff = rng.range(3500.0, 12000.0);
        let t_pix = tau[(y as usize).min(h - 1) * w + (x as usize).min(w - 1)];
        for (img, &wl) in images.iter_mut().zip(wavelengths) {
            let colour =
                crate::model::catalog::planck(wl, teff) / crate::model::catalog::planck(0.55, teff);
            let dim = (-t_pix * v_a * (0.55 / wl)).exp();
            for dy in -2i64..=2 {
                for dx in -2i64..=2 {
                    let (px, py) = (x as i64 + dx, y as i64 + dy);
                    if px < 0 || py < 0 || px >= w as i64 || py >= h as i64 {
                        continue;
                    }
                    let r2 = (px as f64 + 0.5 - x).powi(2) + (py as f64 + 0.5 - y).powi(2);
                    let i = py as usize * w + px as usize;
                    img.data[i] += (amp * colour * dim * (-r2 / 0.4).exp()) as f32;
                }
            }
        }
    }
}
