//! Where the illuminating star is (as given, from the header's OBJECT through the
//! nebula catalog and the WCS, or the brightest point source near the centre), and
//! the crop around it.

use super::stars::{Saturation, part_centre};
use super::{PrepareOptions, StarLocator};
use crate::ingest::Frame;
use crate::ingest::wcs::Wcs;
use anyhow::{Result, anyhow};
use std::path::Path;

/// The largest flat-topped compact core (a plateau of pixels within 1% of its top,
/// at most 40 px in equivalent radius, whose surroundings 2–5 px out fall well below
/// it towards the frame's median) whose centre lies within max(`radius`, its own
/// radius) of (x, y), 0-based: a processed photograph's clipped star. Returns the
/// plateau's centroid and equivalent radius.
fn flat_core_near(frame: &Frame, x: f64, y: f64, radius: f64) -> Option<(f64, f64, f64)> {
    let (w, h, data) = (frame.width, frame.height, &frame.data);
    let med = super::stats::median(data).unwrap_or(0.0);
    let reach = 2.0 * radius + 40.0;
    let (x0, x1) = (
        (x - reach).floor().max(0.0) as usize,
        ((x + reach).ceil().max(0.0) as usize).min(w - 1),
    );
    let (y0, y1) = (
        (y - reach).floor().max(0.0) as usize,
        ((y + reach).ceil().max(0.0) as usize).min(h - 1),
    );
    let mut seen = vec![false; w * h];
    let mut best: Option<(f64, f64, f64)> = None;
    for py in y0..=y1 {
        for px in x0..=x1 {
            let i = py * w + px;
            let v = data[i] as f64;
            if seen[i] || !v.is_finite() || v <= med || !super::psf::flat_top(data, w, h, px, py) {
                continue;
            }
            let tol = 0.01 * (v - med);
            let mut part = vec![i];
            let mut k = 0;
            seen[i] = true;
            while k < part.len() && part.len() <= 6000 {
                let j = part[k];
                k += 1;
                let (jx, jy) = ((j % w) as isize, (j / w) as isize);
                for (dx, dy) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
                    let (nx, ny) = (jx + dx, jy + dy);
                    if nx < 0 || ny < 0 || nx >= w as isize || ny >= h as isize {
                        continue;
                    }
                    let n = ny as usize * w + nx as usize;
                    if !seen[n] && ((data[n] as f64) - v).abs() <= tol {
                        seen[n] = true;
                        part.push(n);
                    }
                }
            }
            let r_eq = (part.len() as f64 / std::f64::consts::PI).sqrt();
            if part.len() < 3 || r_eq > 40.0 {
                continue;
            }
            let (cx, cy) = super::stats::centroid(&part, w);
            if (cx - x).hypot(cy - y) > radius.max(r_eq) {
                continue;
            }
            // Its surroundings fall well below the top, as a star's profile does.
            let ring = super::stats::annulus_medians(
                data,
                data,
                w,
                h,
                cx.round() as usize,
                cy.round() as usize,
                r_eq + 2.0,
                r_eq + 5.0,
            )
            .0;
            if ring - med < 0.8 * (v - med) && best.is_none_or(|b| r_eq > b.2) {
                best = Some((cx, cy, r_eq));
            }
        }
    }
    best
}

/// The brightest source (saturated part, else a flat-topped compact core, else
/// candidate) within `radius` of (x, y), 0-based, if any; the radius grows with a
/// core's size.
fn brightest_near(
    frame: &Frame,
    sat: &Saturation,
    cands: &[(usize, usize, f64, f64)],
    x: f64,
    y: f64,
    radius: f64,
) -> Option<(f64, f64)> {
    let w = frame.width;
    let mut best: Option<(f64, f64, f64)> = None;
    for c in &sat.parts {
        let (cx, cy, r) = part_centre(c, w);
        if (cx - x).hypot(cy - y) <= radius.max(r) + 1.5 && best.is_none_or(|b| r > b.2) {
            best = Some((cx, cy, r));
        }
    }
    if let Some((cx, cy, _)) = best {
        return Some((cx, cy));
    }
    if let Some((cx, cy, _)) = flat_core_near(frame, x, y, radius) {
        return Some((cx, cy));
    }
    cands
        .iter()
        .filter(|c| (c.0 as f64 - x).hypot(c.1 as f64 - y) <= radius && !sat.pixels[c.1 * w + c.0])
        .max_by(|a, b| (a.2).total_cmp(&b.2))
        .map(|c| (c.0 as f64, c.1 as f64))
}

/// The star in FITS 1-based pixels and a sentence saying how it was found.
pub fn locate(
    how: StarLocator,
    frame: &Frame,
    wcs: Option<&Wcs>,
    sat: &Saturation,
    cands: &[(usize, usize, f64, f64)],
    fwhm: f64,
    input: &Path,
) -> Result<((f64, f64), String)> {
    // A position that cannot be used is refused input (exit status 2).
    let ctx = |msg: String| crate::error::refused(anyhow!("{}: {msg}", input.display()));
    let (w, h) = (frame.width, frame.height);
    let given = match how {
        StarLocator::Pixel(x, y) => Some(crate::ingest::GivenStar::Pixel(x, y)),
        StarLocator::RaDec(ra, dec) => Some(crate::ingest::GivenStar::RaDec(ra, dec)),
        StarLocator::Auto => None,
    };
    if let Some(g) = given {
        return crate::ingest::place_star(g, frame, wcs, input);
    }
    match how {
        StarLocator::Pixel(..) | StarLocator::RaDec(..) => unreachable!("placed above"),
        StarLocator::Auto => {
            // The header's OBJECT, if the catalog knows it and the WCS puts its star
            // on the frame.
            if let Some(obj) = frame
                .key("OBJECT")
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty())
                && let Ok(neb) = crate::model::catalog::find_nebula(&obj)
                && let Some(wcs) = wcs
                && let Ok(Some((x, y))) = wcs.radec_to_pixel(neb.ra_deg, neb.dec_deg)
                && x >= 0.5
                && y >= 0.5
                && x <= w as f64 + 0.5
                && y <= h as f64 + 0.5
            {
                // Catalogue positions and fitted WCSs are approximate: the brightest
                // point source within a few FWHM (at least 8 px) is the star.
                let r = (3.0 * fwhm).max(8.0);
                return Ok(
                    match brightest_near(frame, sat, cands, x - 1.0, y - 1.0, r) {
                        Some((px, py)) => {
                            let (px, py) = (px + 1.0, py + 1.0);
                            (
                                (px, py),
                                format!(
                                    "OBJECT '{obj}' is {} in the catalog: {} at RA {}, Dec {} -> pixel ({x:.1}, {y:.1}); the brightest point source (saturated or flat-topped cores first) within {r:.0} px is at ({px:.1}, {py:.1})",
                                    neb.name, neb.star, neb.ra_deg, neb.dec_deg
                                ),
                            )
                        }
                        None => (
                            (x, y),
                            format!(
                                "OBJECT '{obj}' is {} in the catalog: {} at RA {}, Dec {} -> pixel ({x:.2}, {y:.2}) (no point source within {r:.0} px; the catalogue position is used)",
                                neb.name, neb.star, neb.ra_deg, neb.dec_deg
                            ),
                        ),
                    },
                );
            }
            let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
            let near =
                |x: f64, y: f64| (x - cx).abs() < w as f64 / 4.0 && (y - cy).abs() < h as f64 / 4.0;
            let mut best: Option<(f64, f64, f64)> = None;
            for c in &sat.parts {
                let (sx, sy, _) = part_centre(c, w);
                let flux = c.len() as f64 * 1e300_f64.sqrt();
                if near(sx, sy) && best.is_none_or(|b| flux > b.2) {
                    best = Some((sx, sy, flux));
                }
            }
            for &(x, y, f, _) in cands {
                if near(x as f64, y as f64)
                    && best.is_none_or(|b| f > b.2)
                    && !sat.pixels[y * w + x]
                {
                    best = Some((x as f64, y as f64, f));
                }
            }
            let (x, y, _) = best.ok_or_else(|| ctx("found no compact source near the frame's centre; give --star-pixel X,Y or --star-radec RA,DEC".into()))?;
            let (x, y) = (x + 1.0, y + 1.0);
            let why = match frame.key("OBJECT") {
                Some(o) if !o.trim().is_empty() => format!(
                    " (OBJECT '{}' gave no position: not in the catalog, or no WCS)",
                    o.trim()
                ),
                _ => String::new(),
            };
            Ok((
                (x, y),
                format!(
                    "found the illuminating star at pixel ({x:.1}, {y:.1}), the brightest compact source near the centre{why}"
                ),
            ))
        }
    }
}

/// Crop: a square centred on the star, the largest inside the frame by default.
/// Returns the 0-based origin, side and output resolution.
/// `bail!` for refused input (exit status 2).
macro_rules! refuse {
    ($($t:tt)*) => {
        return Err(crate::error::refused(anyhow!($($t)*)))
    };
}

pub fn crop(
    opts: &PrepareOptions,
    star: (f64, f64),
    w: usize,
    h: usize,
    input: &Path,
) -> Result<(usize, usize, usize, usize)> {
    let (sx, sy) = star;
    let (px, py) = (sx - 0.5, sy - 0.5); // star in 0-based edge coordinates
    let room = px.min(w as f64 - px).min(py).min(h as f64 - py);
    let side = match opts.crop {
        Some(0) => {
            return Err(crate::error::refused(anyhow!(
                "--crop must be at least 1 pixel"
            )));
        }
        Some(s) => s,
        None => ((2.0 * room).floor() as usize).max(1),
    };
    if side > w.min(h) {
        refuse!(
            "{}: a crop of {side} pixels is larger than the {w}x{h} frame",
            input.display()
        );
    }
    let place = |p: f64, n: usize, side: usize| -> Option<usize> {
        let o = (p - side as f64 / 2.0).round();
        (o >= 0.0 && o + side as f64 <= n as f64).then_some(o as usize)
    };
    let mut side = side;
    let (x0, y0) = loop {
        match (place(px, w, side), place(py, h, side)) {
            (Some(x0), Some(y0)) => break (x0, y0),
            // Rounding can push the default square out by a pixel: one smaller.
            _ if opts.crop.is_none() && side > 1 => side -= 1,
            _ => refuse!(
                "{}: a crop of {side} pixels centred on the star at ({sx:.1}, {sy:.1}) runs off the edge of the {w}x{h} frame",
                input.display()
            ),
        }
    };
    let resolution = opts.resolution.unwrap_or(side);
    if resolution > side {
        refuse!(
            "{}: resolution {resolution} exceeds the crop of {side} pixels",
            input.display()
        );
    }
    Ok((x0, y0, side, resolution))
}
