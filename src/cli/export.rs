//! `nebula3d export`: volumes for other tools.

use super::Reporter;
use crate::io::export::{RadmcOptions, cm_per_unit, sky_wcs};
use crate::io::volume::VolumeFile;
use crate::model::catalog::DustModel;
use anyhow::{Result, anyhow, bail};
use clap::{Args, ValueEnum};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportFormat {
    /// FITS density cube with the sky WCS on axes 1-2.
    Fits,
    /// RADMC-3D deck (needs a physical length unit).
    Radmc3d,
    /// VTK XML ImageData (.vti) for ParaView.
    Vtk,
}

/// Options of `export` (also the [export] table of a pipeline file).
#[derive(Args, Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExportOptions {
    /// RADMC-3D and FITS in physical units: dust opacity in cm^2/g in the fitted band
    /// (default 2.1e4, Draine's Milky Way dust at V per gram of dust).
    #[arg(long, value_parser = super::ranges::real_in("opacity"), allow_hyphen_values = true)]
    pub opacity: Option<f64>,
    /// RADMC-3D: write dust_density.binp (binary, for large grids) instead of .inp.
    #[arg(long)]
    #[serde(default)]
    pub binary: bool,
    /// RADMC-3D: dust model for dustkappa_*.inp (default catalogs/dust/mw_rv31_d03.toml).
    #[arg(long)]
    pub dust: Option<PathBuf>,
    /// RADMC-3D: star radius in solar radii (default: the blackbody at --teff with the
    /// fitted luminosity, where the volume has a distance, zero point and band; else 1).
    #[arg(long, value_parser = super::ranges::real_in("star-radius"), allow_hyphen_values = true)]
    pub star_radius: Option<f64>,
    /// RADMC-3D: star temperature in kelvin (default: the volume's star_teff).
    #[arg(long, value_parser = super::ranges::real_in("teff"), allow_hyphen_values = true)]
    pub teff: Option<f64>,
    /// Distance in pc: sets the voxel size from the volume's sky WCS (fixes a "cube"
    /// run without refitting).
    #[arg(long, conflicts_with_all = ["length_unit", "cube_side"], value_parser = super::ranges::real_in("distance"), allow_hyphen_values = true)]
    pub distance: Option<f64>,
    /// Length unit to export in (pc, au, ly, km, m, cm); a "cube" volume also needs --cube-side.
    #[arg(long, value_parser = super::ranges::length_unit)]
    pub length_unit: Option<String>,
    /// Side of the box along x in --length-unit (with a "cube" volume).
    #[arg(long, requires = "length_unit", value_parser = super::ranges::real_in("cube-side"), allow_hyphen_values = true)]
    pub cube_side: Option<f64>,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Volume file (HDF5).
    pub volume: PathBuf,
    /// Output kind.
    #[arg(long, value_enum)]
    pub format: ExportFormat,
    /// Output file (fits: .fits; vtk: .vti) or folder (radmc3d).
    #[arg(long, short)]
    pub out: PathBuf,
    #[command(flatten)]
    pub opts: ExportOptions,
}

/// The volume in the length the options ask for (see `VolumeFile::with_length`).
fn rescaled(vf: VolumeFile, o: &ExportOptions) -> Result<VolumeFile> {
    let positive = |v: f64, what: &str| -> Result<f64> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            bail!("{what} must be a positive number (got {v})")
        }
    };
    if let Some(d) = o.distance {
        let d = positive(d, "--distance")?;
        let w = sky_wcs(&vf).ok_or_else(|| {
            anyhow!(
                "--distance needs the volume's sky WCS, and it records none; \
                 give --length-unit U --cube-side S"
            )
        })?;
        // Small-angle: a voxel is one pixel of the crop at the volume's resolution.
        let mut out = vf.with_length(w.pixel_scale().to_radians() * d, "pc")?;
        out.calibration.distance_pc = Some(d);
        return Ok(out);
    }
    let Some(unit) = &o.length_unit else {
        return Ok(vf);
    };
    let new_cm = cm_per_unit(unit)
        .ok_or_else(|| anyhow!("--length-unit '{unit}' is not one of pc, au, ly, km, m, cm"))?;
    let h = match (o.cube_side, cm_per_unit(&vf.length_unit)) {
        (Some(side), _) => positive(side, "--cube-side")? / vf.volume.nx as f64,
        (None, Some(old_cm)) => vf.volume.voxel_size * old_cm / new_cm,
        (None, None) => bail!(
            "the volume's length unit is '{}': --length-unit {unit} needs --cube-side S \
             (the box side in {unit}), or give --distance PC",
            vf.length_unit
        ),
    };
    vf.with_length(h, unit)
}

/// The output's name agrees with `--format` (a refusal exits with status 2): a FITS
/// cube ends in .fits (.fit, .fts), VTK in .vti, and a RADMC-3D deck is a folder.
pub fn check_out(format: ExportFormat, out: &Path) -> Result<()> {
    let ext = out
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let (ok, want) = match format {
        ExportFormat::Fits => (
            ["fits", "fit", "fts"].contains(&ext.as_str()),
            "a .fits file",
        ),
        ExportFormat::Vtk => (ext == "vti", "a .vti file"),
        ExportFormat::Radmc3d => (
            !out.is_file() && !["fits", "fit", "fts", "vti", "h5", "png"].contains(&ext.as_str()),
            "a folder",
        ),
    };
    if !ok {
        let name = format.to_possible_value().map(|v| v.get_name().to_string());
        bail!(
            "--out {}: --format {} writes {want}; the name says otherwise",
            out.display(),
            name.unwrap_or_default()
        );
    }
    Ok(())
}

/// Dust densities in g/cm³ must be normal float32 numbers: a box of 1e30 pc would
/// write an all-zero cube (underflow) and call it an export.
fn check_physical(vf: &VolumeFile, format: ExportFormat, opacity: f64) -> Result<()> {
    let Some(cm) = cm_per_unit(&vf.length_unit) else {
        return Ok(());
    };
    if format == ExportFormat::Vtk {
        return Ok(());
    }
    // As io::export writes them: extinction per cm over the opacity.
    let f = vf.dust.kappa / cm / opacity;
    let v = &vf.volume;
    let max = v.max_density() as f64;
    let min = v
        .density
        .iter()
        .filter(|d| **d > 0.0)
        .fold(f32::INFINITY, |m, d| m.min(*d)) as f64;
    if max == 0.0 {
        return Ok(());
    }
    let (lo, hi) = (min * f, max * f);
    if !(lo >= f32::MIN_POSITIVE as f64 && hi <= f32::MAX as f64) {
        bail!(
            "in {} the densities would be {lo:.3e} to {hi:.3e} g/cm^3, outside float32 \
             ([{:e}, {:e}]): check --cube-side, --distance and --opacity",
            vf.length_unit,
            f32::MIN_POSITIVE,
            f32::MAX
        );
    }
    Ok(())
}

pub fn export(
    volume: &Path,
    format: ExportFormat,
    out: &Path,
    o: &ExportOptions,
) -> Result<String> {
    check_out(format, out).map_err(super::invalid)?;
    let vf = rescaled(super::isolate::read_volume(volume)?, o).map_err(super::invalid)?;
    let (dust, dust_name) = match &o.dust {
        Some(p) => (
            DustModel::load(p)?,
            p.file_stem()
                .map(|s| s.to_string_lossy().replace(char::is_whitespace, "_"))
                .unwrap_or_else(|| "dust".into()),
        ),
        None => (DustModel::default_model(), "mw_rv31_d03".into()),
    };
    // --opacity, else the volume's (in its band), else the dust model's in that band.
    let opacity = match o.opacity {
        Some(k) => k,
        None if vf.calibration.opacity_cm2_per_g > 0.0 && o.dust.is_none() => {
            vf.calibration.opacity_cm2_per_g
        }
        None => {
            dust.opacity_in(Some(&crate::io::export::fitted_band(&vf, &dust)))
                .0
        }
    };
    check_physical(&vf, format, opacity).map_err(super::invalid)?;
    // The per-voxel intervals of `--uncertainty`, where the volume has them.
    let intervals = match format {
        ExportFormat::Fits | ExportFormat::Vtk => {
            crate::io::volume::read_intervals(volume, vf.volume.len())?
        }
        ExportFormat::Radmc3d => vec![],
    };
    let note = match format {
        ExportFormat::Fits => crate::io::export::write_fits(&vf, out, opacity, &intervals)?,
        ExportFormat::Radmc3d => {
            let ro = RadmcOptions {
                opacity,
                binary: o.binary,
                dust,
                dust_name,
                star_radius_rsun: o.star_radius,
                teff: o.teff,
            };
            crate::io::export::write_radmc3d(&vf, out, &ro)?
        }
        ExportFormat::Vtk => crate::io::export::write_vtk(&vf, out, opacity, &intervals)?,
    };
    Ok(note)
}

pub fn export_cmd(a: &ExportArgs, rep: &Reporter) -> Result<()> {
    let note = export(&a.volume, a.format, &a.out, &a.opts)?;
    let format = a
        .format
        .to_possible_value()
        .map(|v| v.get_name().to_string());
    rep.say(format!(
        "exported {} as {} to {}: {note}",
        a.volume.display(),
        format.clone().unwrap_or_default(),
        a.out.display()
    ));
    rep.json(serde_json::json!({
        "command": "export",
        "volume": a.volume,
        "format": format,
        "out": a.out,
        "note": note,
    }));
    Ok(())
}
