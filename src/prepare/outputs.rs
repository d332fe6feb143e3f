//! What `prepare` writes: target.fits (target, WEIGHT, MASK, provenance cards) and
//! mask.png (what was subtracted and what was masked).

use super::{MASK_BLANK, MASK_GLARE, MASK_SATURATED, MASK_STAR, MASK_USER, Prepared};
use anyhow::{Context, Result};
use std::path::Path;

/// SHA-256 of a file, as "sha256:HEX".
pub fn checksum(path: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut f =
        std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let k = f.read(&mut buf)?;
        if k == 0 {
            break;
        }
        h.update(&buf[..k]);
    }
    let hex: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("sha256:{hex}"))
}

/// Header cards shared by target.fits and later outputs: what was done to the frame.
pub fn provenance_cards(p: &Prepared) -> crate::io::output::Header {
    use crate::io::output::{Card, card};
    let (tx, ty) = p.star_target();
    let name = p
        .frame_path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut h = vec![
        card(
            "BUNIT",
            Card::Text(p.unit.clone()),
            "unit of the input frame",
        ),
        card(
            "FRAME",
            Card::Text(name.chars().take(68).collect()),
            "input frame",
        ),
        card(
            "FRAMESUM",
            Card::Text(p.checksum.clone()),
            "checksum of the input frame",
        ),
        card(
            "SKY",
            Card::Real(p.sky),
            "sky level subtracted (frame units)",
        ),
        card(
            "SKYSIG",
            Card::Real(p.sky_sigma),
            "sky noise per frame pixel",
        ),
        card("PSFFWHM", Card::Real(p.psf_fwhm), "PSF FWHM, frame pixels"),
        card("PSFBETA", Card::Real(p.psf_beta), "PSF Moffat beta"),
        card(
            "PSFNSTAR",
            Card::Int(p.psf_stars as i64),
            "stars the PSF rests on (0 = default)",
        ),
        card(
            "SKYMODEL",
            Card::Text(p.background.to_string()),
            "background subtracted",
        ),
        card(
            "STARX",
            Card::Real(tx),
            "illuminating star, this image, 1-based",
        ),
        card(
            "STARY",
            Card::Real(ty),
            "illuminating star, this image, 1-based",
        ),
        card(
            "STARFX",
            Card::Real(p.star_frame.0),
            "illuminating star, input frame, 1-based",
        ),
        card(
            "STARFY",
            Card::Real(p.star_frame.1),
            "illuminating star, input frame, 1-based",
        ),
        card(
            "CROPX0",
            Card::Int(p.crop_origin.0 as i64 + 1),
            "first frame column of the crop, 1-based",
        ),
        card(
            "CROPY0",
            Card::Int(p.crop_origin.1 as i64 + 1),
            "first frame row of the crop, 1-based",
        ),
        card(
            "CROPSIZE",
            Card::Int(p.fine.side as i64),
            "crop side, frame pixels",
        ),
        card(
            "RESAMPLE",
            Card::Real(p.fine.side as f64 / p.target.side as f64),
            "frame pixels per pixel",
        ),
        card(
            "NSTARS",
            Card::Int(p.count(MASK_STAR) as i64),
            "foreground stars masked",
        ),
        card(
            "NSAT",
            Card::Int(p.count(MASK_SATURATED) as i64),
            "saturated stars and trails masked",
        ),
        card(
            "NGLARE",
            Card::Int(p.count(MASK_GLARE) as i64),
            "central star glare masks",
        ),
    ];
    h.push(card(
        "NSUB",
        Card::Int(p.sources.iter().filter(|s| s.subtracted).count() as i64),
        "star models subtracted",
    ));
    if let Some(f) = p.star_flux {
        h.push(card(
            "STARFLUX",
            Card::Real(f),
            "central star total counts, fitted Moffat",
        ));
        h.push(card(
            "STARSAT",
            Card::Int(p.star_saturated as i64),
            "1 = central star saturated (flux from wings)",
        ));
    }
    if let Some(g) = p.gain {
        h.push(card("GAIN", Card::Real(g), "e-/ADU used for Poisson noise"));
    }
    h
}

/// Writes DIR/target.fits (target, WEIGHT, MASK) and DIR/mask.png.
pub fn write_outputs(p: &Prepared, dir: &Path) -> Result<()> {
    use crate::io::output::{Card, HduData, HduSpec, card, write_fits_hdus};
    std::fs::create_dir_all(dir)
        .with_context(|| format!("{}: cannot create the folder", dir.display()))?;
    let n = p.target.side;
    let mut header = provenance_cards(p);
    if let Some(w) = &p.wcs {
        header.extend(w.cards());
    }
    let input = std::fs::canonicalize(&p.frame_path).unwrap_or_else(|_| p.frame_path.clone());
    header.extend(crate::io::headers::provenance_cards(
        &crate::io::volume::Provenance {
            input_file: input.display().to_string(),
            input_checksum: p.checksum.clone(),
            object: crate::io::headers::object_of(&p.frame.cards).unwrap_or_default(),
            ..Default::default()
        },
        &[format!("prepared from {}", p.frame_origin)],
    ));
    let weight = p.target.weight();
    let mut wh = vec![card(
        "BUNIT",
        Card::Text(format!("1/({})^2", p.unit)),
        "1/sigma^2; 0 = no information",
    )];
    let mut mh = vec![card(
        "MASKBITS",
        Card::Text("1 blank 2 star 4 saturated 8 glare 16 user".into()),
        "mask bit meanings",
    )];
    if let Some(w) = &p.wcs {
        wh.extend(w.cards());
        mh.extend(w.cards());
    }
    write_fits_hdus(
        &dir.join("target.fits"),
        &[
            HduSpec {
                name: "TARGET",
                dims: vec![n, n],
                data: HduData::F32(&p.target.value),
                header,
            },
            HduSpec {
                name: "WEIGHT",
                dims: vec![n, n],
                data: HduData::F32(&weight),
                header: wh,
            },
            HduSpec {
                name: "MASK",
                dims: vec![n, n],
                data: HduData::U8(&p.target.mask),
                header: mh,
            },
        ],
    )?;
    write_mask_png(p, &dir.join("mask.png"))
}

/// The frame with every mask and the crop drawn, for a person to check at a glance:
/// left the frame as read, with red foreground stars, yellow saturation, cyan glare,
/// magenta user mask and blanks, blue where star models were subtracted; right the
/// frame after subtraction with the same masks; green crop, a cross at the star.
/// The colour of a masked pixel, by why it is masked (the central star's glare,
/// saturation, a star, the user's mask or a blank); None where unmasked.
pub fn mask_tint(bits: u8) -> Option<[u8; 3]> {
    if bits & MASK_GLARE != 0 {
        Some([0, 220, 255])
    } else if bits & MASK_SATURATED != 0 {
        Some([255, 220, 0])
    } else if bits & MASK_STAR != 0 {
        Some([255, 40, 40])
    } else if bits & (MASK_USER | MASK_BLANK) != 0 {
        Some([255, 0, 255])
    } else {
        None
    }
}

/// A grey level, half-way to `tint` where there is one.
pub fn tinted(g: u8, tint: Option<[u8; 3]>) -> [u8; 3] {
    match tint {
        Some(t) => [0, 1, 2].map(|c| ((g as u16 + t[c] as u16) / 2) as u8),
        None => [g, g, g],
    }
}

pub fn write_mask_png(p: &Prepared, path: &Path) -> Result<()> {
    let frame = &p.frame;
    let (w, h) = (frame.width, frame.height);
    // Big frames are shown shrunk so the picture stays a glance (at most 2048 px).
    let step = w.max(h).div_ceil(1024).max(1);
    let (ow, oh) = (w.div_ceil(step), h.div_ceil(step));
    let flat: Vec<f32> = frame
        .data
        .iter()
        .zip(&p.sky_model)
        .map(|(v, b)| v - b)
        .filter(|v| v.is_finite())
        .collect();
    let stretch = crate::io::output::Stretch::for_values(flat.iter());
    let mask = &p.frame_mask;
    let gap = 4usize;
    let mut img = image::RgbImage::new((2 * ow + gap) as u32, oh as u32);
    let floor = p.sky_sigma as f32;
    for oy in 0..oh {
        for ox in 0..ow {
            let (x, y) = (ox * step, oy * step);
            let i = y * w + x;
            let v = frame.data[i];
            let sub = p.subtracted.get(i).copied().unwrap_or(0.0);
            let bg = p.sky_model.get(i).copied().unwrap_or(p.sky as f32);
            for panel in 0..2 {
                let shown = if panel == 0 { v - bg } else { v - bg - sub };
                let g = if shown.is_finite() {
                    (stretch.apply(shown) * 255.0) as u8
                } else {
                    0
                };
                let tint = mask_tint(mask[i]).or_else(|| {
                    // Where a star's model was subtracted (left panel: the frame as read).
                    (panel == 0 && sub > floor).then_some([60, 90, 255])
                });
                let px = tinted(g, tint);
                let col = ox + panel * (ow + gap);
                img.put_pixel(col as u32, (oh - 1 - oy) as u32, image::Rgb(px));
            }
        }
    }
    let (x0, y0, s) = (p.crop_origin.0, p.crop_origin.1, p.fine.side);
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        let (ox, oy) = (x / step, y / step);
        if ox < ow && oy < oh {
            for panel in 0..2 {
                img.put_pixel(
                    (ox + panel * (ow + gap)) as u32,
                    (oh - 1 - oy) as u32,
                    image::Rgb(c),
                );
            }
        }
    };
    for k in 0..s {
        for (x, y) in [
            (x0 + k, y0),
            (x0 + k, y0 + s - 1),
            (x0, y0 + k),
            (x0 + s - 1, y0 + k),
        ] {
            put(x, y, [0, 255, 0]);
        }
    }
    let (cx, cy) = (
        (p.star_frame.0 - 1.0).round() as isize,
        (p.star_frame.1 - 1.0).round() as isize,
    );
    for d in -6isize..=6 {
        for (x, y) in [(cx + d, cy), (cx, cy + d)] {
            if x >= 0 && y >= 0 {
                put(x as usize, y as usize, [0, 255, 0]);
            }
        }
    }
    crate::io::atomic::write_with(path, |tmp| {
        image::DynamicImage::ImageRgb8(img).save_with_format(tmp, image::ImageFormat::Png)?;
        Ok(())
    })
    .with_context(|| format!("{}: cannot write PNG", path.display()))
}
