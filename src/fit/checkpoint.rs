//! Checkpoints: where a run stands, written atomically to DIR/checkpoint.h5 at sweep
//! boundaries, and the per-sweep log line they carry.

use super::settings::Settings;
use crate::io::atomic;
use anyhow::{Context, Result, anyhow, bail};
use hdf5_metno as hdf5;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One line of log.jsonl.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogLine {
    pub level: usize,
    pub n: usize,
    pub sweep: usize,
    pub err: f64,
    pub relative_rms: f64,
    pub relative_change: f64,
    pub drift: f64,
    /// Relative L2 between the optimizer's image and a full render by the backend.
    #[serde(default)]
    pub render_check: f64,
    pub evaluations: u64,
    pub seconds: f64,
    pub elapsed: f64,
    /// "voxels" (the per-voxel fit) or "uniform-depth" (the baseline's column sweeps).
    #[serde(default)]
    pub stage: String,
    /// chi² per weighted pixel: Err over the number of pixels with weight.
    #[serde(default)]
    pub chi2_per_pixel: f64,
    /// λ of the prior during the sweep (0 without one).
    #[serde(default)]
    pub prior_weight: f64,
    /// Line searches where the rule against unseen dust kept the lower density
    /// (absent where the OpenCL optimizer ran: it does not report them).
    #[serde(default)]
    pub kept_lower: Option<u64>,
    /// Voxels at the optical-depth ceiling after the sweep.
    #[serde(default)]
    pub at_ceiling: u64,
}

/// Version of the checkpoint's layout and of its settings schema; a checkpoint of
/// another version is refused rather than misread.
pub const CHECKPOINT_FORMAT: i64 = 2;

/// Where a run stands: written atomically to DIR/checkpoint.h5 at sweep boundaries.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub settings: Settings,
    pub input_checksum: String,
    /// Level index into `settings.levels` and the next sweep number in it.
    pub level: usize,
    pub sweep: usize,
    pub level_done: bool,
    pub density: Vec<f32>,
    pub log: Vec<LogLine>,
    pub elapsed: f64,
    pub finished: bool,
    /// The gradient fit's state at the sweep boundary (its optical depths in float64
    /// and the L-BFGS memory), so a resume continues bit for bit; None for Powell,
    /// whose state is a function of the densities.
    pub gradient: Option<crate::fit::gradient::GradientState>,
    /// A multi-band run's inputs (None for one band).
    pub bands: Option<BandsRun>,
}

/// What a multi-band run fits beyond its settings: the files (as given, and
/// absolute), the names given with --bands, the flux scale asked for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BandsRun {
    pub inputs: Vec<std::path::PathBuf>,
    pub absolute: Vec<Option<std::path::PathBuf>>,
    pub names: Option<Vec<String>>,
    pub flux: Option<crate::fit::bands::FluxScale>,
}

fn attr_str(loc: &hdf5::Location, name: &str, v: &str) -> Result<()> {
    let s: hdf5::types::VarLenUnicode = v.parse().map_err(|e| anyhow!("{e}"))?;
    loc.new_attr::<hdf5::types::VarLenUnicode>()
        .create(name)?
        .write_scalar(&s)?;
    Ok(())
}

fn read_attr_str(loc: &hdf5::Location, name: &str) -> Result<String> {
    let s: hdf5::types::VarLenUnicode = loc
        .attr(name)
        .map_err(|_| anyhow!("'{name}' is missing"))?
        .read_scalar()?;
    Ok(s.as_str().to_string())
}

/// Root attribute of the checkpoint's checksum.
const CHECKSUM_ATTR: &str = "checksum_sha256";

/// SHA-256 over everything a resume trusts: the densities, the settings text as
/// stored, where the run stands, the input's checksum and the log.
fn checksum(settings_json: &str, c: &Checkpoint, log_text: &str, bands: Option<&str>) -> String {
    let mut nums: Vec<u8> = Vec::new();
    for x in [
        c.level as i64,
        c.sweep as i64,
        c.level_done as i64,
        c.finished as i64,
    ] {
        nums.extend(x.to_le_bytes());
    }
    nums.extend(c.elapsed.to_le_bytes());
    // The gradient fit's state: x, the L-BFGS pairs and the iteration count.
    let mut gradient: Vec<u8> = Vec::new();
    if let Some(g) = &c.gradient {
        gradient.extend(crate::io::volume::f64_bytes(&g.x));
        for pair in g.memory.s.iter().chain(&g.memory.y) {
            gradient.extend(crate::io::volume::f32_bytes(pair));
        }
        gradient.extend(g.memory.iterations.to_le_bytes());
    }
    let density = crate::io::volume::f32_bytes(&c.density);
    let mut parts: Vec<&[u8]> = vec![
        &density,
        settings_json.as_bytes(),
        &nums,
        c.input_checksum.as_bytes(),
        log_text.as_bytes(),
    ];
    // Only where there is one, so Powell checkpoints keep their checksums.
    if c.gradient.is_some() {
        parts.push(&gradient);
    }
    if let Some(b) = bands {
        parts.push(b.as_bytes());
    }
    crate::io::volume::sha256_parts(&parts)
}

fn log_text(log: &[LogLine]) -> String {
    log.iter()
        .map(|l| serde_json::to_string(l).unwrap())
        .collect::<Vec<_>>()
        .join("\n")
}

/// Levels a run can have: increasing sides ending at its resolution.
fn check_levels(s: &Settings) -> Result<()> {
    let l = &s.levels;
    if l.is_empty() || l.windows(2).any(|w| w[0] >= w[1]) || l.last() != Some(&s.resolution) {
        bail!(
            "levels {l:?} are not increasing sides ending at the resolution {}",
            s.resolution
        );
    }
    Ok(())
}

impl Checkpoint {
    pub fn write(&self, path: &Path) -> Result<()> {
        atomic::write_with(path, |tmp| {
            let f = crate::io::h5::create(tmp)?;
            self.write_density(&f)?;
            let root: &hdf5::Location = &f;
            let settings = serde_json::to_string(&self.settings)?;
            let log = log_text(&self.log);
            attr_str(root, "settings", &settings)?;
            attr_str(root, "input_checksum", &self.input_checksum)?;
            attr_str(root, "log", &log)?;
            let bands = self.bands.as_ref().map(serde_json::to_string).transpose()?;
            if let Some(b) = &bands {
                attr_str(root, "bands", b)?;
            }
            attr_str(
                root,
                CHECKSUM_ATTR,
                &checksum(&settings, self, &log, bands.as_deref()),
            )?;
            for (k, v) in [
                ("level", self.level as i64),
                ("sweep", self.sweep as i64),
                ("format_version", CHECKPOINT_FORMAT),
                ("level_done", self.level_done as i64),
                ("finished", self.finished as i64),
            ] {
                root.new_attr::<i64>().create(k)?.write_scalar(&v)?;
            }
            root.new_attr::<f64>()
                .create("elapsed")?
                .write_scalar(&self.elapsed)?;
            attr_str(root, "program_version", &crate::version_string())?;
            if let Some(g) = &self.gradient {
                write_gradient(&f, g)?;
            }
            f.flush()?;
            // HDF5 writes its metadata cache at close; dropping would hide that error.
            f.close()?;
            Ok(())
        })
        .with_context(|| format!("{}: cannot write checkpoint", path.display()))
    }

    /// `/density` shaped and labelled like the volume file's: (nz, ny, nx) of the
    /// checkpoint's level, `axis_order` and `units` on the dataset. (Checkpoints from
    /// before stored it flat; `read` takes both, by its number of values.)
    fn write_density(&self, f: &hdf5::File) -> Result<()> {
        let n = self
            .settings
            .levels
            .get(self.level)
            .copied()
            .context("the checkpoint's level is not one of the run's")?;
        let arr = ndarray::Array3::from_shape_vec((n, n, n), self.density.clone())
            .context("the densities do not fill the level's cube")?;
        let ds = f.new_dataset_builder().with_data(&arr).create("density")?;
        attr_str(&ds, "axis_order", crate::io::volume::AXIS_ORDER)?;
        attr_str(
            &ds,
            "units",
            &format!(
                "density (kappa * density = extinction per {})",
                self.settings.length_unit
            ),
        )
    }

    pub fn read(path: &Path) -> Result<Self> {
        let inner = || -> Result<Self> {
            if !path.exists() {
                bail!("no checkpoint (checkpoint.h5) in this folder");
            }
            if path.is_dir() {
                bail!("is a folder, not a checkpoint file");
            }
            let f = crate::io::h5::open(path).map_err(|_| anyhow!("not a readable HDF5 file"))?;
            let root: &hdf5::Location = &f;
            let int = |k: &str| -> Result<i64> {
                root.attr(k)
                    .map_err(|_| anyhow!("'{k}' is missing"))?
                    .read_scalar::<i64>()
                    .map_err(Into::into)
            };
            match int("format_version") {
                Ok(CHECKPOINT_FORMAT) => {}
                Ok(v) => bail!(
                    "checkpoint format {v} is not this program's ({CHECKPOINT_FORMAT}); start the run afresh"
                ),
                Err(_) => {
                    bail!(
                        "has no format version: the checkpoint is damaged or not nebula3d's; start the run afresh"
                    )
                }
            }
            let settings_json = read_attr_str(root, "settings")?;
            let settings: Settings = serde_json::from_str(&settings_json).map_err(|_| {
                anyhow!(
                    "its settings are unreadable (the checkpoint is damaged); start the run afresh"
                )
            })?;
            settings.dust().context("settings")?;
            check_levels(&settings).context("settings")?;
            crate::model::volume::check_luminosity(settings.star_luminosity).context("settings")?;
            let log_text = read_attr_str(root, "log")?;
            let log = log_text
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(serde_json::from_str)
                .collect::<Result<Vec<LogLine>, _>>()
                .map_err(|_| {
                    anyhow!(
                        "its log is unreadable (the checkpoint is damaged); start the run afresh"
                    )
                })?;
            // Everything a resume trusts is checked here, before the run rewrites any
            // output: the level exists, the densities have its size and are physical.
            let level = int("level")?;
            let n = usize::try_from(level)
                .ok()
                .and_then(|l| settings.levels.get(l))
                .copied()
                .ok_or_else(|| {
                    anyhow!(
                        "level {level} is not one of the run's {} levels",
                        settings.levels.len()
                    )
                })?;
            let sweep =
                usize::try_from(int("sweep")?).map_err(|_| anyhow!("'sweep' is negative"))?;
            let ds = f
                .dataset("density")
                .map_err(|_| anyhow!("no dataset 'density'"))?;
            let voxels = crate::model::volume::check_shape(n, n, n)?;
            if ds.size() != voxels {
                bail!(
                    "'density' holds {} values; level {} ({n}³) needs {voxels}",
                    ds.size(),
                    level + 1
                );
            }
            // Shaped (nz, ny, nx) since format 2's labelled density; flat before.
            let shape = ds.shape();
            if shape.len() != 1 && shape != [n, n, n] {
                bail!(
                    "'density' has shape {shape:?}; level {} needs ({n}, {n}, {n}) or {voxels} values",
                    level + 1
                );
            }
            let density = ds.read_raw::<f32>()?;
            if let Some(i) = density.iter().position(|d| !(d.is_finite() && *d >= 0.0)) {
                bail!(
                    "density {} at voxel {i} is not a finite number >= 0; the checkpoint is damaged, start the run afresh",
                    density[i]
                );
            }
            let elapsed: f64 = root.attr("elapsed")?.read_scalar()?;
            if !(elapsed.is_finite() && elapsed >= 0.0) {
                bail!("'elapsed' is {elapsed}, not a time");
            }
            // Only a multi-band run has them.
            let bands_json = read_attr_str(root, "bands").ok();
            let bands = bands_json
                .as_deref()
                .map(serde_json::from_str::<BandsRun>)
                .transpose()
                .map_err(|_| {
                    anyhow!(
                        "its bands are unreadable (the checkpoint is damaged); start the run afresh"
                    )
                })?;
            // The strategy's state, of the size and sign its strategy says (the bands'
            // strategy keeps optical depths).
            let (values, nonnegative) = match &bands {
                Some(_) => (voxels, true),
                None => crate::fit::strategy::state_shape(&settings, n),
            };
            let gradient = read_gradient(&f, values, nonnegative)?;
            let c = Self {
                bands,
                gradient,
                input_checksum: read_attr_str(root, "input_checksum")?,
                level: level as usize,
                sweep,
                level_done: int("level_done")? != 0,
                finished: int("finished")? != 0,
                density,
                log,
                elapsed,
                settings,
            };
            let stored = read_attr_str(root, CHECKSUM_ATTR).map_err(|_| {
                anyhow!("has no checksum (damaged, or written by an older nebula3d); start the run afresh")
            })?;
            if stored != checksum(&settings_json, &c, &log_text, bands_json.as_deref()) {
                bail!(
                    "checksum mismatch: the densities, the settings or the run's state are not \
                     what nebula3d wrote (the checkpoint is damaged or was edited); start the run afresh"
                );
            }
            Ok(c)
        };
        inner().with_context(|| format!("{}", path.display()))
    }
}

/// The gradient fit's state under `/gradient`: `x` (optical depth per voxel, float64,
/// shaped like the density), `s` and `y` (the L-BFGS pairs, oldest first, float32,
/// `(pairs, nz, ny, nx)`) and the iteration count.
fn write_gradient(f: &hdf5::File, g: &crate::fit::gradient::GradientState) -> Result<()> {
    let grp = f.create_group("gradient")?;
    let nn = g.x.len();
    let n = (nn as f64).cbrt().round() as usize;
    // Optical depths are shaped like the density; a random field's (ξ, envelope) is flat.
    let cube = n * n * n == nn;
    if cube {
        grp.new_dataset_builder()
            .with_data(&ndarray::Array3::from_shape_vec((n, n, n), g.x.clone())?)
            .create("x")?;
    } else {
        grp.new_dataset_builder().with_data(&g.x[..]).create("x")?;
    }
    for (name, pairs) in [("s", &g.memory.s), ("y", &g.memory.y)] {
        if pairs.is_empty() {
            continue;
        }
        let flat: Vec<f32> = pairs.iter().flatten().copied().collect();
        if cube {
            grp.new_dataset_builder()
                .with_data(&ndarray::Array4::from_shape_vec(
                    (pairs.len(), n, n, n),
                    flat,
                )?)
                .create(name)?;
        } else {
            grp.new_dataset_builder()
                .with_data(&ndarray::Array2::from_shape_vec((pairs.len(), nn), flat)?)
                .create(name)?;
        }
    }
    grp.new_attr::<u64>()
        .create("iterations")?
        .write_scalar(&g.memory.iterations)?;
    Ok(())
}

fn read_gradient(
    f: &hdf5::File,
    voxels: usize,
    nonnegative: bool,
) -> Result<Option<crate::fit::gradient::GradientState>> {
    let Ok(grp) = f.group("gradient") else {
        return Ok(None);
    };
    let x = grp
        .dataset("x")
        .map_err(|_| anyhow!("'gradient/x' is missing"))?
        .read_raw::<f64>()?;
    if x.len() != voxels {
        bail!(
            "'gradient/x' holds {} values, the level needs {voxels}",
            x.len()
        );
    }
    if let Some(i) = x
        .iter()
        .position(|v| !(v.is_finite() && (*v >= 0.0 || !nonnegative)))
    {
        bail!(
            "optical depth {} at voxel {i} of 'gradient/x' is not a finite number >= 0; the checkpoint is damaged",
            x[i]
        );
    }
    let mut memory = crate::fit::lbfgs::Memory::default();
    for name in ["s", "y"] {
        // No dataset: no pairs yet (a memory just reset).
        let flat = match grp.dataset(name) {
            Ok(ds) => ds.read_raw::<f32>()?,
            Err(_) => vec![],
        };
        if flat.len() % voxels != 0 || flat.len() / voxels > crate::fit::lbfgs::MEMORY {
            bail!("'gradient/{name}' does not hold whole pairs of this level");
        }
        if flat.iter().any(|v| !v.is_finite()) {
            bail!("'gradient/{name}' holds non-finite values; the checkpoint is damaged");
        }
        let pairs = flat.chunks(voxels).map(|c| c.to_vec()).collect();
        if name == "s" {
            memory.s = pairs;
        } else {
            memory.y = pairs;
        }
    }
    if memory.s.len() != memory.y.len() {
        bail!("'gradient/s' and 'gradient/y' hold different numbers of pairs");
    }
    memory.iterations = grp.attr("iterations")?.read_scalar()?;
    Ok(Some(crate::fit::gradient::GradientState { x, memory }))
}
