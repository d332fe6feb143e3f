//! `nebula3d synth`: a synthetic nebula volume file.

use super::{Reporter, parse_vec3};
use crate::io::volume::{Provenance, VolumeFile};
use crate::model::dust::{DEFAULT_ALBEDO, DEFAULT_G, DEFAULT_KAPPA, Dust};
use crate::model::scene::Star;
use crate::model::synth;
use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use glam::DVec3;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Output volume file (.h5).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Voxels per side of a cube (the name reconstruct uses; --n is kept as an alias).
    #[arg(long = "resolution", alias = "n", default_value_t = 64, value_parser = super::ranges::int_in::<usize>("resolution"), allow_hyphen_values = true)]
    pub n: usize,
    /// Non-cubic shape NX,NY,NZ (overrides --n).
    #[arg(long)]
    pub shape: Option<String>,
    /// Seed of the random cloud.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Mean optical depth from the star to the box edge.
    #[arg(long, default_value_t = 1.0, value_parser = super::ranges::real_in("tau"), allow_hyphen_values = true)]
    pub tau: f64,
    /// Extinction per density and length.
    #[arg(long, default_value_t = DEFAULT_KAPPA, value_parser = super::ranges::real_in("kappa"), allow_hyphen_values = true)]
    pub kappa: f64,
    /// Dust albedo.
    #[arg(long, default_value_t = DEFAULT_ALBEDO, value_parser = super::ranges::real_in("albedo"), allow_hyphen_values = true)]
    pub albedo: f64,
    /// Henyey-Greenstein asymmetry g.
    #[arg(long, default_value_t = DEFAULT_G, allow_hyphen_values = true, value_parser = super::ranges::real_in("g"))]
    pub g: f64,
    /// Star luminosity, image units × length² (--luminosity is kept as an alias).
    #[arg(long = "star-luminosity", alias = "luminosity", default_value_t = 1.0, value_parser = super::ranges::real_in("star-luminosity"), allow_hyphen_values = true)]
    pub luminosity: f64,
    /// Star temperature in kelvin (for spectral renders).
    #[arg(long, value_parser = super::ranges::real_in("teff"), allow_hyphen_values = true)]
    pub teff: Option<f64>,
    /// A star X,Y,Z,L: position in the box's length units (side 1, centred on the
    /// origin) and luminosity; given once per star, the first the primary
    /// (default: one star at the centre of luminosity --star-luminosity). E.g.
    /// --star=-0.125,0,0,1 --star=0.125,0,0,0.3
    #[arg(long = "star", allow_hyphen_values = true, action = clap::ArgAction::Append)]
    pub stars: Vec<String>,
}

pub fn synth_cmd(a: &SynthArgs, rep: &Reporter) -> Result<()> {
    let (nx, ny, nz, dust, stars) = checked(a).map_err(super::invalid)?;
    let volume = synth::nebula(nx, ny, nz, a.seed, a.tau, a.kappa.max(1e-300))
        .context("building the synthetic nebula")?;
    write(a, volume, dust, &stars, rep)
}

/// The options' values, each checked (a refusal exits with status 2).
fn checked(a: &SynthArgs) -> Result<(usize, usize, usize, Dust, Vec<Star>)> {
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
    if let Some(t) = a.teff
        && !(t.is_finite() && t > 0.0)
    {
        bail!("--teff {t}: a star's temperature is a positive number of kelvin");
    }
    // Sized by --n or --shape: checked against free memory before building.
    crate::model::volume::check_shape(nx, ny, nz)
        .map_err(|e| anyhow!("--n/--shape {nx},{ny},{nz}: {e}"))?;
    let dust = Dust::new(a.albedo, a.g, a.kappa)?;
    let stars = if a.stars.is_empty() {
        vec![Star::new(DVec3::ZERO, a.luminosity)?]
    } else {
        a.stars
            .iter()
            .map(|s| {
                let v: Vec<f64> = s
                    .split(',')
                    .map(|p| p.trim().parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| anyhow!("--star '{s}' is not four numbers X,Y,Z,L"))?;
                if v.len() != 4 {
                    bail!("--star '{s}' is not four numbers X,Y,Z,L");
                }
                Star::new(DVec3::new(v[0], v[1], v[2]), v[3])
                    .map_err(|e| anyhow!("--star '{s}': {e}"))
            })
            .collect::<Result<_>>()?
    };
    Ok((nx, ny, nz, dust, stars))
}

fn write(
    a: &SynthArgs,
    volume: crate::model::volume::Volume,
    dust: Dust,
    stars: &[Star],
    rep: &Reporter,
) -> Result<()> {
    let (nx, ny, nz) = (volume.nx, volume.ny, volume.nz);
    let star = stars[0];
    let mut vf = VolumeFile {
        volume,
        length_unit: "cube".into(),
        dust,
        star_position: star.position,
        star_luminosity: star.luminosity,
        image_unit: "arbitrary".into(),
        star_teff: a.teff,
        provenance: Provenance {
            input_file: format!("synthetic (seed {}, tau {})", a.seed, a.tau),
            optimizer_settings: "{}".into(),
            final_error: f64::NAN,
            ..Default::default()
        },
        bands: vec![],
        calibration: Default::default(),
        frame_pixel: None,
        stars: vec![],
    };
    if stars.len() > 1 {
        vf.set_stars(
            stars
                .iter()
                .enumerate()
                .map(|(k, s)| crate::io::volume::StarRecord {
                    position: s.position,
                    luminosity: s.luminosity,
                    teff: if k == 0 { a.teff } else { None },
                    origin: "synth --star".into(),
                })
                .collect(),
        )?;
    }
    vf.write(&a.out)?;
    rep.say(format!(
        "wrote a {nx}x{ny}x{nz} synthetic nebula (seed {}, mean optical depth {} to the edge) to {}",
        a.seed,
        a.tau,
        a.out.display()
    ));
    rep.json(serde_json::json!({
        "command": "synth",
        "out": a.out,
        "shape_xyz": [nx, ny, nz],
        "seed": a.seed,
        "tau": a.tau,
        "stars": stars.len(),
    }));
    Ok(())
}
