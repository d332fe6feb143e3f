//! Multi-band input: the planes of one FITS cube, or several single-plane files,
//! each named by its band. Where the names come from, in order: `--bands` (one name
//! per plane or file, in order), the per-plane keywords `FILTERn` or `BANDn` (as
//! `nebula3d render` writes its cubes), a cube's `FILTER` listing the planes
//! (`'B,V,R'`), a single file's `FILTER`; a 3-plane cube without names is a colour
//! photograph, planes R, G, B, taken as the bands R, V, B (G is closest to V).
//! One-band runs do not come here: a 3-plane cube stays luminance for them
//! (`PlaneChoice::Auto`).

use super::{Frame, PlaneChoice, ReadOptions, header_value, read_frame};
use anyhow::{Result, anyhow};
use std::path::{Path, PathBuf};

/// `bail!` for refused input (exit status 2): names that do not fit, files that do
/// not share a grid.
macro_rules! bail {
    ($($t:tt)*) => {
        return Err(crate::error::refused(anyhow!($($t)*)))
    };
}

/// The most two bands' WCSs may disagree, in pixels, anywhere on the frame: bands are
/// fitted pixel by pixel, not resampled.
pub const WCS_TOLERANCE_PX: f64 = 0.25;

/// One band's plane and where its name came from.
#[derive(Debug, Clone)]
pub struct BandFrame {
    pub band: String,
    pub frame: Frame,
    /// "--bands", "FILTER2", "RGB plane 1", ...
    pub named_by: String,
}

/// The bands of `paths`: one cube (its planes) or several files (one plane each).
/// `names`: `--bands`, when given. Refuses, in one line naming the file: a count of
/// names that does not match, a band twice, planes of different sizes, a plane or
/// file without a band name.
pub fn read_bands(
    paths: &[PathBuf],
    opts: &ReadOptions,
    names: Option<&[String]>,
) -> Result<Vec<BandFrame>> {
    if let PlaneChoice::Plane(k) = opts.plane {
        bail!(
            "--plane {k} with --bands: every plane of a cube is a band; drop --plane, or drop --bands to fit plane {k} alone"
        );
    }
    let out = match paths {
        [] => bail!("no input file"),
        [one] => read_cube(one, opts, names)?,
        many => read_files(many, opts, names)?,
    };
    for (i, b) in out.iter().enumerate() {
        if b.band.trim().is_empty() {
            bail!(
                "{}: band {} has an empty name",
                b.frame.path.display(),
                i + 1
            );
        }
        if let Some(o) = out[..i]
            .iter()
            .find(|o| o.band.eq_ignore_ascii_case(&b.band))
        {
            bail!(
                "{}: band {} is given twice ({} and {})",
                b.frame.path.display(),
                b.band,
                o.named_by,
                b.named_by
            );
        }
        let f = &out[0].frame;
        if (b.frame.width, b.frame.height) != (f.width, f.height) {
            bail!(
                "{}: band {} is {}x{} pixels but band {} ({}) is {}x{}; several bands need one pixel grid",
                b.frame.path.display(),
                b.band,
                b.frame.width,
                b.frame.height,
                out[0].band,
                f.path.display(),
                f.width,
                f.height
            );
        }
    }
    if paths.len() > 1 {
        same_grid(&out)?;
    }
    Ok(out)
}

/// Several files: their WCSs (where they have one) agree within
/// [`WCS_TOLERANCE_PX`] at the frame's corners and centre, else refused by name.
fn same_grid(bands: &[BandFrame]) -> Result<()> {
    let wcs_of = |b: &BandFrame| super::wcs::Wcs::from_cards(&b.frame.cards).ok().flatten();
    let Some(w0) = wcs_of(&bands[0]) else {
        return Ok(());
    };
    let f0 = &bands[0].frame;
    let (w, h) = (f0.width as f64, f0.height as f64);
    let points = [(1.0, 1.0), (w, 1.0), (1.0, h), (w, h), (w / 2.0, h / 2.0)];
    let sys = |x: &super::wcs::Wcs| x.frame().map(|f| f.describe()).unwrap_or("?");
    for b in &bands[1..] {
        let Some(wb) = wcs_of(b) else { continue };
        if sys(&w0) != sys(&wb) {
            bail!(
                "{}: its WCS is in {} but {}'s is in {}; several bands need one pixel grid (reproject the files onto one first)",
                b.frame.path.display(),
                sys(&wb),
                f0.path.display(),
                sys(&w0)
            );
        }
        for &(x, y) in &points {
            let (lon, lat) = w0.pixel_to_world(x, y);
            let d = match wb.world_to_pixel(lon, lat) {
                Some((bx, by)) => (bx - x).hypot(by - y),
                None => f64::INFINITY,
            };
            if d.is_nan() || d > WCS_TOLERANCE_PX {
                bail!(
                    "{}: its WCS puts the sky at pixel ({x:.0}, {y:.0}) of {} {} px away (more than {WCS_TOLERANCE_PX}); several bands are fitted pixel by pixel on one grid, not resampled: reproject the files onto one grid first",
                    b.frame.path.display(),
                    f0.path.display(),
                    crate::error::num(d)
                );
            }
        }
    }
    Ok(())
}

/// `--bands` names `given` where the file says `header` (FILTER and the like): refused
/// when both are names and differ (case aside), rather than the header silently lost.
fn agree(path: &Path, given: &str, key: &str, header: Option<&str>) -> Result<()> {
    // A name the dust model does not know is refused later, by that name.
    let known = |n: &str| {
        crate::model::catalog::DustModel::default_model()
            .band(n)
            .is_ok()
    };
    if let Some(hv) = header
        && known(given)
        && !hv.trim().is_empty()
        && !hv.trim().eq_ignore_ascii_case(given.trim())
    {
        bail!(
            "{}: --bands names it {given} but its {key} says '{}'; give the header's band, or fix the header",
            path.display(),
            hv.trim()
        );
    }
    Ok(())
}

fn split_names(s: &str) -> Vec<String> {
    s.split([',', ' ', ';'])
        .map(|t| t.trim().to_string())
        .filter(|t| !t.is_empty())
        .collect()
}

fn read_cube(path: &Path, opts: &ReadOptions, names: Option<&[String]>) -> Result<Vec<BandFrame>> {
    let plane = |k: usize| {
        read_frame(
            path,
            &ReadOptions {
                plane: PlaneChoice::Plane(k),
                ..opts.clone()
            },
        )
    };
    let first = plane(1)?;
    let planes = header_value(&first.cards, "NAXIS3")
        .and_then(|v| v.trim().parse::<usize>().ok())
        .unwrap_or(1);
    let filter = first.key("FILTER");
    let listed = filter.as_deref().map(split_names).unwrap_or_default();
    let name_of = |k: usize| -> Result<(String, String)> {
        if let Some(n) = names {
            if n.len() != planes {
                bail!(
                    "{}: --bands names {} band(s) but the file has {planes} plane(s)",
                    path.display(),
                    n.len()
                );
            }
            let header = [format!("FILTER{k}"), format!("BAND{k}")]
                .into_iter()
                .find_map(|key| first.key(&key).map(|v| (key, v)))
                .or_else(|| {
                    (planes > 1 && listed.len() == planes)
                        .then(|| ("FILTER".to_string(), listed[k - 1].clone()))
                })
                .or_else(|| {
                    (planes == 1)
                        .then(|| filter.clone().map(|f| ("FILTER".to_string(), f)))
                        .flatten()
                });
            if let Some((key, v)) = &header {
                agree(path, &n[k - 1], key, Some(v))?;
            }
            return Ok((n[k - 1].clone(), "--bands".into()));
        }
        for key in [format!("FILTER{k}"), format!("BAND{k}")] {
            if let Some(v) = first.key(&key) {
                return Ok((v, key));
            }
        }
        if planes > 1 && listed.len() == planes {
            return Ok((listed[k - 1].clone(), "FILTER".into()));
        }
        if planes == 1
            && let Some(f) = &filter
        {
            return Ok((f.clone(), "FILTER".into()));
        }
        if planes == 3 {
            let rgb = ["R", "V", "B"];
            return Ok((rgb[k - 1].into(), format!("RGB plane {k}")));
        }
        bail!(
            "{}: plane {k} of {planes} has no band name (FILTER{k} or BAND{k}); name the planes with --bands",
            path.display()
        )
    };
    let mut out = vec![];
    for k in 1..=planes {
        let (band, named_by) = name_of(k)?;
        let frame = if k == 1 { first.clone() } else { plane(k)? };
        out.push(BandFrame {
            band,
            frame,
            named_by,
        });
    }
    Ok(out)
}

fn read_files(
    paths: &[PathBuf],
    opts: &ReadOptions,
    names: Option<&[String]>,
) -> Result<Vec<BandFrame>> {
    if let Some(n) = names
        && n.len() != paths.len()
    {
        bail!(
            "--bands names {} band(s) for {} input files",
            n.len(),
            paths.len()
        );
    }
    paths
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let frame = read_frame(p, opts)?;
            if frame.key("NAXIS3").is_some_and(|v| v.trim() != "1") {
                bail!(
                    "{}: a cube; with several input files each is one band's image",
                    p.display()
                );
            }
            let (band, named_by) = match names {
                Some(n) => {
                    agree(p, &n[i], "FILTER", frame.key("FILTER").as_deref())?;
                    (n[i].clone(), "--bands".to_string())
                }
                None => match frame.key("FILTER") {
                    Some(f) => (f, format!("FILTER of {}", p.display())),
                    None => bail!(
                        "{}: no FILTER keyword to name its band; name the files' bands with --bands",
                        p.display()
                    ),
                },
            };
            Ok(BandFrame {
                band,
                frame,
                named_by,
            })
        })
        .collect()
}
