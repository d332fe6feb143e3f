//! Spectral renders (catalogs: tests/catalog.rs; exports: tests/export.rs).

mod common;

use common::nebula3d_ok as nebula3d;
use common::random_volume;
use fitsio::FitsFile;
use glam::DVec3;
use nebula3d::io::volume::VolumeFile;
use nebula3d::model::catalog::DustModel;
use nebula3d::model::scene::{Camera, ViewSpec};
use nebula3d::model::volume::Volume;
use nebula3d::render::cpu::CpuBackend;
use nebula3d::render::spectral::{band_setups, render_bands};

fn volume_file(vol: Volume) -> VolumeFile {
    common::volume_file(vol, "pc", DVec3::new(0.01, -0.02, 0.0))
}

fn read_fits(path: &std::path::Path) -> Vec<f32> {
    let mut f = FitsFile::open(path).unwrap();
    let hdu = f.primary_hdu().unwrap();
    hdu.read_image(&mut f).unwrap()
}

#[test]
fn each_band_is_the_grayscale_render_with_that_bands_dust() {
    let dir = tempfile::tempdir().unwrap();
    let vol_path = dir.path().join("v.h5");
    let vf = volume_file(random_volume(12, 10, 9, 4, 0.4));
    vf.write(&vol_path).unwrap();
    let v = vol_path.to_str().unwrap();
    let cube = dir.path().join("cube.fits");
    nebula3d(&[
        "render",
        v,
        "--bands",
        "B,V,R",
        "--backend",
        "cpu",
        "--out",
        cube.to_str().unwrap(),
        "-q",
    ]);
    let planes = read_fits(&cube);
    let n = 12 * 10;
    assert_eq!(planes.len(), 3 * n);
    let model = DustModel::default_model();
    let setups = band_setups(
        &model,
        &["B".into(), "V".into(), "R".into()],
        "V",
        1.5,
        2.0,
        15000.0,
    )
    .unwrap();
    for (k, s) in setups.iter().enumerate() {
        let out = dir.path().join(format!("{}.fits", s.name));
        let (a, g, kappa, l) = (
            s.dust.albedo.to_string(),
            s.dust.g().to_string(),
            s.dust.kappa.to_string(),
            s.luminosity.to_string(),
        );
        nebula3d(&[
            "render",
            v,
            "--albedo",
            &a,
            "--g",
            &g,
            "--kappa",
            &kappa,
            "--luminosity",
            &l,
            "--backend",
            "cpu",
            "--out",
            out.to_str().unwrap(),
            "-q",
        ]);
        assert_eq!(
            &planes[k * n..(k + 1) * n],
            &read_fits(&out)[..],
            "band {}",
            s.name
        );
    }
    // V is the input band: its kappa and luminosity are the fit's.
    assert_eq!((setups[1].dust.kappa, setups[1].luminosity), (1.5, 2.0));
    let band = model.band("B").unwrap();
    assert_eq!((band.albedo, band.g, band.a_over_av), (0.653, 0.565, 1.310));
}

/// Blue-to-red ratio of the total scattered light.
fn blue_red(vol: &Volume, lum: f64) -> (f64, f64) {
    let model = DustModel::default_model();
    let setups = band_setups(
        &model,
        &["B".into(), "V".into(), "R".into()],
        "V",
        1.0,
        lum,
        15000.0,
    )
    .unwrap();
    let cam = Camera::new(ViewSpec::Front, vol, None, None).unwrap();
    let imgs = render_bands(
        &mut CpuBackend::new(),
        vol,
        &[(DVec3::ZERO, setups.clone())],
        &cam,
    )
    .unwrap();
    (imgs[0].sum() / imgs[2].sum(), imgs[1].sum())
}

fn sphere(n: usize, rho: f32) -> Volume {
    let mut v = Volume::new(n, n, n, 1.0 / n as f64).unwrap();
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let c = v.voxel_centre(x, y, z);
                if c.length() < 0.45 {
                    let i = v.index(x, y, z);
                    v.density[i] = rho;
                }
            }
        }
    }
    v
}

#[test]
fn more_dust_is_redder() {
    let mut last = f64::INFINITY;
    for rho in [0.01f32, 0.3, 1.0, 3.0, 10.0] {
        let (ratio, _) = blue_red(&sphere(16, rho), 1.0);
        assert!(ratio < last, "rho {rho}: B/R {ratio} not below {last}");
        last = ratio;
    }
}

#[test]
fn brighter_star_with_less_dust_is_bluer_at_the_same_brightness() {
    // Fig. 7: fit the same V brightness with a 10x brighter star and less dust.
    let (r1, v1) = blue_red(&sphere(16, 3.0), 1.0);
    let (mut lo, mut hi) = (1e-4f32, 3.0f32);
    for _ in 0..50 {
        let mid = (lo * hi).sqrt();
        let (_, v) = blue_red(&sphere(16, mid), 10.0);
        if v > v1 { hi = mid } else { lo = mid }
    }
    let rho2 = (lo * hi).sqrt();
    let (r2, v2) = blue_red(&sphere(16, rho2), 10.0);
    assert!((v2 / v1 - 1.0).abs() < 1e-3, "V not matched: {v2} vs {v1}");
    assert!(rho2 < 3.0);
    assert!(
        r2 > r1,
        "brighter star, less dust: B/R {r2} should exceed {r1}"
    );
}

#[test]
fn turntable_frames_share_one_size() {
    let dir = tempfile::tempdir().unwrap();
    let vol_path = dir.path().join("v.h5");
    volume_file(random_volume(8, 6, 10, 2, 0.3))
        .write(&vol_path)
        .unwrap();
    let out = dir.path().join("turn");
    nebula3d(&[
        "render",
        vol_path.to_str().unwrap(),
        "--turntable",
        "6",
        "--backend",
        "cpu",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    let sizes: Vec<(u32, u32)> = (0..6)
        .map(|k| image::image_dimensions(out.join(format!("frame_{k:04}.png"))).unwrap())
        .collect();
    assert!(sizes.iter().all(|s| *s == sizes[0]), "{sizes:?}");
}

#[test]
fn record_bands_stores_the_dust_per_band_in_the_volume() {
    let dir = tempfile::tempdir().unwrap();
    let vol_path = dir.path().join("v.h5");
    let vf = volume_file(random_volume(6, 6, 6, 3, 0.2));
    vf.write(&vol_path).unwrap();
    let out = dir.path().join("c.fits");
    nebula3d(&[
        "render",
        vol_path.to_str().unwrap(),
        "--bands",
        "B,R",
        "--record-bands",
        "--backend",
        "cpu",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    let back = VolumeFile::read(&vol_path).unwrap();
    assert_eq!(back.volume, vf.volume, "densities must be untouched");
    let names: Vec<&str> = back.bands.iter().map(|b| b.name.as_str()).collect();
    assert_eq!(names, vec!["B", "R"]);
    let b = &back.bands[0].dust;
    assert_eq!((b.albedo, b.g()), (0.653, 0.565));
    assert!((b.kappa - 1.5 * 1.31).abs() < 1e-12);
}
