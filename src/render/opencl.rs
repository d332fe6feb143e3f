//! OpenCL backend through `opencl3`. The kernels in `kernels/*.cl` are embedded in
//! the binary and compiled at run time with the scene's build options (`Spec`);
//! compiled programs are cached per option string for the life of the backend.

use super::adjoint::FrontModel;
use super::{Backend, CAMERA_PARAMS, Illumination, Image, Plan, Precision, finish_image};
use crate::model::scene::{Camera, Scene};
use anyhow::{Context as _, Result, anyhow, bail};
use opencl3::command_queue::CommandQueue;
use opencl3::context::Context;
use opencl3::device::{CL_DEVICE_TYPE_ALL, CL_DEVICE_TYPE_GPU, Device};
use opencl3::kernel::{ExecuteKernel, Kernel};
use opencl3::memory::{Buffer, CL_MEM_READ_ONLY, CL_MEM_READ_WRITE, CL_MEM_WRITE_ONLY};
use opencl3::platform::get_platforms;
use opencl3::program::Program;
use opencl3::types::{CL_BLOCKING, cl_float};
use std::collections::HashMap;
use std::ptr;

/// The kernel sources, in the order they are concatenated; a program holds the
/// common definitions and one stage's kernels, so a render does not compile the
/// optimizer and the other way round.
pub const KERNEL_SOURCES: [(&str, &str); 6] = [
    ("common.cl", include_str!("../../kernels/common.cl")),
    ("illuminate.cl", include_str!("../../kernels/illuminate.cl")),
    ("project.cl", include_str!("../../kernels/project.cl")),
    ("prior.cl", include_str!("../../kernels/prior.cl")),
    ("optimize.cl", include_str!("../../kernels/optimize.cl")),
    ("adjoint.cl", include_str!("../../kernels/adjoint.cl")),
];

/// The files of the adjoint's program (its sweep kernels come from illuminate.cl,
/// built with `DENSITY_REAL`).
const ADJOINT_FILES: &[&str] = &["common.cl", "illuminate.cl", "adjoint.cl"];

/// Work-group of `tau_sweep` (x, y).
const SWEEP_LOCAL: [usize; 2] = [32, 2];

/// The files of the program that holds kernel `name`.
fn program_files(name: &str) -> &'static [&'static str] {
    match name {
        "optimize_run" | "prior_probe" => &["common.cl", "prior.cl", "optimize.cl"],
        _ => &["common.cl", "illuminate.cl", "project.cl"],
    }
}

/// Everything `optimize_run` needs for one sweep (see `Optimizer::sweep_opencl`).
pub struct OptimizeJob<'a> {
    pub options: &'a str,
    pub rho: &'a [f32],
    pub tau_ext: &'a [f64],
    pub j: &'a [f64],
    pub t: &'a [f64],
    pub image: &'a [f64],
    pub target: &'a [f64],
    pub weight: &'a [f64],
    /// Unattenuated source per voxel (`Geometry::source0`).
    pub source: &'a [f64],
    pub l_self: &'a [f32],
    pub start: &'a [u64],
    pub shadow_u: &'a [u32],
    pub shadow_l: &'a [f32],
    pub order: &'a [u32],
    pub runs: &'a [usize],
    pub rho_step: f64,
    pub line_tol: f64,
    pub deadline: Option<std::time::Instant>,
}

/// What a device sweep returns.
pub struct OptimizeResult {
    pub rho: Vec<f32>,
    pub image: Vec<f64>,
    pub evaluations: u64,
    pub complete: bool,
}

/// The program text for kernel `name`. (opencl3 0.12's multi-source create passes
/// the sources in a way PoCL 3.1 reads past, so they are joined here.)
pub fn kernel_source(name: &str) -> String {
    program_source(program_files(name))
}

fn program_source(files: &[&str]) -> String {
    KERNEL_SOURCES
        .iter()
        .filter(|(file, _)| files.contains(file))
        .map(|(file, text)| format!("/* ---- {file} ---- */\n{text}\n"))
        .collect()
}

/// One OpenCL device as `nebula3d devices` lists it.
#[derive(Debug, Clone)]
pub struct DeviceInfo {
    pub index: usize,
    pub platform: String,
    pub name: String,
    pub kind: &'static str,
    pub compute_units: u32,
    pub fp64: bool,
    /// cl_khr_int64_base_atomics, which the adjoint's fixed-point sums need.
    pub int64_atomics: bool,
    pub version: String,
}

/// OpenCL set-up is serialised: some ICDs (PoCL among them) can report no devices
/// to threads that enumerate platforms concurrently.
static SETUP: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn all_devices() -> Result<Vec<(DeviceInfo, Device)>> {
    let _guard = SETUP.lock().unwrap_or_else(|e| e.into_inner());
    let platforms = get_platforms().map_err(|e| anyhow!("no OpenCL platform ({e})"))?;
    let mut out = Vec::new();
    for p in platforms {
        let pname = p.name().unwrap_or_else(|_| "unknown platform".into());
        let Ok(ids) = p.get_devices(CL_DEVICE_TYPE_ALL) else {
            continue;
        };
        for id in ids {
            let d = Device::new(id);
            let ty = d.dev_type().unwrap_or(0);
            let info = DeviceInfo {
                index: out.len(),
                platform: pname.clone(),
                name: d.name().unwrap_or_else(|_| "unknown device".into()),
                kind: if ty & CL_DEVICE_TYPE_GPU != 0 {
                    "GPU"
                } else if ty & opencl3::device::CL_DEVICE_TYPE_CPU != 0 {
                    "CPU"
                } else {
                    "other"
                },
                compute_units: d.max_compute_units().unwrap_or(0),
                fp64: d.double_fp_config().map(|c| c != 0).unwrap_or(false),
                int64_atomics: d
                    .extensions()
                    .map(|e| {
                        e.split_whitespace()
                            .any(|x| x == "cl_khr_int64_base_atomics")
                    })
                    .unwrap_or(false),
                version: d.version().unwrap_or_default(),
            };
            out.push((info, d));
        }
    }
    Ok(out)
}

/// Every OpenCL device on this machine, GPUs and CPUs alike.
pub fn list_devices() -> Result<Vec<DeviceInfo>> {
    Ok(all_devices()?.into_iter().map(|(i, _)| i).collect())
}

/// Per star its cell (`cpu::star_cell`, computed in float64 on the host so both
/// backends sweep the same voxels) as the kernels read it: x, y, z, unused.
fn star_cells(stars: impl Iterator<Item = glam::DVec3>, dims: [usize; 3]) -> Vec<i32> {
    stars
        .flat_map(|s| {
            let c = super::cpu::star_cell(s, dims);
            [c[0] as i32, c[1] as i32, c[2] as i32, 0]
        })
        .collect()
}

/// The sweep's last shell per star: the largest |dx| + |dy| + |dz| from its cell.
fn last_shells(cells: &[i32], dims: [usize; 3]) -> Vec<i32> {
    cells
        .chunks(4)
        .map(|c| {
            (0..3)
                .map(|a| (c[a]).abs().max((dims[a] as i32 - 1 - c[a]).abs()))
                .sum()
        })
        .collect()
}

/// Global size of the per-shell kernels (`tau_sweep`, `adjoint_sweep`): an explicit
/// work-group, because left to the driver PoCL ran the sweep's hundreds of small
/// launches as one work item per group, 4x slower than the exact mode.
fn sweep_global(dims: [usize; 3]) -> [usize; 2] {
    [
        dims[0].div_ceil(SWEEP_LOCAL[0]) * SWEEP_LOCAL[0],
        dims[1].div_ceil(SWEEP_LOCAL[1]) * SWEEP_LOCAL[1],
    ]
}

/// The fast sweep's two kernels (`tau_exact`, `tau_sweep`) for one grid.
struct Sweep<'a> {
    exact: &'a Kernel,
    shells: &'a Kernel,
    dims: [usize; 3],
    radius: i32,
}

impl Sweep<'_> {
    /// Enqueues star `k`'s `tau_star`: its exact voxels, then the shells outward
    /// (shells up to the exact radius hold exact voxels only).
    #[allow(clippy::too_many_arguments)]
    fn enqueue<R, T>(
        &self,
        queue: &CommandQueue,
        rho: &Buffer<R>,
        stars: &Buffer<T>,
        cells: &Buffer<i32>,
        k: i32,
        last: i32,
        tau: &Buffer<T>,
    ) -> Result<()> {
        let n = self.dims.iter().product::<usize>();
        unsafe {
            ExecuteKernel::new(self.exact)
                .set_arg(rho)
                .set_arg(stars)
                .set_arg(cells)
                .set_arg(&k)
                .set_arg(tau)
                .set_global_work_size(n)
                .enqueue_nd_range(queue)?;
            for shell in (self.radius + 1)..=last {
                ExecuteKernel::new(self.shells)
                    .set_arg(rho)
                    .set_arg(stars)
                    .set_arg(cells)
                    .set_arg(&k)
                    .set_arg(&shell)
                    .set_arg(tau)
                    .set_global_work_sizes(&sweep_global(self.dims))
                    .set_local_work_sizes(&SWEEP_LOCAL)
                    .enqueue_nd_range(queue)?;
            }
        }
        Ok(())
    }
}

pub struct OpenClBackend {
    info: DeviceInfo,
    context: Context,
    queue: CommandQueue,
    double: bool,
    programs: HashMap<String, Program>,
    illumination: Illumination,
}

impl OpenClBackend {
    /// Opens device `index` of `nebula3d devices`, or by default the first GPU, else
    /// the first device of any kind.
    pub fn new(index: Option<usize>, precision: Precision) -> Result<Self> {
        let devices = all_devices()?;
        if devices.is_empty() {
            bail!("no OpenCL device found");
        }
        let (info, device) = match index {
            Some(i) => devices.get(i).cloned().ok_or_else(|| {
                anyhow!(
                    "OpenCL device {i} does not exist ({} found; see `nebula3d devices`)",
                    devices.len()
                )
            })?,
            None => devices
                .iter()
                .find(|(i, _)| i.kind == "GPU")
                .unwrap_or(&devices[0])
                .clone(),
        };
        let double = precision == Precision::F64;
        if double && !info.fp64 {
            bail!(
                "OpenCL device '{}' has no float64 support; use --precision f32",
                info.name
            );
        }
        let context = Context::from_device(&device)
            .map_err(|e| anyhow!("cannot create an OpenCL context on '{}': {e}", info.name))?;
        #[allow(deprecated)]
        let queue = CommandQueue::create_default(&context, 0)
            .map_err(|e| anyhow!("cannot create an OpenCL queue on '{}': {e}", info.name))?;
        Ok(Self {
            info,
            context,
            queue,
            double,
            programs: HashMap::new(),
            illumination: Illumination::Exact,
        })
    }

    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    fn kernel(&mut self, options: &str, name: &str) -> Result<Kernel> {
        self.kernel_in(program_files(name), options, name)
    }

    /// Kernel `name` of the program made of `files`, built with `options`.
    fn kernel_in(&mut self, files: &[&str], options: &str, name: &str) -> Result<Kernel> {
        let key = format!("{}|{options}", files.join(","));
        if !self.programs.contains_key(&key) {
            let program = Program::create_and_build_from_source(
                &self.context,
                &program_source(files),
                options,
            )
            .map_err(|log| {
                anyhow!(
                    "OpenCL build failed on '{}' with options {options}: {log}",
                    self.info.name
                )
            })?;
            self.programs.insert(key.clone(), program);
        }
        Kernel::create(&self.programs[&key], name)
            .map_err(|e| anyhow!("OpenCL kernel '{name}': {e}"))
    }

    fn upload<T>(&self, data: &[T], flags: u64) -> Result<Buffer<T>> {
        let mut buf = unsafe {
            Buffer::<T>::create(&self.context, flags, data.len().max(1), ptr::null_mut())?
        };
        if !data.is_empty() {
            unsafe {
                self.queue
                    .enqueue_write_buffer(&mut buf, CL_BLOCKING, 0, data, &[])?
            };
        }
        Ok(buf)
    }

    fn alloc<T>(&self, len: usize, flags: u64) -> Result<Buffer<T>> {
        Ok(unsafe { Buffer::<T>::create(&self.context, flags, len.max(1), ptr::null_mut())? })
    }

    /// Runs `illuminate` and, when `image` is set, `project`; returns the source (as
    /// f64, only without `image`) and the unit-luminosity image.
    fn run(&mut self, plan: &Plan, density: &[f32], image: bool) -> Result<(Vec<f64>, Vec<f64>)> {
        if plan.spec.double != self.double {
            bail!("internal: plan precision differs from the backend's");
        }
        let options = plan.spec.build_options();
        // NEBULA3D_PROFILE=1: phase times on stderr (each phase waits for the queue).
        let profile = std::env::var("NEBULA3D_PROFILE").as_deref() == Ok("1");
        let t0 = std::time::Instant::now();
        let mark = |what: &str, q: &CommandQueue| {
            if profile {
                let _ = q.finish();
                eprintln!(
                    "profile: {what} done at {:.2} ms",
                    t0.elapsed().as_secs_f64() * 1e3
                );
            }
        };
        let illuminate = self.kernel(&options, "illuminate")?;
        let project = self.kernel(&options, "project")?;
        let stars: Vec<f64> = plan.stars.iter().flatten().copied().collect();
        let cam: [f64; CAMERA_PARAMS] = plan.camera_params();
        let n = density.len();
        let fast = plan.spec.fast();
        let (sweep_exact, sweep) = if fast {
            (
                Some(self.kernel(&options, "tau_exact")?),
                Some(self.kernel(&options, "tau_sweep")?),
            )
        } else {
            (None, None)
        };
        let dims = [plan.spec.nx, plan.spec.ny, plan.spec.nz];
        let cells = star_cells(
            plan.stars
                .iter()
                .map(|s| glam::DVec3::new(s[0], s[1], s[2])),
            dims,
        );
        let shells = last_shells(&cells, dims);
        mark("programs", &self.queue);
        let rho = self.upload(density, CL_MEM_READ_ONLY)?;
        let (w, h) = (plan.camera.width, plan.camera.height);
        let out = self.alloc::<cl_float>(w * h, CL_MEM_WRITE_ONLY)?;
        let mut unit = vec![0.0f32; w * h];
        macro_rules! go {
            ($t:ty) => {{
                let stars: Vec<$t> = stars.iter().map(|&v| v as $t).collect();
                let cam: Vec<$t> = cam.iter().map(|&v| v as $t).collect();
                let stars = self.upload(&stars, CL_MEM_READ_ONLY)?;
                let cam = self.upload(&cam, CL_MEM_READ_ONLY)?;
                let src = self.alloc::<$t>(n, CL_MEM_READ_WRITE)?;
                let tau = self.alloc::<$t>(
                    if fast { n * plan.stars.len() } else { 1 },
                    CL_MEM_READ_WRITE,
                )?;
                if let (Some(ex), Some(sw)) = (&sweep_exact, &sweep) {
                    let cells = self.upload(&cells, CL_MEM_READ_ONLY)?;
                    for (k, &last) in shells.iter().enumerate() {
                        let sweep = Sweep {
                            exact: ex,
                            shells: sw,
                            dims,
                            radius: plan.spec.sweep_radius as i32,
                        };
                        sweep.enqueue(&self.queue, &rho, &stars, &cells, k as i32, last, &tau)?;
                    }
                    self.queue.finish()?;
                }
                mark("uploads and tau_star sweep", &self.queue);
                unsafe {
                    ExecuteKernel::new(&illuminate)
                        .set_arg(&rho)
                        .set_arg(&stars)
                        .set_arg(&cam)
                        .set_arg(&tau)
                        .set_arg(&src)
                        .set_global_work_size(n)
                        .enqueue_nd_range(&self.queue)?;
                    mark("illuminate", &self.queue);
                    if image {
                        ExecuteKernel::new(&project)
                            .set_arg(&rho)
                            .set_arg(&src)
                            .set_arg(&cam)
                            .set_arg(&out)
                            .set_global_work_sizes(&[w, h])
                            .enqueue_nd_range(&self.queue)?;
                        self.queue
                            .enqueue_read_buffer(&out, CL_BLOCKING, 0, &mut unit, &[])?;
                        mark("project and read back", &self.queue);
                    }
                }
                // A render needs only the image; the source is read back on request.
                let mut host = vec![0 as $t; if image { 0 } else { n }];
                if !image {
                    unsafe {
                        self.queue
                            .enqueue_read_buffer(&src, CL_BLOCKING, 0, &mut host, &[])?;
                    }
                }
                host.into_iter().map(|v| v as f64).collect::<Vec<f64>>()
            }};
        }
        let src = if self.double { go!(f64) } else { go!(f32) };
        self.queue.finish()?;
        Ok((src, unit.into_iter().map(f64::from).collect()))
    }
}

impl OpenClBackend {
    pub fn is_double(&self) -> bool {
        self.double
    }

    /// Runs one optimizer sweep on the device: a launch per run of independent voxels.
    /// `prior_delta` of `kernels/prior.cl` for each (voxel, density) of `at`, on the
    /// densities `rho`, built with `options` (as `Optimizer::sweep_opencl` builds the
    /// line search): the device's prior, for tests against `fit::prior::local_change`.
    pub fn prior_probe(
        &mut self,
        options: &str,
        rho: &[f32],
        at: &[(u32, f64)],
    ) -> Result<Vec<f64>> {
        let kernel = self.kernel(options, "prior_probe")?;
        let rho = self.upload(rho, CL_MEM_READ_ONLY)?;
        let voxels: Vec<u32> = at.iter().map(|a| a.0).collect();
        let voxels = self.upload(&voxels, CL_MEM_READ_ONLY)?;
        let len = at.len() as i32;
        macro_rules! go {
            ($t:ty) => {{
                let xs: Vec<$t> = at.iter().map(|a| a.1 as $t).collect();
                let xs = self.upload(&xs, CL_MEM_READ_ONLY)?;
                let out = self.upload(&vec![0 as $t; at.len()], CL_MEM_READ_WRITE)?;
                unsafe {
                    ExecuteKernel::new(&kernel)
                        .set_arg(&rho)
                        .set_arg(&voxels)
                        .set_arg(&xs)
                        .set_arg(&out)
                        .set_arg(&len)
                        .set_global_work_size(at.len().max(1))
                        .enqueue_nd_range(&self.queue)?;
                }
                self.queue.finish()?;
                let mut host = vec![0 as $t; at.len()];
                unsafe {
                    self.queue
                        .enqueue_read_buffer(&out, CL_BLOCKING, 0, &mut host, &[])?
                };
                host.into_iter().map(|v| v as f64).collect::<Vec<f64>>()
            }};
        }
        Ok(if self.double { go!(f64) } else { go!(f32) })
    }

    pub fn optimize_sweep(&mut self, job: &OptimizeJob) -> Result<OptimizeResult> {
        let kernel = self.kernel(job.options, "optimize_run")?;
        let nn = job.rho.len();
        let mut rho = self.upload(job.rho, CL_MEM_READ_WRITE)?;
        let geo_l = self.upload(job.l_self, CL_MEM_READ_ONLY)?;
        let geo_start = self.upload(job.start, CL_MEM_READ_ONLY)?;
        let geo_u = self.upload(job.shadow_u, CL_MEM_READ_ONLY)?;
        let geo_sl = self.upload(job.shadow_l, CL_MEM_READ_ONLY)?;
        let order = self.upload(job.order, CL_MEM_READ_ONLY)?;
        let evals = self.upload(&vec![0u32; nn], CL_MEM_READ_WRITE)?;
        let mut complete = true;
        macro_rules! go {
            ($t:ty) => {{
                let conv = |v: &[f64]| -> Vec<$t> { v.iter().map(|&x| x as $t).collect() };
                let tau = self.upload(&conv(job.tau_ext), CL_MEM_READ_WRITE)?;
                let jb = self.upload(&conv(job.j), CL_MEM_READ_WRITE)?;
                let tb = self.upload(&conv(job.t), CL_MEM_READ_WRITE)?;
                let img = self.upload(&conv(job.image), CL_MEM_READ_WRITE)?;
                let tgt = self.upload(&conv(job.target), CL_MEM_READ_ONLY)?;
                let wgt = self.upload(&conv(job.weight), CL_MEM_READ_ONLY)?;
                let g = self.upload(&conv(job.source), CL_MEM_READ_ONLY)?;
                let (step, tol) = (job.rho_step as $t, job.line_tol as $t);
                for (k, w) in job.runs.windows(2).enumerate() {
                    if k % 64 == 0
                        && let Some(dl) = job.deadline
                    {
                        self.queue.finish()?;
                        if std::time::Instant::now() >= dl {
                            complete = false;
                            break;
                        }
                    }
                    let (start, len) = (w[0] as i32, (w[1] - w[0]) as i32);
                    unsafe {
                        ExecuteKernel::new(&kernel)
                            .set_arg(&rho)
                            .set_arg(&tau)
                            .set_arg(&jb)
                            .set_arg(&tb)
                            .set_arg(&img)
                            .set_arg(&tgt)
                            .set_arg(&wgt)
                            .set_arg(&g)
                            .set_arg(&geo_l)
                            .set_arg(&geo_start)
                            .set_arg(&geo_u)
                            .set_arg(&geo_sl)
                            .set_arg(&order)
                            .set_arg(&start)
                            .set_arg(&len)
                            .set_arg(&step)
                            .set_arg(&tol)
                            .set_arg(&evals)
                            .set_global_work_size(len as usize)
                            .enqueue_nd_range(&self.queue)?;
                    }
                }
                self.queue.finish()?;
                let mut image = vec![0 as $t; job.image.len()];
                unsafe {
                    self.queue
                        .enqueue_read_buffer(&img, CL_BLOCKING, 0, &mut image, &[])?
                };
                image.into_iter().map(|v| v as f64).collect::<Vec<f64>>()
            }};
        }
        let image = if self.double { go!(f64) } else { go!(f32) };
        let mut out = vec![0f32; nn];
        let mut ev = vec![0u32; nn];
        unsafe {
            self.queue
                .enqueue_read_buffer(&rho, CL_BLOCKING, 0, &mut out, &[])?;
            self.queue
                .enqueue_read_buffer(&evals, CL_BLOCKING, 0, &mut ev, &[])?;
        }
        let _ = &mut rho;
        Ok(OptimizeResult {
            rho: out,
            image,
            evaluations: ev.iter().map(|&e| e as u64).sum(),
            complete,
        })
    }
}

impl Backend for OpenClBackend {
    fn describe(&self) -> String {
        format!(
            "OpenCL device {} '{}' ({}, {}, {})",
            self.info.index,
            self.info.name,
            self.info.platform,
            self.info.kind,
            if self.double { "float64" } else { "float32" }
        )
    }

    fn source(&mut self, plan: &Plan, density: &[f32]) -> Result<Vec<f64>> {
        Ok(self.run(plan, density, false)?.0)
    }

    fn set_illumination(&mut self, choice: Illumination) {
        self.illumination = choice;
    }

    fn illumination(&self) -> Illumination {
        self.illumination
    }

    fn render(&mut self, scene: &Scene, camera: &Camera) -> Result<Image> {
        let plan = Plan::new(scene, camera, self.double)
            .with_illumination(self.illumination.choose(scene, camera));
        let (_, unit) = self
            .run(&plan, &scene.volume.density, true)
            .with_context(|| format!("rendering on {}", self.info.name))?;
        finish_image(&plan, unit)
    }
}

/// A float type the kernels compute in (`USE_DOUBLE`).
trait DeviceReal: Copy + Default + 'static {
    fn of(v: f64) -> Self;
    fn get(self) -> f64;
}

impl DeviceReal for f32 {
    fn of(v: f64) -> Self {
        v as f32
    }
    fn get(self) -> f64 {
        self as f64
    }
}

impl DeviceReal for f64 {
    fn of(v: f64) -> Self {
        v
    }
    fn get(self) -> f64 {
        self
    }
}

/// The device buffers of a front model: the geometry (stars, source0) uploaded once,
/// the rest work space reused by every call.
struct FrontBuffers<T> {
    stars: Buffer<T>,
    source0: Buffer<T>,
    x: Buffer<T>,
    tau: Buffer<T>,
    lit: Buffer<T>,
    t: Buffer<T>,
    direct: Buffer<T>,
    image: Buffer<T>,
    dimage: Buffer<T>,
    up: Buffer<i64>,
    grad: Buffer<i64>,
}

enum FrontBuffersOf {
    F32(FrontBuffers<f32>),
    F64(FrontBuffers<f64>),
}

/// What every call on one front model shares.
struct FrontMeta {
    n: usize,
    options: String,
    fast: bool,
    radius: i32,
    kh: f64,
    cells: Buffer<i32>,
    shells: Vec<i32>,
    /// The largest unattenuated source: the device holds source0 divided by it, so
    /// float32 kernels stay in range whatever the luminosity and length unit.
    source_scale: f64,
}

/// A `FrontModel` on an OpenCL device (`OpenClBackend::front_upload`); its geometry
/// stays there across calls of `front_forward` and `front_gradient`.
pub struct DeviceFront {
    meta: FrontMeta,
    bufs: FrontBuffersOf,
}

/// The kernels of the adjoint's program.
const ADJOINT_KERNELS: [&str; 4] = [
    "adjoint_lit",
    "adjoint_front",
    "adjoint_columns",
    "adjoint_exact",
];

/// The binary point `E` of the adjoint's fixed-point sums (see `kernels/adjoint.cl`):
/// the largest with `bound · 2^E ≤ 2^61` (a factor 4 below the 63 bits), where
/// `bound = Σ|lambda| · max(1, 2 KH (NX + NY + NZ))` bounds every sum; 0 without
/// lambda. At most `limit` in magnitude, so that 2^±E are normal numbers of the
/// kernels' precision (126 for float32: only a normalised image below ~1e-20, which
/// float32 does not resolve anyway, would want more).
fn fixed_point_exponent(lambda_sum: f64, kh: f64, n: usize, limit: i32) -> i32 {
    let bound = lambda_sum * (2.0 * kh * (3 * n) as f64).max(1.0);
    if !(bound > 0.0 && bound.is_finite()) {
        return 0;
    }
    let limit = limit as f64;
    (61.0 - bound.log2()).floor().clamp(-limit, limit) as i32
}

/// Checks a per-voxel or per-pixel input of the gradient.
fn check_finite(what: &str, v: &[f64], len: usize, shape: &str) -> Result<()> {
    if v.len() != len {
        bail!("{what}: {} values for {shape} ({len} expected)", v.len());
    }
    if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        bail!("{what}: value {i} is {x}, not a finite number");
    }
    Ok(())
}

impl OpenClBackend {
    /// Puts `model` on the device: builds the adjoint's program for its grid (in this
    /// backend's precision) and uploads the stars and their unattenuated sources.
    pub fn front_upload(&mut self, model: &FrontModel) -> Result<DeviceFront> {
        if !self.info.int64_atomics {
            bail!(
                "OpenCL device '{}' lacks cl_khr_int64_base_atomics, which the gradient's \
                 deterministic sums need; use --backend cpu",
                self.info.name
            );
        }
        let stars: Vec<(&Plan, glam::DVec3, &[f64])> = model.stars().collect();
        let Some(first) = stars.first() else {
            bail!("the front model has no star");
        };
        let n = model.n;
        let dims = [n, n, n];
        let mut spec = first.0.spec.clone();
        spec.double = self.double;
        spec.nstars = stars.len();
        let fast = spec.fast();
        let options = format!("{} -DDENSITY_REAL=1", spec.build_options());
        let mut names = ADJOINT_KERNELS.to_vec();
        if fast {
            names.extend(["adjoint_sweep", "tau_exact", "tau_sweep"]);
        }
        for name in names {
            self.kernel_in(ADJOINT_FILES, &options, name)?;
        }
        let cells = star_cells(stars.iter().map(|s| s.1), dims);
        let shells = last_shells(&cells, dims);
        let largest = stars
            .iter()
            .flat_map(|s| s.2.iter())
            .fold(0.0f64, |a, b| a.max(b.abs()));
        let source_scale = if largest > 0.0 && largest.is_finite() {
            largest
        } else {
            1.0
        };
        let bufs = if self.double {
            FrontBuffersOf::F64(self.front_buffers(&stars, source_scale, n, fast)?)
        } else {
            FrontBuffersOf::F32(self.front_buffers(&stars, source_scale, n, fast)?)
        };
        Ok(DeviceFront {
            meta: FrontMeta {
                n,
                options,
                fast,
                radius: spec.sweep_radius as i32,
                kh: spec.kh,
                cells: self.upload(&cells, CL_MEM_READ_ONLY)?,
                shells,
                source_scale,
            },
            bufs,
        })
    }

    fn front_buffers<T: DeviceReal>(
        &self,
        stars: &[(&Plan, glam::DVec3, &[f64])],
        scale: f64,
        n: usize,
        fast: bool,
    ) -> Result<FrontBuffers<T>> {
        let nn = n * n * n;
        let k = stars.len();
        let pos: Vec<T> = stars
            .iter()
            .flat_map(|s| [s.1.x, s.1.y, s.1.z, 0.0])
            .map(T::of)
            .collect();
        let s0: Vec<T> = stars
            .iter()
            .flat_map(|s| s.2.iter().map(|v| T::of(v / scale)))
            .collect();
        let rw = CL_MEM_READ_WRITE;
        Ok(FrontBuffers {
            stars: self.upload(&pos, CL_MEM_READ_ONLY)?,
            source0: self.upload(&s0, CL_MEM_READ_ONLY)?,
            x: self.alloc(nn, CL_MEM_READ_ONLY)?,
            tau: self.alloc(if fast { k * nn } else { 1 }, rw)?,
            lit: self.alloc(k * nn, rw)?,
            t: self.alloc(nn, rw)?,
            direct: self.alloc(nn, rw)?,
            image: self.alloc(n * n, rw)?,
            dimage: self.alloc(n * n, CL_MEM_READ_ONLY)?,
            up: self.alloc(if fast { nn } else { 1 }, rw)?,
            grad: self.alloc(nn, rw)?,
        })
    }

    /// The front view of optical depths `x` (`FrontModel::forward`'s image).
    pub fn front_forward(&mut self, dev: &mut DeviceFront, x: &[f64]) -> Result<Vec<f64>> {
        Ok(self.front_run(dev, x, None)?.0)
    }

    /// The front view of `x` and ∂E/∂x for `dimage = ∂E/∂I` per pixel
    /// (`FrontModel::forward` and `gradient`), bit-identical from run to run.
    pub fn front_gradient(
        &mut self,
        dev: &mut DeviceFront,
        x: &[f64],
        dimage: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>)> {
        let (image, grad) = self.front_run(dev, x, Some(dimage))?;
        Ok((image, grad.unwrap_or_default()))
    }

    fn front_run(
        &mut self,
        dev: &mut DeviceFront,
        x: &[f64],
        dimage: Option<&[f64]>,
    ) -> Result<(Vec<f64>, Option<Vec<f64>>)> {
        let n = dev.meta.n;
        check_finite("optical depths", x, n * n * n, &format!("an {n}³ cube"))?;
        if let Some((i, v)) = x.iter().enumerate().find(|(_, v)| **v < 0.0) {
            bail!("optical depths: value {i} is {v}, below 0");
        }
        if let Some(g) = dimage {
            check_finite("image gradient", g, n * n, &format!("an {n}x{n} image"))?;
        }
        let mut kernels = HashMap::new();
        let mut names = ADJOINT_KERNELS.to_vec();
        if dev.meta.fast {
            names.extend(["adjoint_sweep", "tau_exact", "tau_sweep"]);
        }
        for name in names {
            kernels.insert(
                name,
                self.kernel_in(ADJOINT_FILES, &dev.meta.options, name)?,
            );
        }
        match &mut dev.bufs {
            FrontBuffersOf::F32(b) => self.front_run_in(&dev.meta, b, &kernels, x, dimage),
            FrontBuffersOf::F64(b) => self.front_run_in(&dev.meta, b, &kernels, x, dimage),
        }
    }

    fn front_run_in<T: DeviceReal>(
        &self,
        m: &FrontMeta,
        b: &mut FrontBuffers<T>,
        kernels: &HashMap<&str, Kernel>,
        x: &[f64],
        dimage: Option<&[f64]>,
    ) -> Result<(Vec<f64>, Option<Vec<f64>>)> {
        let n = m.n;
        let (nn, np) = (n * n * n, n * n);
        let q = &self.queue;
        // NEBULA3D_PROFILE=1: phase times on stderr (each phase waits for the queue).
        let profile = std::env::var("NEBULA3D_PROFILE").as_deref() == Ok("1");
        let t0 = std::time::Instant::now();
        let mark = |what: &str| {
            if profile {
                let _ = q.finish();
                eprintln!(
                    "profile: adjoint {what} done at {:.2} ms",
                    t0.elapsed().as_secs_f64() * 1e3
                );
            }
        };
        let xs: Vec<T> = x.iter().map(|&v| T::of(v)).collect();
        unsafe { q.enqueue_write_buffer(&mut b.x, CL_BLOCKING, 0, &xs, &[])? };
        let dims = [n, n, n];
        // One work item per pixel's column, in explicit work-groups (as the sweep).
        let columns = sweep_global(dims);
        // The forward pass: tau_star, S e^-tau per star, the columns.
        for (k, &last) in m.shells.iter().enumerate() {
            let k = k as i32;
            unsafe {
                if m.fast {
                    let sweep = Sweep {
                        exact: &kernels["tau_exact"],
                        shells: &kernels["tau_sweep"],
                        dims,
                        radius: m.radius,
                    };
                    sweep.enqueue(q, &b.x, &b.stars, &m.cells, k, last, &b.tau)?;
                }
                ExecuteKernel::new(&kernels["adjoint_lit"])
                    .set_arg(&b.x)
                    .set_arg(&b.stars)
                    .set_arg(&b.source0)
                    .set_arg(&b.tau)
                    .set_arg(&k)
                    .set_arg(&b.lit)
                    .set_global_work_size(nn)
                    .enqueue_nd_range(q)?;
            }
        }
        mark("tau_star and lit");
        let mut image_dev = vec![T::default(); np];
        unsafe {
            ExecuteKernel::new(&kernels["adjoint_front"])
                .set_arg(&b.x)
                .set_arg(&b.lit)
                .set_arg(&b.t)
                .set_arg(&b.image)
                .set_global_work_sizes(&columns)
                .set_local_work_sizes(&SWEEP_LOCAL)
                .enqueue_nd_range(q)?;
            q.enqueue_read_buffer(&b.image, CL_BLOCKING, 0, &mut image_dev, &[])?;
        }
        mark("front columns");
        let image: Vec<f64> = image_dev.iter().map(|v| v.get() * m.source_scale).collect();
        let Some(dimage) = dimage else {
            return Ok((image, None));
        };
        // The adjoint, for G normalised to at most 1 in magnitude (float32 range);
        // the gradient is linear in G and in the sources.
        let gmax = dimage.iter().fold(0.0f64, |a, g| a.max(g.abs()));
        if gmax == 0.0 {
            return Ok((image, Some(vec![0.0; nn])));
        }
        let gs: Vec<T> = dimage.iter().map(|&g| T::of(g / gmax)).collect();
        // Σ_v |lambda_v| = Σ_p |G_p| I_p: every term of a column's sum is >= 0.
        let lambda_sum: f64 = gs
            .iter()
            .zip(&image_dev)
            .map(|(g, i)| (g.get() * i.get()).abs())
            .sum();
        let limit = if std::mem::size_of::<T>() == 4 {
            126
        } else {
            1000
        };
        let e = fixed_point_exponent(lambda_sum, m.kh, n, limit);
        let (scale, unscale) = (T::of((e as f64).exp2()), T::of((-e as f64).exp2()));
        unsafe {
            q.enqueue_write_buffer(&mut b.dimage, CL_BLOCKING, 0, &gs, &[])?;
            ExecuteKernel::new(&kernels["adjoint_columns"])
                .set_arg(&b.x)
                .set_arg(&b.dimage)
                .set_arg(&b.t)
                .set_arg(&b.lit)
                .set_arg(&b.direct)
                .set_global_work_sizes(&columns)
                .set_local_work_sizes(&SWEEP_LOCAL)
                .enqueue_nd_range(q)?;
            mark("adjoint columns");
            q.enqueue_fill_buffer(&mut b.grad, &[0i64], 0, nn * 8, &[])?;
        }
        mark("zeroed sums");
        for (k, &last) in m.shells.iter().enumerate() {
            let k = k as i32;
            unsafe {
                if m.fast {
                    q.enqueue_fill_buffer(&mut b.up, &[0i64], 0, nn * 8, &[])?;
                    for shell in ((m.radius + 1)..=last).rev() {
                        ExecuteKernel::new(&kernels["adjoint_sweep"])
                            .set_arg(&b.stars)
                            .set_arg(&m.cells)
                            .set_arg(&k)
                            .set_arg(&shell)
                            .set_arg(&b.lit)
                            .set_arg(&b.up)
                            .set_arg(&b.grad)
                            .set_arg(&scale)
                            .set_arg(&unscale)
                            .set_global_work_sizes(&sweep_global(dims))
                            .set_local_work_sizes(&SWEEP_LOCAL)
                            .enqueue_nd_range(q)?;
                    }
                    mark("sweep backwards");
                }
                ExecuteKernel::new(&kernels["adjoint_exact"])
                    .set_arg(&b.stars)
                    .set_arg(&m.cells)
                    .set_arg(&k)
                    .set_arg(&b.lit)
                    .set_arg(&b.up)
                    .set_arg(&b.grad)
                    .set_arg(&scale)
                    .set_arg(&unscale)
                    .set_global_work_size(nn)
                    .enqueue_nd_range(q)?;
            }
        }
        mark("exact traversals scattered");
        let mut direct = vec![T::default(); nn];
        let mut fixed = vec![0i64; nn];
        unsafe {
            q.enqueue_read_buffer(&b.direct, CL_BLOCKING, 0, &mut direct, &[])?;
            q.enqueue_read_buffer(&b.grad, CL_BLOCKING, 0, &mut fixed, &[])?;
        }
        // Summed on the host in float64: the direct terms and the scattered ones.
        let unit = (-e as f64).exp2();
        let back = m.source_scale * gmax;
        let grad = direct
            .iter()
            .zip(&fixed)
            .map(|(d, &f)| (d.get() + f as f64 * unit) * back)
            .collect();
        Ok((image, Some(grad)))
    }
}
