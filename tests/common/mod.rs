//! Helpers shared by the integration tests.
#![allow(dead_code)]

use nebula3d::model::dust::Dust;
use nebula3d::model::scene::{Camera, Scene, Star, ViewSpec};
use nebula3d::model::synth::Rng;
use nebula3d::model::volume::Volume;
use nebula3d::render::cpu::CpuBackend;
use nebula3d::render::opencl::OpenClBackend;
use nebula3d::render::{Backend, Image, Precision};

/// The OpenCL backend (PoCL in CI). A missing platform fails the test unless
/// NEBULA3D_SKIP_OPENCL=1 says that this machine has none, so a broken install
/// cannot pass silently.
pub fn opencl(precision: Precision) -> Option<OpenClBackend> {
    match OpenClBackend::new(None, precision) {
        Ok(b) => Some(b),
        Err(e) if std::env::var("NEBULA3D_SKIP_OPENCL").as_deref() == Ok("1") => {
            eprintln!("skipping OpenCL checks: {e:#}");
            None
        }
        Err(e) => panic!(
            "no OpenCL device ({e:#}); install pocl-opencl-icd or set NEBULA3D_SKIP_OPENCL=1"
        ),
    }
}

/// Random clumpy density: uniform noise with a few empty voxels, scaled so the
/// largest per-voxel optical depth is `max_voxel_tau` for kappa = 1.
pub fn random_volume(nx: usize, ny: usize, nz: usize, seed: u64, max_voxel_tau: f64) -> Volume {
    let mut rng = Rng::new(seed);
    let n = nx.max(ny).max(nz);
    let h = 1.0 / n as f64;
    let density: Vec<f32> = (0..nx * ny * nz)
        .map(|_| {
            let u = rng.uniform();
            if u < 0.2 {
                0.0
            } else {
                (u * u * max_voxel_tau / h) as f32
            }
        })
        .collect();
    Volume::from_density(nx, ny, nz, h, density).unwrap()
}

pub fn render_cpu(volume: &Volume, dust: Dust, stars: &[Star], view: ViewSpec) -> Image {
    let scene = Scene::new(volume, dust, stars).unwrap();
    let cam = Camera::new(view, volume, None, None).unwrap();
    CpuBackend::new().render(&scene, &cam).unwrap()
}

pub fn assert_physical(img: &Image, what: &str) {
    for (i, v) in img.data.iter().enumerate() {
        assert!(v.is_finite() && *v >= 0.0, "{what}: pixel {i} is {v}");
    }
}

/// The `nebula3d` binary with these arguments, not yet run.
/// A volume file of `vol` with the tests' usual dust and star, in `unit`.
pub fn volume_file(
    vol: Volume,
    unit: &str,
    star_position: glam::DVec3,
) -> nebula3d::io::volume::VolumeFile {
    nebula3d::io::volume::VolumeFile {
        volume: vol,
        length_unit: unit.into(),
        dust: Dust::new(0.6, 0.6, 1.5).unwrap(),
        star_position,
        star_luminosity: 2.0,
        image_unit: "adu".into(),
        star_teff: Some(15000.0),
        provenance: nebula3d::io::volume::Provenance {
            final_error: f64::NAN,
            ..Default::default()
        },
        bands: vec![],
        calibration: Default::default(),
        frame_pixel: None,
        stars: vec![],
    }
}

/// The `/density` dataset of an HDF5 volume or checkpoint, as stored.
pub fn density(path: &std::path::Path) -> Vec<f32> {
    let f = hdf5_metno::File::open(path).unwrap();
    f.dataset("density").unwrap().read_raw().unwrap()
}

/// Equal bit for bit (what resume and requeue promise).
pub fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

pub fn command(args: &[&str]) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_nebula3d"));
    c.args(args);
    c
}

/// Runs the binary and returns what it did.
pub fn nebula3d(args: &[&str]) -> std::process::Output {
    command(args).output().expect("the binary runs")
}

/// Runs the binary and asserts that it succeeded.
pub fn nebula3d_ok(args: &[&str]) -> std::process::Output {
    let o = nebula3d(args);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
    o
}

pub fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A refusal: non-zero exit, one line on stderr naming the problem, no panic.
pub fn assert_refused(o: &std::process::Output, needle: &str) {
    let e = stderr(o);
    assert!(!o.status.success(), "succeeded: {e}");
    assert!(!e.contains("panicked"), "panic: {e}");
    assert!(e.contains(needle), "expected '{needle}' in: {e}");
    let lines = e.lines().filter(|l| !l.trim().is_empty()).count();
    assert!(lines <= 3, "more than a short message: {e}");
}

/// One 80-character FITS header card.
pub fn card(key: &str, value: &str) -> String {
    format!("{:<80}", format!("{key:<8}= {value:>20}"))
}

/// A FITS file in bytes, written by hand so tests control every card (cfitsio would
/// refuse to write the damaged headers the robustness tests need): `cards` after
/// SIMPLE, then END, the header padded to 2880 bytes, then `data` padded likewise.
pub fn fits_bytes(cards: &[String], data: &[u8]) -> Vec<u8> {
    let mut out = card("SIMPLE", "T").into_bytes();
    for c in cards {
        out.extend_from_slice(format!("{c:<80}").as_bytes());
    }
    out.extend_from_slice(format!("{:<80}", "END").as_bytes());
    while !out.len().is_multiple_of(2880) {
        out.push(b' ');
    }
    out.extend_from_slice(data);
    while !out.len().is_multiple_of(2880) {
        out.push(0);
    }
    out
}

/// A float32 (BITPIX -32) image of `width` × `height`, row 0 first, with extra cards.
pub fn fits_f32(width: usize, height: usize, data: &[f32], extra: &[String]) -> Vec<u8> {
    let mut cards = vec![
        card("BITPIX", "-32"),
        card("NAXIS", "2"),
        card("NAXIS1", &width.to_string()),
        card("NAXIS2", &height.to_string()),
    ];
    cards.extend_from_slice(extra);
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_be_bytes()).collect();
    fits_bytes(&cards, &bytes)
}

/// Writes `fits_f32` to `path`.
pub fn write_fits_f32(
    path: &std::path::Path,
    width: usize,
    height: usize,
    data: &[f32],
    extra: &[String],
) {
    std::fs::write(path, fits_f32(width, height, data, extra)).unwrap();
}

/// A tangent-plane WCS centred on pixel (cx, cy), 1 arcsec per pixel.
pub fn tan_wcs(cx: f64, cy: f64) -> Vec<String> {
    vec![
        card("CTYPE1", "'RA---TAN'"),
        card("CTYPE2", "'DEC--TAN'"),
        card("CRPIX1", &cx.to_string()),
        card("CRPIX2", &cy.to_string()),
        card("CRVAL1", "83.8"),
        card("CRVAL2", "-5.4"),
        card("CD1_1", "-2.8E-4"),
        card("CD2_2", "2.8E-4"),
    ]
}
