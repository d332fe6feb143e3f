//! The catalogs in `catalogs/`: band-dependent dust models and known reflection
//! nebulae with their illuminating stars. Both are validated as they are read.

use crate::model::dust::Dust;
use anyhow::{Context, Result, anyhow, bail};
use serde::Deserialize;
use std::path::Path;

/// The nebula catalog, embedded so that `--target` works from any folder.
pub const NEBULAE_TOML: &str = include_str!("../../catalogs/nebulae.toml");
/// The default dust model, embedded likewise.
pub const DEFAULT_DUST_TOML: &str = include_str!("../../catalogs/dust/mw_rv31_d03.toml");

/// Opacity for a dust model that gives none, cm^2/g (the bundled model's).
pub const DEFAULT_OPACITY: f64 = 2.1e4;

#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct BandEntry {
    pub name: String,
    pub wavelength_um: f64,
    pub albedo: f64,
    pub g: f64,
    pub a_over_av: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct DustModel {
    pub name: String,
    pub source: String,
    pub reference_band: String,
    /// Extinction per gram of dust in the reference band, cm^2/g: what turns a fit's
    /// optical depths into g cm^-3 and M_sun (`model::units`).
    #[serde(default)]
    pub opacity_cm2_per_g: Option<f64>,
    #[serde(rename = "band")]
    pub bands: Vec<BandEntry>,
}

impl DustModel {
    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let m: DustModel =
            toml::from_str(text).map_err(|e| anyhow!("{origin}: not a dust model: {e}"))?;
        if m.bands.is_empty() {
            bail!("{origin}: the dust model has no [[band]]");
        }
        for b in &m.bands {
            Dust::new(b.albedo, b.g, 1.0).map_err(|e| anyhow!("{origin}: band {}: {e}", b.name))?;
            if !(b.wavelength_um.is_finite() && b.wavelength_um > 0.0) {
                bail!("{origin}: band {}: wavelength must be positive", b.name);
            }
            if !(b.a_over_av.is_finite() && b.a_over_av > 0.0) {
                bail!("{origin}: band {}: a_over_av must be positive", b.name);
            }
        }
        m.band(&m.reference_band)
            .with_context(|| format!("{origin}: reference band"))?;
        if let Some(k) = m.opacity_cm2_per_g
            && !(k.is_finite() && k > 0.0)
        {
            bail!("{origin}: opacity_cm2_per_g must be a positive number of cm^2/g (got {k})");
        }
        Ok(m)
    }

    /// The opacity (cm^2/g) in `band` (scaled by A_band / A_ref; the reference band
    /// when the table lacks it), and its source.
    pub fn opacity_in(&self, band: Option<&str>) -> (f64, String) {
        let (k, source) = self.opacity();
        let r = self.band(&self.reference_band).map_or(1.0, |b| b.a_over_av);
        match band.and_then(|b| self.band(b).ok()) {
            Some(b) if b.name != self.reference_band => (
                k * b.a_over_av / r,
                format!(
                    "{source}, scaled to {} by A_{}/A_{}",
                    b.name, b.name, self.reference_band
                ),
            ),
            _ => (k, source),
        }
    }

    /// The opacity (cm^2/g, reference band) to convert with, and its source.
    pub fn opacity(&self) -> (f64, String) {
        match self.opacity_cm2_per_g {
            Some(k) => (k, format!("{} ({})", self.name, self.reference_band)),
            None => (
                DEFAULT_OPACITY,
                format!(
                    "nebula3d's default, the dust model '{}' gives none",
                    self.name
                ),
            ),
        }
    }

    pub fn load(path: &Path) -> Result<Self> {
        // A FIFO would block the read: refused by name (io::paths).
        let text = crate::io::paths::read_text(path, "a dust model")?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn default_model() -> Self {
        Self::parse(DEFAULT_DUST_TOML, "catalogs/dust/mw_rv31_d03.toml")
            .expect("bundled dust model is valid")
    }

    pub fn band(&self, name: &str) -> Result<&BandEntry> {
        self.bands
            .iter()
            .find(|b| b.name.eq_ignore_ascii_case(name))
            .ok_or_else(|| {
                let names: Vec<&str> = self.bands.iter().map(|b| b.name.as_str()).collect();
                anyhow!(
                    "band '{name}' is not in dust model '{}' (it has {})",
                    self.name,
                    names.join(", ")
                )
            })
    }

    /// The dust of `band` for a volume fitted with extinction `kappa_ref` in the
    /// reference band: kappa scales with A_lambda / A_V.
    pub fn dust_for(&self, band: &str, kappa_ref: f64) -> Result<Dust> {
        let b = self.band(band)?;
        let r = self.band(&self.reference_band)?;
        Ok(Dust::new(
            b.albedo,
            b.g,
            kappa_ref * b.a_over_av / r.a_over_av,
        )?)
    }
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Nebula {
    pub name: String,
    #[serde(default)]
    pub aliases: Vec<String>,
    pub star: String,
    pub ra_deg: f64,
    pub dec_deg: f64,
    pub spectral_type: String,
    pub teff_k: f64,
    pub v_mag: f64,
    #[serde(default)]
    pub distance_pc: f64,
    /// Further illuminating stars (`[[nebula.other_stars]]`), after `star`.
    #[serde(default)]
    pub other_stars: Vec<CatalogStar>,
}

/// A further star of a nebula in the catalog.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct CatalogStar {
    pub name: String,
    pub ra_deg: f64,
    pub dec_deg: f64,
    /// Apparent V magnitude: ties the star's luminosity to the first star's.
    pub v_mag: f64,
}

impl Nebula {
    /// Every star's "RA,Dec" (degrees), the primary first.
    pub fn star_radecs(&self) -> Vec<String> {
        std::iter::once((self.ra_deg, self.dec_deg))
            .chain(self.other_stars.iter().map(|s| (s.ra_deg, s.dec_deg)))
            .map(|(r, d)| format!("{r},{d}"))
            .collect()
    }
}

#[derive(Debug, Deserialize)]
struct NebulaFile {
    nebula: Vec<Nebula>,
}

fn squash(s: &str) -> String {
    s.chars()
        .filter(|c| c.is_alphanumeric())
        .collect::<String>()
        .to_ascii_lowercase()
}

pub fn nebulae() -> Result<Vec<Nebula>> {
    let f: NebulaFile =
        toml::from_str(NEBULAE_TOML).map_err(|e| anyhow!("catalogs/nebulae.toml: {e}"))?;
    for n in &f.nebula {
        let ok = (0.0..360.0).contains(&n.ra_deg)
            && (-90.0..=90.0).contains(&n.dec_deg)
            && (2000.0..=60000.0).contains(&n.teff_k)
            && (-2.0..=20.0).contains(&n.v_mag)
            && n.distance_pc >= 0.0
            && n.other_stars.iter().all(|s| {
                (0.0..360.0).contains(&s.ra_deg)
                    && (-90.0..=90.0).contains(&s.dec_deg)
                    && (-2.0..=20.0).contains(&s.v_mag)
            });
        if !ok {
            bail!(
                "catalogs/nebulae.toml: entry '{}' has a value out of range",
                n.name
            );
        }
    }
    Ok(f.nebula)
}

/// Looks a nebula up by name or alias, ignoring case, spaces and punctuation.
pub fn find_nebula(name: &str) -> Result<Nebula> {
    let key = squash(name);
    let all = nebulae()?;
    all.iter()
        .find(|n| squash(&n.name) == key || n.aliases.iter().any(|a| squash(a) == key))
        .cloned()
        .ok_or_else(|| {
            let names: Vec<&str> = all.iter().map(|n| n.name.as_str()).collect();
            anyhow!(
                "no nebula '{name}' in the catalog; known: {}",
                names.join(", ")
            )
        })
}

/// Planck's B_lambda(T) up to a constant, for the star's colour.
pub fn planck(wavelength_um: f64, teff_k: f64) -> f64 {
    // hc/k = 14387.77 um K.
    let x = 14387.77 / (wavelength_um * teff_k);
    1.0 / (wavelength_um.powi(5) * x.exp_m1())
}
