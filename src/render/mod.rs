//! The forward model of MODEL.md ("Single scattering, discretised per voxel"), on two
//! backends that share one plan: OpenCL kernels (`kernels/*.cl`) and a pure-Rust
//! mirror that is the oracle in tests and the fallback without an OpenCL device.
//!
//! Both work in grid units (voxel edge = 1, voxel i spans [i, i+1]) and for unit
//! luminosity; the host scales the result by `L_max / h²` in float64 at the end, so
//! luminosities from 1e-30 to 1e30 neither underflow nor overflow inside the kernels.

pub mod spectral;

pub mod adjoint;
pub mod auto;
pub mod cases;
pub mod cpu;
pub mod grid;
pub mod opencl;

use crate::model::scene::{Camera, Scene};
use anyhow::{Result, bail};
use glam::DVec3;
use std::fmt::Write as _;

/// What a scene needs from the kernels; the OpenCL build options are generated from
/// this and the CPU mirror branches on the same fields, so the two cannot drift.
#[derive(Debug, Clone, PartialEq)]
pub struct Spec {
    pub nx: usize,
    pub ny: usize,
    pub nz: usize,
    /// kappa · h: extinction per unit density across one voxel edge.
    pub kh: f64,
    pub albedo: f64,
    pub g: f64,
    /// g == 0: the phase function is the constant 1/(4 pi).
    pub isotropic: bool,
    pub nstars: usize,
    /// False when no path through the box reaches an optical depth that the chosen
    /// precision can see; then the kernels skip the star-to-voxel traversals.
    pub extinction: bool,
    pub double: bool,
    pub oversample: u32,
    /// How `tau_star` is computed: `Exact` or `Fast`, never `Auto` (resolved by
    /// `Plan::with_illumination`).
    pub illumination: Illumination,
    /// Fast sweep: planes of voxel centres between a voxel and the point it
    /// interpolates from (`FAST_STEP`).
    pub sweep_step: u32,
    /// Fast sweep: Chebyshev radius around the star's cell traversed exactly
    /// (`FAST_EXACT_RADIUS`).
    pub sweep_radius: u32,
}

/// How the optical depth from the star to every voxel centre is computed.
///
/// - `Exact`: one ray-voxel traversal from the star to every voxel (MODEL.md), O(n⁴).
/// - `Fast`: short characteristics swept outward from the star, O(n³): a voxel's
///   `tau_star` is the bilinear interpolation of `tau_star` at the four voxel centres
///   where its ray toward the star crosses the next plane of centres (along the ray's
///   dominant axis), plus the exact optical depth of the segment from there to the
///   voxel's centre. Voxels within `FAST_EXACT_RADIUS` of the star, on the three
///   planes of voxels through the star and on the faces of the box that a star
///   outside sees first are traversed exactly (see `kernels/illuminate.cl`).
/// - `Auto`: `Fast` where its error on the scene stays below `auto::AUTO_FAST_TOLERANCE`
///   of the view (from `AUTO_FAST_VOXELS` voxels up, measured on the scene:
///   `auto::choose`), else `Exact`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Illumination {
    Exact,
    Fast,
    #[default]
    Auto,
}

/// Voxel count from which `auto` illumination considers `fast` (64³); below it the
/// exact traversal is cheap.
pub const AUTO_FAST_VOXELS: usize = 64 * 64 * 64;

/// Chebyshev radius (voxels, counted from the star's voxel) within which `fast`
/// illumination keeps the exact traversal, at least: there the ray direction
/// changes fastest from voxel to voxel, interpolation would be least accurate, and
/// the voxels are the brightest (1/r²). The radius is the larger of this and
/// `1/FAST_EXACT_FRACTION` of the grid's longest side; its (2R+1)³ traversals cost
/// O(n⁴/FAST_EXACT_FRACTION³), a small part of the sweep up to 512³.
pub const FAST_EXACT_RADIUS: u32 = 8;
/// See `FAST_EXACT_RADIUS`.
pub const FAST_EXACT_FRACTION: u32 = 8;

/// Planes of voxel centres a fast-sweep voxel steps back toward the star before it
/// interpolates: each interpolation blurs `tau_star` across about a voxel, so fewer
/// of them along a ray keep shadows sharper, at a cost of `FAST_STEP` voxels of
/// exact walk per voxel (fewer near the planes through the star).
pub const FAST_STEP: u32 = 4;

impl Illumination {
    /// `Exact` or `Fast` where no scene is at hand: `Auto` is `Exact` below 64³ voxels
    /// and `Fast` from there, as before issue 25. The renderers and the fit decide on
    /// the scene instead (`choose`); this is for labels and estimates only.
    pub fn resolve(self, nx: usize, ny: usize, nz: usize) -> Self {
        match self {
            Self::Auto if nx * ny * nz >= AUTO_FAST_VOXELS => Self::Fast,
            Self::Auto => Self::Exact,
            other => other,
        }
    }

    /// `Exact` or `Fast` for rendering `scene` through `camera`: `Auto` takes fast only
    /// where its error stays below `auto::AUTO_FAST_TOLERANCE` (`auto::choose`).
    pub fn choose(self, scene: &Scene, camera: &Camera) -> Self {
        match self {
            Self::Auto => auto::choose(scene, camera).illumination,
            other => other,
        }
    }

    /// `choose` for the front view of densities `density` (`n³`, voxel edge `h`), as
    /// a fit's forward model sees them at the start of a level.
    pub fn choose_front(
        self,
        n: usize,
        h: f64,
        dust: crate::model::dust::Dust,
        stars: &[crate::model::scene::Star],
        density: &[f32],
    ) -> Result<Self> {
        if self != Self::Auto {
            return Ok(self);
        }
        let vol = crate::model::volume::Volume::from_density(n, n, n, h, density.to_vec())?;
        let scene = Scene::new(&vol, dust, stars)?;
        let cam = Camera::new(crate::model::scene::ViewSpec::Front, &vol, None, Some(1))?;
        Ok(self.choose(&scene, &cam))
    }

    /// One line saying what this choice does on this scene, e.g. "auto → exact
    /// (ray traversal …): fast would be 3.4e-3 off (estimated on sampled lines of
    /// sight), above 1e-3".
    pub fn describe_for(self, scene: &Scene, camera: &Camera) -> String {
        let what = |m: Self| match m {
            Self::Exact => "exact (ray traversal from the star to every voxel)",
            _ => "fast (short characteristics swept from the star)",
        };
        match self {
            Self::Auto => {
                let c = auto::choose(scene, camera);
                let (cmp, e) = if c.illumination == Self::Fast {
                    ("within", c.estimate)
                } else {
                    ("above", c.estimate)
                };
                format!(
                    "auto → {}: fast {cmp} {:e} of the view (error {e:.1e}; {})",
                    what(c.illumination),
                    auto::AUTO_FAST_TOLERANCE,
                    c.how
                )
            }
            m => what(m).to_string(),
        }
    }

    /// One line saying what this choice does on a grid of this size without a scene
    /// (`resolve`), e.g. "auto → fast (short characteristics; 128x128x128 ≥ 64³ voxels)".
    pub fn describe(self, nx: usize, ny: usize, nz: usize) -> String {
        let what = |m: Self| match m {
            Self::Exact => "exact (ray traversal from the star to every voxel)",
            _ => "fast (short characteristics swept from the star)",
        };
        match self {
            Self::Auto => {
                let r = self.resolve(nx, ny, nz);
                let cmp = if r == Self::Fast { "≥" } else { "<" };
                format!("auto → {}; {nx}x{ny}x{nz} {cmp} 64³ voxels", what(r))
            }
            m => what(m).to_string(),
        }
    }
}

crate::keywords!(Illumination { Exact => "exact", Fast => "fast", Auto => "auto" });

/// A tuning constant, overridden for measurements by an environment variable.
fn env_or(key: &str, default: u32) -> u32 {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Largest optical depth below which `exp(-tau)` equals 1 to the precision in use.
fn negligible_tau(double: bool) -> f64 {
    if double { 1e-17 } else { 1e-9 }
}

impl Spec {
    pub fn for_scene(scene: &Scene, oversample: u32, double: bool) -> Self {
        let v = scene.volume;
        let kh = scene.dust.kappa * v.voxel_size;
        let diag = ((v.nx * v.nx + v.ny * v.ny + v.nz * v.nz) as f64).sqrt();
        let max_tau = kh * v.max_density() as f64 * diag;
        Self {
            nx: v.nx,
            ny: v.ny,
            nz: v.nz,
            kh,
            albedo: scene.dust.albedo,
            g: scene.dust.g(),
            isotropic: scene.dust.g() == 0.0,
            nstars: scene.stars.len(),
            extinction: max_tau > negligible_tau(double),
            double,
            oversample,
            illumination: Illumination::Exact,
            sweep_step: env_or("NEBULA3D_FAST_STEP", FAST_STEP),
            sweep_radius: env_or(
                "NEBULA3D_FAST_RADIUS",
                FAST_EXACT_RADIUS.max((v.nx.max(v.ny).max(v.nz) as u32) / FAST_EXACT_FRACTION),
            ),
        }
    }

    /// True when `tau_star` comes from the short-characteristics sweep.
    pub fn fast(&self) -> bool {
        self.extinction && self.illumination == Illumination::Fast
    }

    /// OpenCL build options that specialise the kernels to this scene.
    pub fn build_options(&self) -> String {
        let mut o = String::from("-cl-std=CL1.2");
        let mut def = |k: &str, v: String| write!(o, " -D{k}={v}").unwrap();
        // `{:e}` prints the shortest decimal that round-trips the f64; without
        // float64 the literal gets an `f` so the kernel never touches doubles.
        let suffix = if self.double { "" } else { "f" };
        let real = |v: f64| format!("{v:e}{suffix}");
        def("MIN_R2", format!("((real){})", real(cpu::MIN_R2_GRID)));
        def("NX", self.nx.to_string());
        def("NY", self.ny.to_string());
        def("NZ", self.nz.to_string());
        def("KH", real(self.kh));
        def("ALBEDO", real(self.albedo));
        def("HG_G", real(self.g));
        def("ISOTROPIC", (self.isotropic as u8).to_string());
        def("NSTARS", self.nstars.to_string());
        def("EXTINCTION", (self.extinction as u8).to_string());
        def("USE_DOUBLE", (self.double as u8).to_string());
        def("OVERSAMPLE", self.oversample.to_string());
        def("FAST_ILLUMINATION", (self.fast() as u8).to_string());
        def("FAST_EXACT_RADIUS", self.sweep_radius.to_string());
        def("FAST_STEP", self.sweep_step.max(1).to_string());
        o
    }
}

/// Everything a backend needs, in grid units and for unit luminosity.
#[derive(Debug, Clone)]
pub struct Plan {
    pub spec: Spec,
    /// Per star: grid position x, y, z and luminosity relative to the brightest.
    pub stars: Vec<[f64; 4]>,
    /// Multiplies the unit-luminosity image: L_max / h².
    pub scale: f64,
    pub camera: Camera,
}

/// Camera parameters as the kernels read them (see `kernels/project.cl`).
pub const CAMERA_PARAMS: usize = 12;

impl Plan {
    pub fn new(scene: &Scene, camera: &Camera, double: bool) -> Self {
        let v = scene.volume;
        let lmax = scene.stars.iter().map(|s| s.luminosity).fold(0.0, f64::max);
        let stars = scene
            .stars
            .iter()
            .map(|s| {
                let p = v.to_grid(s.position);
                [p.x, p.y, p.z, s.luminosity / lmax]
            })
            .collect();
        Self {
            spec: Spec::for_scene(scene, camera.oversample, double),
            stars,
            scale: lmax / (v.voxel_size * v.voxel_size),
            camera: *camera,
        }
    }

    /// Observer direction, right, up, pixel edge (grid units).
    pub fn camera_params(&self) -> [f64; CAMERA_PARAMS] {
        let c = &self.camera;
        let (d, r, u) = (c.toward_observer, c.right, c.up);
        [
            d.x,
            d.y,
            d.z,
            r.x,
            r.y,
            r.z,
            u.x,
            u.y,
            u.z,
            c.pixel_grid,
            c.width as f64,
            c.height as f64,
        ]
    }

    /// The same plan with `tau_star` computed as `choice` says (`Auto` resolved by
    /// the grid's size).
    pub fn with_illumination(mut self, choice: Illumination) -> Self {
        let s = &self.spec;
        self.spec.illumination = choice.resolve(s.nx, s.ny, s.nz);
        self
    }

    pub fn box_centre(&self) -> DVec3 {
        DVec3::new(
            self.spec.nx as f64,
            self.spec.ny as f64,
            self.spec.nz as f64,
        ) / 2.0
    }
}

/// Bytes a render of `plan` holds at its peak, on the CPU backend or on OpenCL
/// (whose buffers live in host memory on a CPU driver such as PoCL): the density,
/// the per-voxel source, `tau_star` per star for the fast sweep, the image; plus the
/// volume as read. An estimate for refusing a render that cannot fit, not a bound.
pub fn memory_estimate(plan: &Plan, opencl: bool) -> u64 {
    let s = &plan.spec;
    let n = (s.nx * s.ny * s.nz) as u64;
    let px = (plan.camera.width * plan.camera.height) as u64;
    let real = if opencl && !s.double { 4 } else { 8 };
    let tau = if s.fast() {
        real * n * plan.stars.len() as u64
    } else {
        0
    };
    let device = if opencl { 4 * n + 4 * px } else { 0 };
    // The volume, the source, tau, the image in f64 and f32, the device's copies.
    4 * n + real * n + tau + 12 * px + device
}

/// A rendered surface-brightness image; `data[row * width + col]`, row 0 at the bottom
/// (as FITS displays it).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Image {
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Sum in float64.
    pub fn sum(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum()
    }

    pub fn max(&self) -> f32 {
        self.data.iter().copied().fold(0.0, f32::max)
    }
}

/// Relative L2 difference |a - b| / |b| of two images, in float64.
pub fn relative_l2(a: &Image, b: &Image) -> f64 {
    assert_eq!((a.width, a.height), (b.width, b.height));
    relative_l2_of(
        a.data
            .iter()
            .zip(&b.data)
            .map(|(&x, &y)| (x as f64, y as f64)),
    )
}

/// Relative L2 difference |a - b| / |b| over pairs (a, b): 0 when both are zero,
/// infinite when only the reference b is.
pub fn relative_l2_of(pairs: impl Iterator<Item = (f64, f64)>) -> f64 {
    let (num, den) = pairs.fold((0.0f64, 0.0f64), |(n, d), (x, y)| {
        (n + (x - y) * (x - y), d + y * y)
    });
    if den == 0.0 {
        if num == 0.0 { 0.0 } else { f64::INFINITY }
    } else {
        (num / den).sqrt()
    }
}

/// Scales a unit-luminosity image to physical units, refusing values float32 cannot hold.
pub(crate) fn finish_image(plan: &Plan, unit: Vec<f64>) -> Result<Image> {
    let mut data = Vec::with_capacity(unit.len());
    for v in unit {
        let s = v * plan.scale;
        if !s.is_finite() || s > f32::MAX as f64 {
            bail!(
                "surface brightness {s:e} exceeds the float32 range of the output; \
                 lower the star luminosity or change the length unit"
            );
        }
        data.push(s as f32);
    }
    Ok(Image {
        width: plan.camera.width,
        height: plan.camera.height,
        data,
    })
}

/// A renderer of the forward model.
pub trait Backend {
    /// Human-readable name, with the device for OpenCL.
    fn describe(&self) -> String;
    /// Per-voxel scattered source toward the camera, `J / (1 - exp(-sigma_t l))`, for
    /// unit luminosity (the quantity both backends share; see `kernels/illuminate.cl`).
    fn source(&mut self, plan: &Plan, density: &[f32]) -> Result<Vec<f64>>;
    /// The image of `scene` seen by `camera`.
    fn render(&mut self, scene: &Scene, camera: &Camera) -> Result<Image>;
    /// How later renders compute `tau_star` (default: `Exact`).
    fn set_illumination(&mut self, choice: Illumination);
    /// The choice set by `set_illumination`.
    fn illumination(&self) -> Illumination;
}

/// Which backend the user asked for: OpenCL when a device exists (`auto`), or one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BackendChoice {
    Auto,
    Cpu,
    Opencl,
}

crate::keywords!(BackendChoice { Auto => "auto", Cpu => "cpu", Opencl => "opencl" });

/// Floating-point precision of the OpenCL kernels (the CPU mirror is always f64).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F32,
    F64,
}

crate::keywords!(Precision { F32 => "f32", F64 => "f64" });

/// Opens the backend the user asked for. `auto` falls back to the CPU, and the
/// returned note says why, so the choice is never silent.
pub fn open_backend(
    choice: BackendChoice,
    device: Option<usize>,
    precision: Precision,
) -> Result<(Box<dyn Backend>, Option<String>)> {
    match choice {
        BackendChoice::Cpu => Ok((Box::new(cpu::CpuBackend::new()), None)),
        BackendChoice::Opencl => Ok((
            Box::new(opencl::OpenClBackend::new(device, precision)?),
            None,
        )),
        BackendChoice::Auto => match opencl::OpenClBackend::new(device, precision) {
            Ok(b) => Ok((Box::new(b), None)),
            // A device the user named is not replaced by the CPU behind their back.
            Err(e) if device.is_some() => Err(e),
            Err(e) => Ok((
                Box::new(cpu::CpuBackend::new()),
                Some(format!(
                    "no usable OpenCL device ({e:#}); rendering on the CPU"
                )),
            )),
        },
    }
}
