//! Several bands in one fit: one density fitted to every band's image at once.
//!
//! The variables are the optical depths `x` in the dust model's reference band (V for
//! the bundled model). In band `b` the dust has its own albedo and `g`, an opacity
//! `A_b / A_ref` times the reference one (`x_b = s_b x`), and the star its blackbody
//! brightness (`render::spectral::band_setups`). The illumination operator is in
//! optical-depth units, so each band's front model differs only in its source; the
//! objective is
//!
//! `E(x) = Σ_b Σ_p w_bp (a_b I_bp(s_b x) + sky_b(p) - t_bp)² + λ R(x) + μ Σ x`
//!
//! with each band's own weights (noise) and zero point: a sky plane per band and,
//! where asked, a flux scale `a_b` (per band, or one for all bands: the star's
//! luminosity from colour). Both enter linearly and are solved exactly for every
//! `x` (variable projection, as in `fit::objective`), so the gradient is the chi²
//! gradient with them held fixed: `Σ_b s_b a_b J_b^T ∂chi²/∂I_b`. With one band of
//! `s = 1`, a fixed scale and the same options this is `fit::objective` to the bit
//! (tests/bands.rs pins it).

use super::lbfgs::{Memory, Point};
use super::objective::{prior_terms, regular_terms, solve_amplitudes};
use super::optimize::Prior;
use crate::model::catalog::DustModel;
use crate::model::scene::Star;
use crate::render::Illumination;
use crate::render::adjoint::FrontModel;
use anyhow::{Result, bail};
use glam::DVec3;
use rayon::prelude::*;

/// Which flux scale each band's image is fitted with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum FluxScale {
    /// The bands' brightness as the star's luminosity and spectrum give it.
    #[default]
    Fixed,
    /// One free factor for all bands: the luminosity, found from the bands together.
    Common,
    /// A free factor per band (bands without a common calibration).
    PerBand,
}

/// One band's data and physics.
#[derive(Debug, Clone)]
pub struct Band {
    pub name: String,
    /// Optical depth in this band per unit of the reference band's, `A_b / A_ref`.
    pub tau_scale: f64,
    /// The front view with this band's albedo, g and star brightness.
    pub model: FrontModel,
    /// Target, `n × n`, row 0 at the bottom, and 1/sigma² per pixel (0: no data).
    pub target: Vec<f64>,
    pub weight: Vec<f64>,
}

/// One band's part of the objective at a point.
#[derive(Debug, Clone)]
pub struct BandTerms {
    pub name: String,
    pub chi2: f64,
    /// Pixels with weight, for chi² per pixel.
    pub pixels: usize,
    /// Sky plane (offset, per cube side in u, in v), image units.
    pub sky: Option<[f64; 3]>,
    /// The flux scale the band's image was multiplied by (1 when fixed).
    pub scale: f64,
    /// The dust's front view in this band (before scale and sky).
    pub image: Vec<f64>,
    /// The model the band's target is compared with: `scale · image + sky`.
    pub model: Vec<f64>,
}

/// The objective's parts at one point.
#[derive(Debug, Clone)]
pub struct BandsTerms {
    pub chi2: f64,
    pub prior_sum: f64,
    pub prior: f64,
    pub value: f64,
    pub bands: Vec<BandTerms>,
}

#[derive(Debug, Clone)]
pub struct BandsObjective {
    pub n: usize,
    pub bands: Vec<Band>,
    /// A sky plane per band.
    pub sky: bool,
    pub flux: FluxScale,
    pub prior: Prior,
    pub prior_weight: f64,
    /// `μ Σ x`, as `fit::objective::Objective::unseen_weight`.
    pub unseen_weight: f64,
}

/// Dust and star per band from the dust model: the star of luminosity `l_ref` in the
/// reference band at `star` (length units), a blackbody of `teff_k`.
#[allow(clippy::too_many_arguments)]
pub fn band_models(
    n: usize,
    h: f64,
    model: &DustModel,
    bands: &[String],
    kappa_ref: f64,
    star: DVec3,
    l_ref: f64,
    teff_k: f64,
    illumination: Illumination,
) -> Result<Vec<(String, f64, FrontModel)>> {
    let setups = crate::render::spectral::band_setups(
        model,
        bands,
        &model.reference_band,
        kappa_ref,
        l_ref,
        teff_k,
    )?;
    setups
        .iter()
        .map(|s| {
            let stars = [Star::new(star, s.luminosity)?];
            let m = FrontModel::new(n, h, s.dust, &stars, illumination)?;
            Ok((s.name.clone(), s.dust.kappa / kappa_ref, m))
        })
        .collect()
}

impl BandsObjective {
    /// Checks the bands against each other: names unique, targets and weights `n²`.
    pub fn validate(&self) -> Result<()> {
        if self.bands.is_empty() {
            bail!("no bands to fit");
        }
        for (i, b) in self.bands.iter().enumerate() {
            if self.bands[..i]
                .iter()
                .any(|o| o.name.eq_ignore_ascii_case(&b.name))
            {
                bail!("band {} is given twice", b.name);
            }
            if b.model.n != self.n
                || b.target.len() != self.n * self.n
                || b.weight.len() != self.n * self.n
            {
                bail!("band {}: its image is not {}x{}", b.name, self.n, self.n);
            }
            if !(b.tau_scale.is_finite() && b.tau_scale > 0.0) {
                bail!(
                    "band {}: opacity ratio {} is not positive",
                    b.name,
                    b.tau_scale
                );
            }
        }
        Ok(())
    }

    pub fn pixels(&self) -> usize {
        self.bands
            .iter()
            .map(|b| b.weight.iter().filter(|&&w| w > 0.0).count())
            .sum::<usize>()
            .max(1)
    }

    pub fn evaluate(&self, x: &[f64]) -> (BandsTerms, Vec<f64>) {
        let (t, g, _) = self.evaluate_with_curvature(x, false);
        (t, g)
    }

    /// Value, parts, gradient ∂E/∂x and (where `curvature`) a diagonal curvature
    /// estimate, each band's Gauss–Newton diagonal (`fit::objective`) chained by s_b².
    pub fn evaluate_with_curvature(
        &self,
        x: &[f64],
        curvature: bool,
    ) -> (BandsTerms, Vec<f64>, Option<Vec<f64>>) {
        let n = self.n;
        let per_band: Vec<(Vec<f64>, crate::render::adjoint::Forward)> = self
            .bands
            .iter()
            .map(|b| {
                let xb: Vec<f64> = if b.tau_scale == 1.0 {
                    x.to_vec()
                } else {
                    x.par_iter().map(|v| v * b.tau_scale).collect()
                };
                let fwd = b.model.forward(&xb);
                (xb, fwd)
            })
            .collect();
        let images: Vec<&[f64]> = per_band.iter().map(|(_, f)| &f.image[..]).collect();
        let (amps, models) = self.zero_points(&images);
        let mut grad = vec![0.0f64; n * n * n];
        let mut curv = curvature.then(|| vec![0.0f64; n * n * n]);
        let mut bands = vec![];
        let mut chi2 = 0.0;
        for (k, (b, (xb, fwd))) in self.bands.iter().zip(&per_band).enumerate() {
            let (scale, sky) = amps[k];
            let mut c2 = 0.0;
            let dimage: Vec<f64> = models[k]
                .iter()
                .zip(&b.target)
                .zip(&b.weight)
                .map(|((m, t), w)| {
                    let r = m - t;
                    c2 += w * r * r;
                    2.0 * w * r * scale
                })
                .collect();
            chi2 += c2;
            let w2: Option<Vec<f64>> = curvature.then(|| {
                if scale == 1.0 {
                    b.weight.clone()
                } else {
                    b.weight.iter().map(|w| w * scale * scale).collect()
                }
            });
            let (g, c) = b
                .model
                .gradient_and_curvature(xb, fwd, &dimage, w2.as_deref());
            let s = b.tau_scale;
            grad.par_iter_mut().zip(&g).for_each(|(a, g)| *a += s * g);
            if let (Some(acc), Some(c)) = (curv.as_mut(), c) {
                acc.par_iter_mut()
                    .zip(&c)
                    .for_each(|(a, c)| *a += s * s * c);
            }
            bands.push(BandTerms {
                name: b.name.clone(),
                chi2: c2,
                pixels: b.weight.iter().filter(|&&w| w > 0.0).count(),
                sky,
                scale,
                image: fwd.image.clone(),
                model: models[k].clone(),
            });
        }
        let (prior_sum, prior) = regular_terms(
            self.prior,
            self.prior_weight,
            self.unseen_weight,
            n,
            x,
            &mut grad,
            curv.as_deref_mut(),
        );
        (
            BandsTerms {
                chi2,
                prior_sum,
                prior,
                value: chi2 + prior,
                bands,
            },
            grad,
            curv,
        )
    }

    /// The zero points that minimise chi² for these images (one weighted least-squares
    /// solve over all bands' pixels, as the flux scale may be shared), and each band's
    /// model image with them: per band (scale, sky plane).
    #[allow(clippy::type_complexity)]
    fn zero_points(&self, images: &[&[f64]]) -> (Vec<(f64, Option<[f64; 3]>)>, Vec<Vec<f64>>) {
        let n = self.n;
        let np = n * n;
        let nb = self.bands.len();
        let total = nb * np;
        // Columns over the concatenated pixels of all bands; a band's own columns
        // are 0 in the other bands.
        let mut cols: Vec<Vec<f64>> = vec![];
        let band_col = |k: usize, f: &dyn Fn(usize) -> f64| {
            let mut c = vec![0.0; total];
            for p in 0..np {
                c[k * np + p] = f(p);
            }
            c
        };
        match self.flux {
            FluxScale::Fixed => {}
            FluxScale::Common => {
                cols.push(images.iter().flat_map(|i| i.iter().copied()).collect());
            }
            FluxScale::PerBand => {
                for (k, img) in images.iter().enumerate() {
                    cols.push(band_col(k, &|p| img[p]));
                }
            }
        }
        let n_scale = cols.len();
        if self.sky {
            let coord = |k: usize| (k as f64 + 0.5) / n as f64 - 0.5;
            for k in 0..nb {
                cols.push(band_col(k, &|_| 1.0));
                cols.push(band_col(k, &|p| coord(p % n)));
                cols.push(band_col(k, &|p| coord(p / n)));
            }
        }
        // With a fixed scale the image is part of the residual, as in fit::objective.
        let fixed = self.flux == FluxScale::Fixed;
        let mut resid = Vec::with_capacity(total);
        let mut weight = Vec::with_capacity(total);
        for (b, img) in self.bands.iter().zip(images) {
            for p in 0..np {
                resid.push(if fixed {
                    b.target[p] - img[p]
                } else {
                    b.target[p]
                });
                weight.push(b.weight[p]);
            }
        }
        let amp = if cols.is_empty() {
            vec![]
        } else {
            solve_amplitudes(&cols, &weight, &resid)
        };
        let scale_of = |k: usize| match self.flux {
            FluxScale::Fixed => 1.0,
            FluxScale::Common => amp[0],
            FluxScale::PerBand => amp[k],
        };
        let mut out = vec![];
        let mut models = vec![];
        for (k, img) in images.iter().enumerate() {
            let scale = scale_of(k);
            let sky = self.sky.then(|| {
                let j = n_scale + 3 * k;
                [amp[j], amp[j + 1], amp[j + 2]]
            });
            let mut m: Vec<f64> = if fixed {
                img.to_vec()
            } else {
                img.iter().map(|v| scale * v).collect()
            };
            if let Some(s) = sky {
                for (j, a) in s.iter().enumerate() {
                    if *a != 0.0 {
                        let c = &cols[n_scale + 3 * k + j][k * np..(k + 1) * np];
                        m.iter_mut().zip(c).for_each(|(m, b)| *m += a * b);
                    }
                }
            }
            out.push((scale, sky));
            models.push(m);
        }
        (out, models)
    }
}

/// `base` scaled by the factor (on a log grid from 1e-2 to `upper / max(base)`, 8
/// steps a decade, refined by golden section) whose chi² over all bands is least. A
/// start fitted to one band's brightness may be thin dust where the truth is thick
/// (both can be as bright); the bands' colours tell them apart.
pub fn scaled_start(objective: &BandsObjective, base: &[f64], upper: f64) -> Vec<f64> {
    let peak = base.iter().fold(0.0f64, |a, &b| a.max(b));
    if peak <= 0.0 {
        return base.to_vec();
    }
    let scaled = |c: f64| -> Vec<f64> { base.iter().map(|&v| (v * c).min(upper)).collect() };
    let chi2 = |c: f64| objective.evaluate(&scaled(c)).0.chi2;
    let (lo, hi) = (1e-2f64.ln(), (upper / peak).max(2e-2).ln());
    let steps = ((hi - lo) / std::f64::consts::LN_10 * 8.0).ceil().max(2.0) as usize;
    let grid: Vec<f64> = (0..=steps)
        .map(|k| (lo + (hi - lo) * k as f64 / steps as f64).exp())
        .chain([1.0])
        .collect();
    let values: Vec<f64> = grid.iter().map(|&c| chi2(c)).collect();
    let best = (0..grid.len())
        .min_by(|&a, &b| values[a].total_cmp(&values[b]))
        .unwrap_or(0);
    let mut c_best = grid[best];
    if best < grid.len() - 1 {
        let (mut a, mut b) = (
            grid[best.saturating_sub(1)].ln(),
            grid[(best + 1).min(grid.len() - 2)].ln(),
        );
        let phi = 0.5 * (5f64.sqrt() - 1.0);
        for _ in 0..16 {
            let (c, d) = (b - phi * (b - a), a + phi * (b - a));
            if chi2(c.exp()) < chi2(d.exp()) {
                b = d;
            } else {
                a = c;
            }
        }
        let c = (0.5 * (a + b)).exp();
        if chi2(c) < values[best] {
            c_best = c;
        }
    }
    scaled(c_best)
}

/// The bands' fit at the last level, as the outputs use it.
#[derive(Debug, Clone)]
pub struct BandsFit {
    pub x: Vec<f64>,
    pub terms: BandsTerms,
    /// The prior's weight at the end.
    pub prior_weight: f64,
}

/// The bands' strategy: projected L-BFGS on `BandsObjective` (the gradient strategy's
/// sweep, `gradient::sweep_box`), one level's state for the level driver.
pub struct Bands {
    objective: BandsObjective,
    /// The first band's one-band problem: the level's grid and star for the driver.
    problem: super::optimize::Problem,
    /// Each band's dust and star, for the render check.
    setups: Vec<crate::render::spectral::BandSetup>,
    point: Point,
    terms: BandsTerms,
    memory: Memory,
    /// κ h of the reference band: optical depth per voxel per unit of density.
    kh: f64,
    upper: f64,
}

impl Bands {
    /// A level's fit of `objective` from optical depths `x0` (reference band), or
    /// from `state` where a checkpoint has one.
    pub fn new(
        mut objective: BandsObjective,
        problem: super::optimize::Problem,
        setups: Vec<crate::render::spectral::BandSetup>,
        kh: f64,
        x0: Vec<f64>,
        rules: super::optimize::Rules,
        state: Option<super::gradient::GradientState>,
    ) -> Result<Self> {
        objective.prior = rules.prior;
        objective.prior_weight = rules.prior_weight;
        objective.unseen_weight = rules.tie;
        objective.validate()?;
        let n = objective.n;
        let (x, memory) = match state {
            Some(s) if s.x.len() == n * n * n => (s.x, s.memory),
            _ => (x0, Memory::default()),
        };
        let (terms, g, diag) = objective.evaluate_with_curvature(&x, true);
        Ok(Self {
            point: Point {
                f: terms.value,
                x,
                g,
                diag: diag.unwrap_or_default(),
            },
            terms,
            memory,
            objective,
            problem,
            setups,
            kh,
            upper: rules.tau_max,
        })
    }

    fn reevaluate(&mut self) {
        let (terms, g, diag) = self.objective.evaluate_with_curvature(&self.point.x, true);
        self.point.f = terms.value;
        self.point.g = g;
        self.point.diag = diag.unwrap_or_default();
        self.terms = terms;
    }
}

impl super::strategy::Strategy for Bands {
    fn n(&self) -> usize {
        self.objective.n
    }

    fn problem(&self) -> &super::optimize::Problem {
        &self.problem
    }

    fn stage(&self) -> &'static str {
        "bands"
    }

    fn pixels(&self) -> usize {
        self.objective.pixels()
    }

    fn sweep(
        &mut self,
        deadline: Option<std::time::Instant>,
        _device: Option<&mut crate::render::opencl::OpenClBackend>,
    ) -> Result<super::optimize::SweepStats> {
        let o = &self.objective;
        Ok(super::gradient::sweep_box(
            &mut self.point,
            &mut self.memory,
            &mut self.terms,
            self.upper,
            deadline,
            |t: &BandsTerms| t.chi2,
            &|x: &[f64]| {
                let (t, g, d) = o.evaluate_with_curvature(x, true);
                let f = t.value;
                (t, f, g, d.unwrap_or_default())
            },
        ))
    }

    /// chi² over all bands.
    fn err(&self) -> f64 {
        self.terms.chi2
    }

    /// The first band's dust image.
    fn image(&self) -> Vec<f64> {
        self.terms.bands[0].image.clone()
    }

    fn density(&self) -> Vec<f32> {
        self.point.x.iter().map(|&x| (x / self.kh) as f32).collect()
    }

    fn prior_sum(&self, prior: Prior) -> f64 {
        prior_terms(prior, 1.0, self.objective.n, &self.point.x, None)
    }

    fn set_rules(&mut self, rules: super::optimize::Rules) {
        let o = &mut self.objective;
        if rules.take_into(&mut o.prior, &mut o.prior_weight, &mut self.upper) {
            // The curvature pairs belong to the old objective.
            self.memory.reset();
            self.reevaluate();
        }
    }

    fn set_free_luminosities(&mut self, free: super::luminosity::Free, _now: bool) -> Result<()> {
        if !free.is_empty() {
            bail!("internal: several bands fit the star's brightness by their flux scales");
        }
        Ok(())
    }

    fn volume(&self) -> crate::model::volume::Volume {
        super::strategy::volume_of(self)
    }

    /// sqrt(chi² / Σ w t²) over all bands.
    fn relative_rms(&self) -> f64 {
        let den: f64 = self
            .objective
            .bands
            .iter()
            .map(|b| {
                b.weight
                    .iter()
                    .zip(&b.target)
                    .map(|(w, t)| w * t * t)
                    .sum::<f64>()
            })
            .sum();
        if den > 0.0 {
            (self.err() / den).sqrt()
        } else {
            0.0
        }
    }

    /// The largest over the bands of the relative L2 between the band's dust image
    /// and a full render in that band's dust and star, with the fit's illumination.
    fn check_against(&self, backend: &mut dyn crate::render::Backend) -> Result<f64> {
        use crate::model::scene::{Camera, Scene, ViewSpec};
        let vol = self.volume();
        let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1))?;
        let before = backend.illumination();
        backend.set_illumination(self.objective.bands[0].model.illumination);
        let mut worst = 0.0f64;
        let mut result = Ok(());
        for (s, b) in self.setups.iter().zip(&self.terms.bands) {
            let star = [Star::new(self.problem.star().position, s.luminosity)?];
            let img =
                Scene::new(&vol, s.dust, &star).and_then(|scene| backend.render(&scene, &cam));
            match img {
                Ok(img) => {
                    worst = worst.max(crate::render::relative_l2_of(
                        b.image
                            .iter()
                            .zip(&img.data)
                            .map(|(a, b)| (*a as f32 as f64, *b as f64)),
                    ))
                }
                Err(e) => {
                    result = Err(e);
                    break;
                }
            }
        }
        backend.set_illumination(before);
        result.map(|_| worst)
    }

    fn gradient_state(&self) -> Option<super::gradient::GradientState> {
        Some(super::gradient::GradientState {
            x: self.point.x.clone(),
            memory: self.memory.clone(),
        })
    }
}

/// Each band's target and weights (`n × n`) at side `n`, in the bands' order.
pub type Targets<'a> = dyn Fn(usize) -> Result<Vec<(Vec<f64>, Vec<f64>)>> + 'a;

/// The bands' fit as the level driver runs it (`fit::driver::Fit`): each level's
/// objective from `targets` (each band's target and weights at a side), and the first
/// band's one-band problem for the driver's uniform-depth start, whose densities in
/// that band's dust are the reference band's (`x_b = s_b x` and `κ_b = s_b κ`).
pub struct BandsLevels<'a> {
    pub settings: &'a super::Settings,
    /// The bands in the order they are fitted; the uniform-depth start fits the first.
    pub names: Vec<String>,
    pub dust_model: DustModel,
    pub targets: &'a Targets<'a>,
    /// The star (length units) and its luminosity in the reference band.
    pub star: DVec3,
    pub l_ref: f64,
    pub teff: f64,
    /// A sky plane per band.
    pub sky: bool,
    pub flux: FluxScale,
    /// A flat start is scaled to the factor that fits the bands best (`scaled_start`).
    pub scaled_flat_start: bool,
    pub unit: String,
    /// What a checkpoint holds to resume the run (None: no resume, as in the bench).
    pub run: Option<super::BandsRun>,
}

impl BandsLevels<'_> {
    fn setups(&self) -> Result<Vec<crate::render::spectral::BandSetup>> {
        crate::render::spectral::band_setups(
            &self.dust_model,
            &self.names,
            &self.dust_model.reference_band,
            self.settings.kappa,
            self.l_ref,
            self.teff,
        )
    }

    /// The objective at side `n`, the prior's weight 0 (the driver's rules set it).
    pub fn objective(&self, n: usize) -> Result<BandsObjective> {
        let models = band_models(
            n,
            self.settings.cube_side / n as f64,
            &self.dust_model,
            &self.names,
            self.settings.kappa,
            self.star,
            self.l_ref,
            self.teff,
            self.settings.fit_illumination,
        )?;
        let bands = models
            .into_iter()
            .zip((self.targets)(n)?)
            .map(|((name, tau_scale, model), (target, weight))| Band {
                name,
                tau_scale,
                model,
                target,
                weight,
            })
            .collect();
        Ok(BandsObjective {
            n,
            bands,
            sky: self.sky,
            flux: self.flux,
            prior: self.settings.prior,
            prior_weight: 0.0,
            unseen_weight: super::optimize::TIE_CHI2,
        })
    }
}

impl super::driver::Fit for BandsLevels<'_> {
    fn problem(&self, n: usize) -> Result<super::optimize::Problem> {
        let first = self.setups()?.swap_remove(0);
        let (target, weight) = (self.targets)(n)?.swap_remove(0);
        Ok(super::optimize::Problem {
            n,
            h: self.settings.cube_side / n as f64,
            dust: first.dust,
            stars: vec![Star::new(self.star, first.luminosity)?],
            target,
            weight,
        })
    }

    fn build(
        &self,
        level: super::strategy::Level,
        start: super::strategy::Start,
        state: Option<super::gradient::GradientState>,
    ) -> Result<Box<dyn super::strategy::Strategy>> {
        use super::strategy::Start;
        let n = level.problem.n;
        let objective = self.objective(n)?;
        let kh = self.settings.kappa * level.problem.h;
        let upper = level.rules.tau_max;
        let rho = match start {
            Start::Densities(d) => d,
            Start::Columns(o) => o.rho,
        };
        let flat = rho.iter().all(|&r| r == rho[0]);
        let x0 = if self.scaled_flat_start && flat && state.is_none() {
            scaled_start(&objective, &vec![1.0; n * n * n], upper)
        } else {
            rho.iter()
                .map(|&r| (r as f64 * kh).clamp(0.0, upper))
                .collect()
        };
        Ok(Box::new(Bands::new(
            objective,
            level.problem,
            self.setups()?,
            kh,
            x0,
            level.rules,
            state,
        )?))
    }

    fn unit(&self) -> &str {
        &self.unit
    }

    fn bands(&self) -> Option<super::BandsRun> {
        self.run.clone()
    }
}

/// What a multi-band reconstruction gives back.
#[derive(Debug, Clone)]
pub struct BandsOutcome {
    pub volume_file: crate::io::volume::VolumeFile,
    pub terms: BandsTerms,
    /// The luminosity in the reference band, and how it was found.
    pub luminosity: f64,
    pub luminosity_route: String,
    /// Where each band's name came from.
    pub named_by: Vec<String>,
    pub notes: Vec<String>,
    /// The bands' grade (`fit::quality::assess_bands`); `poor` is not a result.
    pub quality: super::quality::BandsQuality,
    /// False where `--max-time` stopped the run (its checkpoint resumes it).
    pub complete: bool,
}

/// The refusal of several illuminating stars (the band models hold one star).
const SEVERAL_STARS: &str = "several stars with several bands are not supported yet: fit the bands with one \
                             star, or the stars in one band";

/// The bands of `inputs` (`ingest::bands`: one cube, or one file per band), their
/// names in the dust model, and the star's temperature: what `reconstruct` refuses
/// before it starts.
pub fn check_input(
    settings: &super::Settings,
    inputs: &[std::path::PathBuf],
    names: Option<&[String]>,
) -> Result<(Vec<crate::ingest::bands::BandFrame>, Vec<String>, f64)> {
    let input = inputs
        .first()
        .ok_or_else(|| anyhow::anyhow!("no input file"))?;
    let opts = settings.prepare_options()?;
    if settings.prior == Prior::Field {
        bail!(
            "--prior field is not available with --bands yet (the random field is fitted to one band)"
        );
    }
    // Further stars given by the user are refused before anything is read or written
    // (a catalog's further stars once prepare has placed them, in `reconstruct_files`).
    if !opts.other_stars.is_empty() {
        bail!(SEVERAL_STARS);
    }
    let frames = crate::ingest::bands::read_bands(inputs, &opts.read, names)?;
    // The star is placed on the first band before any band is prepared (prepare's own
    // refusal would reach us as another band's failure).
    let given = match opts.star {
        crate::prepare::StarLocator::Pixel(x, y) => Some(crate::ingest::GivenStar::Pixel(x, y)),
        crate::prepare::StarLocator::RaDec(a, d) => Some(crate::ingest::GivenStar::RaDec(a, d)),
        crate::prepare::StarLocator::Auto => None,
    };
    if let (Some(g), Some(b)) = (given, frames.first()) {
        let wcs = crate::ingest::wcs::Wcs::from_cards(&b.frame.cards)
            .ok()
            .flatten();
        crate::ingest::place_star(g, &b.frame, wcs.as_ref(), &b.frame.path)?;
    }
    if frames.len() < 2 {
        bail!(
            "{}: one band ({}); several bands need a cube of two or more planes, or two or more files",
            input.display(),
            frames[0].band
        );
    }
    let dust_model = DustModel::default_model();
    let band_names: Vec<String> = frames
        .iter()
        .map(|f| {
            dust_model
                .band(&f.band)
                .map(|b| b.name.clone())
                .map_err(|e| anyhow::anyhow!("{}: {e:#}", f.frame.path.display()))
        })
        .collect::<Result<_>>()?;
    let teff = settings.teff.ok_or_else(|| {
        anyhow::anyhow!(
            "{}: several bands need the star's temperature for its colour (--teff K, or --target)",
            input.display()
        )
    })?;
    Ok((frames, band_names, teff))
}

/// `reconstruct --bands`: the planes of `settings.input` as bands (`names`, or from
/// the header: `ingest::bands`), each prepared on its own (background, noise) around
/// the star found in the first band, their masks joined (a pixel masked in one band
/// is masked in all), then one density fitted to all of them, coarse to fine, with
/// the gradient strategy. The star's luminosity in the dust model's reference band
/// is `settings.star_luminosity` where given, else fitted from the bands together.
/// Writes volume.h5 (with `/bands/<name>`), targets.fits and fronts.fits (one plane
/// per band), the first band's prepare outputs, and report.json with per-band chi².
pub fn reconstruct(settings: &super::Settings, names: Option<&[String]>) -> Result<BandsOutcome> {
    reconstruct_files(
        settings,
        std::slice::from_ref(&settings.input),
        names,
        None,
        None,
        &mut super::Silent,
    )
}

/// `reconstruct` of the bands in `inputs`: one cube, or one file per band (named by
/// their `FILTER` or `names`; `settings.input` is the first). `flux`: how the bands'
/// brightness is scaled; None: fixed by a given luminosity, else one scale for all.
/// The levels run in `fit::driver` (checkpoints, `resume`, `--max-time`, interrupts),
/// continuing from `resume` where given.
pub fn reconstruct_files(
    settings: &super::Settings,
    inputs: &[std::path::PathBuf],
    names: Option<&[String]>,
    flux: Option<FluxScale>,
    resume: Option<super::Checkpoint>,
    progress: &mut dyn super::Progress,
) -> Result<BandsOutcome> {
    use crate::io::output::{Card, card, write_fits};
    use crate::model::volume::Volume;
    let started = std::time::Instant::now();
    let asked = flux;
    let opts0 = settings.prepare_options()?;
    let (frames, band_names, teff) = check_input(settings, inputs, names)?;
    let dust_model = DustModel::default_model();
    let mut notes = vec![];
    // Each band prepared on its own around the first band's star, masks joined.
    let prepared = crate::prepare::bands::prepare_bands(inputs, &opts0, &band_names)?;
    notes.push(prepared[0].star_note.clone());
    // A catalog's further stars are known once prepare has placed them: refused
    // before anything is written.
    if super::stars_of(&prepared[0], settings)?.len() > 1 {
        return Err(crate::error::refused(anyhow::anyhow!(SEVERAL_STARS)));
    }
    let given = !(settings.luminosity_default || settings.luminosity_auto);
    let flux = match flux {
        Some(FluxScale::Fixed) if !given => {
            return Err(crate::error::refused(anyhow::anyhow!(
                "--band-flux given needs the star's luminosity: give --star-luminosity L"
            )));
        }
        Some(f) => f,
        None if given => FluxScale::Fixed,
        None => FluxScale::Common,
    };
    let fixed = flux == FluxScale::Fixed;
    let l_ref = if given { settings.star_luminosity } else { 1.0 };
    let sky = settings.fit_sky == super::settings::Switch::On;
    let kappa = settings.kappa;
    if fixed {
        check_bands_reachable(settings, &prepared, &band_names, &dust_model, l_ref, teff)?;
    }
    // Several files: each one's checksum, in band order.
    let sum = prepared
        .iter()
        .map(|p| p.checksum.as_str())
        .collect::<Vec<_>>()
        .join(", ");
    if let Some(c) = &resume
        && c.input_checksum != sum
    {
        bail!(
            "{}: the inputs changed since the checkpoint was written ({sum} now, {} then); refusing to resume",
            settings.input.display(),
            c.input_checksum
        );
    }
    let out = &settings.out;
    std::fs::create_dir_all(out)
        .map_err(|e| anyhow::anyhow!("{}: cannot create the folder: {e}", out.display()))?;
    crate::prepare::write_outputs(&prepared[0], out)?;
    let star = super::star_positions(&prepared[0], settings.cube_side)[0];
    // Each band's target at a level, masked pixels filled as one band's are.
    let targets = |n: usize| -> Result<Vec<(Vec<f64>, Vec<f64>)>> {
        let mut tw = crate::prepare::bands::targets_at(&prepared, n)?;
        if settings.masked_weight > 0.0 {
            for (t, w) in tw.iter_mut() {
                super::fill_masked(t, w, n, settings.masked_weight);
            }
        }
        Ok(tw)
    };
    let fit = BandsLevels {
        settings,
        names: band_names.clone(),
        dust_model: dust_model.clone(),
        targets: &targets,
        star,
        l_ref,
        teff,
        sky,
        flux,
        scaled_flat_start: false,
        unit: prepared[0].unit.clone(),
        run: Some(super::BandsRun {
            inputs: inputs.to_vec(),
            absolute: inputs
                .iter()
                .map(|p| std::fs::canonicalize(p).ok())
                .collect(),
            names: names.map(|n| n.to_vec()),
            flux: asked,
        }),
    };
    let mut backend = super::open(settings)?;
    let levels = super::driver::run(
        super::driver::Run {
            settings,
            fit: &fit,
            input_checksum: &sum,
            free: &Default::default(),
            backend: backend.as_mut(),
            device: None,
            started,
        },
        resume.as_ref(),
        progress,
    )?;
    let n = *settings
        .levels
        .last()
        .ok_or_else(|| anyhow::anyhow!("no levels"))?;
    let x = levels
        .strategy
        .gradient_state()
        .ok_or_else(|| anyhow::anyhow!("internal: the bands' fit keeps its optical depths"))?
        .x;
    let mut objective = fit.objective(n)?;
    objective.prior_weight = levels.prior_weight;
    let r = BandsFit {
        terms: objective.evaluate(&x).0,
        x,
        prior_weight: levels.prior_weight,
    };
    notes.push(format!(
        "{n}³: chi² per pixel {:.3} ({})",
        r.terms.chi2 / objective.pixels() as f64,
        r.terms
            .bands
            .iter()
            .map(|b| format!("{} {:.3}", b.name, b.chi2 / b.pixels.max(1) as f64))
            .collect::<Vec<_>>()
            .join(", "),
    ));
    let n = objective.n;
    let h = settings.cube_side / n as f64;
    let kh = kappa * h;
    // With a scale per band, the luminosity is the reference band's (else the
    // first band's) scale: each band's zero point is its own.
    let at = r
        .terms
        .bands
        .iter()
        .position(|b| b.name == dust_model.reference_band)
        .unwrap_or(0);
    let scale = if fixed { 1.0 } else { r.terms.bands[at].scale };
    let luminosity = l_ref * scale;
    let route = match flux {
        FluxScale::Fixed => "given".to_string(),
        FluxScale::Common => "fitted from the bands together (one flux scale for all)".to_string(),
        FluxScale::PerBand => format!(
            "{} band {}'s own flux scale (a zero point per band: colour does not set it)",
            if given { "given, times" } else { "from" },
            r.terms.bands[at].name
        ),
    };
    let volume = Volume::from_density(n, n, n, h, r.x.iter().map(|&v| (v / kh) as f32).collect())?;
    let image_plane = |v: &[f64]| crate::render::Image {
        width: n,
        height: n,
        data: v.iter().map(|&a| a as f32).collect(),
    };
    let header: Vec<_> = band_names
        .iter()
        .enumerate()
        .map(|(k, b)| {
            card(
                &format!("BAND{}", k + 1),
                Card::Text(b.clone()),
                "plane's band",
            )
        })
        .collect();
    let targets: Vec<_> = objective
        .bands
        .iter()
        .map(|b| image_plane(&b.target))
        .collect();
    write_fits(
        &out.join("targets.fits"),
        &targets.iter().collect::<Vec<_>>(),
        &header,
    )?;
    let fronts: Vec<_> = r
        .terms
        .bands
        .iter()
        .map(|b| image_plane(&b.image.iter().map(|v| v * b.scale).collect::<Vec<_>>()))
        .collect();
    write_fits(
        &out.join("fronts.fits"),
        &fronts.iter().collect::<Vec<_>>(),
        &header,
    )?;
    let bands_dust: Vec<crate::io::volume::BandDust> = band_names
        .iter()
        .map(|b| {
            Ok(crate::io::volume::BandDust {
                name: b.clone(),
                dust: dust_model.dust_for(b, kappa)?,
            })
        })
        .collect::<Result<_>>()?;
    let vf = crate::io::volume::VolumeFile {
        volume,
        length_unit: settings.length_unit.clone(),
        dust: dust_model.dust_for(&dust_model.reference_band, kappa)?,
        star_position: star,
        star_luminosity: luminosity,
        image_unit: prepared[0].unit.clone(),
        star_teff: Some(teff),
        provenance: crate::io::volume::Provenance {
            program_version: crate::version_string(),
            // Several files: each one's path and checksum, in band order.
            input_file: inputs
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            input_checksum: sum.clone(),
            optimizer_settings: serde_json::to_string(settings)?,
            final_error: r.terms.chi2,
            ..Default::default()
        },
        bands: bands_dust,
        calibration: Default::default(),
        frame_pixel: None,
        stars: vec![],
    };
    vf.write(&out.join("volume.h5"))?;
    let quality = grade(&r, &objective, &prepared, &vf, star)?;
    let report = serde_json::json!({
        "bands": r.terms.bands.iter().zip(&frames).map(|(b, f)| serde_json::json!({
            "name": b.name,
            "named_by": f.named_by,
            "chi2": b.chi2,
            "pixels": b.pixels,
            "chi2_per_pixel": b.chi2 / b.pixels.max(1) as f64,
            "sky": b.sky,
            "flux_scale": b.scale,
        })).collect::<Vec<_>>(),
        "reference_band": dust_model.reference_band,
        "chi2_per_pixel": r.terms.chi2 / objective.pixels() as f64,
        "star_luminosity": luminosity,
        "luminosity_route": route,
        "star_teff": teff,
        "prior_weight": r.prior_weight,
        "optimizer": "gradient",
        "complete": levels.complete,
        "quality": quality,
    });
    crate::io::atomic::write_with(&out.join("report.json"), |tmp| {
        Ok(std::fs::write(
            tmp,
            serde_json::to_string_pretty(&report)? + "\n",
        )?)
    })?;
    Ok(BandsOutcome {
        complete: levels.complete,
        volume_file: vf,
        terms: r.terms,
        luminosity,
        luminosity_route: route,
        named_by: frames.into_iter().map(|f| f.named_by).collect(),
        notes,
        quality,
    })
}

/// Grades the last level's fit: each band as a one-band fit would be
/// (`fit::quality::assess` on the band's target, weights and model, the joined mask,
/// the volume's column depths in that band's opacity), then the bands together.
fn grade(
    r: &BandsFit,
    objective: &BandsObjective,
    prepared: &[crate::prepare::Prepared],
    vf: &crate::io::volume::VolumeFile,
    star: DVec3,
) -> Result<super::quality::BandsQuality> {
    use super::quality::{BandQuality, assess, assess_bands};
    let n = objective.n;
    let h = vf.volume.voxel_size;
    let mut masked = vec![false; n * n];
    for p in prepared {
        for (m, q) in masked.iter_mut().zip(super::report::masked_pixels(p, n)?) {
            *m |= q;
        }
    }
    let tau_ref = super::report::optical_depths(&vf.volume, vf.dust.kappa).0;
    let empty = vf.volume.max_density() == 0.0;
    let at_ceiling =
        r.x.iter()
            .filter(|&&x| x >= super::optimize::TAU_MAX)
            .count() as u64;
    let star_px = (
        star.x / h + n as f64 / 2.0 - 0.5,
        star.y / h + n as f64 / 2.0 - 0.5,
    );
    let power = |b: &Band| -> f64 { b.weight.iter().zip(&b.target).map(|(w, t)| w * t * t).sum() };
    let rms = |chi2: f64, power: f64| {
        if power > 0.0 {
            (chi2 / power).sqrt()
        } else {
            0.0
        }
    };
    let mut bands = vec![];
    for ((b, t), p) in objective.bands.iter().zip(&r.terms.bands).zip(prepared) {
        // Only n, target and weight of the problem are read.
        let problem = super::optimize::Problem {
            n,
            h,
            dust: vf.dust,
            stars: vec![Star::new(star, 1.0)?],
            target: b.target.clone(),
            weight: b.weight.clone(),
        };
        let front = crate::render::Image {
            width: n,
            height: n,
            data: t.model.iter().map(|&v| v as f32).collect(),
        };
        let mut quality = assess(
            &problem,
            &front,
            &masked,
            super::report::masked_share(p),
            rms(t.chi2, power(b)),
            empty,
            star_px,
            tau_ref * b.tau_scale,
            at_ceiling,
            &vf.volume,
        );
        // Where the bands' flux scales were fitted, a luminosity too low is not it.
        if objective.flux != FluxScale::Fixed {
            let other = if objective.flux == FluxScale::PerBand {
                "a band processed non-linearly"
            } else {
                "a band calibrated or processed otherwise (--band-flux per-band)"
            };
            quality.cause = quality.cause.replace(
                super::quality::LOW_LUMINOSITY,
                &format!(
                    "the bands disagree with one density lit by this star (its brightness \
                     was fitted to them): {other}, or dust whose colours are not the dust \
                     table's"
                ),
            );
        }
        bands.push(BandQuality {
            name: b.name.clone(),
            pixels: (0..n * n)
                .filter(|&i| !masked[i] && b.weight[i] > 0.0)
                .count(),
            quality,
        });
    }
    let total: f64 = objective.bands.iter().map(power).sum();
    Ok(assess_bands(bands, rms(r.terms.chi2, total)))
}

/// With the star's luminosity given (`--band-flux given`), a band whose target no dust
/// lit by that star can reach (more than 1% of its pixels above the brightest any dust
/// can be, by 3 sigma; see `optimize::brightness_bound`) is refused before anything is
/// written, as one band's fit refuses it: the input, not the fit, is at fault.
fn check_bands_reachable(
    settings: &super::Settings,
    prepared: &[crate::prepare::Prepared],
    band_names: &[String],
    dust_model: &DustModel,
    l_ref: f64,
    teff: f64,
) -> Result<()> {
    let Some(&n) = settings.levels.last() else {
        return Ok(());
    };
    let h = settings.cube_side / n as f64;
    let star = super::problem_at(&prepared[0], settings, n)?.stars[0].position;
    let tw = crate::prepare::bands::targets_at(prepared, n)?;
    let setups = crate::render::spectral::band_setups(
        dust_model,
        band_names,
        &dust_model.reference_band,
        settings.kappa,
        l_ref,
        teff,
    )?;
    for ((name, (target, weight)), setup) in band_names.iter().zip(tw).zip(setups) {
        let problem = super::optimize::Problem {
            n,
            h,
            dust: dust_model.dust_for(name, settings.kappa)?,
            stars: vec![Star::new(star, setup.luminosity)?],
            target,
            weight,
        };
        if let Some((share, factor)) = super::unreachable(&problem)? {
            let need = l_ref * factor;
            return Err(crate::error::refused(anyhow::anyhow!(
                "band {name}: the star is too faint to light this image: {:.1}% of the pixels are brighter than any dust lit by a star of luminosity {l_ref:e} can be (in {}); a luminosity of at least {need:.3e} would fit (--star-luminosity {need:.3e}), or let the bands' brightness be fitted (--band-flux shared)",
                100.0 * share,
                prepared[0].unit
            )));
        }
    }
    Ok(())
}
