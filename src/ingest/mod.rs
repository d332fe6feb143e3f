//! Ingest: telescope frames (FITS of every BITPIX, scaled, blank-marked, gzipped,
//! tile-compressed, multi-extension, cubes) and photographs (PNG, JPEG, TIFF) into one
//! `Frame`: float32 values with NaN where a pixel is missing, and the header cards.
//!
//! FITS goes through cfitsio (`fitsio-sys`) directly so that BLANK pixels come back
//! as NaN (cfitsio's `nulval`), which the high-level `fitsio` reader does not expose.

pub mod bands;
pub mod wcs;

use anyhow::{Context, Result, anyhow, bail};
use fitsio_sys as sys;
use std::ffi::{CStr, CString};
use std::os::raw::{c_char, c_int};
use std::path::{Path, PathBuf};

/// Rec. 709 luminance weights, as the bundled example was made.
pub const LUMINANCE: [f64; 3] = [0.2126, 0.7152, 0.0722];

/// Which plane of a 3-D cube to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum PlaneChoice {
    /// One plane stays itself; three planes (R, G, B) become luminance.
    #[default]
    Auto,
    /// 1-based plane number, as FITS counts.
    Plane(usize),
}

/// Which HDU to read.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum HduChoice {
    /// The first HDU that holds an image of two or more axes.
    #[default]
    FirstImage,
    /// 0-based HDU index (0 = primary), as astropy counts.
    Index(usize),
    /// EXTNAME, case-insensitive.
    Name(String),
}

impl std::str::FromStr for HduChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.parse::<usize>() {
            Ok(i) => Ok(Self::Index(i)),
            Err(_) if !s.trim().is_empty() => Ok(Self::Name(s.trim().to_string())),
            Err(_) => Err("an HDU is a number (0 = primary) or an EXTNAME".into()),
        }
    }
}

/// A 2-D frame, row 0 at the bottom (FITS order). Missing pixels are NaN.
#[derive(Debug, Clone)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
    /// The header cards of the HDU read (80-character records), empty for photos.
    pub cards: Vec<String>,
    pub path: PathBuf,
    /// A short description of what was read ("HDU 1 'SCI', BITPIX 16", "PNG 8-bit").
    pub origin: String,
}

impl Frame {
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// The raw value text of header keyword `key`, quotes removed for strings.
    pub fn key(&self, key: &str) -> Option<String> {
        header_value(&self.cards, key)
    }

    pub fn key_f64(&self, key: &str) -> Option<f64> {
        self.key(key).and_then(|v| v.trim().parse::<f64>().ok())
    }

    pub fn valid_count(&self) -> usize {
        self.data.iter().filter(|v| v.is_finite()).count()
    }
}

/// The value of `key` in 80-character FITS cards: strings without their quotes
/// ('' inside a string is one quote), numbers and logicals as written.
pub fn header_value(cards: &[String], key: &str) -> Option<String> {
    let key = key.to_ascii_uppercase();
    for card in cards {
        // `get` rather than slicing: a damaged card may hold non-ASCII bytes.
        let (Some(name), Some("= "), Some(rest)) = (card.get(..8), card.get(8..10), card.get(10..))
        else {
            continue;
        };
        if name.trim_end() != key {
            continue;
        }
        let rest = rest.trim_start();
        if let Some(s) = rest.strip_prefix('\'') {
            let mut out = String::new();
            let mut chars = s.chars().peekable();
            while let Some(c) = chars.next() {
                if c == '\'' {
                    if chars.peek() == Some(&'\'') {
                        out.push('\'');
                        chars.next();
                    } else {
                        break;
                    }
                } else {
                    out.push(c);
                }
            }
            return Some(out.trim_end().to_string());
        }
        let value = rest.split('/').next().unwrap_or("").trim();
        // FITS allows D as the exponent letter.
        return Some(value.replace('D', "E"));
    }
    None
}

/// What the user asked to read.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ReadOptions {
    pub hdu: HduChoice,
    pub plane: PlaneChoice,
}

/// A star's position as the user gave it (`--star-pixel`, `--star-radec`, `--target`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GivenStar {
    /// FITS 1-based pixel.
    Pixel(f64, f64),
    /// ICRS degrees.
    RaDec(f64, f64),
}

/// A star given by pixel or RA/Dec, placed on `frame`, in FITS 1-based pixels with a
/// sentence saying how: refused input (exit status 2) when off the frame, behind the
/// projection or without a WCS to place it. `prepare::locate` places given stars with
/// it; a multi-band run checks its star with it before preparing any band.
pub fn place_star(
    how: GivenStar,
    frame: &Frame,
    wcs: Option<&wcs::Wcs>,
    input: &Path,
) -> Result<((f64, f64), String)> {
    let ctx = |msg: String| crate::error::refused(anyhow!("{}: {msg}", input.display()));
    let (w, h) = (frame.width, frame.height);
    let n = crate::error::num;
    let on_frame =
        |x: f64, y: f64| x >= 0.5 && x <= w as f64 + 0.5 && y >= 0.5 && y <= h as f64 + 0.5;
    match how {
        GivenStar::Pixel(x, y) => {
            if !on_frame(x, y) {
                return Err(ctx(format!(
                    "--star-pixel {},{} is outside the {w}x{h} frame (FITS pixels run from 0.5 to {}.5 and 0.5 to {}.5)",
                    n(x),
                    n(y),
                    w,
                    h
                )));
            }
            Ok(((x, y), format!("star at pixel ({x:.2}, {y:.2}) as given")))
        }
        GivenStar::RaDec(ra, dec) => {
            let wcs = wcs.ok_or_else(|| ctx("--star-radec needs a celestial WCS, and this frame has none; give --star-pixel X,Y".into()))?;
            let (x, y) = wcs
                .radec_to_pixel(ra, dec)
                .map_err(|e| ctx(format!("--star-radec: {e}")))?
                .ok_or_else(|| {
                    ctx(format!(
                        "the star at RA {ra}, Dec {dec} (--star-radec or --target) lies on the far side of the frame's projection"
                    ))
                })?;
            if !on_frame(x, y) {
                return Err(ctx(format!(
                    "the star at RA {ra}, Dec {dec} (--star-radec or --target) lands at pixel ({}, {}), outside the {w}x{h} frame (is the frame of this field?)",
                    n(x),
                    n(y)
                )));
            }
            let sky = wcs.frame().map(|f| f.describe()).unwrap_or("ICRS");
            Ok((
                (x, y),
                format!("star at RA {ra}, Dec {dec} (ICRS, frame {sky}) -> pixel ({x:.2}, {y:.2})"),
            ))
        }
    }
}

/// Reads a frame from FITS (by content) or a photograph (by extension).
pub fn read_frame(path: &Path, opts: &ReadOptions) -> Result<Frame> {
    read_inner(path, opts).with_context(|| path.display().to_string())
}

fn read_inner(path: &Path, opts: &ReadOptions) -> Result<Frame> {
    let meta = std::fs::metadata(path).map_err(|_| anyhow!("no such file"))?;
    if meta.is_dir() {
        bail!("is a folder, not an image file");
    }
    if !meta.is_file() {
        // A FIFO would block the open for ever (no writer): refused before opening.
        return Err(crate::error::refused(anyhow!(
            "is {}, not an image file",
            crate::io::paths::kind_of(meta.file_type())
        )));
    }
    if meta.len() == 0 {
        bail!("the file is empty");
    }
    let name = path.to_string_lossy().to_ascii_lowercase();
    let photo = [".png", ".jpg", ".jpeg", ".tif", ".tiff"]
        .iter()
        .any(|e| name.ends_with(e));
    let frame = if photo {
        read_photo(path)?
    } else {
        read_fits(path, opts)?
    };
    if frame.width < 2 || frame.height < 2 {
        bail!(
            "the image is {}x{} pixels; at least 2x2 are needed",
            frame.width,
            frame.height
        );
    }
    if frame.valid_count() == 0 {
        bail!("the image has no valid pixel (all blank or NaN)");
    }
    Ok(frame)
}

fn read_photo(path: &Path) -> Result<Frame> {
    let img = image::open(path).map_err(|e| anyhow!("cannot read the picture: {e}"))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    // Keep the picture's own units: 0..255 for 8-bit, 0..65535 for 16-bit.
    let (full, depth) = match img.color() {
        image::ColorType::L8
        | image::ColorType::La8
        | image::ColorType::Rgb8
        | image::ColorType::Rgba8 => (255.0, "8-bit"),
        image::ColorType::L16
        | image::ColorType::La16
        | image::ColorType::Rgb16
        | image::ColorType::Rgba16 => (65535.0, "16-bit"),
        _ => (1.0, "float"),
    };
    let rgb = img.to_rgb32f();
    let mut data = vec![0f32; w * h];
    for (x, y, p) in rgb.enumerate_pixels() {
        let l =
            LUMINANCE[0] * p[0] as f64 + LUMINANCE[1] * p[1] as f64 + LUMINANCE[2] * p[2] as f64;
        // Pictures store the top row first; frames keep row 0 at the bottom.
        data[(h - 1 - y as usize) * w + x as usize] = (l * full) as f32;
    }
    Ok(Frame {
        width: w,
        height: h,
        data,
        cards: vec![],
        path: path.to_path_buf(),
        origin: format!("{depth} picture, as luminance"),
    })
}

/// A cfitsio file handle closed on drop.
struct Fits(*mut sys::fitsfile);

impl Drop for Fits {
    fn drop(&mut self) {
        let mut status = 0;
        unsafe { sys::ffclos(self.0, &mut status) };
    }
}

fn cfitsio_error(status: c_int) -> String {
    let mut buf = [0 as c_char; 32];
    unsafe { sys::ffgerr(status, buf.as_mut_ptr()) };
    let text = unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_string_lossy()
        .into_owned();
    format!("{text} (cfitsio status {status})")
}

fn check(status: c_int, what: &str) -> Result<()> {
    if status == 0 {
        Ok(())
    } else {
        bail!("{what}: {}", cfitsio_error(status))
    }
}

const IMAGE_HDU: c_int = 0;

struct HduInfo {
    kind: c_int,
    dims: Vec<i64>,
    bitpix: c_int,
    cards: Vec<String>,
}

fn hdu_info(f: &Fits) -> Result<HduInfo> {
    let mut status = 0;
    let mut kind = 0;
    unsafe { sys::ffghdt(f.0, &mut kind, &mut status) };
    check(status, "reading the HDU type")?;
    let mut nkeys: c_int = 0;
    let mut more: c_int = 0;
    unsafe { sys::ffghsp(f.0, &mut nkeys, &mut more, &mut status) };
    check(status, "reading the header")?;
    let mut cards = Vec::with_capacity(nkeys as usize);
    for i in 1..=nkeys {
        let mut buf = [0 as c_char; 81];
        unsafe { sys::ffgrec(f.0, i, buf.as_mut_ptr(), &mut status) };
        check(status, "reading a header card")?;
        cards.push(
            unsafe { CStr::from_ptr(buf.as_ptr()) }
                .to_string_lossy()
                .into_owned(),
        );
    }
    let (mut dims, mut bitpix) = (vec![], 0);
    if kind == IMAGE_HDU {
        let mut naxis: c_int = 0;
        unsafe { sys::ffgidm(f.0, &mut naxis, &mut status) };
        check(status, "reading NAXIS")?;
        dims = vec![0i64; naxis.max(0) as usize];
        if naxis > 0 {
            unsafe { sys::ffgiszll(f.0, naxis, dims.as_mut_ptr(), &mut status) };
            check(status, "reading the image size")?;
        }
        unsafe { sys::ffgidt(f.0, &mut bitpix, &mut status) };
        check(status, "reading BITPIX")?;
    }
    Ok(HduInfo {
        kind,
        dims,
        bitpix,
        cards,
    })
}

fn read_fits(path: &Path, opts: &ReadOptions) -> Result<Frame> {
    let cpath = CString::new(path.to_string_lossy().as_bytes())
        .map_err(|_| anyhow!("the file name contains a NUL byte"))?;
    let mut status = 0;
    let mut ptr: *mut sys::fitsfile = std::ptr::null_mut();
    // READONLY = 0. `ffdkopn` opens the file as named, without cfitsio's extended
    // file-name syntax, so names with brackets are not misread as filters.
    unsafe { sys::ffdkopn(&mut ptr, cpath.as_ptr(), 0, &mut status) };
    if status != 0 {
        if !ptr.is_null() {
            let mut s2 = 0;
            unsafe { sys::ffclos(ptr, &mut s2) };
        }
        bail!("not a readable FITS file: {}", cfitsio_error(status));
    }
    let f = Fits(ptr);
    let mut nhdu: c_int = 0;
    unsafe { sys::ffthdu(f.0, &mut nhdu, &mut status) };
    check(status, "counting HDUs")?;
    let goto = |i: usize| -> Result<HduInfo> {
        let mut status = 0;
        let mut kind = 0;
        unsafe { sys::ffmahd(f.0, i as c_int + 1, &mut kind, &mut status) };
        check(status, &format!("moving to HDU {i}"))?;
        hdu_info(&f)
    };
    let is_image =
        |h: &HduInfo| h.kind == IMAGE_HDU && h.dims.len() >= 2 && h.dims.iter().all(|&d| d > 0);
    let (index, info) = match &opts.hdu {
        HduChoice::Index(i) => {
            if *i >= nhdu as usize {
                bail!("HDU {i} does not exist (the file has {nhdu}, numbered from 0)");
            }
            (*i, goto(*i)?)
        }
        HduChoice::Name(name) => {
            let mut found = None;
            for i in 0..nhdu as usize {
                let h = goto(i)?;
                if header_value(&h.cards, "EXTNAME").is_some_and(|n| n.eq_ignore_ascii_case(name)) {
                    found = Some((i, h));
                    break;
                }
            }
            found.ok_or_else(|| anyhow!("no HDU has EXTNAME '{name}'"))?
        }
        HduChoice::FirstImage => {
            let mut found = None;
            for i in 0..nhdu as usize {
                let h = goto(i)?;
                if is_image(&h) {
                    found = Some((i, h));
                    break;
                }
            }
            found.ok_or_else(|| anyhow!("no HDU holds an image (of two or more axes)"))?
        }
    };
    if info.kind != IMAGE_HDU {
        bail!("HDU {index} is a table, not an image; choose an image HDU with --hdu");
    }
    if !is_image(&info) {
        bail!(
            "HDU {index} holds no 2-D image (NAXIS = {})",
            info.dims.len()
        );
    }
    check_scaling(&info.cards)?;
    let (w, h) = (info.dims[0] as usize, info.dims[1] as usize);
    let dims_text = info
        .dims
        .iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join(" x ");
    let n = info
        .dims
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(usize::try_from(d).ok()?))
        .ok_or_else(|| anyhow!("HDU {index}: an image of {dims_text} pixels is too large"))?;
    let planes = n / (w * h);
    // The header's size is checked against the bytes the file holds and against free
    // memory before anything is allocated (a damaged NAXIS can claim 10^18 pixels).
    check_data_size(&f, path, index, &dims_text, info.bitpix, n)?;
    crate::model::memory::check_items(
        n,
        std::mem::size_of::<f64>() + std::mem::size_of::<f32>(),
        &format!("HDU {index}'s image of {dims_text} pixels"),
    )?;
    let mut all = vec![0f64; n];
    let mut anynul: c_int = 0;
    // nulval = NaN: cfitsio writes NaN for BLANK pixels (and keeps IEEE NaNs).
    unsafe {
        sys::ffgpvd(
            f.0,
            1,
            1,
            n as i64,
            f64::NAN,
            all.as_mut_ptr(),
            &mut anynul,
            &mut status,
        )
    };
    check(status, "reading the pixels (is the file truncated?)")?;
    let plane_len = w * h;
    let (data, what): (Vec<f32>, String) = match (opts.plane, planes) {
        (PlaneChoice::Auto, 1) => (all.iter().map(|&v| v as f32).collect(), String::new()),
        (PlaneChoice::Auto, 3) => {
            let mut d = vec![0f32; plane_len];
            for (i, o) in d.iter_mut().enumerate() {
                let v: f64 = (0..3).map(|p| LUMINANCE[p] * all[p * plane_len + i]).sum();
                *o = v as f32;
            }
            (d, ", 3 planes as R, G, B luminance".into())
        }
        (PlaneChoice::Auto, k) => {
            bail!("HDU {index} is a cube of {k} planes; choose one with --plane (1..{k})")
        }
        (PlaneChoice::Plane(k), total) => {
            if k == 0 || k > total {
                bail!("plane {k} does not exist (the cube has {total}, numbered from 1)");
            }
            let s = &all[(k - 1) * plane_len..k * plane_len];
            (
                s.iter().map(|&v| v as f32).collect(),
                format!(", plane {k} of {total}"),
            )
        }
    };
    let extname = header_value(&info.cards, "EXTNAME")
        .map(|n| format!(" '{n}'"))
        .unwrap_or_default();
    Ok(Frame {
        width: w,
        height: h,
        data,
        cards: info.cards,
        path: path.to_path_buf(),
        origin: format!("HDU {index}{extname}, BITPIX {}{what}", info.bitpix),
    })
}

/// BSCALE and BZERO, when present, are finite numbers and BSCALE is not 0 (cfitsio
/// would silently ignore text or scale every pixel to 0); GAIN and SATURATE, which
/// prepare uses for noise and saturation, are numbers too.
fn check_scaling(cards: &[String]) -> Result<()> {
    for key in ["BSCALE", "BZERO", "GAIN", "SATURATE"] {
        let Some(text) = header_value(cards, key) else {
            continue;
        };
        let v = text.trim().parse::<f64>().ok().filter(|v| v.is_finite());
        let Some(v) = v else {
            bail!("{key} = '{text}' is not a finite number");
        };
        match key {
            "BSCALE" if v == 0.0 => bail!("BSCALE = 0 would make every pixel 0"),
            "GAIN" if v <= 0.0 => bail!("GAIN = {v} is not a positive number of e-/ADU"),
            _ => {}
        }
    }
    Ok(())
}

/// An uncompressed image's pixels must lie inside the file: a header that claims more
/// data than the file holds is refused before the pixels are allocated.
fn check_data_size(
    f: &Fits,
    path: &Path,
    index: usize,
    dims_text: &str,
    bitpix: c_int,
    n: usize,
) -> Result<()> {
    let mut status = 0;
    let compressed = unsafe { sys::fits_is_compressed_image(f.0, &mut status) } != 0;
    let gzipped = std::fs::File::open(path)
        .and_then(|mut file| {
            use std::io::Read;
            let mut magic = [0u8; 2];
            file.read_exact(&mut magic).map(|_| magic == [0x1f, 0x8b])
        })
        .unwrap_or(false);
    if compressed || gzipped {
        // Tile-compressed and gzipped data are smaller than the image; cfitsio
        // checks their sizes as it decompresses, and the memory guard still applies.
        return Ok(());
    }
    let (mut head, mut start, mut end) = (0i64, 0i64, 0i64);
    unsafe { sys::ffghadll(f.0, &mut head, &mut start, &mut end, &mut status) };
    check(status, "locating the pixels")?;
    let len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let need = (n as u128) * (bitpix.unsigned_abs() as u128 / 8);
    let have = (len as u128).saturating_sub(start.max(0) as u128);
    if need > have {
        bail!(
            "HDU {index}'s header claims {dims_text} pixels of BITPIX {bitpix} ({need} bytes) \
             but the file holds {have} bytes after the header; it is truncated or NAXIS is wrong"
        );
    }
    Ok(())
}
