//! Command line: turns arguments into typed values at the boundary, then calls the
//! stages. Nothing below this module knows about clap or the terminal.

use crate::bench;
use crate::dust::{DEFAULT_ALBEDO, DEFAULT_G, DEFAULT_KAPPA, Dust};
use crate::output::{self, Card, Header, ImageFormat, card};
use crate::render::{BackendChoice, Precision, open_backend};
use crate::scene::{Camera, Scene, Star, ViewSpec};
use crate::synth;
use crate::volume::{Provenance, VolumeFile};
use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Parser, Subcommand};
use glam::DVec3;
use std::path::{Path, PathBuf};
use std::time::Instant;

const EXAMPLES: &str = "\
Examples:
  nebula3d render examples/synthetic_nebula.h5 --out front.png --out front.fits
  nebula3d render examples/synthetic_nebula.h5 --view side --out side.png
  nebula3d render examples/synthetic_nebula.h5 --view 30,15 --size 512 --out tilt.png
  nebula3d devices
  nebula3d synth --n 64 --seed 7 --out cloud.h5
  nebula3d bench render --sizes 32,64,128";

#[derive(Parser, Debug)]
#[command(
    name = "nebula3d",
    version,
    about = "3D dust volumes of reflection nebulae from a single telescope image",
    after_help = EXAMPLES
)]
pub struct Cli {
    /// Print nothing but errors.
    #[arg(long, short, global = true)]
    pub quiet: bool,
    /// Print one JSON object per result on standard output (machine-readable log).
    #[arg(long, global = true)]
    pub json: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Render a volume file to FITS (float32, model in the header) or PNG (asinh stretch).
    #[command(after_help = "Examples:
  nebula3d render vol.h5 --out front.fits --out front.png
  nebula3d render vol.h5 --view side --backend cpu --out side.png
  nebula3d render vol.h5 --view 45,20 --size 256 --out tilt.fits")]
    Render(RenderArgs),
    /// Turn a telescope frame or photograph into the target image the optimizer fits.
    #[command(after_help = "Examples:
  nebula3d prepare examples/data/ngc7023.fits --star-radec 315.40383,68.16328 --out prep
  nebula3d prepare frame.fits.fz --hdu SCI --resolution 64 --out prep
  nebula3d prepare photo.jpg --star-pixel 812,600 --crop 900 --out prep")]
    Prepare(PrepareCmd),
    /// List the OpenCL platforms and devices (index for --device).
    Devices,
    /// Write a synthetic nebula volume file (for demos, tests and benchmarks).
    Synth(SynthArgs),
    /// Time the renderer: `nebula3d bench render` (results go in docs/BENCHMARKS.md).
    Bench(BenchArgs),
}

#[derive(Args, Debug, Clone)]
pub struct BackendArgs {
    /// auto picks OpenCL when a device exists and says which it used.
    #[arg(long, default_value = "auto", value_parser = clap::value_parser!(BackendChoice))]
    pub backend: BackendChoice,
    /// OpenCL device index from `nebula3d devices` (default: first GPU, else first device).
    #[arg(long)]
    pub device: Option<usize>,
    /// Precision of the OpenCL kernels: f32 or f64 (the CPU backend always uses f64).
    #[arg(long, default_value = "f32", value_parser = clap::value_parser!(Precision))]
    pub precision: Precision,
}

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
    #[arg(long)]
    pub size: Option<usize>,
    /// Rays per pixel side (default: enough to sample every voxel under a pixel).
    #[arg(long)]
    pub oversample: Option<u32>,
    /// Override the file's albedo.
    #[arg(long, allow_hyphen_values = true)]
    pub albedo: Option<f64>,
    /// Override the file's Henyey-Greenstein asymmetry g.
    #[arg(long, allow_hyphen_values = true)]
    pub g: Option<f64>,
    /// Override the file's extinction per density and length.
    #[arg(long, allow_hyphen_values = true)]
    pub kappa: Option<f64>,
    /// Override the file's star luminosity.
    #[arg(long, allow_hyphen_values = true)]
    pub luminosity: Option<f64>,
    /// Override the star position X,Y,Z (length units, box centred on the origin).
    #[arg(long, allow_hyphen_values = true)]
    pub star: Option<String>,
    #[command(flatten)]
    pub backend: BackendArgs,
}

#[derive(Args, Debug)]
pub struct PrepareCmd {
    /// Input frame: FITS (.fits, .fit, .fts, .gz, .fz) or a PNG, JPEG or TIFF picture.
    pub input: PathBuf,
    /// Output folder (target.fits, mask.png).
    #[arg(long, short)]
    pub out: PathBuf,
    #[command(flatten)]
    pub prep: PrepareArgs,
}

/// The options of `prepare`, shared with `reconstruct`.
#[derive(Args, Debug, Clone)]
pub struct PrepareArgs {
    /// Output side in pixels (default: the crop side).
    #[arg(long, allow_hyphen_values = true)]
    pub resolution: Option<i64>,
    /// HDU to read: a number (0 = primary) or an EXTNAME (default: first image HDU).
    #[arg(long)]
    pub hdu: Option<String>,
    /// Plane of a 3-D cube, from 1 (default: a 3-plane cube becomes luminance).
    #[arg(long)]
    pub plane: Option<usize>,
    /// Illuminating star by sky position RA,DEC in degrees (needs a WCS).
    #[arg(long, allow_hyphen_values = true, conflicts_with = "star_pixel")]
    pub star_radec: Option<String>,
    /// Illuminating star by FITS 1-based pixel X,Y.
    #[arg(long, allow_hyphen_values = true)]
    pub star_pixel: Option<String>,
    /// Mask foreground stars, saturation and the central glare: on or off.
    #[arg(long, default_value = "on")]
    pub mask_stars: String,
    /// Multiplies every automatic mask radius.
    #[arg(long, default_value_t = 1.0)]
    pub mask_radius_scale: f64,
    /// Your own mask (FITS or picture of the frame's size; non-zero = masked).
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// Crop side in frame pixels (default: the largest square around the star).
    #[arg(long, allow_hyphen_values = true)]
    pub crop: Option<i64>,
    /// PSF FWHM in pixels (default: measured on the frame's stars).
    #[arg(long)]
    pub psf_fwhm: Option<f64>,
    /// Detection threshold for foreground stars, in sigma.
    #[arg(long, default_value_t = 5.0)]
    pub detect_sigma: f64,
    /// Sky model: constant, plane or none.
    #[arg(long, default_value = "constant", value_parser = clap::value_parser!(crate::prepare::Background))]
    pub background: crate::prepare::Background,
}

fn parse_pair(s: &str, what: &str) -> Result<(f64, f64)> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow!("{what} '{s}' is not two numbers"))?;
    if v.len() != 2 || v.iter().any(|x| !x.is_finite()) {
        bail!("{what} '{s}' is not two finite numbers");
    }
    Ok((v[0], v[1]))
}

impl PrepareArgs {
    pub fn options(&self) -> Result<crate::prepare::PrepareOptions> {
        use crate::ingest::{HduChoice, PlaneChoice, ReadOptions};
        use crate::prepare::{PrepareOptions, StarLocator};
        let positive = |v: Option<i64>, what: &str| -> Result<Option<usize>> {
            match v {
                Some(n) if n < 1 => bail!("{what} must be at least 1 pixel (got {n})"),
                Some(n) => Ok(Some(n as usize)),
                None => Ok(None),
            }
        };
        let star = match (&self.star_radec, &self.star_pixel) {
            (Some(s), _) => {
                let (ra, dec) = parse_pair(s, "--star-radec")?;
                if !(-90.0..=90.0).contains(&dec) {
                    bail!("--star-radec: declination {dec} is outside [-90, 90]");
                }
                StarLocator::RaDec(ra, dec)
            }
            (None, Some(p)) => {
                let (x, y) = parse_pair(p, "--star-pixel")?;
                StarLocator::Pixel(x, y)
            }
            (None, None) => StarLocator::Auto,
        };
        let mask_stars = match self.mask_stars.as_str() {
            "on" => true,
            "off" => false,
            other => bail!("--mask-stars '{other}' is not on or off"),
        };
        if !(self.detect_sigma.is_finite() && self.detect_sigma > 0.0) {
            bail!("--detect-sigma must be positive");
        }
        if let Some(f) = self.psf_fwhm
            && !(f.is_finite() && f > 0.0)
        {
            bail!("--psf-fwhm must be positive");
        }
        Ok(PrepareOptions {
            read: ReadOptions {
                hdu: match &self.hdu {
                    Some(h) => h.parse::<HduChoice>().map_err(|e| anyhow!("--hdu: {e}"))?,
                    None => HduChoice::FirstImage,
                },
                plane: match self.plane {
                    Some(0) => bail!("--plane counts from 1"),
                    Some(k) => PlaneChoice::Plane(k),
                    None => PlaneChoice::Auto,
                },
            },
            star,
            mask_stars,
            mask_radius_scale: self.mask_radius_scale,
            user_mask: self.mask.clone(),
            crop: positive(self.crop, "--crop")?,
            resolution: positive(self.resolution, "--resolution")?,
            psf_fwhm: self.psf_fwhm,
            detect_sigma: self.detect_sigma,
            background: self.background,
        })
    }
}

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Output volume file (.h5).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Voxels per side of a cube.
    #[arg(long, default_value_t = 64)]
    pub n: usize,
    /// Non-cubic shape NX,NY,NZ (overrides --n).
    #[arg(long)]
    pub shape: Option<String>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Mean optical depth from the star to the box edge.
    #[arg(long, default_value_t = 1.0)]
    pub tau: f64,
    #[arg(long, default_value_t = DEFAULT_KAPPA)]
    pub kappa: f64,
    #[arg(long, default_value_t = DEFAULT_ALBEDO)]
    pub albedo: f64,
    #[arg(long, default_value_t = DEFAULT_G, allow_hyphen_values = true)]
    pub g: f64,
    #[arg(long, default_value_t = 1.0)]
    pub luminosity: f64,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// What to time: render.
    pub what: String,
    /// Cube sizes.
    #[arg(long, default_value = "32,64,128,256", value_delimiter = ',')]
    pub sizes: Vec<usize>,
    /// Timed runs per case (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
    /// cpu, opencl or both.
    #[arg(long, default_value = "both")]
    pub backends: String,
    #[arg(long)]
    pub device: Option<usize>,
}

/// Messages for a person go to standard error, unless --quiet.
pub struct Reporter {
    quiet: bool,
    json: bool,
}

impl Reporter {
    pub fn say(&self, msg: impl AsRef<str>) {
        if !self.quiet {
            eprintln!("{}", msg.as_ref());
        }
    }

    pub fn json(&self, value: serde_json::Value) {
        if self.json {
            println!("{value}");
        }
    }
}

pub fn main() -> Result<()> {
    let cli = Cli::parse();
    let rep = Reporter {
        quiet: cli.quiet,
        json: cli.json,
    };
    match cli.command {
        Command::Render(a) => render(&a, &rep),
        Command::Prepare(a) => prepare_cmd(&a, &rep),
        Command::Devices => devices(&rep),
        Command::Synth(a) => synth_cmd(&a, &rep),
        Command::Bench(a) => match a.what.as_str() {
            "render" => bench::render(&a.sizes, a.runs, &a.backends, a.device, &rep),
            other => bail!("unknown benchmark '{other}'; available: render"),
        },
    }
}

/// Parses "X,Y,Z" into a vector of finite numbers.
pub fn parse_vec3(s: &str, what: &str) -> Result<DVec3> {
    let parts: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow!("{what} '{s}' is not three numbers X,Y,Z"))?;
    if parts.len() != 3 || parts.iter().any(|v| !v.is_finite()) {
        bail!("{what} '{s}' is not three finite numbers X,Y,Z");
    }
    Ok(DVec3::new(parts[0], parts[1], parts[2]))
}

fn render(a: &RenderArgs, rep: &Reporter) -> Result<()> {
    let formats: Vec<ImageFormat> = a
        .out
        .iter()
        .map(|p| ImageFormat::from_path(p))
        .collect::<Result<_>>()?;
    let mut vf = VolumeFile::read(&a.volume)?;
    vf.dust = Dust::new(
        a.albedo.unwrap_or(vf.dust.albedo),
        a.g.unwrap_or(vf.dust.g()),
        a.kappa.unwrap_or(vf.dust.kappa),
    )?;
    if let Some(l) = a.luminosity {
        vf.star_luminosity = l;
    }
    if let Some(s) = &a.star {
        vf.star_position = parse_vec3(s, "--star")?;
    }
    let stars = [vf.star()?];
    let scene = Scene::new(&vf.volume, vf.dust, &stars)?;
    let camera = Camera::new(a.view, &vf.volume, a.size, a.oversample)?;
    let (mut backend, note) =
        open_backend(a.backend.backend, a.backend.device, a.backend.precision)?;
    if let Some(n) = note {
        rep.say(n);
    }
    let t0 = Instant::now();
    let image = backend.render(&scene, &camera)?;
    let seconds = t0.elapsed().as_secs_f64();
    let header = image_header(&vf, &stars[0], &camera, &a.volume, &backend.describe());
    for (path, fmt) in a.out.iter().zip(&formats) {
        match fmt {
            ImageFormat::Fits => output::write_fits(path, &[&image], &header)?,
            ImageFormat::Png => output::write_png(path, &image)?,
        }
    }
    let v = &vf.volume;
    rep.say(format!(
        "rendered the {} view ({}x{} px, {} ray(s)/px) of the {}x{}x{} volume on {} in {:.1} ms; \
         peak {:.4e} {}; wrote {}",
        camera.view,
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
        a.out
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    ));
    rep.json(serde_json::json!({
        "command": "render",
        "view": camera.view.to_string(),
        "width": image.width,
        "height": image.height,
        "backend": backend.describe(),
        "seconds": seconds,
        "peak": image.max(),
        "sum": image.sum(),
        "outputs": a.out,
    }));
    Ok(())
}

/// Header cards of a rendered image: units, the model, the view and provenance.
pub fn image_header(
    vf: &VolumeFile,
    star: &Star,
    camera: &Camera,
    volume_path: &Path,
    backend: &str,
) -> Header {
    let v = &vf.volume;
    let mut h: Header = vec![
        card(
            "BUNIT",
            Card::Text(vf.image_unit.clone()),
            "surface brightness unit",
        ),
        card(
            "VIEW",
            Card::Text(camera.view.to_string()),
            "front, side or AZ,EL (deg)",
        ),
        card(
            "ALBEDO",
            Card::Real(vf.dust.albedo),
            "dust single-scattering albedo",
        ),
        card(
            "HG_G",
            Card::Real(vf.dust.g()),
            "Henyey-Greenstein asymmetry",
        ),
        card(
            "KAPPA",
            Card::Real(vf.dust.kappa),
            "extinction per density per length",
        ),
        card(
            "LSTAR",
            Card::Real(star.luminosity),
            "star luminosity, BUNIT * length^2",
        ),
        card(
            "STARX",
            Card::Real(star.position.x),
            "star x, length units from centre",
        ),
        card("STARY", Card::Real(star.position.y), "star y"),
        card(
            "STARZ",
            Card::Real(star.position.z),
            "star z (toward observer)",
        ),
        card(
            "VOXSIZE",
            Card::Real(v.voxel_size),
            "voxel edge, length units",
        ),
        card("LUNIT", Card::Text(vf.length_unit.clone()), "length unit"),
        card("VOLNX", Card::Int(v.nx as i64), "volume voxels along x"),
        card("VOLNY", Card::Int(v.ny as i64), "volume voxels along y"),
        card("VOLNZ", Card::Int(v.nz as i64), "volume voxels along z"),
        card(
            "PIXSIZE",
            Card::Real(camera.pixel_grid * v.voxel_size),
            "pixel edge, length units",
        ),
        card(
            "NRAYS",
            Card::Int((camera.oversample * camera.oversample) as i64),
            "rays averaged per pixel",
        ),
        card(
            "BACKEND",
            Card::Text(backend.chars().take(68).collect()),
            "renderer",
        ),
        card("PROGRAM", Card::Text(crate::version_string()), "software"),
        card(
            "VOLUME",
            Card::Text(
                volume_path
                    .file_name()
                    .map(|n| n.to_string_lossy().chars().take(68).collect())
                    .unwrap_or_default(),
            ),
            "volume file",
        ),
    ];
    // The crop's WCS applies to the front view at the volume's own pixel grid.
    if camera.view == ViewSpec::Front && camera.pixel_grid == 1.0 {
        h.extend(wcs_cards(&vf.provenance.wcs));
    }
    h
}

/// Parses stored WCS header cards ("KEY = value / comment" lines) back into cards.
pub fn wcs_cards(text: &str) -> Header {
    let mut out = Header::new();
    for line in text.lines() {
        let Some((key, rest)) = line.split_once('=') else {
            continue;
        };
        let key = key.trim();
        if key.is_empty() || key.len() > 8 {
            continue;
        }
        let value = rest.split(" /").next().unwrap_or("").trim();
        let parsed = if let Some(s) = value.strip_prefix('\'') {
            Card::Text(s.trim_end_matches('\'').trim().to_string())
        } else if let Ok(i) = value.parse::<i64>() {
            Card::Int(i)
        } else if let Ok(f) = value.parse::<f64>() {
            Card::Real(f)
        } else {
            continue;
        };
        out.push(card(key, parsed, ""));
    }
    out
}

fn prepare_cmd(a: &PrepareCmd, rep: &Reporter) -> Result<()> {
    use crate::prepare::{MASK_GLARE, MASK_SATURATED, MASK_STAR};
    let opts = a.prep.options()?;
    let t0 = Instant::now();
    let p = crate::prepare::prepare(&a.input, &opts)?;
    crate::prepare::write_outputs(&p, &a.out)?;
    let (tx, ty) = p.star_target();
    rep.say(format!(
        "{}: {} ({}x{})",
        a.input.display(),
        p.frame_origin,
        p.frame_size.0,
        p.frame_size.1
    ));
    rep.say(&p.star_note);
    rep.say(format!(
        "sky {:.6e} +- {:.3e} {} per pixel subtracted; PSF FWHM {:.2} px; masked {} foreground stars, {} saturated, {} central glare",
        p.sky,
        p.sky_sigma,
        p.unit,
        p.psf_fwhm,
        p.count(MASK_STAR),
        p.count(MASK_SATURATED),
        p.count(MASK_GLARE)
    ));
    let kept = p.target.variance.iter().filter(|v| v.is_finite()).count();
    rep.say(format!(
        "crop {} px at ({}, {}) resampled to {}x{} ({:.1}% of pixels kept); star at ({tx:.2}, {ty:.2}) in the target; wrote {} and {} in {:.1} s",
        p.fine.side,
        p.crop_origin.0 + 1,
        p.crop_origin.1 + 1,
        p.target.side,
        p.target.side,
        100.0 * kept as f64 / (p.target.side * p.target.side) as f64,
        a.out.join("target.fits").display(),
        a.out.join("mask.png").display(),
        t0.elapsed().as_secs_f64()
    ));
    rep.json(serde_json::json!({
        "command": "prepare",
        "input": a.input,
        "star_frame": [p.star_frame.0, p.star_frame.1],
        "star_target": [tx, ty],
        "sky": p.sky, "sky_sigma": p.sky_sigma, "psf_fwhm": p.psf_fwhm,
        "stars_masked": p.count(MASK_STAR), "saturated_masked": p.count(MASK_SATURATED),
        "crop": [p.crop_origin.0 + 1, p.crop_origin.1 + 1, p.fine.side],
        "resolution": p.target.side,
    }));
    Ok(())
}

fn devices(rep: &Reporter) -> Result<()> {
    let list = crate::render::opencl::list_devices()?;
    if list.is_empty() {
        println!("no OpenCL devices; the CPU backend will be used");
    }
    for d in &list {
        println!(
            "{}: {} [{}] on {} ({} compute units, float64 {}, {})",
            d.index,
            d.name,
            d.kind,
            d.platform,
            d.compute_units,
            if d.fp64 { "yes" } else { "no" },
            d.version
        );
    }
    let _ = rep;
    Ok(())
}

fn synth_cmd(a: &SynthArgs, rep: &Reporter) -> Result<()> {
    let (nx, ny, nz) = match &a.shape {
        Some(s) => {
            let v = parse_vec3(s, "--shape")?;
            let ok = |x: f64| x >= 1.0 && x.fract() == 0.0;
            if !(ok(v.x) && ok(v.y) && ok(v.z)) {
                bail!("--shape '{s}' must be three positive integers");
            }
            (v.x as usize, v.y as usize, v.z as usize)
        }
        None => (a.n, a.n, a.n),
    };
    if nx == 0 || ny == 0 || nz == 0 {
        bail!("volume size must be at least 1 voxel");
    }
    if !(a.tau.is_finite() && a.tau >= 0.0) {
        bail!("--tau {} must be finite and >= 0", a.tau);
    }
    let dust = Dust::new(a.albedo, a.g, a.kappa)?;
    let star = Star::new(DVec3::ZERO, a.luminosity)?;
    let volume = synth::nebula(nx, ny, nz, a.seed, a.tau, a.kappa.max(1e-300))
        .context("building the synthetic nebula")?;
    let vf = VolumeFile {
        volume,
        length_unit: "cube".into(),
        dust,
        star_position: star.position,
        star_luminosity: star.luminosity,
        image_unit: "arbitrary".into(),
        provenance: Provenance {
            input_file: format!("synthetic (seed {}, tau {})", a.seed, a.tau),
            optimizer_settings: "{}".into(),
            final_error: f64::NAN,
            ..Default::default()
        },
        bands: vec![],
    };
    vf.write(&a.out)?;
    rep.say(format!(
        "wrote a {nx}x{ny}x{nz} synthetic nebula (seed {}, mean optical depth {} to the edge) to {}",
        a.seed,
        a.tau,
        a.out.display()
    ));
    Ok(())
}
