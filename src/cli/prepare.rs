//! `nebula3d prepare`: the target a fit would use, and its mask picture.

use super::Reporter;
use super::args::PrepareArgs;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct PrepareCmd {
    /// Input frame: FITS (.fits, .fit, .fts, .gz, .fz) or a PNG, JPEG or TIFF picture.
    pub input: PathBuf,
    /// Output folder (target.fits, mask.png).
    #[arg(long, short)]
    pub out: PathBuf,
    #[command(flatten)]
    pub prep: PrepareArgs,
}

pub fn prepare_cmd(a: &PrepareCmd, rep: &Reporter) -> Result<()> {
    use crate::prepare::{MASK_GLARE, MASK_SATURATED, MASK_STAR};
    let opts = a.prep.options().map_err(super::invalid)?;
    let t0 = Instant::now();
    // A reconstruct may be writing target.fits and mask.png here: one run at a time.
    let _lock = super::reconstruct::lock_out(&a.out)?;
    let bar = super::progress_bar(rep, crate::prepare::STAGES.len() as u64, "prepare");
    // The stage that runs, and how many of the stages are done (one may be skipped:
    // the PSF is measured on the models only where too few stars were isolated).
    let stages = &crate::prepare::STAGES;
    let p = crate::prepare::prepare_with(&a.input, &opts, &mut |stage| {
        let done = stages
            .iter()
            .position(|s| *s == stage)
            .unwrap_or(stages.len());
        bar.set_message(format!("prepare: {stage}"));
        bar.set_position(done as u64);
    });
    bar.finish_and_clear();
    let p = p?;
    let kept = check_weights(&a.input, &p)?;
    crate::prepare::write_outputs(&p, &a.out)?;
    let (tx, ty) = p.star_target();
    rep.say(format!(
        "{}: {} ({}x{})",
        a.input.display(),
        p.frame_origin,
        p.frame_size.0,
        p.frame_size.1
    ));
    rep.say(&p.star_note);
    rep.say(&p.psf_note);
    rep.say(p.noise.note());
    rep.say(format!(
        "sky ({}) {:.6e} +- {:.3e} {} per pixel subtracted; star models subtracted: {} foreground, {} saturated, {} central (their uncertain cores masked)",
        p.background,
        p.sky,
        p.sky_sigma,
        p.unit,
        p.count(MASK_STAR),
        p.count(MASK_SATURATED),
        p.count(MASK_GLARE)
    ));
    if let Some(f) = p.star_flux {
        rep.say(format!(
            "central star: fitted total {f:.6e} {} (summed over its PSF){}",
            p.unit,
            if p.star_saturated {
                ", saturated: from its wings"
            } else {
                ""
            }
        ));
    }
    rep.say(format!(
        "crop {} px at ({}, {}) resampled to {}x{} ({:.1}% of pixels kept); star at ({tx:.2}, {ty:.2}) in the target; wrote {} and {} in {:.1} s",
        p.fine.side,
        p.crop_origin.0 + 1,
        p.crop_origin.1 + 1,
        p.target.side,
        p.target.side,
        100.0 * kept as f64 / (p.target.side * p.target.side) as f64,
        a.out.join("target.fits").display(),
        a.out.join("mask.png").display(),
        t0.elapsed().as_secs_f64()
    ));
    rep.json(serde_json::json!({
        "command": "prepare",
        "input": a.input,
        "star_frame": [p.star_frame.0, p.star_frame.1],
        "star_target": [tx, ty],
        "sky": p.sky, "sky_sigma": p.sky_sigma, "psf_fwhm": p.psf_fwhm, "psf_beta": p.psf_beta,
        "psf_stars": p.psf_stars, "star_flux": p.star_flux, "star_saturated": p.star_saturated,
        "stars_masked": p.count(MASK_STAR), "saturated_masked": p.count(MASK_SATURATED),
        "crop": [p.crop_origin.0 + 1, p.crop_origin.1 + 1, p.fine.side],
        "resolution": p.target.side,
    }));
    Ok(())
}

/// Pixels that carry weight (a finite, positive variance whose inverse is finite in
/// float32); none at all is refused: a frame of values near 1e-36 has variances that
/// underflow, and "98% kept" would be a lie about a target that constrains nothing.
pub fn check_weights(input: &std::path::Path, p: &crate::prepare::Prepared) -> Result<usize> {
    let kept = p
        .target
        .weight()
        .iter()
        .filter(|w| w.is_finite() && **w > 0.0)
        .count();
    if kept == 0 {
        let peak = p.target.value.iter().fold(0f32, |m, v| m.max(v.abs()));
        return Err(super::invalid(anyhow::anyhow!(
            "{}: no pixel of the prepared target carries weight (peak {peak:e} {}): its \
             noise is below what float32 holds; scale the frame (e.g. to counts) and try again",
            input.display(),
            p.unit
        )));
    }
    Ok(kept)
}
