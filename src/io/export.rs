//! Exports of a volume for other tools: a FITS cube (astropy, ds9), a RADMC-3D deck
//! and VTK ImageData (.vti, ParaView). Each file is written atomically; the layouts
//! are documented in the README.

use crate::ingest::wcs::Wcs;
use crate::io::atomic;
use crate::io::headers::{card_lines, physical_cards, provenance_cards, wcs_cards};
use crate::io::output::{Card, HduData, HduSpec, Header, card, write_fits_hdus};
use crate::io::volume::VolumeFile;
use crate::model::catalog::DustModel;
use anyhow::{Context, Result, anyhow, bail};
use std::io::Write;
use std::path::Path;

pub use crate::model::units::cm_per_unit;

const PHYSICAL_UNITS: &str = "pc, au, ly, km, m or cm";

/// Centimetres per length unit of the volume, or the fix when the run has no physical
/// scale (a format that needs centimetres must not silently write a 1 cm box).
pub fn physical_cm(vf: &VolumeFile, format: &str) -> Result<f64> {
    cm_per_unit(&vf.length_unit).ok_or_else(|| {
        anyhow!(
            "{format} needs a physical size, and this volume's length unit is '{}'; \
             give --distance PC (uses the volume's sky WCS) or --length-unit U --cube-side S \
             (U one of {PHYSICAL_UNITS})",
            vf.length_unit
        )
    })
}

/// Dust mass density in g/cm³ per unit of the volume's density, for a dust opacity
/// `opacity_cgs` (cm²/g) in the fitted band: extinction per cm = kappa·density / (cm
/// per unit) = opacity·rho.
fn grams_per_cm3(vf: &VolumeFile, opacity_cgs: f64, cm: f64) -> Result<f64> {
    if !(opacity_cgs.is_finite() && opacity_cgs > 0.0) {
        bail!("--opacity must be a positive number of cm^2/g");
    }
    Ok(vf.dust.kappa / cm / opacity_cgs)
}

/// The volume with the opacity an export converts with, so that every card and
/// attribute derived from the calibration uses it.
fn with_opacity(vf: &VolumeFile, opacity_cgs: f64) -> VolumeFile {
    let mut out = vf.clone();
    if out.calibration.opacity_cm2_per_g != opacity_cgs {
        out.calibration.opacity_cm2_per_g = opacity_cgs;
        out.calibration.opacity_source = "export --opacity".into();
    }
    out
}

/// The band the volume was fitted in, as the dust table names it: the calibration's
/// band where the table has it, else the table's reference band.
pub fn fitted_band(vf: &VolumeFile, dust: &DustModel) -> String {
    vf.calibration
        .band
        .as_deref()
        .and_then(crate::model::units::phot_band)
        .and_then(|b| dust.band(b.name).ok())
        .map(|b| b.name.clone())
        .unwrap_or_else(|| dust.reference_band.clone())
}

/// The sky WCS the volume records (of its front view at its own grid), if usable.
pub fn sky_wcs(vf: &VolumeFile) -> Option<Wcs> {
    let lines = card_lines(&wcs_cards(&vf.provenance.wcs));
    Wcs::from_cards(&lines).ok().flatten()
}

/// Density cube (nz, ny, nx). Axes 1-2 carry the sky WCS of the crop when the volume
/// has one (x, y are its pixel axes), axis 3 is the line of sight, linear, toward the
/// observer, centred on the box; without a WCS all three are linear X, Y, Z. In a
/// physical length unit the data are g/cm³ (for `opacity_cgs`), else the volume's own
/// density (kappa·density = extinction per length unit) with no BUNIT.
pub fn write_fits(
    vf: &VolumeFile,
    path: &Path,
    opacity_cgs: f64,
    intervals: &[(&str, Vec<f32>)],
) -> Result<String> {
    let vf = &with_opacity(vf, opacity_cgs);
    let v = &vf.volume;
    let h = v.voxel_size;
    let cm = cm_per_unit(&vf.length_unit);
    let mut hdr = Header::new();
    // The density's unit factor (g cm^-3 where lengths are physical), applied to the
    // intervals' datasets too, and the unit card they all carry.
    let factor = cm
        .map(|cm| grams_per_cm3(vf, opacity_cgs, cm))
        .transpose()?;
    let scale = |d: &[f32]| -> Vec<f32> {
        match factor {
            Some(f) => d.iter().map(|&x| (x as f64 * f) as f32).collect(),
            None => d.to_vec(),
        }
    };
    let bunit = factor.map(|_| card("BUNIT", Card::Text("g cm-3".into()), "dust mass density"));
    let what = match &bunit {
        Some(c) => {
            hdr.push(c.clone());
            format!("dust density in g/cm^3 for an opacity of {opacity_cgs:e} cm^2/g")
        }
        None => {
            hdr.push(card(
                "DENSITY",
                Card::Text("kappa*density = extinction per length unit".into()),
                "",
            ));
            "the volume's density (no physical unit)".into()
        }
    };
    let data = scale(&v.density);
    let lunit = vf.length_unit.clone();
    let linear = |hdr: &mut Header, a: usize, n: usize, name: &str, note: &str| {
        hdr.push(card(&format!("CTYPE{a}"), Card::Text(name.into()), note));
        hdr.push(card(&format!("CUNIT{a}"), Card::Text(lunit.clone()), ""));
        hdr.push(card(
            &format!("CRPIX{a}"),
            Card::Real((n as f64 + 1.0) / 2.0),
            "box centre",
        ));
        hdr.push(card(&format!("CRVAL{a}"), Card::Real(0.0), ""));
    };
    let sky = sky_wcs(vf);
    let note = match &sky {
        Some(w) => {
            let mut cards = w.cards();
            if let Some(c) = cards.iter_mut().find(|(k, _, _)| k == "WCSAXES") {
                c.1 = Card::Int(3);
            }
            hdr.extend(cards);
            // A CD matrix excludes CDELT, so the third axis takes CD3_3.
            linear(&mut hdr, 3, v.nz, "Z", "line of sight, toward the observer");
            hdr.push(card("CD3_3", Card::Real(h), "voxel size"));
            "sky WCS on axes 1-2"
        }
        None => {
            for (a, n, name) in [(1, v.nx, "X"), (2, v.ny, "Y"), (3, v.nz, "Z")] {
                linear(
                    &mut hdr,
                    a,
                    n,
                    name,
                    if a == 3 { "toward the observer" } else { "" },
                );
                hdr.push(card(&format!("CDELT{a}"), Card::Real(h), "voxel size"));
            }
            "no sky WCS in the volume: linear axes"
        }
    };
    hdr.extend([
        card("VOXSIZE", Card::Real(h), "voxel edge, length units"),
        card("LUNIT", Card::Text(vf.length_unit.clone()), "length unit"),
        card(
            "KAPPA",
            Card::Real(vf.dust.kappa),
            "extinction per density per length",
        ),
        card("ALBEDO", Card::Real(vf.dust.albedo), ""),
        card("HG_G", Card::Real(vf.dust.g()), ""),
        card("LSTAR", Card::Real(vf.star_luminosity), ""),
        card(
            "STARX",
            Card::Real(vf.star_position.x),
            "length units from centre",
        ),
        card("STARY", Card::Real(vf.star_position.y), ""),
        card("STARZ", Card::Real(vf.star_position.z), ""),
        card("PROGRAM", Card::Text(crate::version_string()), ""),
    ]);
    hdr.extend(extra_star_cards(vf));
    hdr.extend(physical_cards(vf));
    hdr.extend(provenance_cards(
        &vf.provenance,
        &[format!("export fits: {what}, {note}")],
    ));
    let scaled: Vec<(String, Vec<f32>)> = intervals
        .iter()
        .map(|(name, d)| (name.to_uppercase(), scale(d)))
        .collect();
    let mut hdus = vec![HduSpec {
        name: "DENSITY",
        dims: vec![v.nz, v.ny, v.nx],
        data: HduData::F32(&data),
        header: hdr,
    }];
    for (name, values) in &scaled {
        hdus.push(HduSpec {
            name,
            dims: vec![v.nz, v.ny, v.nx],
            data: HduData::F32(values),
            header: bunit.iter().cloned().collect(),
        });
    }
    write_fits_hdus(path, &hdus)?;
    let extensions = if scaled.is_empty() {
        String::new()
    } else {
        let names: Vec<&str> = scaled.iter().map(|(n, _)| n.as_str()).collect();
        format!("; uncertainty extensions {}", names.join(", "))
    };
    Ok(format!(
        "density cube {}x{}x{}, {what}, {note}{extensions}",
        v.nx, v.ny, v.nz
    ))
}

/// What a RADMC-3D deck needs beyond the volume.
#[derive(Debug, Clone)]
pub struct RadmcOptions {
    /// Dust opacity in cm²/g in the band the volume was fitted in (`fitted_band`).
    pub opacity: f64,
    /// dust_density.binp (RADMC-3D's binary format) instead of .inp.
    pub binary: bool,
    /// Band table: wavelengths, albedo, g and A_lambda/A_V of the dust.
    pub dust: DustModel,
    /// Species name: dustkappa_<name>.inp.
    pub dust_name: String,
    /// Star radius in solar radii (the image scales with R²); None: the blackbody
    /// at Teff that has the fitted luminosity (needs distance, zero point and band).
    pub star_radius_rsun: Option<f64>,
    /// Star temperature in kelvin (else the volume's star_teff).
    pub teff: Option<f64>,
}

use crate::model::units::{M_SUN_G, R_SUN_CM, planck_nu};
/// Dust temperature written so `radmc3d image` runs without `mctherm`: at 10 K the
/// dust emits nothing at optical and near-infrared wavelengths.
const COLD_DUST_K: f64 = 10.0;

fn write_text(path: &Path, body: impl FnOnce(&mut dyn Write) -> std::io::Result<()>) -> Result<()> {
    atomic::write_with(path, |tmp| {
        let mut f = std::io::BufWriter::new(std::fs::File::create(tmp)?);
        body(&mut f)?;
        f.flush()?;
        Ok(())
    })
    .with_context(|| format!("{}: cannot write", path.display()))
}

/// Per-cell values as RADMC-3D's dust_density/dust_temperature: ASCII (.inp, .dat) or
/// binary (int8 iformat=1, int8 precision=8, int8 nrcells, int8 nrspec, doubles).
fn write_cells(
    path: &Path,
    values: &mut dyn Iterator<Item = f64>,
    n: usize,
    binary: bool,
) -> Result<()> {
    write_text(path, |f| {
        if binary {
            for i in [1i64, 8, n as i64, 1] {
                f.write_all(&i.to_le_bytes())?;
            }
            for v in values {
                f.write_all(&v.to_le_bytes())?;
            }
        } else {
            writeln!(f, "1\n{n}\n1")?;
            for v in values {
                writeln!(f, "{v:.9e}")?;
            }
        }
        Ok(())
    })
}

/// NSTARS and, for stars 2.., LSTARk and STARkX/Y/Z (star 1 is LSTAR, STARX/Y/Z);
/// nothing for a one-star volume.
fn extra_star_cards(vf: &VolumeFile) -> Header {
    let stars = vf.star_records();
    if stars.len() < 2 {
        return vec![];
    }
    let mut cards = vec![card(
        "NSTARS",
        Card::Int(stars.len() as i64),
        "illuminating stars",
    )];
    for (k, r) in stars.iter().enumerate().skip(1) {
        let k = k + 1;
        cards.push(card(&format!("LSTAR{k}"), Card::Real(r.luminosity), ""));
        for (axis, x) in [
            ("X", r.position.x),
            ("Y", r.position.y),
            ("Z", r.position.z),
        ] {
            cards.push(card(&format!("STAR{k}{axis}"), Card::Real(x), ""));
        }
    }
    cards
}

/// A RADMC-3D deck (manual of RADMC-3D 2.0, chapter "Main input and output files"):
/// amr_grid.inp (regular Cartesian grid, walls in cm), dust_density.inp or .binp
/// (g/cm³, x fastest), dust_temperature.dat (10 K, so images need no mctherm),
/// stars.inp (position in cm, radius, blackbody at Teff via the negative-flux rule),
/// wavelength_micron.inp (the dust table's bands), dustopac.inp and
/// dustkappa_<name>.inp (kappa_abs, kappa_scat and g per band, the extinction scaled
/// by A_lambda/A_V from `opacity` in the reference band), radmc3d.inp
/// (Henyey-Greenstein scattering). Returns a note for the user.
pub fn write_radmc3d(vf: &VolumeFile, dir: &Path, o: &RadmcOptions) -> Result<String> {
    let cm = physical_cm(vf, "radmc3d")?;
    let rho = grams_per_cm3(vf, o.opacity, cm)?;
    let teff = o.teff.or(vf.star_teff).ok_or_else(|| {
        anyhow!("radmc3d needs the star's temperature: give --teff K (the volume records none)")
    })?;
    if !(teff.is_finite() && teff > 0.0) {
        bail!("--teff must be a positive number of kelvin");
    }
    let band = fitted_band(vf, &o.dust);
    let fitted = o.dust.band(&band)?.clone();
    let mut vt = with_opacity(vf, o.opacity);
    vt.star_teff = Some(teff);
    let (radius, radius_note) = match (o.star_radius_rsun, vt.quantities().star_radius_rsun) {
        (Some(r), _) => {
            if !(r.is_finite() && r > 0.0) {
                bail!("--star-radius must be a positive number of solar radii");
            }
            (r, format!("R = {r} R_sun (--star-radius)"))
        }
        (None, Some(r)) => (
            r,
            format!(
                "R = {r:.4e} R_sun: a {teff} K blackbody with the fitted luminosity, so the image is in the data's absolute flux"
            ),
        ),
        (None, None) => (
            1.0,
            "R = 1 R_sun: the volume lacks a distance, zero point or band, so the image is not \
             in the data's absolute flux (it scales with R^2; give --star-radius)"
                .to_string(),
        ),
    };
    if o.dust_name.is_empty() || o.dust_name.contains(char::is_whitespace) {
        bail!("dust species name '{}' must be one word", o.dust_name);
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the folder", dir.display()))?;
    let v = &vf.volume;
    let walls = |n: usize| -> Vec<String> {
        (0..=n)
            .map(|i| format!("{:.9e}", (i as f64 - n as f64 / 2.0) * v.voxel_size * cm))
            .collect()
    };
    write_text(&dir.join("amr_grid.inp"), |f| {
        // iformat, regular grid, Cartesian, no grid info, all axes active.
        writeln!(f, "1\n0\n0\n0\n1 1 1\n{} {} {}", v.nx, v.ny, v.nz)?;
        for n in [v.nx, v.ny, v.nz] {
            writeln!(f, "{}", walls(n).join(" "))?;
        }
        Ok(())
    })?;
    let (density_name, other) = if o.binary {
        ("dust_density.binp", "dust_density.inp")
    } else {
        ("dust_density.inp", "dust_density.binp")
    };
    write_cells(
        &dir.join(density_name),
        &mut v.density.iter().map(|&d| d as f64 * rho),
        v.len(),
        o.binary,
    )?;
    // RADMC-3D reads whichever exists; a stale file of the other kind would be ambiguous.
    let _ = std::fs::remove_file(dir.join(other));
    write_cells(
        &dir.join("dust_temperature.dat"),
        &mut std::iter::repeat_n(COLD_DUST_K, v.len()),
        v.len(),
        false,
    )?;
    let mut bands = o.dust.bands.clone();
    bands.sort_by(|a, b| a.wavelength_um.total_cmp(&b.wavelength_um));
    let lams: Vec<String> = bands
        .iter()
        .map(|b| format!("{:.6e}", b.wavelength_um))
        .collect();
    write_text(&dir.join("wavelength_micron.inp"), |f| {
        writeln!(f, "{}", lams.len())?;
        lams.iter().try_for_each(|l| writeln!(f, "{l}"))
    })?;
    // Every star: its own temperature (else --teff / star 0's), and a radius that
    // keeps its luminosity relative to star 0's at the fitted band (R² ∝ L / B_ν(T)).
    let lam = fitted.wavelength_um;
    let stars: Vec<(glam::DVec3, f64, f64)> = vf
        .star_records()
        .iter()
        .map(|r| {
            let t = r.teff.or(o.teff).unwrap_or(teff);
            let ratio =
                (r.luminosity / vf.star_luminosity) * planck_nu(lam, teff) / planck_nu(lam, t);
            (r.position * cm, radius * ratio.sqrt(), t)
        })
        .collect();
    write_text(&dir.join("stars.inp"), |f| {
        writeln!(f, "2\n{} {}", stars.len(), lams.len())?;
        for (s, r, _) in &stars {
            writeln!(
                f,
                "{:.9e} {:.9e} {:.9e} {:.9e} {:.9e}",
                r * R_SUN_CM,
                M_SUN_G,
                s.x,
                s.y,
                s.z
            )?;
        }
        lams.iter().try_for_each(|l| writeln!(f, "{l}"))?;
        // A negative first flux is the star's blackbody temperature.
        stars.iter().try_for_each(|(_, _, t)| writeln!(f, "-{t}"))
    })?;
    write_text(&dir.join(format!("dustkappa_{}.inp", o.dust_name)), |f| {
        writeln!(f, "# {} ({})", o.dust.name, o.dust.source)?;
        writeln!(
            f,
            "# extinction {:e} cm^2/g in band {band}, scaled by A_lambda/A_{band}; in band {band} \
             the fit's own albedo {} and g {} (what reproduces the data), elsewhere the table's; written by {}",
            o.opacity,
            vf.dust.albedo,
            vf.dust.g(),
            crate::version_string()
        )?;
        writeln!(f, "3\n{}", bands.len())?;
        for b in &bands {
            let ext = o.opacity * b.a_over_av / fitted.a_over_av;
            let (albedo, g) = if b.name == fitted.name {
                (vf.dust.albedo, vf.dust.g())
            } else {
                (b.albedo, b.g)
            };
            writeln!(
                f,
                "{:.6e} {:.6e} {:.6e} {:.6}",
                b.wavelength_um,
                ext * (1.0 - albedo),
                ext * albedo,
                g
            )?;
        }
        Ok(())
    })?;
    write_text(&dir.join("dustopac.inp"), |f| {
        writeln!(f, "2\n1\n-----------------------------")?;
        writeln!(f, "1\n0\n{}\n-----------------------------", o.dust_name)
    })?;
    write_text(&dir.join("radmc3d.inp"), |f| {
        writeln!(f, "nphot_scat = 1000000")?;
        // 2 = Henyey-Greenstein with the g column (1 would make scattering isotropic).
        writeln!(f, "scattering_mode_max = 2")?;
        writeln!(f, "istar_sphere = 0")
    })?;
    let command = radmc3d_command(vf, fitted.wavelength_um);
    write_text(&dir.join("nebula3d_image.sh"), |f| {
        writeln!(
            f,
            "#!/bin/sh\n# The front view of nebula3d's front.fits, pixel for pixel, in erg s-1 cm-2 Hz-1 sr-1;"
        )?;
        writeln!(f, "# {radius_note}.\ncd \"$(dirname \"$0\")\" && {command}")
    })?;
    Ok(format!(
        "RADMC-3D deck in cm ({} = {cm:e} cm), {} cells, star {teff} K, {radius_note}; \
         render the front view with: cd {} && {command}",
        vf.length_unit,
        v.len(),
        dir.display(),
    ))
}

/// The `radmc3d image` command that renders the front view of a deck: the fitted
/// band's wavelength, seen from +z (`incl 0`), one pixel per voxel over the box
/// (`npix`/`sizeau`, or `npixx`/`npixy`/`zoomau` for a box that is not square), without
/// the star's own point (`nostar`), single scattering as nebula3d's model
/// (`maxnrscat 1`: RADMC-3D's scattering Monte Carlo stopped at the first event;
/// its deterministic modes are out of reach: `simplescat` needs spherical
/// coordinates, and `lambdasinglescat` is read as `lambda` by RADMC-3D 2.0's parser).
/// Drop `maxnrscat 1` for multiple scattering.
pub fn radmc3d_command(vf: &VolumeFile, lambda_um: f64) -> String {
    let v = &vf.volume;
    // RADMC-3D reads `sizeau` and `zoomau` with its own 1.496e13 cm per au, not the
    // IAU's 1.495978707e13: in its au the image falls on the voxels exactly.
    const RADMC3D_AU_CM: f64 = 1.496e13;
    let au = cm_per_unit(&vf.length_unit).unwrap_or(f64::NAN) / RADMC3D_AU_CM;
    let (wx, wy) = (
        v.nx as f64 * v.voxel_size * au,
        v.ny as f64 * v.voxel_size * au,
    );
    let geometry = if v.nx == v.ny {
        format!("npix {} sizeau {wx:.9e}", v.nx)
    } else {
        format!(
            // truepix: RADMC-3D would otherwise round a pixel count down to keep
            // pixels square (12 x px / px floors to 11).
            "npixx {} npixy {} zoomau {:.9e} {:.9e} {:.9e} {:.9e} truepix",
            v.nx,
            v.ny,
            -wx / 2.0,
            wx / 2.0,
            -wy / 2.0,
            wy / 2.0
        )
    };
    format!("radmc3d image lambda {lambda_um} incl 0 {geometry} nostar maxnrscat 1")
}

fn base64(bytes: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let b = [c[0], *c.get(1).unwrap_or(&0), *c.get(2).unwrap_or(&0)];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for k in 0..4 {
            if k <= c.len() {
                out.push(T[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// VTK XML ImageData: points at the voxel corners, origin at the box corner so the box
/// is centred on 0, spacing = voxel size in the volume's length unit. Cell data
/// `density` (Float32, x fastest) in g cm^-3 (for `opacity_cgs`) where the length unit
/// is physical, else the volume's own density; field data the units, the star
/// (position, luminosity in the volume's units and in L_sun where known, Teff),
/// the distance, the dust and the provenance.
pub fn write_vtk(
    vf: &VolumeFile,
    path: &Path,
    opacity_cgs: f64,
    intervals: &[(&str, Vec<f32>)],
) -> Result<String> {
    let vf = &with_opacity(vf, opacity_cgs);
    let v = &vf.volume;
    let h = v.voxel_size;
    let ext = v.extent();
    let (scale, unit) = match cm_per_unit(&vf.length_unit) {
        Some(cm) => (grams_per_cm3(vf, opacity_cgs, cm)?, "g cm-3".to_string()),
        None => (
            1.0,
            format!(
                "density (kappa * density = extinction per {})",
                vf.length_unit
            ),
        ),
    };
    // Each cell array: its byte count, then float32 values in the density's unit.
    let encode = |values: &[f32]| -> String {
        let mut raw = Vec::with_capacity(8 + 4 * values.len());
        raw.extend_from_slice(&((4 * values.len()) as u64).to_le_bytes());
        for d in values {
            raw.extend_from_slice(&((*d as f64 * scale) as f32).to_le_bytes());
        }
        base64(&raw)
    };
    let mut cells = vec![("density", encode(&v.density))];
    for (name, values) in intervals {
        cells.push((name, encode(values)));
    }
    let q = vf.quantities();
    let s = vf.star_position;
    let mut numbers: Vec<(&str, Vec<f64>)> = vec![
        ("voxel_size", vec![h]),
        ("star_position", vec![s.x, s.y, s.z]),
        ("star_luminosity", vec![vf.star_luminosity]),
        ("kappa", vec![vf.dust.kappa]),
        ("albedo", vec![vf.dust.albedo]),
        ("g", vec![vf.dust.g()]),
    ];
    let stars = vf.star_records();
    if stars.len() > 1 {
        numbers.push(("n_stars", vec![stars.len() as f64]));
        let flat = |f: &dyn Fn(&crate::io::volume::StarRecord) -> Vec<f64>| {
            stars.iter().flat_map(f).collect::<Vec<f64>>()
        };
        numbers.push((
            "stars_position",
            flat(&|r| vec![r.position.x, r.position.y, r.position.z]),
        ));
        numbers.push(("stars_luminosity", flat(&|r| vec![r.luminosity])));
    }
    for (name, value) in [
        ("star_teff", vf.star_teff),
        ("distance", vf.calibration.distance_pc),
        ("star_luminosity_lsun", q.star_band_lsun),
        ("star_radius_rsun", q.star_radius_rsun),
        (
            "opacity",
            (cm_per_unit(&vf.length_unit).is_some()).then_some(opacity_cgs),
        ),
        ("dust_mass", q.dust_mass_msun),
    ] {
        if let Some(x) = value {
            numbers.push((name, vec![x]));
        }
    }
    let units = format!(
        "density: {unit}; voxel_size, star_position: {l}; star_luminosity: {} {l}2; \
         kappa: {l}-1 per unit of density; star_teff: K; distance: pc; \
         star_luminosity_lsun: solLum in band {}; star_radius_rsun: solRad; opacity: cm2 g-1; \
         dust_mass: solMass",
        vf.image_unit,
        vf.calibration.band.as_deref().unwrap_or("?"),
        l = vf.length_unit
    );
    let p = &vf.provenance;
    let strings = [
        ("length_unit", vf.length_unit.clone()),
        ("units", units),
        ("program_version", crate::version_string()),
        ("input_file", p.input_file.clone()),
        ("input_checksum", p.input_checksum.clone()),
        ("object", p.object.clone()),
        ("relative_quantities", q.relative.join("; ")),
    ];
    atomic::write_with(path, |tmp| {
        let mut f = std::io::BufWriter::new(std::fs::File::create(tmp)?);
        writeln!(f, r#"<?xml version="1.0"?>"#)?;
        writeln!(f, r#"<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt64">"#)?;
        writeln!(
            f,
            r#"  <ImageData WholeExtent="0 {} 0 {} 0 {}" Origin="{:e} {:e} {:e}" Spacing="{h:e} {h:e} {h:e}">"#,
            v.nx, v.ny, v.nz, -ext.x / 2.0, -ext.y / 2.0, -ext.z / 2.0
        )?;
        writeln!(f, "    <FieldData>")?;
        for (name, values) in &numbers {
            let text: Vec<String> = values.iter().map(|x| format!("{x:e}")).collect();
            writeln!(
                f,
                r#"      <DataArray type="Float64" Name="{name}" NumberOfTuples="1" NumberOfComponents="{}" format="ascii">{}</DataArray>"#,
                values.len(),
                text.join(" ")
            )?;
        }
        // VTK's ASCII string arrays: each string's bytes as numbers, ended by a 0.
        for (name, text) in &strings {
            let mut codes: Vec<String> = text.bytes().map(|b| b.to_string()).collect();
            codes.push("0".into());
            writeln!(
                f,
                r#"      <DataArray type="String" Name="{name}" NumberOfTuples="1" format="ascii">{}</DataArray>"#,
                codes.join(" ")
            )?;
        }
        writeln!(f, "    </FieldData>")?;
        writeln!(f, r#"    <Piece Extent="0 {} 0 {} 0 {}">"#, v.nx, v.ny, v.nz)?;
        writeln!(f, r#"      <CellData Scalars="density">"#)?;
        for (name, data) in &cells {
            writeln!(
                f,
                r#"        <DataArray type="Float32" Name="{name}" format="binary">"#
            )?;
            writeln!(f, "{data}")?;
            writeln!(f, "        </DataArray>")?;
        }
        writeln!(f, "      </CellData>")?;
        writeln!(f, "    </Piece>")?;
        writeln!(f, "  </ImageData>")?;
        writeln!(f, "</VTKFile>")?;
        f.flush()?;
        Ok(())
    })
    .with_context(|| format!("{}: cannot write VTK file", path.display()))?;
    let names: Vec<&str> = cells.iter().map(|(n, _)| *n).collect();
    Ok(format!(
        "VTK ImageData, spacing {h:e} {}, cell data {} in {unit}; units and the star in field data",
        vf.length_unit,
        names.join(", ")
    ))
}

#[cfg(test)]
mod tests {
    #[test]
    fn base64_matches_rfc4648() {
        assert_eq!(super::base64(b""), "");
        assert_eq!(super::base64(b"f"), "Zg==");
        assert_eq!(super::base64(b"fo"), "Zm8=");
        assert_eq!(super::base64(b"foobar"), "Zm9vYmFy");
    }
}
