//! The HDF5 volume file: exact round trips, the MODEL.md layout as outside tools see
//! it, and clear refusals of broken files.

mod common;

use common::random_volume;
use glam::DVec3;
use hdf5_metno as hdf5;
use nebula3d::io::volume::{BandDust, Provenance, VolumeFile};
use nebula3d::model::dust::Dust;
use nebula3d::model::units::Calibration;
use std::path::Path;

fn sample() -> VolumeFile {
    VolumeFile {
        volume: random_volume(7, 5, 3, 11, 0.4),
        length_unit: "pc".into(),
        dust: Dust::new(0.55, -0.3, 2.5).unwrap(),
        star_position: DVec3::new(0.1, -0.2, 0.05),
        star_luminosity: 3.5e3,
        image_unit: "MJy/sr".into(),
        star_teff: Some(18600.0),
        provenance: Provenance {
            program_version: "nebula3d test".into(),
            input_file: "frame.fits".into(),
            input_checksum: "sha256:abc".into(),
            wcs: "CTYPE1  = 'RA---TAN'\nCRPIX1  = 4.0".into(),
            optimizer_settings: "{\"preset\":\"fast\"}".into(),
            final_error: 0.25,
            date: "2026-01-02T03:04:05".into(),
            input_as_given: "frame.fits".into(),
            object: "NGC 7023".into(),
            star_sky: Some([315.40383, 68.16328]),
            star_sky_frame: "ICRS".into(),
        },
        bands: vec![BandDust {
            name: "B".into(),
            dust: Dust::new(0.653, 0.565, 1.31).unwrap(),
        }],
        calibration: Calibration {
            distance_pc: Some(357.0),
            zero_point: Some(25.0),
            zero_point_source: "the header's PHOTZP".into(),
            band: Some("V".into()),
            band_source: "--band".into(),
            opacity_cm2_per_g: 2.1e4,
            opacity_source: "test".into(),
            luminosity_guess: false,
        },
        frame_pixel: Some(0.5),
        stars: vec![],
    }
}

#[test]
fn round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.h5");
    let vf = sample();
    vf.write(&path).unwrap();
    assert_eq!(VolumeFile::read(&path).unwrap(), vf);
    // Nothing but the file itself is left in the folder.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn layout_is_what_model_md_promises() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.h5");
    let vf = sample();
    vf.write(&path).unwrap();
    let f = hdf5::File::open(&path).unwrap();
    let ds = f.dataset("density").unwrap();
    assert_eq!(ds.shape(), vec![3, 5, 7]); // (nz, ny, nx)
    assert_eq!(ds.dtype().unwrap().size(), 4);
    assert!(ds.chunk().is_some(), "not chunked");
    let filters = ds.filters();
    let shuffle = filters
        .iter()
        .position(|x| matches!(x, hdf5::filters::Filter::Shuffle));
    let deflate = filters
        .iter()
        .position(|x| matches!(x, hdf5::filters::Filter::Deflate(_)));
    assert!(
        shuffle.is_some() && deflate.is_some() && shuffle < deflate,
        "{filters:?}"
    );
    // C order: element [z][y][x] is density[(z*ny + y)*nx + x].
    let raw: Vec<f32> = ds.read_raw().unwrap();
    assert_eq!(raw, vf.volume.density);
    for name in [
        "voxel_size",
        "length_unit",
        "kappa",
        "albedo",
        "g",
        "star_position",
        "star_luminosity",
        "axis_order",
        "view_axis",
        "program_version",
        "input_file",
        "input_checksum",
        "wcs",
        "optimizer_settings",
        "final_error",
    ] {
        assert!(f.attr(name).is_ok(), "attribute {name} missing");
    }
    let star: Vec<f64> = f.attr("star_position").unwrap().read_raw().unwrap();
    assert_eq!(star, vec![0.1, -0.2, 0.05]);
    let g: f64 = f.attr("g").unwrap().read_scalar().unwrap();
    assert_eq!(g, -0.3);
    let band = f.group("bands/B").unwrap();
    let k: f64 = band.attr("kappa").unwrap().read_scalar().unwrap();
    assert_eq!(k, 1.31);
}

fn write_broken(path: &Path, skip: &str, shape: &[usize]) {
    let f = hdf5::File::create(path).unwrap();
    let n: usize = shape.iter().product();
    f.new_dataset::<f32>()
        .shape(shape.to_vec())
        .create("density")
        .unwrap()
        .write_raw(&vec![1.0f32; n])
        .unwrap();
    let scalar = |name: &str, v: f64| {
        if name != skip {
            f.new_attr::<f64>()
                .create(name)
                .unwrap()
                .write_scalar(&v)
                .unwrap();
        }
    };
    scalar("voxel_size", 0.1);
    scalar("kappa", 1.0);
    scalar("albedo", 0.6);
    scalar("g", 0.6);
    scalar("star_luminosity", 1.0);
    if skip != "star_position" {
        f.new_attr_builder()
            .with_data(&[0.0f64, 0.0, 0.0])
            .create("star_position")
            .unwrap();
    }
    for (name, v) in [("axis_order", "z,y,x"), ("length_unit", "cube")] {
        if name != skip {
            let s: hdf5::types::VarLenUnicode = v.parse().unwrap();
            f.new_attr::<hdf5::types::VarLenUnicode>()
                .create(name)
                .unwrap()
                .write_scalar(&s)
                .unwrap();
        }
    }
}

#[test]
fn broken_files_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.h5");
    write_broken(&good, "", &[2, 3, 4]);
    let v = VolumeFile::read(&good).unwrap();
    assert_eq!((v.volume.nx, v.volume.ny, v.volume.nz), (4, 3, 2));
    for attr in [
        "kappa",
        "albedo",
        "g",
        "voxel_size",
        "star_position",
        "star_luminosity",
        "axis_order",
        "length_unit",
    ] {
        let p = dir.path().join(format!("no_{attr}.h5"));
        write_broken(&p, attr, &[2, 3, 4]);
        let e = format!("{:#}", VolumeFile::read(&p).unwrap_err());
        assert!(e.contains(attr) && e.contains("missing"), "{attr}: {e}");
        assert!(
            e.contains(&p.display().to_string()),
            "error does not name the file: {e}"
        );
    }
    let flat = dir.path().join("flat.h5");
    write_broken(&flat, "", &[3, 4]);
    let e = format!("{:#}", VolumeFile::read(&flat).unwrap_err());
    assert!(e.contains("2 dimensions"), "{e}");
    let text = dir.path().join("text.h5");
    std::fs::write(&text, "not hdf5").unwrap();
    let e = format!("{:#}", VolumeFile::read(&text).unwrap_err());
    assert!(e.contains("not a readable HDF5 file"), "{e}");
    let e = format!(
        "{:#}",
        VolumeFile::read(&dir.path().join("absent.h5")).unwrap_err()
    );
    assert!(e.contains("no such file"), "{e}");
}

#[test]
fn unphysical_values_in_a_file_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut vf = sample();
    vf.volume.density[3] = -1.0;
    let e = format!(
        "{:#}",
        vf.write(&dir.path().join("x.h5"))
            .and_then(|_| VolumeFile::read(&dir.path().join("x.h5")))
            .unwrap_err()
    );
    assert!(e.contains("densities must be finite and >= 0"), "{e}");
    let p = dir.path().join("g.h5");
    write_broken(&p, "g", &[1, 1, 1]);
    hdf5::File::append(&p)
        .unwrap()
        .new_attr::<f64>()
        .create("g")
        .unwrap()
        .write_scalar(&1.0f64)
        .unwrap();
    let e = format!("{:#}", VolumeFile::read(&p).unwrap_err());
    assert!(e.contains("outside (-1, 1)"), "{e}");
}

#[test]
fn write_into_a_missing_folder_fails_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let e = sample().write(&dir.path().join("nope/v.h5")).unwrap_err();
    assert!(format!("{e:#}").contains("does not exist"));
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// Files written by h5py with numpy byte strings (fixed-length ASCII) are read too.
#[test]
fn fixed_length_string_attributes_are_read() {
    use hdf5::types::FixedAscii;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fixed.h5");
    let vf = sample();
    vf.write(&path).unwrap();
    {
        let file = hdf5::File::open_rw(&path).unwrap();
        for (name, value) in [
            ("axis_order", "z,y,x"),
            ("length_unit", &vf.length_unit[..]),
            ("image_unit", "adu"),
        ] {
            file.delete_attr(name).unwrap();
            let v = FixedAscii::<16>::from_ascii(value.as_bytes()).unwrap();
            file.new_attr::<FixedAscii<16>>()
                .create(name)
                .unwrap()
                .write_scalar(&v)
                .unwrap();
        }
    }
    let back = VolumeFile::read(&path).unwrap();
    assert_eq!(back.length_unit, vf.length_unit);
    assert_eq!(back.image_unit, "adu");
    assert_eq!(back.volume, vf.volume);
}

/// Provenance and physical units as outside tools see them: every numeric root
/// attribute that has a unit names it in `units` (JSON), the derived quantities are
/// there with the calibration, and an uncalibrated file says what is relative.
#[test]
fn every_attribute_with_a_unit_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.h5");
    sample().write(&path).unwrap();
    let f = hdf5::File::open(&path).unwrap();
    let s = |k: &str| {
        f.attr(k)
            .unwrap()
            .read_scalar::<hdf5::types::VarLenUnicode>()
            .unwrap()
            .as_str()
            .to_string()
    };
    let units: serde_json::Value = serde_json::from_str(&s("units")).unwrap();
    let dimensionless = ["albedo", "g", "shape_xyz", "luminosity_guess"];
    for name in f.attr_names().unwrap() {
        let a = f.attr(&name).unwrap();
        let numeric = a.read_raw::<f64>().is_ok();
        if numeric && !dimensionless.contains(&name.as_str()) {
            assert!(
                units[&name].as_str().is_some_and(|u| !u.is_empty()),
                "{name} has no unit: {units}"
            );
        }
    }
    assert_eq!(units["voxel_size"], "pc");
    assert_eq!(units["star_luminosity"], "MJy/sr pc2");
    for k in [
        "voxel_size_pc",
        "star_luminosity_lsun",
        "dust_mass",
        "density_to_g_cm3",
    ] {
        assert!(f.attr(k).is_ok(), "{k}");
    }
    assert_eq!(s("date"), "2026-01-02T03:04:05");
    assert_eq!(s("object"), "NGC 7023");
    let radec = f.attr("star_radec").unwrap().read_raw::<f64>().unwrap();
    assert_eq!(radec, vec![315.40383, 68.16328]);
    drop(f);
    let mut bare = sample();
    bare.calibration = Default::default();
    bare.length_unit = "cube".into();
    bare.write(&path).unwrap();
    let f = hdf5::File::open(&path).unwrap();
    let rel = f
        .attr("relative_quantities")
        .unwrap()
        .read_scalar::<hdf5::types::VarLenUnicode>()
        .unwrap();
    assert!(
        rel.as_str().contains("not L_sun") && rel.as_str().contains("not g cm^-3"),
        "{rel}"
    );
    assert!(f.attr("dust_mass").is_err());
}
