//! Prepare for several bands: each band's plane of the input cube is prepared on its
//! own (its background, noise, saturation and PSF), around the star found in the
//! first band, so that every band has one crop and one pixel grid; the masks (stars,
//! glare, blanks, saturation) are then joined: a pixel masked in one band is masked
//! in all, so that no band's colour is compared with another band's guess.

use super::{PrepareOptions, Prepared, StarLocator, prepare};
use crate::ingest::PlaneChoice;
use anyhow::{Result, anyhow};
use std::path::{Path, PathBuf};

/// Band `k` (0-based) of `names` is plane `k + 1` of the one input cube, or the
/// `k`-th of several input files (one band each, as `ingest::bands::read_bands`).
pub fn prepare_bands(
    inputs: &[PathBuf],
    opts: &PrepareOptions,
    names: &[String],
) -> Result<Vec<Prepared>> {
    let mut out: Vec<Prepared> = vec![];
    for (k, name) in names.iter().enumerate() {
        let mut o = opts.clone();
        let input: &Path = match inputs {
            [cube] => {
                o.read.plane = PlaneChoice::Plane(k + 1);
                cube
            }
            files => files
                .get(k)
                .ok_or_else(|| anyhow!("band {name}: no input file for it"))?,
        };
        if let Some(p0) = out.first() {
            o.star = StarLocator::Pixel(p0.star_frame.0, p0.star_frame.1);
        }
        out.push(prepare(input, &o).map_err(|e| anyhow!("band {name}: {e:#}"))?);
    }
    Ok(out)
}

/// Every band's target and weight (1/variance) at `n × n`, row 0 at the bottom, with
/// the bands' masks joined (weight 0 wherever one band has 0).
pub fn targets_at(prepared: &[Prepared], n: usize) -> Result<Vec<(Vec<f64>, Vec<f64>)>> {
    let mut tw = vec![];
    for p in prepared {
        let (img, _) = p.at_resolution(n)?;
        let t: Vec<f64> = img.value.iter().map(|&v| v as f64).collect();
        let w: Vec<f64> = img.weight().iter().map(|&w| w as f64).collect();
        tw.push((t, w));
    }
    for q in 0..n * n {
        if tw.iter().any(|(_, w): &(Vec<f64>, Vec<f64>)| w[q] <= 0.0) {
            tw.iter_mut().for_each(|(_, w)| w[q] = 0.0);
        }
    }
    Ok(tw)
}
