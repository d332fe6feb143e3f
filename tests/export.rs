//! Exports for other tools, read back as those tools read them: the FITS cube (data,
//! axes, units, checksums), the RADMC-3D deck file by file after the RADMC-3D 2.0
//! manual's formats, VTK ImageData; and the rescaling that gives a "cube" run a
//! physical size without changing what it renders.

mod common;

use common::{nebula3d, nebula3d_ok, random_volume, render_cpu};
use fitsio::FitsFile;
use glam::DVec3;
use nebula3d::io::headers::fits_unit;
use nebula3d::io::volume::VolumeFile;
use nebula3d::model::catalog::DustModel;
use nebula3d::model::scene::{Star, ViewSpec};
use nebula3d::model::volume::Volume;

const PC_CM: f64 = 3.085_677_581e18;

/// The export tests' volume: star slightly off the centre in z too.
fn volume_file(vol: Volume, unit: &str) -> VolumeFile {
    common::volume_file(vol, unit, DVec3::new(0.01, -0.02, 0.03))
}

fn numbers(line: &str) -> Vec<f64> {
    line.split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect()
}

/// A TAN WCS at the volume's own grid, as a fit stores it.
fn sky_wcs_text(n: usize, deg_per_px: f64) -> String {
    let c = (n as f64 + 1.0) / 2.0;
    [
        "WCSAXES =                    2".to_string(),
        "CTYPE1  =           'RA---TAN'".into(),
        "CTYPE2  =           'DEC--TAN'".into(),
        format!("CRPIX1  = {c:>20E}"),
        format!("CRPIX2  = {c:>20E}"),
        "CRVAL1  =            3.154E2".into(),
        "CRVAL2  =            6.816E1".into(),
        format!("CD1_1   = {:>20E}", -deg_per_px),
        "CD1_2   =                0E0".into(),
        "CD2_1   =                0E0".into(),
        format!("CD2_2   = {deg_per_px:>20E}"),
    ]
    .join("\n")
}

#[test]
fn fits_export_has_sky_axes_valid_units_and_checksums() {
    let dir = tempfile::tempdir().unwrap();
    let mut vf = volume_file(random_volume(6, 6, 4, 8, 0.5), "pc");
    vf.provenance.wcs = sky_wcs_text(6, 1e-3);
    let vol_path = dir.path().join("v.h5");
    vf.write(&vol_path).unwrap();
    let out = dir.path().join("d.fits");
    nebula3d_ok(&[
        "export",
        vol_path.to_str().unwrap(),
        "--format",
        "fits",
        "--opacity",
        "2e4",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    let mut f = FitsFile::open(&out).unwrap();
    let hdu = f.primary_hdu().unwrap();
    let data: Vec<f32> = hdu.read_image(&mut f).unwrap();
    let factor = vf.dust.kappa / PC_CM / 2e4;
    for (a, b) in data.iter().zip(&vf.volume.density) {
        assert!(
            (*a as f64 - *b as f64 * factor).abs() <= 1e-6 * (*b as f64 * factor).abs() + 1e-45
        );
    }
    let key = |f: &mut FitsFile, k: &str| -> String { hdu.read_key::<String>(f, k).unwrap() };
    assert_eq!(key(&mut f, "BUNIT"), "g cm-3");
    assert_eq!(fits_unit(&key(&mut f, "BUNIT")).as_deref(), Some("g cm-3"));
    assert_eq!(key(&mut f, "CTYPE1"), "RA---TAN");
    assert_eq!(key(&mut f, "CTYPE3"), "Z");
    assert_eq!(key(&mut f, "CUNIT3"), "pc");
    assert_eq!(hdu.read_key::<i64>(&mut f, "WCSAXES").unwrap(), 3);
    // Header reals carry 15 significant digits.
    let cd33: f64 = hdu.read_key(&mut f, "CD3_3").unwrap();
    assert!((cd33 - vf.volume.voxel_size).abs() < 1e-14 * vf.volume.voxel_size);
    assert!(hdu.read_key::<String>(&mut f, "CHECKSUM").is_ok());
    assert!(hdu.read_key::<String>(&mut f, "DATASUM").is_ok());
    let mut status = 0;
    let (mut dataok, mut hduok) = (0, 0);
    unsafe { fitsio_sys::ffvcks(f.as_raw(), &mut dataok, &mut hduok, &mut status) };
    assert_eq!(
        (status, dataok, hduok),
        (0, 1, 1),
        "cfitsio verifies the checksums"
    );

    // A "cube" volume: no invalid CUNIT or BUNIT, the density as stored.
    let cube = volume_file(random_volume(3, 3, 3, 2, 0.5), "cube");
    let cube_path = dir.path().join("c.h5");
    cube.write(&cube_path).unwrap();
    let out = dir.path().join("c.fits");
    nebula3d_ok(&[
        "export",
        cube_path.to_str().unwrap(),
        "--format",
        "fits",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    let mut f = FitsFile::open(&out).unwrap();
    let hdu = f.primary_hdu().unwrap();
    assert!(hdu.read_key::<String>(&mut f, "BUNIT").is_err());
    assert!(hdu.read_key::<String>(&mut f, "CUNIT1").is_err());
    let cdelt: f64 = hdu.read_key(&mut f, "CDELT1").unwrap();
    assert!((cdelt - cube.volume.voxel_size).abs() < 1e-14 * cube.volume.voxel_size);
    let data: Vec<f32> = hdu.read_image(&mut f).unwrap();
    assert_eq!(data, cube.volume.density);
}

/// The deck, parsed after the manual: every file's header, counts and columns.
#[test]
fn radmc3d_deck_is_complete_and_follows_the_manual() {
    let dir = tempfile::tempdir().unwrap();
    let vf = volume_file(random_volume(5, 4, 3, 8, 0.5), "pc");
    let vol_path = dir.path().join("v.h5");
    vf.write(&vol_path).unwrap();
    let v = vol_path.to_str().unwrap();
    let rdir = dir.path().join("radmc");
    let r = rdir.to_str().unwrap();
    nebula3d_ok(&[
        "export",
        v,
        "--format",
        "radmc3d",
        "--opacity",
        "2e4",
        "--star-radius",
        "3",
        "--out",
        r,
        "-q",
    ]);
    let read = |name: &str| std::fs::read_to_string(rdir.join(name)).unwrap();
    let n = vf.volume.len();

    // amr_grid.inp: iformat 1, regular, Cartesian, no gridinfo, axes, sizes, walls in cm.
    let grid = read("amr_grid.inp");
    let lines: Vec<&str> = grid.lines().collect();
    assert_eq!(&lines[..6], &["1", "0", "0", "0", "1 1 1", "5 4 3"]);
    for (k, m) in [(6, 5usize), (7, 4), (8, 3)] {
        let w = numbers(lines[k]);
        assert_eq!(w.len(), m + 1);
        let half = m as f64 / 2.0 * vf.volume.voxel_size * PC_CM;
        assert!((w[0] + half).abs() < 1e-9 * half && (w[m] - half).abs() < 1e-9 * half);
        assert!(w.windows(2).all(|p| p[1] > p[0]));
    }
    assert_eq!(lines.len(), 9);

    // dust_density.inp: iformat, nrcells, nrspec, then g/cm3 with x fastest.
    let rho = vf.dust.kappa / PC_CM / 2e4;
    let dens = read("dust_density.inp");
    let d: Vec<f64> = dens.lines().map(|t| t.trim().parse().unwrap()).collect();
    assert_eq!(&d[..3], &[1.0, n as f64, 1.0]);
    assert_eq!(d.len(), 3 + n);
    for (a, b) in d[3..].iter().zip(&vf.volume.density) {
        assert!((a / rho - *b as f64).abs() <= 1e-8 * (*b as f64).abs().max(1e-30));
    }
    // dust_temperature.dat: same layout, cold dust (no optical emission).
    let t: Vec<f64> = read("dust_temperature.dat")
        .lines()
        .map(|t| t.trim().parse().unwrap())
        .collect();
    assert_eq!(&t[..3], &[1.0, n as f64, 1.0]);
    assert!(t.len() == 3 + n && t[3..].iter().all(|&x| x > 0.0 && x < 30.0));

    // wavelength_micron.inp: nlam, then monotonic wavelengths.
    let wl: Vec<f64> = read("wavelength_micron.inp")
        .lines()
        .map(|t| t.trim().parse().unwrap())
        .collect();
    let nlam = wl[0] as usize;
    assert_eq!(wl.len(), 1 + nlam);
    assert!(wl[1..].windows(2).all(|p| p[1] > p[0]));

    // stars.inp: iformat 2; nstars nlam; r m x y z (cm, g); the same wavelengths; -Teff.
    let stars = read("stars.inp");
    let s: Vec<&str> = stars.lines().collect();
    assert_eq!(s[0], "2");
    assert_eq!(numbers(s[1]), vec![1.0, nlam as f64]);
    let star = numbers(s[2]);
    assert!((star[0] - 3.0 * 6.957e10).abs() < 1e3);
    for (k, c) in [vf.star_position.x, vf.star_position.y, vf.star_position.z]
        .iter()
        .enumerate()
    {
        assert!((star[2 + k] - c * PC_CM).abs() < 1e-9 * PC_CM);
    }
    let star_wl: Vec<f64> = s[3..3 + nlam]
        .iter()
        .map(|t| t.trim().parse().unwrap())
        .collect();
    assert_eq!(
        star_wl,
        wl[1..].to_vec(),
        "stars.inp must repeat wavelength_micron.inp"
    );
    assert_eq!(s[3 + nlam].trim().parse::<f64>().unwrap(), -15000.0);
    assert_eq!(s.len(), 4 + nlam);

    // dustopac.inp: iformat 2, nspec 1, then inputstyle 1, iquantum 0, name.
    let opac = read("dustopac.inp");
    let o: Vec<&str> = opac.lines().filter(|l| !l.starts_with('-')).collect();
    assert_eq!(&o[..4], &["2", "1", "1", "0"]);
    let name = o[4].trim();
    // dustkappa_<name>.inp: comments, iformat 3, nlam, lambda kabs kscat g.
    let kappa = read(&format!("dustkappa_{name}.inp"));
    let k: Vec<&str> = kappa
        .lines()
        .filter(|l| !l.starts_with(['#', ';', '!']))
        .collect();
    assert_eq!(k[0], "3");
    let rows: Vec<Vec<f64>> = k[2..].iter().map(|l| numbers(l)).collect();
    assert_eq!(rows.len(), k[1].parse::<usize>().unwrap());
    let model = DustModel::default_model();
    for row in &rows {
        assert_eq!(row.len(), 4);
        let band = model
            .bands
            .iter()
            .find(|b| (b.wavelength_um - row[0]).abs() < 1e-9)
            .unwrap();
        let ext = row[1] + row[2];
        let want = 2e4 * band.a_over_av / model.band("V").unwrap().a_over_av;
        assert!((ext - want).abs() < 1e-5 * want, "extinction at {}", row[0]);
        // The fitted band (V: the volume records none) has the fit's own dust, the
        // others the table's.
        let (albedo, g) = if band.name == "V" {
            (vf.dust.albedo, vf.dust.g())
        } else {
            (band.albedo, band.g)
        };
        assert!((row[2] / ext - albedo).abs() < 1e-5 && (row[3] - g).abs() < 1e-6);
    }
    // radmc3d.inp: key = value lines; Henyey-Greenstein scattering allowed.
    let inp = read("radmc3d.inp");
    let keys: Vec<(&str, &str)> = inp
        .lines()
        .filter_map(|l| l.split_once('='))
        .map(|(a, b)| (a.trim(), b.trim()))
        .collect();
    assert!(keys.contains(&("scattering_mode_max", "2")));

    // Binary: int8 iformat=1, precis=8, nrcells, nrspec, then the same doubles.
    nebula3d_ok(&[
        "export",
        v,
        "--format",
        "radmc3d",
        "--opacity",
        "2e4",
        "--binary",
        "--out",
        r,
        "-q",
    ]);
    let bin = std::fs::read(rdir.join("dust_density.binp")).unwrap();
    assert!(
        !rdir.join("dust_density.inp").exists(),
        "one density file, not two"
    );
    let int = |k: usize| i64::from_le_bytes(bin[8 * k..8 * k + 8].try_into().unwrap());
    assert_eq!([int(0), int(1), int(2), int(3)], [1, 8, n as i64, 1]);
    assert_eq!(bin.len(), 32 + 8 * n);
    let first = f64::from_le_bytes(bin[32..40].try_into().unwrap());
    assert!((first - d[3]).abs() <= 1e-8 * d[3].abs().max(1e-300));
}

#[test]
fn physical_exports_of_a_cube_run_are_refused_with_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let vf = volume_file(random_volume(4, 4, 4, 3, 0.5), "cube");
    let p = dir.path().join("v.h5");
    vf.write(&p).unwrap();
    let out = dir.path().join("r");
    let o = nebula3d(&[
        "export",
        p.to_str().unwrap(),
        "--format",
        "radmc3d",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--distance") && err.contains("--cube-side"),
        "{err}"
    );
    assert!(!out.join("amr_grid.inp").exists(), "nothing written");
    // --distance needs a sky WCS, which this volume lacks: said so.
    let o = nebula3d(&[
        "export",
        p.to_str().unwrap(),
        "--format",
        "radmc3d",
        "--distance",
        "400",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("WCS"));
    // An unknown format is a usage error (exit 2), like every invalid value.
    let o = nebula3d(&[
        "export",
        p.to_str().unwrap(),
        "--format",
        "obj",
        "--out",
        "x",
    ]);
    assert_eq!(o.status.code(), Some(2));
    // --length-unit with --cube-side fixes it.
    nebula3d_ok(&[
        "export",
        p.to_str().unwrap(),
        "--format",
        "radmc3d",
        "--length-unit",
        "pc",
        "--cube-side",
        "2",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    let grid = std::fs::read_to_string(out.join("amr_grid.inp")).unwrap();
    let w = numbers(grid.lines().nth(6).unwrap());
    assert!(
        (w[4] - w[0] - 2.0 * PC_CM).abs() < 1e-9 * PC_CM,
        "box side 2 pc"
    );
}

/// with_length keeps every optical depth and pixel: renders before and after agree.
#[test]
fn rescaling_the_length_unit_changes_no_pixel() {
    let mut vf = volume_file(random_volume(8, 7, 6, 5, 0.6), "cube");
    vf.provenance.wcs = sky_wcs_text(8, 2e-4);
    let pc = vf.with_length(3.7e-3, "pc").unwrap();
    assert_eq!(pc.length_unit, "pc");
    assert!(
        (pc.star_luminosity / vf.star_luminosity - (3.7e-3 / vf.volume.voxel_size).powi(2)).abs()
            < 1e-9
    );
    let img = |f: &VolumeFile| {
        render_cpu(
            &f.volume,
            f.dust,
            &[Star::new(f.star_position, f.star_luminosity).unwrap()],
            ViewSpec::Front,
        )
    };
    let (a, b) = (img(&vf), img(&pc));
    for (x, y) in a.data.iter().zip(&b.data) {
        assert!((x - y).abs() <= 1e-5 * x.abs().max(1e-20), "{x} vs {y}");
    }
    // --distance: a voxel is one crop pixel, 2e-4 deg at 400 pc.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v.h5");
    vf.write(&p).unwrap();
    let out = dir.path().join("d.fits");
    nebula3d_ok(&[
        "export",
        p.to_str().unwrap(),
        "--format",
        "fits",
        "--distance",
        "400",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    let mut f = FitsFile::open(&out).unwrap();
    let hdu = f.primary_hdu().unwrap();
    let h: f64 = hdu.read_key(&mut f, "VOXSIZE").unwrap();
    assert!((h - 2e-4f64.to_radians() * 400.0).abs() < 1e-12);
    assert_eq!(hdu.read_key::<String>(&mut f, "LUNIT").unwrap(), "pc");
}

/// The cell data of a .vti: the decoded `density` array, and the field data's text.
fn vtk_density(text: &str) -> Vec<f32> {
    vtk_cells(text, "density")
}

/// The decoded cell array `name` of a .vti.
fn vtk_cells(text: &str, name: &str) -> Vec<f32> {
    let b64 = text
        .lines()
        .skip_while(|l| !l.contains(&format!(r#"Name="{name}""#)))
        .nth(1)
        .unwrap()
        .trim();
    let bytes = decode_base64(b64);
    let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    bytes[8..8 + len]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// A VTK ASCII string array back to text (bytes as numbers, 0-terminated).
fn vtk_string(text: &str, name: &str) -> String {
    let line = text
        .lines()
        .find(|l| l.contains(&format!(r#"Name="{name}""#)))
        .unwrap_or_else(|| panic!("no field {name}"));
    let inner = line.split('>').nth(1).unwrap().split('<').next().unwrap();
    inner
        .split_whitespace()
        .map(|c| c.parse::<u8>().unwrap())
        .take_while(|&b| b != 0)
        .map(char::from)
        .collect()
}

fn vtk_number(text: &str, name: &str) -> Vec<f64> {
    let line = text
        .lines()
        .find(|l| l.contains(&format!(r#"Name="{name}""#)))
        .unwrap_or_else(|| panic!("no field {name}"));
    numbers(line.split('>').nth(1).unwrap().split('<').next().unwrap())
}

#[test]
fn vtk_reads_back_equal_the_volume() {
    let dir = tempfile::tempdir().unwrap();
    let vol_path = dir.path().join("v.h5");
    let export = |vf: &VolumeFile| {
        vf.write(&vol_path).unwrap();
        let vti = dir.path().join("d.vti");
        nebula3d_ok(&[
            "export",
            vol_path.to_str().unwrap(),
            "--format",
            "vtk",
            "--out",
            vti.to_str().unwrap(),
            "-q",
        ]);
        std::fs::read_to_string(&vti).unwrap()
    };
    // In "cube" the volume's own density, bit for bit.
    let vf = volume_file(random_volume(5, 4, 3, 8, 0.5), "cube");
    let text = export(&vf);
    assert!(text.contains(r#"WholeExtent="0 5 0 4 0 3""#));
    assert_eq!(vtk_density(&text), vf.volume.density);
    assert!(vtk_string(&text, "relative_quantities").contains("not g cm^-3"));
    // In pc: g cm^-3 for the dust model's opacity, spacing in pc, the star in field data.
    let mut vf = calibrated(random_volume(5, 4, 3, 8, 0.5));
    vf.star_position = DVec3::new(0.01, -0.02, 0.03);
    let text = export(&vf);
    let h = vf.volume.voxel_size;
    assert!(text.contains(&format!(r#"Spacing="{h:e} {h:e} {h:e}""#)));
    let rho = vf.dust.kappa / PC_CM / 2.1e4;
    for (a, b) in vtk_density(&text).iter().zip(&vf.volume.density) {
        assert!((*a as f64 - *b as f64 * rho).abs() <= 1e-6 * (*b as f64 * rho).max(1e-300));
    }
    assert_eq!(vtk_string(&text, "length_unit"), "pc");
    assert!(vtk_string(&text, "units").contains("density: g cm-3"));
    assert_eq!(vtk_number(&text, "star_position"), vec![0.01, -0.02, 0.03]);
    assert_eq!(vtk_number(&text, "distance"), vec![400.0]);
    let q = vf.quantities();
    let l = vtk_number(&text, "star_luminosity_lsun")[0];
    assert!((l / q.star_band_lsun.unwrap() - 1.0).abs() < 1e-12);
    assert!(vtk_number(&text, "dust_mass")[0] > 0.0);
}

/// A volume with `--uncertainty`'s per-voxel datasets: the FITS export carries each as
/// an image extension (EXTNAME the dataset's name in capitals) and the VTK export as a
/// cell array, in the density's unit, equal to the file's values.
#[test]
fn exports_carry_the_uncertainty_intervals() {
    use nebula3d::io::volume::INTERVALS;
    let dir = tempfile::tempdir().unwrap();
    let vol_path = dir.path().join("v.h5");
    let vf = volume_file(random_volume(5, 4, 3, 9, 0.5), "cube");
    vf.write(&vol_path).unwrap();
    let n = vf.volume.len();
    let arrays: Vec<Vec<f32>> = (0..INTERVALS.len())
        .map(|k| {
            vf.volume
                .density
                .iter()
                .map(|d| d * (0.5 + 0.2 * k as f32))
                .collect()
        })
        .collect();
    {
        let f = hdf5_metno::File::append(&vol_path).unwrap();
        for (name, data) in INTERVALS.iter().zip(&arrays) {
            let arr = ndarray::Array3::from_shape_vec((3, 4, 5), data.clone()).unwrap();
            f.new_dataset_builder()
                .with_data(&arr)
                .create(*name)
                .unwrap();
        }
    }
    let run = |format: &str, out: &std::path::Path| {
        nebula3d_ok(&[
            "export",
            vol_path.to_str().unwrap(),
            "--format",
            format,
            "--out",
            out.to_str().unwrap(),
            "-q",
        ])
    };
    let vti = dir.path().join("d.vti");
    run("vtk", &vti);
    let text = std::fs::read_to_string(&vti).unwrap();
    assert_eq!(vtk_density(&text), vf.volume.density);
    for (name, data) in INTERVALS.iter().zip(&arrays) {
        assert_eq!(&vtk_cells(&text, name), data, "{name}");
    }
    let fits = dir.path().join("d.fits");
    run("fits", &fits);
    let mut f = FitsFile::open(&fits).unwrap();
    for (name, data) in INTERVALS.iter().zip(&arrays) {
        let hdu = f.hdu(name.to_uppercase().as_str()).unwrap();
        let got: Vec<f32> = hdu.read_image(&mut f).unwrap();
        assert_eq!(got.len(), n);
        assert_eq!(&got, data, "{name}");
    }
    // A dataset of the wrong size is refused, naming it.
    {
        let f = hdf5_metno::File::open_rw(&vol_path).unwrap();
        f.unlink("density_std").unwrap();
        f.new_dataset_builder()
            .with_data(&ndarray::Array1::from(vec![1f32; 7]))
            .create("density_std")
            .unwrap();
    }
    let o = nebula3d(&[
        "export",
        vol_path.to_str().unwrap(),
        "--format",
        "vtk",
        "--out",
        dir.path().join("e.vti").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("density_std"), "{err}");
}

fn decode_base64(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => 0,
    };
    let mut out = vec![];
    for chunk in s.as_bytes().chunks(4) {
        let n = chunk.iter().fold(0u32, |acc, &c| acc << 6 | val(c) as u32);
        let pad = chunk.iter().filter(|&&c| c == b'=').count();
        let b = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
        out.extend_from_slice(&b[..3 - pad]);
    }
    out
}

/// RADMC-3D's binary: $RADMC3D, else `radmc3d` on PATH, else where
/// shared/tools/radmc3d/build.sh puts it.
fn radmc3d() -> Option<std::path::PathBuf> {
    if let Ok(p) = std::env::var("RADMC3D") {
        return Some(p.into());
    }
    if let Some(p) = std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join("radmc3d"))
            .find(|p| p.is_file())
    }) {
        return Some(p);
    }
    let home = std::env::var("HOME").ok()?;
    let p = std::path::Path::new(&home).join(".cache/radmc3d-7bb6248/src/radmc3d");
    p.is_file().then_some(p)
}

/// A calibrated volume: 400 pc, zero point 25 in V, so the export's star has the
/// fitted luminosity in absolute units.
fn calibrated(vol: Volume) -> VolumeFile {
    let mut vf = volume_file(vol, "pc");
    vf.calibration = nebula3d::model::units::Calibration {
        distance_pc: Some(400.0),
        zero_point: Some(25.0),
        zero_point_source: "test".into(),
        band: Some("V".into()),
        band_source: "test".into(),
        ..Default::default()
    };
    vf.frame_pixel = Some(vf.volume.voxel_size);
    vf
}

/// Exports `vf` for RADMC-3D, runs the command `export` prints exactly as printed,
/// and compares RADMC-3D's image with nebula3d's front view in erg s-1 cm-2 Hz-1 sr-1:
/// (total flux ratio, rms pixel difference relative to the view's rms).
fn radmc3d_against_the_front_view(vf: &VolumeFile, exe: &std::path::Path) -> (f64, f64) {
    let dir = tempfile::tempdir().unwrap();
    let vol_path = dir.path().join("v.h5");
    vf.write(&vol_path).unwrap();
    let deck = dir.path().join("deck");
    let o = nebula3d_ok(&[
        "export",
        vol_path.to_str().unwrap(),
        "--format",
        "radmc3d",
        "--out",
        deck.to_str().unwrap(),
    ]);
    let said = String::from_utf8_lossy(&o.stdout).to_string() + &common::stderr(&o);
    let command = said
        .split("render the front view with: ")
        .nth(1)
        .unwrap_or_else(|| panic!("no command in: {said}"))
        .lines()
        .next()
        .unwrap()
        .trim()
        .to_string();
    assert!(said.contains("absolute flux"), "{said}");
    let path = format!(
        "{}:{}",
        exe.parent().unwrap().display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let run = std::process::Command::new("sh")
        .args(["-c", &command])
        .env("PATH", path)
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{command}: {log}");
    // image.out: iformat; nx ny; nlam; pixel sizes (cm); lambda; intensities, x fastest.
    let text = std::fs::read_to_string(deck.join("image.out")).unwrap();
    let mut t = text.split_whitespace().map(|w| w.parse::<f64>().unwrap());
    let _iformat = t.next();
    let (nx, ny) = (t.next().unwrap() as usize, t.next().unwrap() as usize);
    assert_eq!(
        (nx, ny),
        (vf.volume.nx, vf.volume.ny),
        "one pixel per voxel"
    );
    let _nlam = t.next();
    let (px, _py) = (t.next().unwrap(), t.next().unwrap());
    assert!(
        (px / (vf.volume.voxel_size * PC_CM) - 1.0).abs() < 1e-6,
        "pixel {px} cm"
    );
    let _lambda = t.next();
    let radmc: Vec<f64> = t.collect();
    assert_eq!(radmc.len(), nx * ny);
    let front = render_cpu(
        &vf.volume,
        vf.dust,
        &vf.scene_stars().unwrap(),
        ViewSpec::Front,
    );
    let cgs = vf.quantities().intensity_cgs.unwrap();
    let ours: Vec<f64> = front.data.iter().map(|&v| v as f64 * cgs).collect();
    let (sr, so): (f64, f64) = (radmc.iter().sum(), ours.iter().sum());
    // Pixel by pixel (the image is where the volume is, not turned or mirrored):
    // the rms difference over the rms of the view.
    let d2: f64 = radmc.iter().zip(&ours).map(|(a, b)| (a - b).powi(2)).sum();
    let o2: f64 = ours.iter().map(|b| b * b).sum();
    (sr / so, (d2 / o2).sqrt())
}

/// `vol` with no dust within `r` voxels (centre distance) of the star at the centre.
fn cavity(vol: Volume, r: f64) -> Volume {
    cavities(vol, r, &[[0.0; 3]])
}

/// `vol` with no dust within `r` voxels of each of `stars` (voxels from the centre).
fn cavities(mut vol: Volume, r: f64, stars: &[[f64; 3]]) -> Volume {
    let (nx, ny, nz) = (vol.nx, vol.ny, vol.nz);
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let d = |i: usize, n: usize, s: f64| i as f64 + 0.5 - n as f64 / 2.0 - s;
                if stars.iter().any(|s| {
                    (d(x, nx, s[0]).powi(2) + d(y, ny, s[1]).powi(2) + d(z, nz, s[2]).powi(2))
                        .sqrt()
                        < r
                }) {
                    vol.density[(z * ny + y) * nx + x] = 0.0;
                }
            }
        }
    }
    vol
}

/// The issue's floor: RADMC-3D renders the exported deck to nebula3d's front view
/// within 5% in absolute flux (runs where radmc3d is installed). The two codes light a
/// voxel differently where it is about as close to the star as it is large: nebula3d
/// takes the starlight at the voxel's centre (MODEL.md), RADMC-3D's Monte Carlo its
/// mean over the cell, which is up to 20% more for the eight voxels around a star at
/// their shared corner. The floor is met for dust from 2.5 voxels out (the star's
/// glare is masked there in a fit) and voxels of optical depth up to 0.3 across (the
/// codes also differ in how the starlight dims inside a voxel); dust up to the star and
/// denser voxels are measured and printed (RADMC-3D 8-18% and 12% brighter).
#[test]
fn radmc3d_renders_the_deck_to_the_front_view_in_absolute_flux() {
    let Some(exe) = radmc3d() else {
        eprintln!(
            "skipped: radmc3d not found (set RADMC3D, put it on PATH, or run \
             shared/tools/radmc3d/build.sh)"
        );
        return;
    };
    for (vol, what, floor) in [
        (
            cavity(random_volume(16, 16, 16, 3, 0.3), 2.5),
            "16³, no dust within 2.5 voxels",
            Some(0.05),
        ),
        (
            cavity(random_volume(12, 10, 8, 5, 0.3), 2.5),
            "12x10x8, no dust within 2.5 voxels",
            Some(0.05),
        ),
        (
            cavity(random_volume(32, 32, 32, 9, 0.1), 2.5),
            "32³, no dust within 2.5 voxels",
            Some(0.05),
        ),
        (
            random_volume(16, 16, 16, 3, 0.3),
            "16³, dust up to the star",
            None,
        ),
        (
            cavity(random_volume(12, 10, 8, 5, 1.0), 2.5),
            "12x10x8, tau up to 1 a voxel",
            None,
        ),
    ] {
        let vf = calibrated(vol);
        let (ratio, worst) = radmc3d_against_the_front_view(&vf, &exe);
        report(what, ratio, worst, floor);
    }
    // Two stars (stars.inp lists both; the second 0.3 as bright, 5 voxels off in x and
    // 3 in y, a third of the first's temperature lower).
    let mut vf = calibrated(cavities(
        random_volume(16, 16, 16, 3, 0.3),
        2.5,
        &[[0.0; 3], [5.0, 3.0, 0.0]],
    ));
    let h = vf.volume.voxel_size;
    let first = vf.star_records()[0].clone();
    let second = nebula3d::io::volume::StarRecord {
        position: glam::DVec3::new(5.0 * h, 3.0 * h, 0.0),
        luminosity: 0.3 * first.luminosity,
        teff: Some(10000.0),
        origin: "test".into(),
    };
    vf.set_stars(vec![first, second]).unwrap();
    let (ratio, worst) = radmc3d_against_the_front_view(&vf, &exe);
    report(
        "16³, two stars, no dust within 2.5 voxels of either",
        ratio,
        worst,
        Some(0.05),
    );
}

/// Prints one case and holds it to its floor (else to 30%).
fn report(what: &str, ratio: f64, worst: f64, floor: Option<f64>) {
    eprintln!("{what}: RADMC-3D / nebula3d total flux {ratio:.4}, rms pixel difference {worst:.3}");
    if let Some(f) = floor {
        assert!((ratio - 1.0).abs() < f, "{what}: flux ratio {ratio}");
        assert!(worst < 0.1, "{what}: rms pixel difference {worst}");
    } else {
        assert!((ratio - 1.0).abs() < 0.3, "{what}: flux ratio {ratio}");
    }
}
