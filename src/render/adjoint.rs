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

use super::cpu::{IlluminationOperator, source};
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
    /// Per star: the illumination in optical-depth units (kh = 1), precomputed.
    illumination_ops: Vec<IlluminationOperator>,
    /// Per star: the plan behind its operator and the star in grid units (for the
    /// OpenCL twin, which computes the illumination itself).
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
        Self::with_sweep(n, h, dust, stars, illumination, None)
    }

    /// `new` with the fast sweep's exact radius and step given (the renderer's
    /// defaults come from the grid's size); for tests that need swept voxels on
    /// small grids.
    pub fn with_sweep(
        n: usize,
        h: f64,
        dust: Dust,
        stars: &[Star],
        illumination: Illumination,
        sweep: Option<(u32, u32)>,
    ) -> Result<Self> {
        let vol = Volume::new(n, n, n, h)?;
        let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1))?;
        let mut ops = vec![];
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
            if let Some((r, st)) = sweep {
                plan.spec.sweep_radius = r;
                plan.spec.sweep_step = st;
            }
            ops.push(IlluminationOperator::new(
                &plan,
                vol.to_grid(star.position),
            )?);
            plans.push((plan, vol.to_grid(star.position)));
        }
        Ok(Self {
            n,
            illumination_ops: ops,
            plans,
            source0,
            illumination,
        })
    }

    /// Bytes the precomputed illumination holds.
    pub fn bytes(&self) -> usize {
        self.illumination_ops
            .iter()
            .map(|o| o.bytes())
            .sum::<usize>()
            + self.source0.len() * self.len() * 8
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
            .illumination_ops
            .iter()
            .zip(&self.source0)
            .map(|(op, s0)| {
                let tau = op.apply(x);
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

    /// The linearised front view `J dx = (∂I/∂x) dx` at the state `fwd` of
    /// `forward(x)`: the image's first-order change for a change `dx` of the optical
    /// depths, exact (not a finite difference). With `gradient` (`Jᵀ`) it makes the
    /// Gauss–Newton products `Jᵀ W J v` of the field fit's Newton–CG. The chain rule
    /// through the same three places as `gradient`, per voxel `v` of a column:
    /// `dI += T_v (e^{-x_v} L_v dx_v - a_v Σ_k lit_k dτ_k - a_v L_v Σ_{w before v} dx_w)`
    /// with `dτ_k = M_k dx` (one illumination per star, as the forward pass).
    pub fn linearised(&self, x: &[f64], fwd: &Forward, dx: &[f64]) -> Vec<f64> {
        let n = self.n;
        let nxy = n * n;
        let dtau: Vec<Vec<f64>> = self
            .illumination_ops
            .iter()
            .map(|op| op.apply(dx))
            .collect();
        (0..nxy)
            .into_par_iter()
            .map(|p| {
                // `before`: Σ dx of the voxels between this one and the observer.
                let (mut before, mut sum) = (0.0, 0.0);
                for z in (0..n).rev() {
                    let v = z * nxy + p;
                    let e = (-x[v]).exp();
                    let a = -(-x[v]).exp_m1();
                    let (mut l, mut dl) = (0.0, 0.0);
                    for (lk, dk) in fwd.lit.iter().zip(&dtau) {
                        l += lk[v];
                        dl += lk[v] * dk[v];
                    }
                    sum += fwd.t[v] * (e * l * dx[v] - a * dl - a * l * before);
                    before += dx[v];
                }
                sum
            })
            .collect()
    }

    /// ∂E/∂x for `dimage = ∂E/∂I` (per pixel), at the state `fwd` of `forward(x)`.
    pub fn gradient(&self, x: &[f64], fwd: &Forward, dimage: &[f64]) -> Vec<f64> {
        self.gradient_and_curvature(x, fwd, dimage, None).0
    }

    /// `gradient`, and with the pixels' weights `w` of `E = Σ w (I - t)²` also a
    /// diagonal curvature estimate for preconditioning: the Gauss–Newton diagonal
    /// `2 w_p (∂I_p/∂x_v)²` of each voxel's own column (its shadow on other
    /// columns left out).
    pub fn gradient_and_curvature(
        &self,
        x: &[f64],
        fwd: &Forward,
        dimage: &[f64],
        weight: Option<&[f64]>,
    ) -> (Vec<f64>, Option<Vec<f64>>) {
        let n = self.n;
        let nxy = n * n;
        let nn = n * nxy;
        let mut grad = vec![0.0f64; nn];
        let mut lambdas: Vec<Vec<f64>> = vec![vec![0.0f64; nn]; self.illumination_ops.len()];
        let mut curv = weight.map(|_| vec![0.0f64; nn]);
        {
            let gp = Shared(grad.as_mut_ptr());
            let gp = &gp;
            let cp = curv.as_mut().map(|c| Shared(c.as_mut_ptr()));
            let cp = &cp;
            let lp: Vec<Shared> = lambdas.iter_mut().map(|l| Shared(l.as_mut_ptr())).collect();
            let lp = &lp;
            (0..nxy).into_par_iter().for_each(|p| {
                let gpx = dimage[p];
                let wp = weight.map(|w| w[p]).unwrap_or(0.0);
                if gpx == 0.0 && wp == 0.0 {
                    return;
                }
                // Σ T J behind each voxel, from the back of the column forward.
                let mut behind = 0.0;
                for z in 0..n {
                    let v = z * nxy + p;
                    let a = -(-x[v]).exp_m1();
                    let l: f64 = fwd.lit.iter().map(|l| l[v]).sum();
                    let tv = fwd.t[v];
                    let di = tv * (-x[v]).exp() * l - behind;
                    // SAFETY: each column writes its own voxels only.
                    unsafe { *gp.0.add(v) = gpx * di };
                    if let Some(c) = cp {
                        unsafe { *c.0.add(v) = 2.0 * wp * di * di };
                    }
                    for (k, lk) in fwd.lit.iter().enumerate() {
                        unsafe { *lp[k].0.add(v) = -gpx * tv * a * lk[v] };
                    }
                    behind += tv * a * l;
                }
            });
        }
        for (op, lambda) in self.illumination_ops.iter().zip(lambdas) {
            let g = op.transpose(&lambda);
            grad.par_iter_mut()
                .zip(g.par_iter())
                .for_each(|(a, b)| *a += b);
        }
        (grad, curv)
    }
}

impl FrontModel {
    /// Per star: its plan (optical-depth units), its position in grid units and its
    /// unattenuated source per voxel; what the OpenCL twin uploads
    /// (`OpenClBackend::front_upload`).
    pub fn stars(&self) -> impl Iterator<Item = (&Plan, DVec3, &[f64])> {
        self.plans
            .iter()
            .zip(&self.source0)
            .map(|((plan, s), s0)| (plan, *s, s0.as_slice()))
    }
}
