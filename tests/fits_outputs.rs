//! The FITS files the program writes, checked for what astropy checks (without
//! Python): units in FITS syntax, CHECKSUM/DATASUM that cfitsio verifies, long
//! strings kept whole with CONTINUE, WCSAXES matching a cube's sky axes.

use fitsio::FitsFile;
use nebula3d::io::output::{Card, card, write_fits};
use nebula3d::render::Image;
use std::ffi::{CStr, CString};

fn image(w: usize, h: usize, v: f32) -> Image {
    Image {
        width: w,
        height: h,
        data: (0..w * h).map(|i| v + i as f32).collect(),
    }
}

/// A keyword's value through cfitsio's long-string reader (follows CONTINUE).
fn long_string(f: &mut FitsFile, key: &str) -> String {
    let k = CString::new(key).unwrap();
    let mut value: *mut std::os::raw::c_char = std::ptr::null_mut();
    let mut comment = [0 as std::os::raw::c_char; 81];
    let mut status = 0;
    unsafe {
        fitsio_sys::ffgkls(
            f.as_raw(),
            k.as_ptr(),
            &mut value,
            comment.as_mut_ptr(),
            &mut status,
        );
        assert_eq!(status, 0, "{key}");
        let s = CStr::from_ptr(value).to_string_lossy().into_owned();
        fitsio_sys::fffree(value as *mut _, &mut status);
        s
    }
}

fn records(f: &mut FitsFile) -> Vec<String> {
    let (mut n, mut more, mut status) = (0, 0, 0);
    unsafe { fitsio_sys::ffghsp(f.as_raw(), &mut n, &mut more, &mut status) };
    (1..=n)
        .map(|i| {
            let mut buf = [0 as std::os::raw::c_char; 81];
            unsafe { fitsio_sys::ffgrec(f.as_raw(), i, buf.as_mut_ptr(), &mut status) };
            unsafe { CStr::from_ptr(buf.as_ptr()) }
                .to_string_lossy()
                .into_owned()
        })
        .collect()
}

#[test]
fn headers_are_valid_fits() {
    let dir = tempfile::tempdir().unwrap();
    let long = format!(
        "OpenCL device 0 '{}' (Portable Computing Language, CPU, float32)",
        "x".repeat(60)
    );
    let sum = format!("sha256:{}", "0123456789abcdef".repeat(4));
    let wcs = [
        card("WCSAXES", Card::Int(2), ""),
        card("CTYPE1", Card::Text("RA---TAN".into()), ""),
        card("CTYPE2", Card::Text("DEC--TAN".into()), ""),
        card("CD1_1", Card::Real(-1e-3), ""),
        card("CD2_2", Card::Real(1e-3), ""),
    ];
    let mut header = vec![
        card("BUNIT", Card::Text("ADU".into()), ""),
        card("BACKEND", Card::Text(long.clone()), "renderer"),
        card("FRAMESUM", Card::Text(sum.clone()), ""),
        card("CUNIT3", Card::Text("cube".into()), ""),
    ];
    header.extend(wcs);
    let (a, b, c) = (image(4, 3, 1.0), image(4, 3, 2.0), image(4, 3, 3.0));
    let path = dir.path().join("cube.fits");
    write_fits(&path, &[&a, &b, &c], &header).unwrap();
    let mut f = FitsFile::open(&path).unwrap();
    let hdu = f.primary_hdu().unwrap();
    assert_eq!(hdu.read_key::<String>(&mut f, "BUNIT").unwrap(), "adu");
    assert!(
        hdu.read_key::<String>(&mut f, "CUNIT3").is_err(),
        "no invalid unit written"
    );
    assert_eq!(long_string(&mut f, "BACKEND"), long);
    assert_eq!(long_string(&mut f, "FRAMESUM"), sum);
    let recs = records(&mut f);
    assert!(recs.iter().any(|r| r.starts_with("CONTINUE")));
    assert!(recs.iter().all(|r| r.len() <= 80));
    // A 3-axis cube with a sky WCS: WCSAXES = 3 and a third axis in the CD form.
    assert_eq!(hdu.read_key::<i64>(&mut f, "NAXIS").unwrap(), 3);
    assert_eq!(hdu.read_key::<i64>(&mut f, "WCSAXES").unwrap(), 3);
    assert_eq!(hdu.read_key::<f64>(&mut f, "CD3_3").unwrap(), 1.0);
    // Real values use an upper-case exponent ("1.6e1" is not FITS).
    assert!(
        recs.iter()
            .filter(|r| r.starts_with("CD1_1"))
            .all(|r| !r[10..30].contains('e'))
    );
    let (mut dataok, mut hduok, mut status) = (0, 0, 0);
    unsafe { fitsio_sys::ffvcks(f.as_raw(), &mut dataok, &mut hduok, &mut status) };
    assert_eq!((status, dataok, hduok), (0, 1, 1));
    let data: Vec<f32> = hdu.read_image(&mut f).unwrap();
    assert_eq!(&data[..12], &a.data[..]);
}

#[test]
fn prepare_writes_units_and_checksums_on_every_hdu() {
    use nebula3d::prepare::{PrepareOptions, StarLocator, prepare, write_outputs};
    let dir = tempfile::tempdir().unwrap();
    // A frame with BUNIT 'ADU', a star and noise-free sky: prepare writes three HDUs.
    let n = 64;
    let path = dir.path().join("f.fits");
    let mut img = image(n, n, 0.0);
    for y in 0..n {
        for x in 0..n {
            let r2 = (x as f32 - 31.5).powi(2) + (y as f32 - 31.5).powi(2);
            img.data[y * n + x] = 10.0 + 500.0 * (-r2 / 40.0).exp() + ((x * 7 + y * 13) % 5) as f32;
        }
    }
    write_fits(
        &path,
        &[&img],
        &vec![card("BUNIT", Card::Text("ADU".into()), "")],
    )
    .unwrap();
    let opts = PrepareOptions {
        star: StarLocator::Pixel(32.5, 32.5),
        mask_stars: false,
        ..PrepareOptions::default()
    };
    let p = prepare(&path, &opts).unwrap();
    write_outputs(&p, dir.path()).unwrap();
    let mut f = FitsFile::open(dir.path().join("target.fits")).unwrap();
    for (k, unit) in [(0, Some("adu")), (1, Some("adu-2")), (2, None)] {
        let hdu = f.hdu(k).unwrap();
        assert_eq!(
            hdu.read_key::<String>(&mut f, "BUNIT").ok().as_deref(),
            unit,
            "HDU {k}"
        );
        let (mut dataok, mut hduok, mut status) = (0, 0, 0);
        unsafe { fitsio_sys::ffvcks(f.as_raw(), &mut dataok, &mut hduok, &mut status) };
        assert_eq!((status, dataok, hduok), (0, 1, 1), "HDU {k}");
    }
}

/// A front view at another size than the volume's grid, and a band cube, carry the
/// crop's sky WCS resampled: the box centre is the same sky position, the pixel
/// scale changes by the size; HISTORY has a long text whole over several cards.
#[test]
fn renders_at_any_size_keep_the_sky_wcs_and_history() {
    let dir = tempfile::tempdir().unwrap();
    let n = 8;
    let c = (n as f64 + 1.0) / 2.0;
    let wcs = [
        "WCSAXES =                    2".to_string(),
        "CTYPE1  =           'RA---TAN'".into(),
        "CTYPE2  =           'DEC--TAN'".into(),
        format!("CRPIX1  = {c:>20E}"),
        format!("CRPIX2  = {c:>20E}"),
        "CRVAL1  =            3.154E2".into(),
        "CRVAL2  =            6.816E1".into(),
        "CD1_1   =              -1.0E-3".into(),
        "CD2_2   =               1.0E-3".into(),
    ]
    .join("\n");
    let mut vf = nebula3d::io::volume::VolumeFile {
        volume: nebula3d::model::volume::Volume::from_density(
            n,
            n,
            n,
            1.0 / n as f64,
            vec![0.5; n * n * n],
        )
        .unwrap(),
        length_unit: "cube".into(),
        dust: nebula3d::model::dust::Dust::default(),
        star_position: glam::DVec3::ZERO,
        star_luminosity: 1.0,
        image_unit: "adu".into(),
        star_teff: Some(10000.0),
        provenance: Default::default(),
        bands: vec![],
        calibration: Default::default(),
        frame_pixel: None,
        stars: vec![],
    };
    vf.provenance.wcs = wcs;
    vf.provenance.input_file = format!("/data/{}/frame.fits", "long-folder-name".repeat(6));
    let v = dir.path().join("v.h5");
    vf.write(&v).unwrap();
    let run = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_nebula3d"))
            .args(args)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let vs = v.to_str().unwrap();
    let big = dir.path().join("big.fits");
    let cube = dir.path().join("cube.fits");
    run(&[
        "render",
        vs,
        "--size",
        "32",
        "--backend",
        "cpu",
        "--out",
        big.to_str().unwrap(),
        "-q",
    ]);
    run(&[
        "render",
        vs,
        "--bands",
        "B,V,R",
        "--size",
        "16",
        "--backend",
        "cpu",
        "--out",
        cube.to_str().unwrap(),
        "-q",
    ]);
    for (path, size) in [(&big, 32.0), (&cube, 16.0)] {
        let mut f = FitsFile::open(path).unwrap();
        let hdu = f.primary_hdu().unwrap();
        let crpix1: f64 = hdu.read_key(&mut f, "CRPIX1").unwrap();
        let cd11: f64 = hdu.read_key(&mut f, "CD1_1").unwrap();
        // The box centre (pixel (size + 1) / 2) is CRVAL; pixels size/n times smaller.
        assert!((crpix1 - (size + 1.0) / 2.0).abs() < 1e-9, "{crpix1}");
        assert!((cd11 + 1e-3 * n as f64 / size).abs() < 1e-12, "{cd11}");
        assert_eq!(
            hdu.read_key::<String>(&mut f, "ORIGIN").unwrap(),
            "nebula3d"
        );
        let recs = records(&mut f);
        let history: String = recs
            .iter()
            .filter(|r| r.starts_with("HISTORY"))
            .map(|r| r[8..].trim_end().to_string())
            .collect();
        assert!(
            history.contains(&"long-folder-name".repeat(6)),
            "{}: {history}",
            path.display()
        );
    }
}
