//! Several illuminating stars in the volume file: the `/stars` record beside the
//! one-star root attributes (which older readers keep using), exact round trips,
//! refusals of edited records, renders that add the stars' light, and exports that
//! carry every star.

mod common;

use common::{nebula3d_ok, random_volume, volume_file};
use fitsio::FitsFile;
use glam::DVec3;
use hdf5_metno as hdf5;
use nebula3d::io::volume::{StarRecord, VolumeFile};
use nebula3d::model::scene::{Camera, Scene, Star, ViewSpec};
use nebula3d::render::cpu::CpuBackend;
use nebula3d::render::{Backend, Image, Precision};

fn record(x: f64, y: f64, z: f64, luminosity: f64, teff: Option<f64>, origin: &str) -> StarRecord {
    StarRecord {
        position: DVec3::new(x, y, z),
        luminosity,
        teff,
        origin: origin.into(),
    }
}

/// The tests' volume file with what a write stamps already set, so a round trip
/// compares equal.
fn stamped(vf: &mut VolumeFile) {
    vf.provenance.final_error = 0.5;
    vf.provenance.program_version = "nebula3d test".into();
    vf.provenance.date = "2026-12-16T00:00:00".into();
}

/// A 6x5x4 volume in pc lit by three stars (one without a temperature).
fn three_stars() -> VolumeFile {
    let mut vf = volume_file(random_volume(6, 5, 4, 3, 0.6), "pc", DVec3::ZERO);
    stamped(&mut vf);
    vf.set_stars(vec![
        record(
            0.0,
            0.0,
            0.0,
            2.0,
            Some(15000.0),
            "--star-pixel; luminosity given",
        ),
        record(
            0.25,
            -0.1,
            0.05,
            0.6,
            Some(9000.0),
            "catalog; luminosity fitted",
        ),
        record(
            -0.2,
            0.15,
            -0.1,
            0.3,
            None,
            "tied: 1.3 mag fainter than star 1",
        ),
    ])
    .unwrap();
    vf
}

#[test]
fn several_stars_round_trip_exactly_beside_the_one_star_attributes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.h5");
    let vf = three_stars();
    vf.write(&path).unwrap();
    let back = VolumeFile::read(&path).unwrap();
    assert_eq!(back, vf);
    assert_eq!(back.star_records().len(), 3);
    assert_eq!(back.star_records()[2].teff, None);

    // What an outside reader sees: star 0 in the old root attributes, every star
    // under /stars, one row each.
    let f = hdf5::File::open(&path).unwrap();
    let pos: Vec<f64> = f.attr("star_position").unwrap().read_raw().unwrap();
    assert_eq!(pos, vec![0.0, 0.0, 0.0]);
    assert_eq!(
        f.attr("star_luminosity")
            .unwrap()
            .read_scalar::<f64>()
            .unwrap(),
        2.0
    );
    assert_eq!(
        f.attr("n_stars").unwrap().read_scalar::<f64>().unwrap(),
        3.0
    );
    let g = f.group("stars").unwrap();
    assert_eq!(g.dataset("position").unwrap().shape(), vec![3, 3]);
    let lum: Vec<f64> = g.dataset("luminosity").unwrap().read_raw().unwrap();
    assert_eq!(lum, vec![2.0, 0.6, 0.3]);
    let teff: Vec<f64> = g.dataset("teff").unwrap().read_raw().unwrap();
    assert!(teff[2].is_nan() && teff[1] == 9000.0);
}

#[test]
fn one_star_volumes_are_written_as_before() {
    let dir = tempfile::tempdir().unwrap();
    let mut plain = volume_file(
        random_volume(4, 4, 4, 5, 0.5),
        "pc",
        DVec3::new(0.1, 0.0, 0.0),
    );
    stamped(&mut plain);
    let mut set = plain.clone();
    set.set_stars(vec![record(0.1, 0.0, 0.0, 2.0, Some(15000.0), "")])
        .unwrap();
    // One star stays in the root attributes only, with the old checksum.
    assert_eq!(set, plain);
    assert_eq!(set.checksum(), plain.checksum());
    let path = dir.path().join("v.h5");
    set.write(&path).unwrap();
    let f = hdf5::File::open(&path).unwrap();
    assert!(f.group("stars").is_err(), "a one-star file gained /stars");
    assert!(f.attr("n_stars").is_err());
    drop(f);
    // And the one-star reader view of a three-star file is its star 0.
    let vf = three_stars();
    assert_eq!(vf.star().unwrap(), Star::new(DVec3::ZERO, 2.0).unwrap());
}

#[test]
fn edited_star_records_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.h5");
    three_stars().write(&path).unwrap();
    {
        let f = hdf5::File::open_rw(&path).unwrap();
        let ds = f.group("stars").unwrap().dataset("luminosity").unwrap();
        ds.write_raw(&[2.0f64, 0.7, 0.3]).unwrap();
    }
    let e = format!("{:#}", VolumeFile::read(&path).unwrap_err());
    assert!(e.contains("checksum mismatch") && e.contains("v.h5"), "{e}");

    // Without the checksum (another tool's file), star 0 must still agree with the
    // root attributes.
    three_stars().write(&path).unwrap();
    {
        let f = hdf5::File::open_rw(&path).unwrap();
        f.delete_attr("checksum_sha256").unwrap();
        let ds = f.group("stars").unwrap().dataset("luminosity").unwrap();
        ds.write_raw(&[2.5f64, 0.6, 0.3]).unwrap();
    }
    let e = format!("{:#}", VolumeFile::read(&path).unwrap_err());
    assert!(e.contains("disagrees"), "{e}");

    // A negative luminosity is refused by name.
    three_stars().write(&path).unwrap();
    {
        let f = hdf5::File::open_rw(&path).unwrap();
        f.delete_attr("checksum_sha256").unwrap();
        let ds = f.group("stars").unwrap().dataset("luminosity").unwrap();
        ds.write_raw(&[2.0f64, -0.6, 0.3]).unwrap();
    }
    let e = format!("{:#}", VolumeFile::read(&path).unwrap_err());
    assert!(e.contains("star 1"), "{e}");
}

fn render(backend: &mut dyn Backend, vf: &VolumeFile, stars: &[Star], view: ViewSpec) -> Image {
    let scene = Scene::new(&vf.volume, vf.dust, stars).unwrap();
    let cam = Camera::new(view, &vf.volume, Some(24), Some(2)).unwrap();
    backend.render(&scene, &cam).unwrap()
}

/// Single scattering is linear in the source: the image of several stars is the sum
/// of each star's image, on the CPU and with OpenCL.
#[test]
fn several_stars_render_as_the_sum_of_each_star() {
    let vf = three_stars();
    let stars = vf.scene_stars().unwrap();
    let mut backends: Vec<Box<dyn Backend>> = vec![Box::new(CpuBackend::new())];
    if let Some(b) = common::opencl(Precision::F32) {
        backends.push(Box::new(b));
    }
    for backend in &mut backends {
        for view in [ViewSpec::Front, ViewSpec::Side] {
            let all = render(backend.as_mut(), &vf, &stars, view);
            let parts: Vec<Image> = stars
                .iter()
                .map(|s| render(backend.as_mut(), &vf, &[*s], view))
                .collect();
            let peak = all.data.iter().copied().fold(0.0f32, f32::max);
            assert!(peak > 0.0);
            for (i, v) in all.data.iter().enumerate() {
                let sum: f32 = parts.iter().map(|p| p.data[i]).sum();
                assert!(
                    (v - sum).abs() <= 2e-5 * peak,
                    "{} {view:?} pixel {i}: {v} against the sum {sum}",
                    backend.describe()
                );
            }
            // Every star adds light somewhere.
            for p in &parts {
                assert!(p.data.iter().any(|&x| x > 0.0));
            }
        }
    }
}

#[test]
fn cli_renders_and_exports_carry_every_star() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.h5");
    let vf = three_stars();
    vf.write(&path).unwrap();
    let v = path.to_str().unwrap();

    // The grayscale render of the file is the library's three-star render.
    let out = dir.path().join("front.fits");
    nebula3d_ok(&[
        "render",
        v,
        "--out",
        out.to_str().unwrap(),
        "--size",
        "24",
        "--oversample",
        "2",
        "--backend",
        "cpu",
        "-q",
    ]);
    let mut f = FitsFile::open(&out).unwrap();
    let data: Vec<f32> = f.primary_hdu().unwrap().read_image(&mut f).unwrap();
    let want = render(
        &mut CpuBackend::new(),
        &vf,
        &vf.scene_stars().unwrap(),
        ViewSpec::Front,
    );
    assert_eq!(data, want.data);

    // Colour: each star in its own colour (star 3 takes --teff).
    let png = dir.path().join("c.png");
    nebula3d_ok(&[
        "render",
        v,
        "--bands",
        "B,V,R",
        "--teff",
        "6000",
        "--size",
        "16",
        "--out",
        png.to_str().unwrap(),
        "--backend",
        "cpu",
        "-q",
    ]);
    assert!(png.is_file());

    // FITS export: NSTARS and the cards of stars 2 and 3.
    let fits = dir.path().join("v.fits");
    nebula3d_ok(&[
        "export",
        v,
        "--format",
        "fits",
        "--out",
        fits.to_str().unwrap(),
        "-q",
    ]);
    let mut f = FitsFile::open(&fits).unwrap();
    let hdu = f.primary_hdu().unwrap();
    assert_eq!(hdu.read_key::<i64>(&mut f, "NSTARS").unwrap(), 3);
    assert_eq!(hdu.read_key::<f64>(&mut f, "LSTAR3").unwrap(), 0.3);
    assert_eq!(hdu.read_key::<f64>(&mut f, "STAR2X").unwrap(), 0.25);

    // RADMC-3D: stars.inp lists all three, each with its temperature, radii in the
    // ratio sqrt(L_k / L_1) where the temperatures agree.
    let rdir = dir.path().join("radmc");
    nebula3d_ok(&[
        "export",
        v,
        "--format",
        "radmc3d",
        "--opacity",
        "2e4",
        "--star-radius",
        "2",
        "--out",
        rdir.to_str().unwrap(),
        "-q",
    ]);
    let text = std::fs::read_to_string(rdir.join("stars.inp")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "2");
    let head: Vec<usize> = lines[1]
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    assert_eq!(head[0], 3);
    let nlam = head[1];
    let row = |k: usize| -> Vec<f64> {
        lines[2 + k]
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect()
    };
    let pc = 3.0857e18;
    assert!((row(1)[2] / pc - 0.25).abs() < 1e-3, "{:?}", row(1));
    assert!((row(2)[3] / pc - 0.15).abs() < 1e-3, "{:?}", row(2));
    let temps: Vec<&str> = lines[2 + 3 + nlam..].to_vec();
    assert_eq!(temps, vec!["-15000", "-9000", "-15000"]);
    // Star 3 has star 1's temperature (the volume's, as --teff was not given).
    let r = (row(2)[0] / row(0)[0]).powi(2);
    assert!((r - 0.3 / 2.0).abs() < 1e-6, "radius² ratio {r}");
}
