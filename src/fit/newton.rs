//! Gauss–Newton with conjugate gradients (Newton–CG) for an unconstrained objective
//! `E(θ) = ½ |r(θ)|²_W + ½ θᵀ P θ` whose metric `M = Jᵀ W J + P` (the Fisher metric
//! plus the prior's) is positive definite and known only through products `M v`: the
//! random-field fit's, where `P` is the identity on the whitened ξ. Each step solves
//! `M p = -∇E` by preconditioned CG, stopped early (truncated Newton: the residual
//! below `TOLERANCE` of the gradient, at most a cap of products), then backtracks
//! along `p` from the full step until the Armijo condition holds.
//!
//! Why not L-BFGS alone: on bright frames the data's curvature near the star is many
//! orders above the prior's, and L-BFGS with a diagonal start learns those directions
//! one pair at a time (a 32³ fit still at chi² per pixel 18.7 after its sweeps,
//! docs/BENCHMARKS.md); CG finds the metric's large eigenvalues first. NIFTy's maps
//! (Leike & Enßlin 2020) are fitted the same way. It is `--optimizer newton`, not the
//! default: its lower objective gave worse volumes on outside frames
//! (docs/BENCHMARKS.md). Every sum runs in fixed chunks (`lbfgs::dot`), so a step
//! does not depend on the thread count.

use super::lbfgs::{ARMIJO, CHUNK, MAX_BACKTRACKS, Point, dot};
use rayon::prelude::*;
use std::time::Instant;

/// CG stops once `|M p + g| <= TOLERANCE |g|` (in the preconditioner's norm).
pub const TOLERANCE: f64 = 0.1;

/// `y += c x`, elementwise (exact in any order).
fn axpy(y: &mut [f64], c: f64, x: &[f64]) {
    y.par_iter_mut()
        .with_min_len(CHUNK)
        .zip(x)
        .for_each(|(y, x)| *y += c * x);
}

/// A point's extra output, value, gradient and preconditioner diagonal.
pub type Evaluator<'a, T> = &'a mut dyn FnMut(&[f64]) -> (T, f64, Vec<f64>, Vec<f64>);

/// What one Newton step did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Step {
    /// Metric products `M v` (each about one gradient's cost).
    pub products: u64,
    /// Evaluations of `E` and its gradient in the line search.
    pub evaluations: u64,
    /// False when no step along the direction lowered `E` (or the deadline passed:
    /// then `stopped`).
    pub moved: bool,
    pub stopped: bool,
}

/// `M p = b` by CG preconditioned with `1/diag`, from `p = 0`, at most `cap` products:
/// the solution and the products used; `None` when the deadline passed.
pub fn conjugate_gradient(
    product: &mut dyn FnMut(&[f64]) -> Vec<f64>,
    b: &[f64],
    diag: &[f64],
    cap: usize,
    tolerance: f64,
    deadline: Option<Instant>,
) -> Option<(Vec<f64>, u64)> {
    let mut p = vec![0.0; b.len()];
    let mut r = b.to_vec();
    let precondition = |r: &[f64]| -> Vec<f64> {
        r.par_iter()
            .with_min_len(CHUNK)
            .zip(diag)
            .map(|(r, d)| r / d.max(f64::MIN_POSITIVE))
            .collect()
    };
    let mut z = precondition(&r);
    let mut rz = dot(&r, &z);
    let stop = tolerance * tolerance * rz;
    let mut d = z.clone();
    let mut products = 0u64;
    while products < cap as u64 && rz > stop && rz > 0.0 {
        if deadline.is_some_and(|dl| Instant::now() >= dl) {
            return None;
        }
        let md = product(&d);
        products += 1;
        let curvature = dot(&d, &md);
        if curvature.is_nan() || curvature <= 0.0 {
            // Not positive definite along d (rounding at convergence): keep what we have.
            break;
        }
        let alpha = rz / curvature;
        axpy(&mut p, alpha, &d);
        axpy(&mut r, -alpha, &md);
        z = precondition(&r);
        let rz_next = dot(&r, &z);
        let beta = rz_next / rz;
        rz = rz_next;
        d.par_iter_mut()
            .with_min_len(CHUNK)
            .zip(&z)
            .for_each(|(d, z)| *d = z + beta * *d);
    }
    Some((p, products))
}

/// One Newton–CG step from `point` (its `f`, `g` and `diag` current): the direction
/// from `conjugate_gradient` on `M p = -g`, then backtracking from the full step.
/// `point` moves to the accepted point (evaluated by `evaluate`, whose extra output
/// `T` comes back with it); unchanged when nothing lowered `f` or the deadline passed.
pub fn step<T>(
    point: &mut Point,
    product: &mut dyn FnMut(&[f64]) -> Vec<f64>,
    evaluate: Evaluator<T>,
    cap: usize,
    deadline: Option<Instant>,
) -> (Step, Option<T>) {
    let mut out = Step::default();
    let minus_g: Vec<f64> = point.g.par_iter().map(|g| -g).collect();
    let Some((dir, products)) =
        conjugate_gradient(product, &minus_g, &point.diag, cap, TOLERANCE, deadline)
    else {
        out.stopped = true;
        return (out, None);
    };
    out.products = products;
    let mut slope = dot(&dir, &point.g);
    // CG from 0 on a positive definite M gives a descent direction; rounding aside.
    let dir = if slope.is_finite() && slope < 0.0 {
        dir
    } else {
        slope = -dot(&minus_g, &minus_g);
        minus_g
    };
    if slope == 0.0 {
        return (out, None);
    }
    let mut alpha = 1.0;
    for _ in 0..MAX_BACKTRACKS {
        if deadline.is_some_and(|dl| Instant::now() >= dl) {
            out.stopped = true;
            return (out, None);
        }
        let mut trial = point.x.clone();
        axpy(&mut trial, alpha, &dir);
        let (t, f, g, diag) = evaluate(&trial);
        out.evaluations += 1;
        if f.is_finite() && f <= point.f + ARMIJO * alpha * slope {
            (point.x, point.f, point.g, point.diag) = (trial, f, g, diag);
            out.moved = true;
            return (out, Some(t));
        }
        // The minimum of the quadratic through f(0), f'(0) and f(α), kept within
        // [0.1 α, 0.5 α]; a non-finite trial halves.
        let next = if f.is_finite() {
            -slope * alpha * alpha / (2.0 * (f - point.f - slope * alpha))
        } else {
            0.5 * alpha
        };
        alpha = next.clamp(0.1 * alpha, 0.5 * alpha);
    }
    (out, None)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CG solves a small SPD system exactly within its dimension's products.
    #[test]
    fn cg_solves_an_spd_system() {
        let n = 12;
        let a: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                (0..n)
                    .map(|j| {
                        let base = 1.0 / (1.0 + (i as f64 - j as f64).abs());
                        if i == j {
                            base + 10f64.powi(i as i32 % 4)
                        } else {
                            base
                        }
                    })
                    .collect()
            })
            .collect();
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).sin()).collect();
        let diag: Vec<f64> = (0..n).map(|i| a[i][i]).collect();
        let mut product = |v: &[f64]| -> Vec<f64> {
            a.iter()
                .map(|row| row.iter().zip(v).map(|(x, y)| x * y).sum())
                .collect()
        };
        let (x, used) = conjugate_gradient(&mut product, &b, &diag, 4 * n, 1e-12, None).unwrap();
        let ax = product(&x);
        let worst = ax
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "residual {worst}, {used} products");
        assert!(used <= 2 * n as u64, "{used} products");
    }

    /// On a nonlinear least-squares problem Newton–CG converges where the full step
    /// overshoots: the line search backtracks and `E` falls every step.
    #[test]
    fn newton_steps_descend_to_the_minimum() {
        // E = ½ Σ (e^{θ_i} - t_i)² + ½ Σ θ_i², with J = diag(e^θ).
        let t = [5.0, 0.1, 40.0, 1.0];
        let eval = |th: &[f64]| {
            let (mut f, mut g, mut d) = (0.0, vec![], vec![]);
            for (x, t) in th.iter().zip(t) {
                let r = x.exp() - t;
                f += 0.5 * r * r + 0.5 * x * x;
                g.push(r * x.exp() + x);
                d.push(x.exp() * x.exp() + 1.0);
            }
            ((), f, g, d)
        };
        let th0 = vec![-2.0; 4];
        let ((), f, g, diag) = eval(&th0);
        let mut p = Point { x: th0, f, g, diag };
        let mut last = p.f;
        for _ in 0..30 {
            let x = p.x.clone();
            let mut product = |v: &[f64]| -> Vec<f64> {
                v.iter()
                    .zip(&x)
                    .map(|(v, x)| (x.exp() * x.exp() + 1.0) * v)
                    .collect()
            };
            let (s, _) = step(&mut p, &mut product, &mut |th| eval(th), 10, None);
            if !s.moved {
                break;
            }
            assert!(p.f <= last, "{} after {last}", p.f);
            last = p.f;
        }
        let gmax = p.g.iter().fold(0.0f64, |a, g| a.max(g.abs()));
        assert!(gmax < 1e-8, "gradient {gmax} at {:?}", p.x);
    }
}
