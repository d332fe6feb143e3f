//! Spectral re-rendering (the paper's Section 6 and Fig. 7): the grayscale fit is
//! rendered again per band with wavelength-dependent dust (albedo, g, and kappa
//! scaled by A_lambda / A_input) and a blackbody star normalised to the fit's
//! luminosity in the input band. Blue comes from scattering, red from extinction.

use crate::model::catalog::{DustModel, planck};
use crate::model::dust::Dust;
use crate::model::scene::{Camera, Scene, Star};
use crate::model::volume::Volume;
use crate::render::{Backend, Image};
use anyhow::{Result, bail};

/// One band's physics.
#[derive(Debug, Clone, PartialEq)]
pub struct BandSetup {
    pub name: String,
    pub wavelength_um: f64,
    pub dust: Dust,
    pub luminosity: f64,
}

/// Dust and star luminosity per band for a volume fitted in `input_band` with
/// extinction `kappa_fit` and luminosity `l_fit`, around a star of `teff_k`.
pub fn band_setups(
    model: &DustModel,
    bands: &[String],
    input_band: &str,
    kappa_fit: f64,
    l_fit: f64,
    teff_k: f64,
) -> Result<Vec<BandSetup>> {
    if bands.is_empty() {
        bail!("no bands given");
    }
    if !(teff_k.is_finite() && teff_k > 0.0) {
        bail!("star temperature {teff_k} K must be positive");
    }
    let input = model.band(input_band)?;
    bands
        .iter()
        .map(|name| {
            let b = model.band(name)?;
            let dust = Dust::new(b.albedo, b.g, kappa_fit * b.a_over_av / input.a_over_av)?;
            let luminosity =
                l_fit * planck(b.wavelength_um, teff_k) / planck(input.wavelength_um, teff_k);
            Ok(BandSetup {
                name: b.name.clone(),
                wavelength_um: b.wavelength_um,
                dust,
                luminosity,
            })
        })
        .collect()
}

/// Renders every band with the grayscale renderer, that band's dust and every star:
/// `stars` holds each star's position and its band setups (`band_setups` with that
/// star's luminosity and temperature); the dust is the same for all stars.
pub fn render_bands(
    backend: &mut dyn Backend,
    volume: &Volume,
    stars: &[(glam::DVec3, Vec<BandSetup>)],
    camera: &Camera,
) -> Result<Vec<Image>> {
    let Some((_, first)) = stars.first() else {
        anyhow::bail!("a spectral render needs at least one star");
    };
    (0..first.len())
        .map(|i| {
            let lit = stars
                .iter()
                .map(|(p, s)| Star::new(*p, s[i].luminosity))
                .collect::<Result<Vec<_>>>()?;
            let scene = Scene::new(volume, first[i].dust, &lit)?;
            backend.render(&scene, camera)
        })
        .collect()
}

/// Indices of the planes to show as red, green and blue: the longest, middle and
/// shortest wavelengths.
pub fn rgb_order(setups: &[BandSetup]) -> [usize; 3] {
    let mut idx: Vec<usize> = (0..setups.len()).collect();
    idx.sort_by(|&a, &b| setups[b].wavelength_um.total_cmp(&setups[a].wavelength_um));
    let n = idx.len();
    [idx[0], idx[n / 2], idx[n - 1]]
}
