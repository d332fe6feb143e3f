//! Physical units: constants, the photometric bands, and the conversions from a fit's
//! own units (the image's surface-brightness unit, a length unit) to L_sun, g cm^-3
//! and M_sun. docs/MODEL.md ("Physical units") derives every formula here.

/// Centimetres per parsec (IAU 2015: 648000/pi au).
pub const CM_PER_PC: f64 = 3.085_677_581_491_367e18;
/// Centimetres per astronomical unit (IAU 2012).
pub const CM_PER_AU: f64 = 1.495_978_707e13;
/// Centimetres per light year (Julian year).
pub const CM_PER_LY: f64 = 9.460_730_472_580_8e17;
/// Nominal solar radius, luminosity (IAU 2015 B3) and mass, cgs.
pub const R_SUN_CM: f64 = 6.957e10;
pub const L_SUN_ERG_S: f64 = 3.828e33;
pub const M_SUN_G: f64 = 1.988_41e33;
/// Stefan-Boltzmann constant, erg s^-1 cm^-2 K^-4.
pub const SIGMA_SB: f64 = 5.670_374_419e-5;
/// Planck's constant (erg s), the speed of light (cm/s), Boltzmann's constant (erg/K).
const H_PLANCK: f64 = 6.626_070_15e-27;
const C_LIGHT: f64 = 2.997_924_58e10;
const K_BOLTZMANN: f64 = 1.380_649e-16;
/// erg s^-1 cm^-2 Hz^-1 per jansky.
pub const ERG_PER_JY: f64 = 1e-23;

/// Centimetres per length unit, for the physical units a run may use.
pub fn cm_per_unit(unit: &str) -> Option<f64> {
    match unit.trim().to_ascii_lowercase().as_str() {
        "cm" => Some(1.0),
        "m" => Some(100.0),
        "km" => Some(1e5),
        "au" => Some(CM_PER_AU),
        "pc" => Some(CM_PER_PC),
        "ly" | "lyr" => Some(CM_PER_LY),
        _ => None,
    }
}

/// A photometric band of the Johnson-Cousins-Bessell system (Vega magnitudes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhotBand {
    pub name: &'static str,
    /// Flux density of a star of magnitude 0, Jy (Bessell, Castelli & Plez 1998, A2).
    pub vega_jy: f64,
    /// The Sun's absolute magnitude in the band (Willmer 2018, ApJS 236, 47; Vega).
    pub m_sun: f64,
}

/// The bands a zero point may be given in.
pub const PHOT_BANDS: [PhotBand; 8] = [
    PhotBand {
        name: "U",
        vega_jy: 1790.0,
        m_sun: 5.61,
    },
    PhotBand {
        name: "B",
        vega_jy: 4063.0,
        m_sun: 5.44,
    },
    PhotBand {
        name: "V",
        vega_jy: 3636.0,
        m_sun: 4.81,
    },
    PhotBand {
        name: "R",
        vega_jy: 3064.0,
        m_sun: 4.43,
    },
    PhotBand {
        name: "I",
        vega_jy: 2416.0,
        m_sun: 4.10,
    },
    PhotBand {
        name: "J",
        vega_jy: 1589.0,
        m_sun: 3.67,
    },
    PhotBand {
        name: "H",
        vega_jy: 1021.0,
        m_sun: 3.32,
    },
    PhotBand {
        name: "K",
        vega_jy: 640.0,
        m_sun: 3.27,
    },
];

/// The band of a name as users and headers write it: "V", "v", "Johnson V",
/// "Bessell-R", "Ks" (its last word, the letter that names the band).
pub fn phot_band(name: &str) -> Option<PhotBand> {
    let word = name
        .split(|c: char| !c.is_ascii_alphanumeric())
        .rfind(|w| !w.is_empty())?;
    let word = match word.to_ascii_uppercase().as_str() {
        "KS" | "K'" => "K".to_string(),
        "RC" => "R".to_string(),
        "IC" => "I".to_string(),
        w => w.to_string(),
    };
    PHOT_BANDS.iter().copied().find(|b| b.name == word)
}

/// Planck's B_nu(T) in erg s^-1 cm^-2 Hz^-1 sr^-1 at `wavelength_um`.
pub fn planck_nu(wavelength_um: f64, teff_k: f64) -> f64 {
    let nu = C_LIGHT / (wavelength_um * 1e-4);
    2.0 * H_PLANCK * nu.powi(3)
        / (C_LIGHT * C_LIGHT)
        / (H_PLANCK * nu / (K_BOLTZMANN * teff_k)).exp_m1()
}

/// What relates a fit's units to physical ones; every part is optional, and what a
/// quantity lacks makes it relative (see `Quantities::relative`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Calibration {
    /// Distance to the nebula, pc.
    pub distance_pc: Option<f64>,
    /// Magnitude of one image unit per frame pixel (PHOTZP, MAGZERO, MAGZPT or
    /// --zero-point), and where it came from.
    pub zero_point: Option<f64>,
    pub zero_point_source: String,
    /// The image's photometric band, and where it came from (an assumption included).
    pub band: Option<String>,
    pub band_source: String,
    /// Dust extinction opacity per gram of dust in the fitted band, cm^2/g, and its source.
    pub opacity_cm2_per_g: f64,
    pub opacity_source: String,
    /// The star's luminosity was guessed (nothing measured it): the dust's scale, and
    /// so its mass, follow the guess.
    pub luminosity_guess: bool,
}

/// The physical quantities of a fit, as far as its calibration allows (None where it
/// does not); all derived, never stored alone.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Quantities {
    pub voxel_pc: Option<f64>,
    pub voxel_au: Option<f64>,
    /// The star's equivalent counts C = L / (4 pi a^2) (a: one frame pixel).
    pub star_counts: Option<f64>,
    /// Apparent and absolute magnitude in the band.
    pub star_mag: Option<f64>,
    pub star_abs_mag: Option<f64>,
    /// Luminosity in the band relative to the Sun's in the same band.
    pub star_band_lsun: Option<f64>,
    /// L_nu of the star at the band, erg s^-1 Hz^-1.
    pub star_l_nu: Option<f64>,
    /// A blackbody at Teff with that L_nu: its radius (R_sun) and bolometric L (L_sun).
    pub star_radius_rsun: Option<f64>,
    pub star_bol_lsun: Option<f64>,
    /// erg s^-1 cm^-2 Hz^-1 sr^-1 per image unit.
    pub intensity_cgs: Option<f64>,
    /// g cm^-3 per unit of the volume's density.
    pub density_g_cm3: Option<f64>,
    /// The densest column's mass column density, g cm^-2, and the dust's total mass.
    pub max_column_g_cm2: Option<f64>,
    pub dust_mass_msun: Option<f64>,
    /// Which quantities stay relative, and why (empty when none do).
    pub relative: Vec<String>,
}

/// Inputs of `quantities`: the fit's geometry and physics in its own units.
pub struct FitUnits<'a> {
    pub length_unit: &'a str,
    pub voxel_size: f64,
    /// Side of one frame pixel in length units (L = 4 pi a^2 C).
    pub frame_pixel: f64,
    pub kappa: f64,
    pub star_luminosity: f64,
    pub teff: Option<f64>,
    /// Wavelength the star's blackbody is evaluated at, um (the band's in the dust
    /// table, so RADMC-3D's star matches).
    pub wavelength_um: Option<f64>,
    /// Sum of the volume's densities and the largest column sum (x, y fixed).
    pub density_sum: f64,
    pub max_column_sum: f64,
}

pub fn quantities(f: &FitUnits, c: &Calibration) -> Quantities {
    let mut q = Quantities::default();
    let cm = cm_per_unit(f.length_unit);
    if c.luminosity_guess {
        q.relative.push(
            "the star's luminosity is a guess (nothing measured the star), and the dust's \
             density and mass scale with it"
                .into(),
        );
    }
    if let Some(cm) = cm {
        q.voxel_pc = Some(f.voxel_size * cm / CM_PER_PC);
        q.voxel_au = Some(f.voxel_size * cm / CM_PER_AU);
    } else {
        q.relative.push(format!(
            "lengths are in '{}' (give --distance PC for pc and au)",
            f.length_unit
        ));
    }
    let band = c.band.as_deref().and_then(phot_band);
    q.star_counts = Some(f.star_luminosity / (4.0 * std::f64::consts::PI * f.frame_pixel.powi(2)));
    match (c.zero_point, band, c.distance_pc) {
        (Some(zp), Some(b), Some(d)) => {
            let counts = q.star_counts.unwrap_or(0.0);
            let m = zp - 2.5 * counts.log10();
            let abs = m - 5.0 * (d / 10.0).log10();
            q.star_mag = Some(m);
            q.star_abs_mag = Some(abs);
            q.star_band_lsun = Some(10f64.powf(-0.4 * (abs - b.m_sun)));
            let d_cm = d * CM_PER_PC;
            let flux_one_count = b.vega_jy * ERG_PER_JY * 10f64.powf(-0.4 * zp);
            let l_nu = 4.0 * std::f64::consts::PI * d_cm * d_cm * flux_one_count * counts;
            q.star_l_nu = Some(l_nu);
            // One image unit is one count per frame pixel of solid angle (a/d)^2.
            if let Some(cm) = cm {
                let theta = f.frame_pixel * cm / d_cm;
                q.intensity_cgs = Some(flux_one_count / (theta * theta));
            }
            if let (Some(t), Some(lam)) = (f.teff, f.wavelength_um) {
                // L_nu = 4 pi R^2 * pi B_nu(T).
                let r = (l_nu / (4.0 * std::f64::consts::PI.powi(2) * planck_nu(lam, t))).sqrt();
                q.star_radius_rsun = Some(r / R_SUN_CM);
                q.star_bol_lsun =
                    Some(4.0 * std::f64::consts::PI * r * r * SIGMA_SB * t.powi(4) / L_SUN_ERG_S);
            } else {
                q.relative
                    .push("the star's radius and bolometric luminosity (no --teff)".into());
            }
        }
        (zp, b, d) => {
            let mut lacking = vec![];
            if zp.is_none() {
                lacking.push("a zero point (PHOTZP, MAGZERO, MAGZPT or --zero-point)");
            }
            if b.is_none() {
                lacking.push("a known band (--band or FILTER: U, B, V, R, I, J, H, K)");
            }
            if d.is_none() {
                lacking.push("a distance (--distance PC)");
            }
            q.relative.push(format!(
                "the star's luminosity is in image units x length^2, not L_sun (it needs {})",
                lacking.join(", ")
            ));
        }
    }
    match cm {
        Some(cm) if c.opacity_cm2_per_g > 0.0 => {
            // kappa * rho is extinction per length unit = opacity * rho_g per cm.
            let g = f.kappa / (cm * c.opacity_cm2_per_g);
            let h_cm = f.voxel_size * cm;
            q.density_g_cm3 = Some(g);
            q.max_column_g_cm2 = Some(f.max_column_sum * g * h_cm);
            q.dust_mass_msun = Some(f.density_sum * g * h_cm.powi(3) / M_SUN_G);
        }
        _ => q.relative.push(
            "the dust is in optical depth per length unit, not g cm^-3 or M_sun (no physical length)"
                .into(),
        ),
    }
    q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sun_at_10_pc_is_one_solar_luminosity() {
        // A star of the Sun's absolute V magnitude at 10 pc, 1 count at ZP = m.
        let c = Calibration {
            distance_pc: Some(10.0),
            zero_point: Some(4.81),
            band: Some("Johnson V".into()),
            opacity_cm2_per_g: 1e4,
            ..Default::default()
        };
        let a = 1e-4;
        let f = FitUnits {
            length_unit: "pc",
            voxel_size: a,
            frame_pixel: a,
            kappa: 1.0,
            star_luminosity: 4.0 * std::f64::consts::PI * a * a,
            teff: Some(5772.0),
            wavelength_um: Some(0.55),
            density_sum: 0.0,
            max_column_sum: 0.0,
        };
        let q = quantities(&f, &c);
        assert!((q.star_band_lsun.unwrap() - 1.0).abs() < 1e-12, "{q:?}");
        // A blackbody at 5772 K with the Sun's V flux: about the Sun (the Sun is no
        // blackbody at V to within ~10%, and Vega's V zero flux is not the Sun's).
        let r = q.star_radius_rsun.unwrap();
        assert!((0.8..1.25).contains(&r), "{r}");
        assert!(q.relative.is_empty(), "{:?}", q.relative);
    }

    #[test]
    fn without_calibration_quantities_are_relative() {
        let f = FitUnits {
            length_unit: "cube",
            voxel_size: 1.0 / 32.0,
            frame_pixel: 1.0 / 32.0,
            kappa: 1.0,
            star_luminosity: 1.0,
            teff: None,
            wavelength_um: None,
            density_sum: 1.0,
            max_column_sum: 1.0,
        };
        let q = quantities(&f, &Calibration::default());
        assert_eq!(q.relative.len(), 3, "{:?}", q.relative);
        assert!(q.dust_mass_msun.is_none() && q.star_band_lsun.is_none());
    }

    #[test]
    fn band_names() {
        assert_eq!(phot_band("V").unwrap().name, "V");
        assert_eq!(phot_band("Bessell-R").unwrap().name, "R");
        assert_eq!(phot_band("Ks").unwrap().name, "K");
        assert!(phot_band("Halpha").is_none());
    }

    #[test]
    fn planck_matches_the_stefan_boltzmann_law() {
        // pi * integral of B_nu d nu = sigma T^4 (midpoint rule in ln lambda).
        let t = 10000.0;
        let (mut s, n) = (0.0, 4000);
        let (l0, l1) = (0.01f64.ln(), 1000f64.ln());
        for i in 0..n {
            let lam = (l0 + (i as f64 + 0.5) * (l1 - l0) / n as f64).exp();
            let nu = C_LIGHT / (lam * 1e-4);
            s += planck_nu(lam, t) * nu * (l1 - l0) / n as f64;
        }
        let want = SIGMA_SB * t.powi(4) / std::f64::consts::PI;
        assert!((s / want - 1.0).abs() < 1e-4, "{s} vs {want}");
    }
}
