//! Bound-constrained limited-memory BFGS (projected L-BFGS): every voxel moves at
//! once along the quasi-Newton direction of the free variables, and a backtracking
//! search along the projected path keeps `0 <= x <= upper`.
//!
//! Why our own and not a crate: `argmin`'s L-BFGS has no bounds, and the L-BFGS-B
//! crates wrap the Fortran code (a gfortran build, and a state we could not write to a
//! checkpoint). Here the whole state is `x` and the correction pairs, stored in
//! float32 (they only precondition; every dot product is float64), so a checkpoint
//! holds it exactly and a resumed run continues bit for bit.
//!
//! Free variables: those not at a bound with the gradient pushing outward. The
//! direction is the two-loop recursion on the free components; a direction that is
//! not a descent one resets the memory to steepest descent.

use rayon::prelude::*;

use std::collections::VecDeque;

/// Correction pairs kept.
pub const MEMORY: usize = 8;

/// Armijo constant of the sufficient-decrease test.
pub(crate) const ARMIJO: f64 = 1e-4;

/// Halvings of the step before a line search gives up.
pub(crate) const MAX_BACKTRACKS: usize = 30;

/// The optimizer's memory: everything beyond `x` that the next step depends on.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Memory {
    pub s: VecDeque<Vec<f32>>,
    pub y: VecDeque<Vec<f32>>,
    pub iterations: u64,
}

/// A point with its value, gradient and a diagonal curvature estimate (the
/// preconditioner: the initial inverse Hessian is `σ / diag`; empty: the identity).
#[derive(Debug, Clone)]
pub struct Point {
    pub x: Vec<f64>,
    pub f: f64,
    pub g: Vec<f64>,
    pub diag: Vec<f64>,
}

/// What the objective returns at a point: (f, ∇f, diagonal curvature or empty).
pub type Evaluated = (f64, Vec<f64>, Vec<f64>);

/// `v ← H0 v` at `p`, with `H0 = D⁻¹` from the point's `diag`, then 0 on the variables
/// held at a bound. (A Fourier-space H0 for the random field, the inverse of the prior
/// plus the data's mean curvature, was tried: the data's curvature near the star is far
/// above its mean, its first steps went too far, and it ended at a higher objective.)
fn apply_h0(p: &Point, free: &[bool], v: &mut [f64]) {
    let hinv = inverse_diag(&p.diag, v.len());
    v.par_iter_mut()
        .with_min_len(CHUNK)
        .zip(&hinv)
        .for_each(|(v, h)| *v *= h);
    v.par_iter_mut()
        .with_min_len(CHUNK)
        .zip(free)
        .for_each(|(v, f)| {
            if !*f {
                *v = 0.0
            }
        });
}

/// The preconditioner's inverse diagonal, floored at 1e-8 of the largest curvature
/// so that voxels the data cannot see do not take unbounded steps.
fn inverse_diag(diag: &[f64], len: usize) -> Vec<f64> {
    if diag.is_empty() {
        return vec![1.0; len];
    }
    let top = diag.iter().fold(0.0f64, |a, &b| a.max(b));
    if top <= 0.0 {
        return vec![1.0; len];
    }
    let floor = 1e-8 * top;
    diag.par_iter()
        .with_min_len(CHUNK)
        .map(|&d| 1.0 / d.max(floor))
        .collect()
}

/// What one iteration did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub evaluations: u64,
    /// False when no step along the direction (nor steepest descent) lowered `f`.
    pub moved: bool,
}

/// Elements per parallel chunk (and the least a parallel task takes: smaller vectors
/// stay on one thread, where rayon's overhead would outweigh the work). Sums run chunk by chunk and add the chunks' partial
/// sums in order, so a result does not depend on the thread count or scheduling (a
/// resumed fit stays bit for bit the uninterrupted one); a vector of one chunk sums in
/// plain order.
pub(crate) const CHUNK: usize = 1 << 15;

/// Σ over `0..len` of `part(range)`, each range at most `CHUNK` long, in order.
pub(crate) fn chunked_sum(len: usize, part: impl Fn(std::ops::Range<usize>) -> f64 + Sync) -> f64 {
    if len <= CHUNK {
        return part(0..len);
    }
    let parts: Vec<f64> = (0..len.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| part(c * CHUNK..(c * CHUNK + CHUNK).min(len)))
        .collect();
    parts.iter().sum()
}

/// Σ a·b over the free components, in float64 (the pairs are stored in float32).
fn dot_free<A: Copy + Into<f64> + Sync, B: Copy + Into<f64> + Sync>(
    a: &[A],
    b: &[B],
    free: &[bool],
) -> f64 {
    chunked_sum(a.len(), |r| {
        a[r.clone()]
            .iter()
            .zip(&b[r.clone()])
            .zip(&free[r])
            .filter(|(_, f)| **f)
            .map(|((x, y), _)| (*x).into() * (*y).into())
            .sum()
    })
}

pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    chunked_sum(a.len(), |r| {
        a[r.clone()].iter().zip(&b[r]).map(|(x, y)| x * y).sum()
    })
}

/// `q += c v` where free (in parallel chunks: elementwise, so exact).
fn axpy32(q: &mut [f64], c: f64, v: &[f32], free: &[bool]) {
    q.par_chunks_mut(CHUNK)
        .zip(v.par_chunks(CHUNK))
        .zip(free.par_chunks(CHUNK))
        .for_each(|((q, v), f)| {
            q.iter_mut().zip(v).zip(f).for_each(|((q, v), f)| {
                if *f {
                    *q += c * *v as f64
                }
            })
        });
}

/// The largest |projected gradient| component: 0 at a bound-constrained stationary point.
pub fn projected_gradient_norm(p: &Point, upper: f64) -> f64 {
    projected_gradient_norm_within(p, 0.0, upper)
}

/// `projected_gradient_norm` for the box `lower <= x <= upper` (infinite bounds: none).
pub fn projected_gradient_norm_within(p: &Point, lower: f64, upper: f64) -> f64 {
    // A maximum is exact in any order.
    p.x.par_iter()
        .with_min_len(CHUNK)
        .zip(&p.g)
        .map(|(&x, &g)| ((x - g).clamp(lower, upper) - x).abs())
        .reduce(|| 0.0, f64::max)
}

impl Memory {
    pub fn reset(&mut self) {
        self.s.clear();
        self.y.clear();
    }

    /// The search direction at `p` (zero on variables held at a bound).
    fn direction(&self, p: &Point, free: &[bool]) -> Vec<f64> {
        let mut q: Vec<f64> =
            p.g.par_iter()
                .with_min_len(CHUNK)
                .zip(free)
                .map(|(g, f)| if *f { *g } else { 0.0 })
                .collect();
        let k = self.s.len();
        let mut alpha = vec![0.0; k];
        let mut rho = vec![0.0; k];
        for i in (0..k).rev() {
            let sy = dot_free(&self.s[i], &self.y[i], free);
            rho[i] = if sy > 0.0 { 1.0 / sy } else { 0.0 };
            alpha[i] = rho[i] * dot_free(&self.s[i], &q, free);
            axpy32(&mut q, -alpha[i], &self.y[i], free);
        }
        // H0 = σ D⁻¹, σ fitted to the newest pair in D's metric (1 without pairs); the
        // products in the order they always had, so small fits keep their numbers.
        let hinv = inverse_diag(&p.diag, q.len());
        let sigma = if k > 0 {
            let (s, y) = (&self.s[k - 1], &self.y[k - 1]);
            let ydy = chunked_sum(y.len(), |r| {
                y[r.clone()]
                    .iter()
                    .zip(&hinv[r.clone()])
                    .zip(&free[r])
                    .filter(|(_, f)| **f)
                    .map(|((y, h), _)| *y as f64 * *y as f64 * h)
                    .sum()
            });
            if ydy > 0.0 {
                dot_free(s, y, free) / ydy
            } else {
                1.0
            }
        } else {
            1.0
        };
        q.par_iter_mut()
            .with_min_len(CHUNK)
            .zip(&hinv)
            .for_each(|(v, h)| *v *= sigma * h);
        for i in 0..k {
            let beta = rho[i] * dot_free(&self.y[i], &q, free);
            axpy32(&mut q, alpha[i] - beta, &self.s[i], free);
        }
        q.par_iter_mut().with_min_len(CHUNK).for_each(|v| *v = -*v);
        q
    }

    /// One iteration from `p` (updated in place). `eval` returns (f, ∇f) at a point;
    /// `first_step` bounds the largest change of a steepest-descent step (used when
    /// the memory is empty, where the gradient alone has no scale).
    pub fn step(
        &mut self,
        p: &mut Point,
        upper: f64,
        first_step: f64,
        eval: &mut dyn FnMut(&[f64]) -> Evaluated,
    ) -> Step {
        self.step_within(p, 0.0, upper, first_step, eval)
    }

    /// Up to `iterations` steps from `p` in the box `lower <= x <= upper`, ending early
    /// where a step cannot lower `f` or the projected gradient is 0. Returns the
    /// evaluations and whether it ran to its end: false when `deadline` passed before
    /// a step, with `p` and the memory as the last whole step left them (the caller
    /// goes back to its own boundary).
    #[allow(clippy::too_many_arguments)]
    pub fn iterate(
        &mut self,
        p: &mut Point,
        lower: f64,
        upper: f64,
        first_step: f64,
        iterations: usize,
        deadline: Option<std::time::Instant>,
        eval: &mut dyn FnMut(&[f64]) -> Evaluated,
    ) -> (u64, bool) {
        let mut evaluations = 0;
        for _ in 0..iterations {
            if deadline.is_some_and(|dl| std::time::Instant::now() >= dl) {
                return (evaluations, false);
            }
            let step = self.step_within(p, lower, upper, first_step, eval);
            evaluations += step.evaluations;
            if !step.moved || projected_gradient_norm_within(p, lower, upper) == 0.0 {
                break;
            }
        }
        (evaluations, true)
    }

    /// `step` in the box `lower <= x <= upper` (infinite bounds: unconstrained, as for
    /// the random-field prior's whitened coordinates).
    pub fn step_within(
        &mut self,
        p: &mut Point,
        lower: f64,
        upper: f64,
        first_step: f64,
        eval: &mut dyn FnMut(&[f64]) -> Evaluated,
    ) -> Step {
        let mut evaluations = 0;
        for attempt in 0..2 {
            let free: Vec<bool> =
                p.x.par_iter()
                    .with_min_len(CHUNK)
                    .zip(&p.g)
                    .map(|(&x, &g)| !((x <= lower && g > 0.0) || (x >= upper && g < 0.0)))
                    .collect();
            let mut d = if self.s.is_empty() {
                // The preconditioned steepest descent, no change above `first_step`.
                let mut d: Vec<f64> = p.g.par_iter().with_min_len(CHUNK).map(|g| -g).collect();
                apply_h0(p, &free, &mut d);
                let dmax = d.iter().fold(0.0f64, |a, v| a.max(v.abs()));
                if dmax == 0.0 {
                    return Step {
                        evaluations,
                        moved: false,
                    };
                }
                let scale = (first_step / dmax).min(1.0);
                d.into_iter().map(|v| v * scale).collect()
            } else {
                self.direction(p, &free)
            };
            let slope = dot(&d, &p.g);
            if slope.is_nan() || slope >= 0.0 {
                // Not a descent direction: forget the curvature and go downhill.
                self.reset();
                if attempt == 0 {
                    continue;
                }
                d.iter_mut().for_each(|v| *v = 0.0);
            }
            let mut alpha = 1.0;
            for _ in 0..MAX_BACKTRACKS {
                let x_new: Vec<f64> =
                    p.x.par_iter()
                        .with_min_len(CHUNK)
                        .zip(&d)
                        .map(|(x, d)| (x + alpha * d).clamp(lower, upper))
                        .collect();
                let moved = chunked_sum(x_new.len(), |r| {
                    x_new[r.clone()]
                        .iter()
                        .zip(&p.x[r.clone()])
                        .zip(&p.g[r])
                        .map(|((a, b), g)| (a - b) * g)
                        .sum()
                });
                if moved == 0.0 {
                    break;
                }
                if moved > 0.0 {
                    // Clipping at the bounds turned the step uphill: shorten it.
                    alpha *= 0.5;
                    continue;
                }
                let (f_new, g_new, diag_new) = eval(&x_new);
                evaluations += 1;
                if f_new.is_finite() && f_new <= p.f + ARMIJO * moved {
                    let s: Vec<f32> = x_new
                        .par_iter()
                        .with_min_len(CHUNK)
                        .zip(&p.x)
                        .map(|(a, b)| (a - b) as f32)
                        .collect();
                    let y: Vec<f32> = g_new
                        .par_iter()
                        .with_min_len(CHUNK)
                        .zip(&p.g)
                        .map(|(a, b)| (a - b) as f32)
                        .collect();
                    let all = vec![true; s.len()];
                    let sy = dot_free(&s, &y, &all);
                    let yy = dot_free(&y, &y, &all);
                    // Keep the pair only where it carries positive curvature.
                    if sy > 1e-12 * yy && sy > 0.0 {
                        if self.s.len() == MEMORY {
                            self.s.pop_front();
                            self.y.pop_front();
                        }
                        self.s.push_back(s);
                        self.y.push_back(y);
                    }
                    *p = Point {
                        x: x_new,
                        f: f_new,
                        g: g_new,
                        diag: diag_new,
                    };
                    self.iterations += 1;
                    return Step {
                        evaluations,
                        moved: true,
                    };
                }
                alpha *= 0.5;
            }
            // The direction failed: retry once from steepest descent.
            if self.s.is_empty() {
                break;
            }
            self.reset();
        }
        Step {
            evaluations,
            moved: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sum over many chunks is the same on one thread and on four, bit for bit.
    #[test]
    fn chunked_sums_do_not_depend_on_the_threads() {
        let a: Vec<f64> = (0..5 * CHUNK + 17)
            .map(|i| ((i as f64) * 0.618).sin() * 1e3)
            .collect();
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| dot(&a, &a) + chunked_sum(a.len(), |r| a[r].iter().sum()))
        };
        assert_eq!(on(1).to_bits(), on(4).to_bits());
    }

    /// A bound-constrained quadratic whose minimum has some variables at each bound.
    #[test]
    fn finds_the_constrained_minimum_of_a_quadratic() {
        let n = 50;
        let centre: Vec<f64> = (0..n).map(|i| (i as f64 - 15.0) * 0.2).collect();
        let weight: Vec<f64> = (0..n).map(|i| 1.0 + (i % 7) as f64 * 10.0).collect();
        let upper = 5.0;
        let mut eval = |x: &[f64]| {
            let mut f = 0.0;
            let g: Vec<f64> = (0..n)
                .map(|i| {
                    // Coupled: each term also pulls toward its neighbour.
                    let d = x[i] - centre[i];
                    let c = if i + 1 < n { x[i] - x[i + 1] } else { 0.0 };
                    let c_prev = if i > 0 { x[i] - x[i - 1] } else { 0.0 };
                    f += weight[i] * d * d + 0.5 * c * c;
                    2.0 * weight[i] * d + c + c_prev
                })
                .collect();
            (f, g, vec![])
        };
        let x0 = vec![1.0; n];
        let (f0, g0, _) = eval(&x0);
        let mut p = Point {
            x: x0,
            f: f0,
            g: g0,
            diag: vec![],
        };
        let mut m = Memory::default();
        for _ in 0..500 {
            if !m.step(&mut p, upper, 0.5, &mut eval).moved {
                break;
            }
        }
        assert!(
            projected_gradient_norm(&p, upper) < 1e-6,
            "{}",
            projected_gradient_norm(&p, upper)
        );
        assert!(p.x.contains(&0.0) && p.x.contains(&upper));
    }
}
