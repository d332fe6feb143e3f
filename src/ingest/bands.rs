//! Multi-band input: the planes of one FITS cube, or several single-plane files,
//! each named by its band. Where the names come from, in order: `--bands` (one name
//! per plane or file, in order), the per-plane keywords `FILTERn` or `BANDn` (as
//! `nebula3d render` writes its cubes), a cube's `FILTER` listing the planes
//! (`'B,V,R'`), a single file's `FILTER`; a 3-plane cube without names is a colour
//! photograph, planes R, G, B, taken as the bands R, V, B (G is closest to V).
//! One-band runs do not come here: a 3-plane cube stays luminance for them
//! (`PlaneChoice::Auto`).

use super::{Frame, PlaneChoice, ReadOptions, header_value, read_frame};
use anyhow::{Result, bail};
use std::path::{Path, PathBuf};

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
    Ok(out)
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
                Some(n) => (n[i].clone(), "--bands".to_string()),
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
