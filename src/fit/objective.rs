//! The fit's objective, apart from any strategy that minimises it:
//!
//! `E(x) = Σ_p w_p (I_p(x) + Σ_j c_j b_j[p] - t_p)² + λ R(x)`
//!
//! over the voxels' optical depths `x = kappa rho h`, with `I` MODEL.md's front view
//! of the scene's stars (`render::adjoint`), `R` the prior, and the nuisance terms
//! `c_j b_j`: a residual sky plane left by prepare (offset and gradient) and the
//! central star's light as a free amplitude on its PSF. The nuisance amplitudes enter
//! linearly, so for every `x` they are solved exactly by weighted least squares
//! (variable projection); at that optimum `∂E/∂c = 0`, so the gradient in `x` is the
//! plain chi² gradient with the amplitudes held fixed.

use super::optimize::Prior;
use crate::render::adjoint::{Forward, FrontModel};
use rayon::prelude::*;

pub use super::prior::TV_EPSILON;

/// Which nuisance terms are fitted with the density.
#[derive(Debug, Clone, Default)]
pub struct Nuisance {
    /// A plane `a + b u + c v` (u, v: pixel centres in cube sides from the centre).
    pub sky: bool,
    /// The central star's image for unit flux (n × n), fitted with an amplitude >= 0.
    pub star_psf: Option<Vec<f64>>,
}

/// The objective's parts at one point.
#[derive(Debug, Clone)]
pub struct Terms {
    /// Σ w (model − target)², nuisance included.
    pub chi2: f64,
    /// The prior's sum R(x) (per unit of λ), and λ R plus the unseen-dust term.
    pub prior_sum: f64,
    pub prior: f64,
    /// chi2 + prior.
    pub value: f64,
    /// Sky plane (offset, per cube side in u, per cube side in v), in image units.
    pub sky: Option<[f64; 3]>,
    /// The central star's fitted flux (the PSF column's amplitude, counts).
    pub star_flux: Option<f64>,
    /// The dust's front view (without the nuisance terms).
    pub image: Vec<f64>,
}

/// One level's objective.
#[derive(Debug, Clone)]
pub struct Objective {
    pub model: FrontModel,
    pub target: Vec<f64>,
    /// 1/sigma² per pixel; 0 where a pixel carries no information.
    pub weight: Vec<f64>,
    pub prior: Prior,
    pub prior_weight: f64,
    pub nuisance: Nuisance,
    /// The rule against unseen dust, `μ Σ x` (chi² per unit of optical depth): dust
    /// the data cannot see (behind opaque dust, in masked columns, in the star's
    /// shadow) costs a little and goes, as Powell's ties keep the lower density.
    pub unseen_weight: f64,
}

impl Objective {
    pub fn n(&self) -> usize {
        self.model.n
    }

    /// Value, parts and gradient ∂E/∂x.
    pub fn evaluate(&self, x: &[f64]) -> (Terms, Vec<f64>) {
        let (t, g, _) = self.evaluate_with_curvature(x, false);
        (t, g)
    }

    /// `evaluate`, and where `curvature` a diagonal estimate of ∂²E/∂x² for
    /// preconditioning (the data term's Gauss–Newton diagonal on each voxel's own
    /// column, plus the prior's diagonal).
    pub fn evaluate_with_curvature(
        &self,
        x: &[f64],
        curvature: bool,
    ) -> (Terms, Vec<f64>, Option<Vec<f64>>) {
        let fwd = self.model.forward(x);
        let (chi2, dimage, sky, star_flux) = self.data_term(&fwd);
        let (mut grad, mut curv) = self.model.gradient_and_curvature(
            x,
            &fwd,
            &dimage,
            curvature.then_some(&self.weight[..]),
        );
        let (prior_sum, prior) = regular_terms(
            self.prior,
            self.prior_weight,
            self.unseen_weight,
            self.n(),
            x,
            &mut grad,
            curv.as_deref_mut(),
        );
        (
            Terms {
                chi2,
                prior_sum,
                prior,
                value: chi2 + prior,
                sky,
                star_flux,
                image: fwd.image,
            },
            grad,
            curv,
        )
    }

    /// The nuisance columns in a fixed order: sky offset, u, v, then the star.
    fn columns(&self) -> Vec<Vec<f64>> {
        let n = self.n();
        let mut cols = vec![];
        if self.nuisance.sky {
            let coord = |k: usize| (k as f64 + 0.5) / n as f64 - 0.5;
            cols.push(vec![1.0; n * n]);
            cols.push((0..n * n).map(|p| coord(p % n)).collect());
            cols.push((0..n * n).map(|p| coord(p / n)).collect());
        }
        if let Some(psf) = &self.nuisance.star_psf {
            cols.push(psf.clone());
        }
        cols
    }

    /// The nuisance columns fitted at the point of `terms`: all of them, less the
    /// star's where its flux was held at 0 (the bound is active there).
    pub(crate) fn active_columns(&self, terms: &Terms) -> Vec<Vec<f64>> {
        let mut cols = self.columns();
        if self.nuisance.star_psf.is_some() && terms.star_flux == Some(0.0) {
            cols.pop();
        }
        cols
    }

    /// `y ← y - B a`, `a` the weighted least-squares amplitudes of the columns `B`
    /// for `y`: the part of an image change the nuisance terms cannot absorb
    /// (variable projection's Jacobian is this projection of the image's).
    pub(crate) fn project_out(&self, cols: &[Vec<f64>], y: &mut [f64]) {
        if cols.is_empty() {
            return;
        }
        let amp = solve_amplitudes(cols, &self.weight, y);
        for (c, a) in cols.iter().zip(&amp) {
            if *a != 0.0 {
                y.iter_mut().zip(c).for_each(|(y, b)| *y -= a * b);
            }
        }
    }

    /// chi², ∂chi²/∂I, and the nuisance amplitudes that minimise chi² for this image.
    fn data_term(&self, fwd: &Forward) -> (f64, Vec<f64>, Option<[f64; 3]>, Option<f64>) {
        let cols = self.columns();
        let resid0: Vec<f64> = fwd
            .image
            .iter()
            .zip(&self.target)
            .map(|(i, t)| t - i)
            .collect();
        let mut amp = vec![0.0; cols.len()];
        if !cols.is_empty() {
            amp = solve_amplitudes(&cols, &self.weight, &resid0);
            // A star's flux is not negative: without its column the rest is refitted.
            if self.nuisance.star_psf.is_some() && *amp.last().unwrap() < 0.0 {
                let k = cols.len() - 1;
                let mut a = solve_amplitudes(&cols[..k], &self.weight, &resid0);
                a.push(0.0);
                amp = a;
            }
        }
        let mut model = fwd.image.clone();
        for (c, a) in cols.iter().zip(&amp) {
            if *a != 0.0 {
                model.iter_mut().zip(c).for_each(|(m, b)| *m += a * b);
            }
        }
        let mut chi2 = 0.0;
        let dimage: Vec<f64> = model
            .iter()
            .zip(&self.target)
            .zip(&self.weight)
            .map(|((m, t), w)| {
                let r = m - t;
                chi2 += w * r * r;
                2.0 * w * r
            })
            .collect();
        let sky = self.nuisance.sky.then(|| [amp[0], amp[1], amp[2]]);
        let star = self
            .nuisance
            .star_psf
            .as_ref()
            .map(|_| *amp.last().unwrap());
        (chi2, dimage, sky, star)
    }

    /// R(x) per unit of λ, adding λ ∂R/∂x to `grad` when given.
    pub fn prior_value_and_gradient(&self, x: &[f64], grad: Option<&mut Vec<f64>>) -> f64 {
        prior_terms(self.prior, self.prior_weight, self.n(), x, grad)
    }
}

/// What the objective adds to chi² beside the data: λ R(x) and the rule against unseen
/// dust μ Σ x. Adds their gradient to `grad` and λ R's Gauss-Newton curvature to
/// `curv`; returns (R(x) per unit of λ, λ R(x) + μ Σ x). Shared by the one-band and
/// the several-band objectives.
pub(crate) fn regular_terms(
    prior: Prior,
    lambda: f64,
    mu: f64,
    n: usize,
    x: &[f64],
    grad: &mut Vec<f64>,
    curv: Option<&mut [f64]>,
) -> (f64, f64) {
    if let Some(c) = curv {
        prior_curvature(prior, lambda, n, x, c);
    }
    let prior_sum = prior_terms(prior, lambda, n, x, Some(grad));
    let mut total = lambda * prior_sum;
    if mu > 0.0 {
        total += mu * x.iter().sum::<f64>();
        grad.par_iter_mut().for_each(|g| *g += mu);
    }
    (prior_sum, total)
}

/// λ R(x)'s parts for prior `prior` on an `n³` cube: returns R(x) per unit of λ and
/// adds λ ∂R/∂x to `grad` when given (`fit::prior::value_and_gradient`).
pub fn prior_terms(
    prior: Prior,
    lambda: f64,
    n: usize,
    x: &[f64],
    grad: Option<&mut Vec<f64>>,
) -> f64 {
    super::prior::value_and_gradient(prior, lambda, n, x, grad)
}

/// Adds the prior's Hessian diagonal (λ times): `fit::prior::add_curvature`.
pub fn prior_curvature(prior: Prior, lambda: f64, n: usize, x: &[f64], c: &mut [f64]) {
    super::prior::add_curvature(prior, lambda, n, x, c)
}

/// Weighted least squares `min_a Σ w (r - Σ a_j c_j)²` for a handful of columns
/// (normal equations, solved by Gaussian elimination with partial pivoting in f64);
/// a column that carries no weight gets 0.
pub(crate) fn solve_amplitudes(cols: &[Vec<f64>], w: &[f64], r: &[f64]) -> Vec<f64> {
    let k = cols.len();
    let mut a = vec![vec![0.0f64; k + 1]; k];
    for i in 0..k {
        for j in 0..k {
            a[i][j] = cols[i]
                .iter()
                .zip(&cols[j])
                .zip(w)
                .map(|((x, y), w)| w * x * y)
                .sum();
        }
        a[i][k] = cols[i]
            .iter()
            .zip(r)
            .zip(w)
            .map(|((x, y), w)| w * x * y)
            .sum();
    }
    let scale = (0..k).map(|i| a[i][i].abs()).fold(0.0, f64::max);
    let mut out = vec![0.0; k];
    if scale == 0.0 {
        return out;
    }
    let mut live = vec![true; k];
    for c in 0..k {
        let p = (c..k)
            .max_by(|&x, &y| a[x][c].abs().total_cmp(&a[y][c].abs()))
            .unwrap();
        if a[p][c].abs() <= 1e-12 * scale {
            live[c] = false;
            continue;
        }
        a.swap(c, p);
        for r in 0..k {
            if r != c {
                let f = a[r][c] / a[c][c];
                if f != 0.0 {
                    let pivot = a[c].clone();
                    for (x, p) in a[r][c..].iter_mut().zip(&pivot[c..]) {
                        *x -= f * p;
                    }
                }
            }
        }
    }
    for c in 0..k {
        if live[c] && a[c][c] != 0.0 {
            out[c] = a[c][k] / a[c][c];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn amplitudes_of_an_exact_combination() {
        let n = 64;
        let c1: Vec<f64> = (0..n).map(|i| 1.0 + 0.0 * i as f64).collect();
        let c2: Vec<f64> = (0..n).map(|i| i as f64 / n as f64).collect();
        let c3: Vec<f64> = (0..n).map(|i| ((i as f64) * 0.3).sin()).collect();
        let r: Vec<f64> = (0..n)
            .map(|i| 2.0 * c1[i] - 0.5 * c2[i] + 3.0 * c3[i])
            .collect();
        let w: Vec<f64> = (0..n).map(|i| 1.0 + (i % 3) as f64).collect();
        let a = solve_amplitudes(&[c1, c2, c3], &w, &r);
        for (x, y) in a.iter().zip([2.0, -0.5, 3.0]) {
            assert!((x - y).abs() < 1e-10, "{a:?}");
        }
    }
}
