//! The front view and its exact adjoint, for the gradient fit.
//!
//! MODEL.md's front view is `I[p] = Σ_z T(v) J(v)` with
//! `J(v) = (1 - e^{-x_v}) Σ_k S_k(v) e^{-tau_k(v)}`, where `x_v = kappa rho_v h` is the
//! voxel's optical depth across its edge (the fit's variable), `S_k` star k's
//! unattenuated source (albedo · P · L_k / 4πr²), `tau_k` the optical depth from star
//! k to the voxel's centre and `T` the transmission toward the observer. For a given
//! `G = ∂E/∂I`, the chain rule through the three places `x` enters gives
//!
//! - emission: `G_p T_v e^{-x_v} Σ_k S_k e^{-tau_k}`,
//! - the way out: `-G_p Σ_{w behind v} T_w J_w` (v dims every voxel behind it),
//! - the way in: `Σ_k M_kᵀ λ_k` with `λ_k(v) = ∂E/∂tau_k(v) = -G_p T_v J_k(v)` and
//!   `tau_k = M_k x` the (linear) illumination, exact traversal or fast sweep,
//!   transposed by `render::cpu::tau_adjoint`.
//!
//! One gradient costs one forward pass plus one transposed illumination per star, in
//! O(n³) memory. Everything is float64 (the fit's sums and its finite-difference
//! checks need it); the kernels' float32 renders are checked against this.

use super::cpu::{source, tau_adjoint, tau_field};
use super::{Illumination, Plan};
use crate::model::dust::Dust;
use crate::model::scene::{Camera, Scene, Star, ViewSpec};
use crate::model::volume::Volume;
use anyhow::Result;
use glam::DVec3;
use rayon::prelude::*;

/// The front view of an `n³` cube as a function of the voxels' optical depths.
#[derive(Debug, Clone)]
pub struct FrontModel {
    pub n: usize,
    /// Per star: a plan in optical-depth units (kh = 1, extinction on) and the star
    /// in grid units.
    plans: Vec<(Plan, DVec3)>,
    /// Per star, per voxel: the unattenuated source in image units.
    source0: Vec<Vec<f64>>,
    pub illumination: Illumination,
}

/// What the forward pass keeps for the adjoint.
#[derive(Debug, Clone)]
pub struct Forward {
    /// The front view, `n × n`, row 0 at the bottom (image units).
    pub image: Vec<f64>,
    /// Per star, `S_k e^{-tau_k}` per voxel.
    lit: Vec<Vec<f64>>,
    /// Transmission from each voxel's front face to the observer (`T`).
    t: Vec<f64>,
}

/// A raw pointer for writes at disjoint indices from parallel columns.
struct Shared(*mut f64);
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

impl FrontModel {
    /// `illumination`: `Auto` is resolved by the grid's size, as the renderer does.
    pub fn new(
        n: usize,
        h: f64,
        dust: Dust,
        stars: &[Star],
        illumination: Illumination,
    ) -> Result<Self> {
        let vol = Volume::new(n, n, n, h)?;
        let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1))?;
        let mut plans = vec![];
        let mut source0 = vec![];
        let illumination = illumination.resolve(n, n, n);
        for star in stars {
            let one = [*star];
            let scene = Scene::new(&vol, dust, &one)?;
            let mut plan = Plan::new(&scene, &cam, true).with_illumination(illumination);
            // With no dust the source is exactly albedo·P/(4π r²) (grid units).
            let s: Vec<f64> = source(&plan, &vol.density, DVec3::Z)
                .iter()
                .map(|v| v * plan.scale)
                .collect();
            source0.push(s);
            plan.spec.kh = 1.0;
            plan.spec.extinction = true;
            plans.push((plan, vol.to_grid(star.position)));
        }
        Ok(Self {
            n,
            plans,
            source0,
            illumination,
        })
    }

    /// Voxels in the cube.
    pub fn len(&self) -> usize {
        self.n * self.n * self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The front view of optical depths `x` (per voxel, `z, y, x` order).
    pub fn forward(&self, x: &[f64]) -> Forward {
        let n = self.n;
        let nxy = n * n;
        let lit: Vec<Vec<f64>> = self
            .plans
            .iter()
            .zip(&self.source0)
            .map(|((plan, s), s0)| {
                let tau = tau_field(plan, x, *s);
                s0.par_iter()
                    .zip(tau.par_iter())
                    .map(|(a, t)| a * (-t).exp())
                    .collect()
            })
            .collect();
        let mut t = vec![0.0f64; n * nxy];
        let tp = Shared(t.as_mut_ptr());
        let tp = &tp;
        let image: Vec<f64> = (0..nxy)
            .into_par_iter()
            .map(|p| {
                let (mut trans, mut sum) = (1.0, 0.0);
                for z in (0..n).rev() {
                    let v = z * nxy + p;
                    // SAFETY: each column writes its own voxels only.
                    unsafe { *tp.0.add(v) = trans };
                    let l: f64 = lit.iter().map(|l| l[v]).sum();
                    sum += trans * -(-x[v]).exp_m1() * l;
                    trans *= (-x[v]).exp();
                }
                sum
            })
            .collect();
        Forward { image, lit, t }
    }

    /// ∂E/∂x for `dimage = ∂E/∂I` (per pixel), at the state `fwd` of `forward(x)`.
    pub fn gradient(&self, x: &[f64], fwd: &Forward, dimage: &[f64]) -> Vec<f64> {
        let n = self.n;
        let nxy = n * n;
        let nn = n * nxy;
        let mut grad = vec![0.0f64; nn];
        let mut lambdas: Vec<Vec<f64>> = vec![vec![0.0f64; nn]; self.plans.len()];
        {
            let gp = Shared(grad.as_mut_ptr());
            let gp = &gp;
            let lp: Vec<Shared> = lambdas.iter_mut().map(|l| Shared(l.as_mut_ptr())).collect();
            let lp = &lp;
            (0..nxy).into_par_iter().for_each(|p| {
                let gpx = dimage[p];
                if gpx == 0.0 {
                    return;
                }
                // Σ T J behind each voxel, from the back of the column forward.
                let mut behind = 0.0;
                for z in 0..n {
                    let v = z * nxy + p;
                    let a = -(-x[v]).exp_m1();
                    let l: f64 = fwd.lit.iter().map(|l| l[v]).sum();
                    let tv = fwd.t[v];
                    let direct = gpx * (tv * (-x[v]).exp() * l - behind);
                    // SAFETY: each column writes its own voxels only.
                    unsafe { *gp.0.add(v) = direct };
                    for (k, lk) in fwd.lit.iter().enumerate() {
                        unsafe { *lp[k].0.add(v) = -gpx * tv * a * lk[v] };
                    }
                    behind += tv * a * l;
                }
            });
        }
        for ((plan, s), lambda) in self.plans.iter().zip(lambdas) {
            let g = tau_adjoint(plan, lambda, *s);
            grad.par_iter_mut()
                .zip(g.par_iter())
                .for_each(|(a, b)| *a += b);
        }
        grad
    }
}

impl FrontModel {
    /// The fast sweep's exact radius and step (the renderer's defaults come from the
    /// grid's size); for tests that need swept voxels on small grids.
    pub fn set_sweep(&mut self, radius: u32, step: u32) {
        for (plan, _) in &mut self.plans {
            plan.spec.sweep_radius = radius;
            plan.spec.sweep_step = step;
        }
    }
}
