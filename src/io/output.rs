//! Image files for people and for other tools: float32 FITS with the model in the
//! header, and PNG pictures with an asinh stretch that shows faint dust.
//! Every file is written atomically.

use crate::io::atomic;
use crate::render::Image;
use anyhow::{Context, Result, bail};
use fitsio::FitsFile;
use std::path::Path;

/// A FITS header value, typed so that fitsio writes it as the right kind of card.
#[derive(Debug, Clone, PartialEq)]
pub enum Card {
    Real(f64),
    Int(i64),
    Text(String),
}

/// An ordered list of (keyword, value, comment) header cards.
pub type Header = Vec<(String, Card, String)>;

pub fn card(key: &str, value: Card, comment: &str) -> (String, Card, String) {
    (key.to_string(), value, comment.to_string())
}

/// Output kinds chosen by file extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Fits,
    Png,
}

impl ImageFormat {
    pub fn from_path(path: &Path) -> Result<Self> {
        let name = path.to_string_lossy().to_ascii_lowercase();
        if name.ends_with(".fits") || name.ends_with(".fit") || name.ends_with(".fts") {
            Ok(Self::Fits)
        } else if name.ends_with(".png") {
            Ok(Self::Png)
        } else {
            bail!(
                "{}: unknown output format; use a name ending in .fits or .png",
                path.display()
            )
        }
    }
}

/// Writes the cards: units in FITS syntax (a unit that is none is left out and named in
/// a COMMENT, so astropy never sees an invalid BUNIT), strings longer than one card with
/// the CONTINUE convention instead of cutting them.
fn write_cards(f: &mut FitsFile, hdu: &fitsio::hdu::FitsHdu, header: &Header) -> Result<()> {
    for (key, value, comment) in header {
        let c = comment.as_str();
        match value {
            Card::Real(v) => hdu.write_key(f, key, (*v, c))?,
            Card::Int(v) => hdu.write_key(f, key, (*v, c))?,
            Card::Text(v) if is_unit_key(key) => match crate::io::headers::fits_unit(v) {
                Some(u) => hdu.write_key(f, key, (u.as_str(), c))?,
                None if v.trim().is_empty() => {}
                None => write_comment(f, &format!("{key} omitted: '{v}' is not a FITS unit"))?,
            },
            Card::Text(v) if key == "HISTORY" => write_history(f, v)?,
            Card::Text(v) if v.len() > 68 => write_long_string(f, key, v, c)?,
            Card::Text(v) => hdu.write_key(f, key, (v.as_str(), c))?,
        }
    }
    Ok(())
}

fn is_unit_key(key: &str) -> bool {
    key == "BUNIT"
        || key
            .strip_prefix("CUNIT")
            .is_some_and(|n| n.parse::<u8>().is_ok())
}

fn cstring(s: &str) -> Result<std::ffi::CString> {
    std::ffi::CString::new(s).context("header text contains NUL")
}

fn write_long_string(f: &mut FitsFile, key: &str, value: &str, comment: &str) -> Result<()> {
    let (k, v, c) = (cstring(key)?, cstring(value)?, cstring(comment)?);
    let mut status = 0;
    unsafe {
        fitsio_sys::ffpkls(f.as_raw(), k.as_ptr(), v.as_ptr(), c.as_ptr(), &mut status);
    }
    if status != 0 {
        bail!("cannot write long string {key} (cfitsio status {status})");
    }
    Ok(())
}

fn write_comment(f: &mut FitsFile, text: &str) -> Result<()> {
    let t = cstring(text)?;
    let mut status = 0;
    unsafe { fitsio_sys::ffpcom(f.as_raw(), t.as_ptr(), &mut status) };
    if status != 0 {
        bail!("cannot write COMMENT (cfitsio status {status})");
    }
    Ok(())
}

/// HISTORY cards; cfitsio continues a long text over as many as it needs.
fn write_history(f: &mut FitsFile, text: &str) -> Result<()> {
    let t = cstring(text)?;
    let mut status = 0;
    unsafe { fitsio_sys::ffphis(f.as_raw(), t.as_ptr(), &mut status) };
    if status != 0 {
        bail!("cannot write HISTORY (cfitsio status {status})");
    }
    Ok(())
}

/// CHECKSUM and DATASUM of the current HDU (cfitsio's fits_write_chksum); last, so
/// that they cover every card.
fn write_checksum(f: &mut FitsFile) -> Result<()> {
    let mut status = 0;
    unsafe { fitsio_sys::ffpcks(f.as_raw(), &mut status) };
    if status != 0 {
        bail!("cannot write CHECKSUM (cfitsio status {status})");
    }
    Ok(())
}

/// Writes a float32 image (or a cube of equal planes) as the primary HDU.
pub fn write_fits(path: &Path, planes: &[&Image], header: &Header) -> Result<()> {
    let first = planes.first().context("no image to write")?;
    if planes
        .iter()
        .any(|p| (p.width, p.height) != (first.width, first.height))
    {
        bail!("planes of a FITS cube must share one size");
    }
    let dims: Vec<usize> = if planes.len() == 1 {
        vec![first.height, first.width]
    } else {
        vec![planes.len(), first.height, first.width]
    };
    let data: Vec<f32> = planes.iter().flat_map(|p| p.data.iter().copied()).collect();
    let mut header = header.clone();
    if planes.len() > 1 {
        plane_axis(&mut header);
    }
    write_fits_hdus(
        path,
        &[HduSpec {
            name: "",
            dims,
            data: HduData::F32(&data),
            header,
        }],
    )
}

/// A cube's third axis is the plane number (1, 2, ...; each plane's band is in its own
/// cards): a sky WCS on axes 1-2 then says WCSAXES = 3, which astropy needs to read
/// the cube without repairing it.
fn plane_axis(header: &mut Header) {
    let Some(pos) = header.iter().position(|(k, _, _)| k == "WCSAXES") else {
        return;
    };
    header[pos].1 = Card::Int(3);
    // With a CD matrix, CDELT is ignored: the third axis then needs CD3_3.
    let cd = header.iter().any(|(k, _, _)| k.starts_with("CD1_"));
    let third = [
        card(
            "CTYPE3",
            Card::Text("PLANE".into()),
            "plane number, see BANDn",
        ),
        card("CRPIX3", Card::Real(1.0), ""),
        card("CRVAL3", Card::Real(1.0), ""),
        card(if cd { "CD3_3" } else { "CDELT3" }, Card::Real(1.0), ""),
    ];
    header.splice(pos + 1..pos + 1, third);
}

/// Pixel data of one HDU.
pub enum HduData<'a> {
    F32(&'a [f32]),
    U8(&'a [u8]),
}

/// One image HDU: `dims` in C order (slowest first, e.g. `[ny, nx]`).
pub struct HduSpec<'a> {
    pub name: &'a str,
    pub dims: Vec<usize>,
    pub data: HduData<'a>,
    pub header: Header,
}

/// A new FITS file at exactly `path`: cfitsio's disk-file create, which does not
/// parse brackets or parentheses in the name as extended file-name syntax.
fn create_fits(path: &Path) -> Result<FitsFile> {
    use std::ffi::CString;
    let c = CString::new(path.to_string_lossy().as_bytes()).context("file name contains NUL")?;
    let mut ptr: *mut fitsio_sys::fitsfile = std::ptr::null_mut();
    let mut status = 0;
    unsafe { fitsio_sys::ffdkinit(&mut ptr, c.as_ptr(), &mut status) };
    if status != 0 || ptr.is_null() {
        bail!("cannot create a FITS file (cfitsio status {status})");
    }
    Ok(unsafe { FitsFile::from_raw(ptr, fitsio::FileOpenMode::READWRITE)? })
}

/// cfitsio's text for a status code, e.g. "error writing to FITS file (106)".
fn cfitsio_error(status: i32) -> String {
    let mut buf = [0 as std::os::raw::c_char; 31];
    unsafe { fitsio_sys::ffgerr(status, buf.as_mut_ptr()) };
    let text = unsafe { std::ffi::CStr::from_ptr(buf.as_ptr()) }.to_string_lossy();
    format!("{text} (cfitsio status {status})")
}

/// Writes a multi-extension FITS file: the first spec is the primary HDU, the others
/// image extensions named by EXTNAME.
pub fn write_fits_hdus(path: &Path, hdus: &[HduSpec]) -> Result<()> {
    atomic::write_with(path, |tmp| {
        let mut f = create_fits(tmp)?;
        for (k, spec) in hdus.iter().enumerate() {
            let bitpix = match spec.data {
                HduData::F32(_) => -32,
                HduData::U8(_) => 8,
            };
            // FITS axes run fastest first.
            let mut naxes: Vec<std::os::raw::c_long> = spec
                .dims
                .iter()
                .rev()
                .map(|&d| d as std::os::raw::c_long)
                .collect();
            let mut status = 0;
            unsafe {
                fitsio_sys::ffcrim(
                    f.as_raw(),
                    bitpix,
                    naxes.len() as i32,
                    naxes.as_mut_ptr(),
                    &mut status,
                )
            };
            if status != 0 {
                bail!("cannot create HDU {k} (cfitsio status {status})");
            }
            let hdu = f.hdu(k)?;
            match spec.data {
                HduData::F32(d) => hdu.write_image(&mut f, d)?,
                HduData::U8(d) => hdu.write_image(&mut f, d)?,
            }
            if k > 0 && !spec.name.is_empty() {
                hdu.write_key(&mut f, "EXTNAME", spec.name)?;
            }
            write_cards(&mut f, &hdu, &spec.header)?;
            write_checksum(&mut f)?;
        }
        // cfitsio writes its buffers at close, and FitsFile's drop ignores that error
        // (a full disk then leaves a truncated file): flush here and check.
        let mut status = 0;
        unsafe { fitsio_sys::ffflus(f.as_raw(), &mut status) };
        if status != 0 {
            bail!("{}", cfitsio_error(status));
        }
        Ok(())
    })
    .with_context(|| format!("{}: cannot write FITS file", path.display()))
}

/// The asinh stretch of a PNG preview: `asinh(v / soft) / asinh(white / soft)` with
/// white at the 99.9th percentile of the lit pixels and the softening at 2% of it,
/// so faint dust stays visible next to the bright core.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stretch {
    pub white: f64,
    pub soft: f64,
}

impl Stretch {
    pub fn for_values<'a>(values: impl Iterator<Item = &'a f32>) -> Self {
        let mut lit: Vec<f32> = values.copied().filter(|v| *v > 0.0).collect();
        if lit.is_empty() {
            return Self {
                white: 1.0,
                soft: 0.02,
            };
        }
        let k = ((lit.len() - 1) as f64 * 0.999).round() as usize;
        let (_, white, _) = lit.select_nth_unstable_by(k, f32::total_cmp);
        let white = *white as f64;
        Self {
            white,
            soft: white * 0.02,
        }
    }

    pub fn apply(&self, v: f32) -> f64 {
        let v = (v as f64).max(0.0);
        ((v / self.soft).asinh() / (self.white / self.soft).asinh()).clamp(0.0, 1.0)
    }
}

fn save_png(path: &Path, img: image::DynamicImage) -> Result<()> {
    atomic::write_png(path, &img).with_context(|| format!("{}: cannot write PNG", path.display()))
}

/// A grey PNG, top row = the image's last row (FITS displays row 0 at the bottom).
pub fn write_png(path: &Path, img: &Image) -> Result<()> {
    let stretch = Stretch::for_values(img.data.iter());
    let mut out = image::GrayImage::new(img.width as u32, img.height as u32);
    for y in 0..img.height {
        for x in 0..img.width {
            let v = (stretch.apply(img.at(x, y)) * 255.0).round() as u8;
            out.put_pixel(x as u32, (img.height - 1 - y) as u32, image::Luma([v]));
        }
    }
    save_png(path, image::DynamicImage::ImageLuma8(out))
}

/// A colour PNG from three planes (red, green, blue) under one common stretch, so
/// that colour ratios are kept.
pub fn write_rgb_png(path: &Path, rgb: [&Image; 3]) -> Result<()> {
    let (w, h) = (rgb[0].width, rgb[0].height);
    let stretch = Stretch::for_values(rgb.iter().flat_map(|p| p.data.iter()));
    let mut out = image::RgbImage::new(w as u32, h as u32);
    for y in 0..h {
        for x in 0..w {
            let px = rgb.map(|p| (stretch.apply(p.at(x, y)) * 255.0).round() as u8);
            out.put_pixel(x as u32, (h - 1 - y) as u32, image::Rgb(px));
        }
    }
    save_png(path, image::DynamicImage::ImageRgb8(out))
}
