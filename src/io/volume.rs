//! The volume file: HDF5 (MODEL.md, "The volume file").
//!
//! Layout: dataset `/density`, float32, shape `(nz, ny, nx)`, C order, chunked and
//! compressed (shuffle, then deflate); the physics and provenance as root attributes.

use crate::io::atomic;
use crate::model::dust::Dust;
use crate::model::scene::Star;
use crate::model::units::{Calibration, FitUnits, Quantities, quantities};
use crate::model::volume::{Volume, check_luminosity};
use anyhow::{Context, Result, anyhow, bail};
use glam::DVec3;
use hdf5::types::VarLenUnicode;
use hdf5_metno as hdf5;
use ndarray::Array3;
use std::path::Path;
use std::str::FromStr;

pub const AXIS_ORDER: &str = "z,y,x";
pub const VIEW_AXIS: &str = "+z toward observer";

/// Provenance carried in the volume file so a user can trace any result.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Provenance {
    pub program_version: String,
    pub input_file: String,
    pub input_checksum: String,
    /// FITS header cards (80-character records, newline separated) of the crop's WCS.
    pub wcs: String,
    /// Optimizer settings as JSON.
    pub optimizer_settings: String,
    /// Final weighted error of the fit (NaN when the volume was not fitted).
    pub final_error: f64,
    /// When the file was made, ISO 8601 UTC (empty: now, at write).
    pub date: String,
    /// The input as given on the command line (`input_file` is absolute).
    pub input_as_given: String,
    /// The frame's OBJECT, else the --target, else empty.
    pub object: String,
    /// The star on the sky (degrees) in `star_sky_frame` ("ICRS", "galactic", ...),
    /// from the frame's WCS.
    pub star_sky: Option<[f64; 2]>,
    pub star_sky_frame: String,
}

/// One illuminating star as the volume file records it (`/stars`).
#[derive(Debug, Clone, PartialEq)]
pub struct StarRecord {
    /// Length units, box centred on the origin.
    pub position: DVec3,
    /// Image units times length² (MODEL.md).
    pub luminosity: f64,
    /// Effective temperature in kelvin, when known.
    pub teff: Option<f64>,
    /// How the star was found and its luminosity set, in words (e.g. "catalog HD 200775;
    /// luminosity fitted"); empty when unknown.
    pub origin: String,
}

impl StarRecord {
    pub fn star(&self) -> Result<Star> {
        Star::new(self.position, self.luminosity)
    }
}

/// Band-dependent dust stored under `/bands/<name>`.
#[derive(Debug, Clone, PartialEq)]
pub struct BandDust {
    pub name: String,
    pub dust: Dust,
}

/// Everything in a volume file: the volume, the physics it was made with, provenance.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeFile {
    pub volume: Volume,
    pub length_unit: String,
    pub dust: Dust,
    /// Star position in length units, box centred on the origin.
    pub star_position: DVec3,
    pub star_luminosity: f64,
    /// Unit of the image the volume reproduces (FITS BUNIT); L_star is in this unit
    /// times length².
    pub image_unit: String,
    /// Effective temperature of the star in kelvin, when known (sets its colour in
    /// spectral renders).
    pub star_teff: Option<f64>,
    pub provenance: Provenance,
    pub bands: Vec<BandDust>,
    /// What relates the volume's units to physical ones (distance, zero point, band,
    /// opacity); see `model::units`.
    pub calibration: Calibration,
    /// Side of one pixel of the input frame in length units (the `a` of L = 4 pi a^2 C);
    /// None when unknown (volumes not fitted to a frame).
    pub frame_pixel: Option<f64>,
    /// Every star when the scene has several (star 0 is the one `star_position`,
    /// `star_luminosity` and `star_teff` describe, which one-star readers see); empty
    /// for a one-star volume. Set it with `set_stars`, which keeps the two agreeing.
    pub stars: Vec<StarRecord>,
}

fn vlu(s: &str) -> Result<VarLenUnicode> {
    VarLenUnicode::from_str(s).map_err(|e| anyhow!("string attribute {s:?}: {e}"))
}

fn write_f64(loc: &hdf5::Location, name: &str, v: f64) -> Result<()> {
    loc.new_attr::<f64>()
        .create(name)?
        .write_scalar(&v)
        .with_context(|| format!("writing attribute {name}"))
}

fn write_str(loc: &hdf5::Location, name: &str, v: &str) -> Result<()> {
    loc.new_attr::<VarLenUnicode>()
        .create(name)?
        .write_scalar(&vlu(v)?)
        .with_context(|| format!("writing attribute {name}"))
}

fn write_dust(loc: &hdf5::Location, dust: &Dust) -> Result<()> {
    write_f64(loc, "kappa", dust.kappa)?;
    write_f64(loc, "albedo", dust.albedo)?;
    write_f64(loc, "g", dust.g())
}

fn read_f64(loc: &hdf5::Location, name: &str) -> Result<f64> {
    let attr = loc
        .attr(name)
        .map_err(|_| anyhow!("required attribute '{name}' is missing"))?;
    attr.read_scalar::<f64>()
        .map_err(|e| anyhow!("attribute '{name}' is not a scalar number: {e}"))
}

fn read_str(loc: &hdf5::Location, name: &str) -> Result<String> {
    let attr = loc
        .attr(name)
        .map_err(|_| anyhow!("required attribute '{name}' is missing"))?;
    if let Ok(s) = attr.read_scalar::<VarLenUnicode>() {
        return Ok(s.as_str().to_string());
    }
    if let Ok(s) = attr.read_scalar::<hdf5::types::VarLenAscii>() {
        return Ok(s.as_str().to_string());
    }
    // Fixed-length strings (h5py's np.bytes_, MATLAB, IDL): HDF5 converts any shorter
    // fixed string into this capacity, padding with NULs.
    if let Ok(s) = attr.read_scalar::<hdf5::types::FixedAscii<65536>>() {
        return Ok(s.as_str().trim_end_matches(['\0', ' ']).to_string());
    }
    attr.read_scalar::<hdf5::types::FixedUnicode<65536>>()
        .map(|s| s.as_str().trim_end_matches(['\0', ' ']).to_string())
        .map_err(|e| anyhow!("attribute '{name}' is not a string: {e}"))
}

fn read_opt_str(loc: &hdf5::Location, name: &str) -> String {
    read_str(loc, name).unwrap_or_default()
}

fn read_dust(loc: &hdf5::Location) -> Result<Dust> {
    let kappa = read_f64(loc, "kappa")?;
    let albedo = read_f64(loc, "albedo")?;
    let g = read_f64(loc, "g")?;
    Ok(Dust::new(albedo, g, kappa)?)
}

/// Chunk of at most 32 voxels a side: small enough for partial reads, large enough
/// for deflate to work on.
fn chunk_shape(v: &Volume) -> (usize, usize, usize) {
    (v.nz.min(32), v.ny.min(32), v.nx.min(32))
}

impl VolumeFile {
    /// Writes the file atomically: a temporary file beside `path`, then a rename.
    pub fn write(&self, path: &Path) -> Result<()> {
        atomic::write_with(path, |tmp| self.write_to(tmp))
            .with_context(|| format!("{}: cannot write volume file", path.display()))
    }

    fn write_to(&self, path: &Path) -> Result<()> {
        let v = &self.volume;
        let file = crate::io::h5::create(path)?;
        let arr = Array3::from_shape_vec((v.nz, v.ny, v.nx), v.density.clone())?;
        let ds = file
            .new_dataset_builder()
            .chunk(chunk_shape(v))
            .shuffle()
            .deflate(4)
            .with_data(&arr)
            .create("density")?;
        write_str(
            &ds,
            "units",
            "density (extinction per length = kappa * density)",
        )?;
        let root: &hdf5::Location = &file;
        write_f64(root, "voxel_size", v.voxel_size)?;
        write_str(root, "length_unit", &self.length_unit)?;
        write_dust(root, &self.dust)?;
        let s = self.star_position;
        root.new_attr_builder()
            .with_data(&[s.x, s.y, s.z])
            .create("star_position")?;
        root.new_attr_builder()
            .with_data(&[v.nx as i64, v.ny as i64, v.nz as i64])
            .create("shape_xyz")?;
        write_f64(root, "star_luminosity", self.star_luminosity)?;
        write_str(root, "image_unit", &self.image_unit)?;
        if let Some(t) = self.star_teff {
            write_f64(root, "star_teff", t)?;
        }
        write_str(root, "axis_order", AXIS_ORDER)?;
        write_str(root, "view_axis", VIEW_AXIS)?;
        let p = &self.provenance;
        let version = if p.program_version.is_empty() {
            crate::version_string()
        } else {
            p.program_version.clone()
        };
        write_str(root, "program_version", &version)?;
        write_str(root, "input_file", &p.input_file)?;
        write_str(root, "input_checksum", &p.input_checksum)?;
        write_str(root, "wcs", &p.wcs)?;
        write_str(root, "optimizer_settings", &p.optimizer_settings)?;
        write_f64(root, "final_error", p.final_error)?;
        self.write_provenance(root)?;
        self.write_physical(root)?;
        write_str(root, CHECKSUM_ATTR, &self.checksum())?;
        self.write_stars(&file)?;
        if !self.bands.is_empty() {
            let group = file.create_group("bands")?;
            for band in &self.bands {
                let g = group.create_group(&band.name)?;
                write_dust(&g, &band.dust)?;
            }
        }
        // Every object must be closed before the file: HDF5 keeps a file with open
        // objects open (and locked) past `close`.
        drop(ds);
        file.flush()?;
        // HDF5 writes its metadata cache at close; dropping would hide that error.
        file.close()?;
        Ok(())
    }

    /// Reads and validates a volume file; every refusal names the file and the problem.
    pub fn read(path: &Path) -> Result<Self> {
        Self::read_inner(path).with_context(|| format!("{}", path.display()))
    }

    fn read_inner(path: &Path) -> Result<Self> {
        if !path.exists() {
            bail!("no such file");
        }
        let file = crate::io::h5::open(path).map_err(|_| anyhow!("not a readable HDF5 file"))?;
        let ds = file
            .dataset("density")
            .map_err(|_| anyhow!("no dataset '/density'"))?;
        let shape = ds.shape();
        if shape.len() != 3 {
            bail!(
                "'/density' has {} dimensions, expected 3 (nz, ny, nx)",
                shape.len()
            );
        }
        let root: &hdf5::Location = &file;
        let axis = read_str(root, "axis_order")?;
        if axis != AXIS_ORDER {
            bail!("axis_order is '{axis}', expected '{AXIS_ORDER}'");
        }
        let voxel_size = read_f64(root, "voxel_size")?;
        let length_unit = read_str(root, "length_unit")?;
        let dust = read_dust(root)?;
        let star = root
            .attr("star_position")
            .map_err(|_| anyhow!("required attribute 'star_position' is missing"))?
            .read_raw::<f64>()
            .map_err(|e| anyhow!("attribute 'star_position' is not numeric: {e}"))?;
        if star.len() != 3 || star.iter().any(|v| !v.is_finite()) {
            bail!("star_position must be 3 finite numbers (x, y, z), got {star:?}");
        }
        let star_luminosity = read_f64(root, "star_luminosity")?;
        check_luminosity(star_luminosity)?;
        // The shape comes from the file: check it, and the memory it needs, before
        // reading (a few bytes of header can claim billions of voxels).
        let (nx, ny, nz) = (shape[2], shape[1], shape[0]);
        if let Ok(attr) = root.attr("shape_xyz") {
            let xyz = attr
                .read_raw::<i64>()
                .map_err(|e| anyhow!("attribute 'shape_xyz' is not integers: {e}"))?;
            if xyz != [nx as i64, ny as i64, nz as i64] {
                bail!(
                    "attribute shape_xyz {xyz:?} disagrees with '/density' of shape (nz, ny, nx) = ({nz}, {ny}, {nx})"
                );
            }
        }
        crate::model::volume::check_shape(nx, ny, nz)?;
        crate::model::volume::check_voxel_size(voxel_size).context("attribute 'voxel_size'")?;
        let density: Vec<f32> = ds
            .read_raw::<f32>()
            .map_err(|e| anyhow!("'/density' cannot be read as float32: {e}"))?;
        let volume = Volume::from_density(nx, ny, nz, voxel_size, density)?;
        // Files of other tools may have no checksum; one that cannot even list its
        // attributes is damaged, and must not pass for one without.
        // hdf5-metno panics (and re-raises the panic) on some damaged attribute
        // tables, so the listing is caught here rather than crash the reader.
        let names = crate::io::catch_quietly(|| root.attr_names())
            .ok()
            .and_then(|r| r.ok())
            .ok_or_else(|| anyhow!("its attributes cannot be listed: the file is damaged"))?;
        // A name that is not text is a damaged header (and may be the checksum's).
        if let Some(n) = names.iter().find(|n| {
            n.chars()
                .any(|c| c == char::REPLACEMENT_CHARACTER || c.is_control())
        }) {
            bail!("an attribute name ({n:?}) is not text: the file is damaged");
        }
        // What the checksum covers must be read as written or not be there at all.
        let present_str = |name: &str| -> Result<String> {
            if names.iter().any(|n| n == name) {
                read_str(root, name).map_err(|e| anyhow!("{e}: the file is damaged"))
            } else {
                Ok(String::new())
            }
        };
        let stored = if names.iter().any(|n| n == CHECKSUM_ATTR) {
            Some(read_str(root, CHECKSUM_ATTR)?)
        } else {
            None
        };
        let provenance = Provenance {
            program_version: read_opt_str(root, "program_version"),
            input_file: read_opt_str(root, "input_file"),
            input_checksum: read_opt_str(root, "input_checksum"),
            wcs: read_opt_str(root, "wcs"),
            optimizer_settings: present_str("optimizer_settings")?,
            final_error: read_f64(root, "final_error").unwrap_or(f64::NAN),
            ..Default::default()
        };
        let stars = read_stars(&file, &names)?;
        let mut bands = Vec::new();
        if let Ok(group) = file.group("bands") {
            for name in group.member_names()? {
                let g = group.group(&name)?;
                let dust = read_dust(&g).with_context(|| format!("band '{name}'"))?;
                bands.push(BandDust { name, dust });
            }
        }
        let vf = Self {
            volume,
            length_unit,
            dust,
            star_position: DVec3::new(star[0], star[1], star[2]),
            star_luminosity,
            image_unit: read_str(root, "image_unit").unwrap_or_else(|_| "arbitrary".into()),
            star_teff: read_f64(root, "star_teff")
                .ok()
                .filter(|t| t.is_finite() && *t > 0.0),
            provenance,
            bands,
            calibration: Calibration::default(),
            frame_pixel: None,
            stars,
        }
        .with_physical(root);
        vf.check_stars()?;
        if let Some(stored) = stored {
            vf.verify(&stored)?;
        }
        Ok(vf)
    }
}

/// Unit of every root attribute that has one, as FITS-style unit strings (the
/// `units` attribute holds this map as JSON; "" where a quantity is relative).
fn attribute_units(vf: &VolumeFile) -> serde_json::Value {
    let l = vf.length_unit.as_str();
    let phys = crate::model::units::cm_per_unit(l).is_some();
    let lum = format!("{} {l}2", vf.image_unit);
    let mut m = serde_json::json!({
        "voxel_size": l,
        "star_position": l,
        "star_luminosity": lum,
        "kappa": format!("{l}-1 per unit of /density"),
        "star_teff": "K",
        "frame_pixel": l,
        "distance": "pc",
        "star_sky": "deg",
        "star_radec": "deg",
        "zero_point": "mag",
        "opacity": "cm2 g-1",
        "voxel_size_pc": "pc",
        "voxel_size_au": "AU",
        "star_luminosity_lsun": "solLum (in the band)",
        "star_luminosity_bol_lsun": "solLum",
        "star_radius_rsun": "solRad",
        "star_abs_mag": "mag",
        "intensity_cgs": "erg s-1 cm-2 Hz-1 sr-1 per image_unit",
        "density_to_g_cm3": "g cm-3 per unit of /density",
        "max_column_density": "g cm-2",
        "dust_mass": "solMass",
        "final_error": "chi2 (weighted squared image_unit)",
    });
    if !phys {
        m["density_to_g_cm3"] = "".into();
    }
    m
}

impl VolumeFile {
    /// The volume's physical quantities as far as its calibration goes.
    pub fn quantities(&self) -> Quantities {
        let v = &self.volume;
        let (nx, ny) = (v.nx, v.ny);
        let mut cols = vec![0.0f64; nx * ny];
        let mut sum = 0.0f64;
        for (i, d) in v.density.iter().enumerate() {
            cols[i % (nx * ny)] += *d as f64;
            sum += *d as f64;
        }
        // The star's blackbody at the band's wavelength in the dust table, as the
        // RADMC-3D export writes it.
        let lam = self.calibration.band.as_deref().and_then(|b| {
            let b = crate::model::units::phot_band(b)?;
            crate::model::catalog::DustModel::default_model()
                .band(b.name)
                .ok()
                .map(|e| e.wavelength_um)
        });
        quantities(
            &FitUnits {
                length_unit: &self.length_unit,
                voxel_size: v.voxel_size,
                frame_pixel: self.frame_pixel.unwrap_or(v.voxel_size),
                kappa: self.dust.kappa,
                star_luminosity: self.star_luminosity,
                teff: self.star_teff,
                wavelength_um: lam,
                density_sum: sum,
                max_column_sum: cols.iter().copied().fold(0.0, f64::max),
            },
            &self.calibration,
        )
    }

    /// Date, absolute input, object and the star on the sky (see `Provenance`).
    fn write_provenance(&self, root: &hdf5::Location) -> Result<()> {
        let p = &self.provenance;
        let date = if p.date.is_empty() {
            crate::io::headers::utc_now()
        } else {
            p.date.clone()
        };
        write_str(root, "date", &date)?;
        write_str(root, "input_as_given", &p.input_as_given)?;
        write_str(root, "object", &p.object)?;
        if let Some(sky) = p.star_sky {
            root.new_attr_builder().with_data(&sky).create("star_sky")?;
            write_str(root, "star_sky_frame", &p.star_sky_frame)?;
            if p.star_sky_frame == "ICRS" {
                root.new_attr_builder()
                    .with_data(&sky)
                    .create("star_radec")?;
            }
        }
        write_str(root, "units", &attribute_units(self).to_string())
    }

    /// The calibration and what it makes of the volume (`quantities`), each with its
    /// unit in `units`; `relative_quantities` says what stays relative and why.
    fn write_physical(&self, root: &hdf5::Location) -> Result<()> {
        let c = &self.calibration;
        if let Some(a) = self.frame_pixel {
            write_f64(root, "frame_pixel", a)?;
        }
        if let Some(d) = c.distance_pc {
            write_f64(root, "distance", d)?;
        }
        if let Some(z) = c.zero_point {
            write_f64(root, "zero_point", z)?;
            write_str(root, "zero_point_source", &c.zero_point_source)?;
        }
        if let Some(b) = &c.band {
            write_str(root, "band", b)?;
            write_str(root, "band_source", &c.band_source)?;
        }
        if c.luminosity_guess {
            write_f64(root, "luminosity_guess", 1.0)?;
        }
        if c.opacity_cm2_per_g > 0.0 {
            write_f64(root, "opacity", c.opacity_cm2_per_g)?;
            write_str(root, "opacity_source", &c.opacity_source)?;
        }
        let q = self.quantities();
        for (name, v) in [
            ("voxel_size_pc", q.voxel_pc),
            ("voxel_size_au", q.voxel_au),
            ("star_luminosity_lsun", q.star_band_lsun),
            ("star_luminosity_bol_lsun", q.star_bol_lsun),
            ("star_radius_rsun", q.star_radius_rsun),
            ("star_abs_mag", q.star_abs_mag),
            ("intensity_cgs", q.intensity_cgs),
            ("density_to_g_cm3", q.density_g_cm3),
            ("max_column_density", q.max_column_g_cm2),
            ("dust_mass", q.dust_mass_msun),
        ] {
            if let Some(v) = v {
                write_f64(root, name, v)?;
            }
        }
        write_str(root, "relative_quantities", &q.relative.join("; "))
    }

    /// Reads what `write_provenance` and `write_physical` wrote (all optional: older
    /// files have none of it).
    fn with_physical(mut self, root: &hdf5::Location) -> Self {
        let p = &mut self.provenance;
        p.date = read_opt_str(root, "date");
        p.input_as_given = read_opt_str(root, "input_as_given");
        p.object = read_opt_str(root, "object");
        p.star_sky = root
            .attr("star_sky")
            .and_then(|a| a.read_raw::<f64>())
            .ok()
            .filter(|v| v.len() == 2 && v.iter().all(|x| x.is_finite()))
            .map(|v| [v[0], v[1]]);
        p.star_sky_frame = read_opt_str(root, "star_sky_frame");
        let num = |name: &str| read_f64(root, name).ok().filter(|v| v.is_finite());
        self.frame_pixel = num("frame_pixel").filter(|a| *a > 0.0);
        let zp = num("zero_point");
        let band = read_str(root, "band").ok().filter(|b| !b.is_empty());
        self.calibration = Calibration {
            distance_pc: num("distance").filter(|d| *d > 0.0),
            zero_point: zp,
            zero_point_source: read_opt_str(root, "zero_point_source"),
            band,
            band_source: read_opt_str(root, "band_source"),
            opacity_cm2_per_g: num("opacity").filter(|k| *k > 0.0).unwrap_or(0.0),
            opacity_source: read_opt_str(root, "opacity_source"),
            luminosity_guess: read_f64(root, "luminosity_guess").is_ok_and(|v| v != 0.0),
        };
        self
    }
}

/// Root attribute holding `VolumeFile::checksum` (files of other tools may lack it).
pub const CHECKSUM_ATTR: &str = "checksum_sha256";

/// The per-voxel uncertainty datasets `--uncertainty` adds to a volume file, in the
/// order the exports write them.
pub const INTERVALS: [&str; 6] = [
    "density_median",
    "density_lo",
    "density_hi",
    "density_lo95",
    "density_hi95",
    "density_std",
];

/// The `INTERVALS` datasets of the volume file at `path` that hold `len` values each
/// (none for a fit without `--uncertainty`); a dataset of another size is an error
/// naming it.
pub fn read_intervals(path: &Path, len: usize) -> Result<Vec<(&'static str, Vec<f32>)>> {
    let file = crate::io::h5::open(path)
        .map_err(|_| anyhow!("{}: not a readable HDF5 file", path.display()))?;
    let mut out = vec![];
    for name in INTERVALS {
        let Ok(ds) = file.dataset(name) else {
            continue;
        };
        let data = ds
            .read_raw::<f32>()
            .map_err(|e| anyhow!("{}: '/{name}' is not readable: {e}", path.display()))?;
        if data.len() != len {
            bail!(
                "{}: '/{name}' holds {} values, the density {len}",
                path.display(),
                data.len()
            );
        }
        out.push((name, data));
    }
    Ok(out)
}

/// "sha256:HEX" of the parts, each prefixed by its length so that no two different
/// lists of parts hash alike.
pub fn sha256_parts(parts: &[&[u8]]) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p);
    }
    let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    format!("sha256:{hex}")
}

/// Densities as little-endian float32 bytes, in the file's (z, y, x) order.
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Values as little-endian float64 bytes, in order (for checksums and keys).
pub fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl VolumeFile {
    /// SHA-256 over the densities, the shape and the physics a render uses (voxel
    /// size, dust, star) and the settings the volume was made with: a flipped bit in
    /// any of them is refused on read instead of rendering as zeros.
    pub fn checksum(&self) -> String {
        let v = &self.volume;
        let mut nums: Vec<u8> = Vec::new();
        for x in [v.nx, v.ny, v.nz] {
            nums.extend((x as u64).to_le_bytes());
        }
        let s = self.star_position;
        for x in [
            v.voxel_size,
            self.dust.kappa,
            self.dust.albedo,
            self.dust.g(),
            self.star_luminosity,
            s.x,
            s.y,
            s.z,
        ] {
            nums.extend(x.to_le_bytes());
        }
        // The other stars (a one-star file's checksum stays what it always was).
        for r in self.stars.iter().skip(1) {
            let t = r.teff.unwrap_or(f64::NAN);
            for x in [r.luminosity, r.position.x, r.position.y, r.position.z, t] {
                nums.extend(x.to_le_bytes());
            }
        }
        sha256_parts(&[
            &f32_bytes(&v.density),
            &nums,
            self.length_unit.as_bytes(),
            self.provenance.optimizer_settings.as_bytes(),
        ])
    }

    fn verify(&self, stored: &str) -> Result<()> {
        if stored != self.checksum() {
            bail!(
                "checksum mismatch: the densities, the dust, the star or the settings are \
                 not what nebula3d wrote (the file is damaged or was edited); \
                 write it again from its run"
            );
        }
        Ok(())
    }
}

impl VolumeFile {
    /// The same volume with voxels of `voxel_size` in `unit`: every length scales by
    /// s = voxel_size / old voxel size, so kappa becomes kappa/s and the luminosity
    /// L·s² (MODEL.md: L is image units × length²), and every optical depth and
    /// every rendered pixel stays as it was. Fixes a "cube" run without refitting.
    pub fn with_length(&self, voxel_size: f64, unit: &str) -> Result<Self> {
        if !(voxel_size.is_finite() && voxel_size > 0.0) {
            bail!("the voxel size must be a positive length (got {voxel_size})");
        }
        if unit.trim().is_empty() {
            bail!("the length unit must not be empty");
        }
        let s = voxel_size / self.volume.voxel_size;
        let scale = |d: &Dust| Dust::new(d.albedo, d.g(), d.kappa / s);
        let mut out = self.clone();
        out.volume.voxel_size = voxel_size;
        out.length_unit = unit.trim().to_string();
        out.dust = scale(&self.dust)?;
        out.star_position = self.star_position * s;
        out.star_luminosity = self.star_luminosity * s * s;
        out.frame_pixel = self.frame_pixel.map(|a| a * s);
        check_luminosity(out.star_luminosity)?;
        for r in &mut out.stars {
            r.position *= s;
            r.luminosity *= s * s;
            check_luminosity(r.luminosity)?;
        }
        for b in &mut out.bands {
            b.dust = scale(&b.dust)?;
        }
        Ok(out)
    }

    /// The first (or only) illuminating star: the one the crop is centred on.
    pub fn star(&self) -> Result<Star> {
        Star::new(self.star_position, self.star_luminosity)
    }

    /// Every illuminating star, star 0 first.
    pub fn star_records(&self) -> Vec<StarRecord> {
        if self.stars.is_empty() {
            vec![StarRecord {
                position: self.star_position,
                luminosity: self.star_luminosity,
                teff: self.star_teff,
                origin: String::new(),
            }]
        } else {
            self.stars.clone()
        }
    }

    /// Every illuminating star, as the renderer takes them.
    pub fn scene_stars(&self) -> Result<Vec<Star>> {
        self.star_records().iter().map(StarRecord::star).collect()
    }

    /// Sets the stars; star 0 also becomes `star_position`, `star_luminosity` and
    /// `star_teff` (what one-star readers use). One star is stored the old way.
    pub fn set_stars(&mut self, stars: Vec<StarRecord>) -> Result<()> {
        let Some(first) = stars.first() else {
            bail!("a volume needs at least one star");
        };
        for r in &stars {
            r.star()?;
        }
        self.star_position = first.position;
        self.star_luminosity = first.luminosity;
        self.star_teff = first.teff;
        self.stars = if stars.len() > 1 { stars } else { vec![] };
        Ok(())
    }

    /// Star 0 of `/stars` and the root attributes describe one star.
    fn check_stars(&self) -> Result<()> {
        if let Some(first) = self.stars.first()
            && (first.position != self.star_position || first.luminosity != self.star_luminosity)
        {
            bail!(
                "'/stars' star 0 (position {}, luminosity {:e}) disagrees with the root \
                 attributes star_position {} and star_luminosity {:e}",
                first.position,
                first.luminosity,
                self.star_position,
                self.star_luminosity
            );
        }
        Ok(())
    }

    /// `/stars`: one row per star (datasets `position` (N, 3), `luminosity`, `teff`
    /// (NaN where unknown) and `origin`), and the root attribute `n_stars`. Written
    /// only for several stars.
    fn write_stars(&self, file: &hdf5::File) -> Result<()> {
        self.check_stars().context("internal")?;
        if self.stars.len() < 2 {
            return Ok(());
        }
        let n = self.stars.len();
        write_f64(file, "n_stars", n as f64)?;
        let g = file.create_group("stars")?;
        let pos: Vec<f64> = self
            .stars
            .iter()
            .flat_map(|r| [r.position.x, r.position.y, r.position.z])
            .collect();
        g.new_dataset_builder()
            .with_data(&ndarray::Array2::from_shape_vec((n, 3), pos)?)
            .create("position")?;
        let lum: Vec<f64> = self.stars.iter().map(|r| r.luminosity).collect();
        g.new_dataset_builder()
            .with_data(&lum)
            .create("luminosity")?;
        let teff: Vec<f64> = self
            .stars
            .iter()
            .map(|r| r.teff.unwrap_or(f64::NAN))
            .collect();
        g.new_dataset_builder().with_data(&teff).create("teff")?;
        let origin: Vec<VarLenUnicode> = self
            .stars
            .iter()
            .map(|r| vlu(&r.origin))
            .collect::<Result<_>>()?;
        g.new_dataset_builder()
            .with_data(&origin)
            .create("origin")?;
        write_str(
            &g,
            "units",
            &format!(
                "position: {0}; luminosity: {1} {0}2; teff: K",
                self.length_unit, self.image_unit
            ),
        )?;
        Ok(())
    }
}

/// Reads `/stars` where the file has it (`names`: the root's attributes).
fn read_stars(file: &hdf5::File, names: &[String]) -> Result<Vec<StarRecord>> {
    let Ok(g) = file.group("stars") else {
        if names.iter().any(|n| n == "n_stars") {
            bail!("attribute n_stars is set but the group '/stars' is missing");
        }
        return Ok(vec![]);
    };
    let f64s = |name: &str| -> Result<Vec<f64>> {
        g.dataset(name)
            .map_err(|_| anyhow!("'/stars' has no dataset '{name}'"))?
            .read_raw::<f64>()
            .map_err(|e| anyhow!("'/stars/{name}' is not numeric: {e}"))
    };
    let pos = f64s("position")?;
    let lum = f64s("luminosity")?;
    let n = lum.len();
    if n == 0 || pos.len() != 3 * n {
        bail!(
            "'/stars' holds {n} luminosities and {} position numbers (expected 3 per star)",
            pos.len()
        );
    }
    let teff = f64s("teff").unwrap_or_else(|_| vec![f64::NAN; n]);
    if teff.len() != n {
        bail!("'/stars/teff' holds {} values for {n} stars", teff.len());
    }
    let origin: Vec<String> = g
        .dataset("origin")
        .and_then(|d| d.read_raw::<VarLenUnicode>())
        .map(|v| v.iter().map(|s| s.as_str().to_string()).collect())
        .unwrap_or_else(|_| vec![String::new(); n]);
    let stars: Vec<StarRecord> = (0..n)
        .map(|k| {
            let r = StarRecord {
                position: DVec3::new(pos[3 * k], pos[3 * k + 1], pos[3 * k + 2]),
                luminosity: lum[k],
                teff: Some(teff[k]).filter(|t| t.is_finite() && *t > 0.0),
                origin: origin.get(k).cloned().unwrap_or_default(),
            };
            r.star().with_context(|| format!("'/stars' star {k}"))?;
            Ok(r)
        })
        .collect::<Result<_>>()?;
    Ok(if stars.len() > 1 { stars } else { vec![] })
}
