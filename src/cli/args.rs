//! The options shared by several commands and pipeline files, and their lowering
//! into the library's validated settings: the only place that knows both.

use crate::model::dust::{DEFAULT_ALBEDO, DEFAULT_G, DEFAULT_KAPPA};
use crate::render::{BackendChoice, Precision};
use anyhow::{Result, anyhow, bail};
use clap::Args;
use std::path::{Path, PathBuf};

#[derive(Args, Debug, Clone)]
pub struct BackendArgs {
    /// auto picks OpenCL when a device exists and says which it used.
    #[arg(long, default_value = "auto", value_parser = clap::value_parser!(BackendChoice))]
    pub backend: BackendChoice,
    /// OpenCL device index from `nebula3d devices` (default: first GPU, else first device).
    #[arg(long)]
    pub device: Option<usize>,
    /// Precision of the OpenCL kernels: f32 or f64 (the CPU backend always uses f64).
    #[arg(long, default_value = "f32", value_parser = clap::value_parser!(Precision))]
    pub precision: Precision,
}

/// A pipeline file: `input`, `out` (relative to the file's folder), `[prepare]` and
/// `[reconstruct]` with the same names as the command-line options.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineFile {
    pub input: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub prepare: PrepareArgs,
    pub reconstruct: ReconstructArgs,
    /// `[render]` or `[[render]]`: renders of the fitted volume after the fit, with
    /// `render`'s option names (`out` relative to the run's folder).
    #[serde(deserialize_with = "one_or_many")]
    pub render: Vec<toml::Table>,
    /// `[export]` or `[[export]]`: exports of the fitted volume, with `export`'s
    /// option names (`format`, `out` relative to the run's folder, ...).
    #[serde(deserialize_with = "one_or_many")]
    pub export: Vec<toml::Table>,
}

fn one_or_many<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<toml::Table>, D::Error> {
    use serde::de::Error;
    // By hand, not an untagged enum: its error ("did not match any variant of untagged
    // enum") says nothing a user can act on.
    match <toml::Value as serde::Deserialize>::deserialize(d)? {
        toml::Value::Table(t) => Ok(vec![t]),
        toml::Value::Array(items) => items
            .into_iter()
            .map(|v| match v {
                toml::Value::Table(t) => Ok(t),
                other => Err(D::Error::custom(format!(
                    "a list of steps holds {} {other}, not a table of options ([[render]] or [[export]] with key = value lines)",
                    other.type_str()
                ))),
            })
            .collect(),
        other => Err(D::Error::custom(format!(
            "expected a table of options ([render], [[render]], [export] or [[export]]), found {} {other}",
            other.type_str()
        ))),
    }
}

/// A pipeline step's table as the command line it stands for: `key = value` becomes
/// `--key value` (underscores as hyphens), `true` a bare flag, an array a comma list
/// (`out` repeats instead). Paths under `out` are made relative to `out_dir`, so the
/// command's own parser checks every value exactly as on the command line.
pub fn step_argv(table: &toml::Table, out_dir: &Path) -> Result<Vec<String>> {
    use toml::Value;
    let scalar = |v: &Value| -> Option<String> {
        match v {
            Value::String(s) => Some(s.clone()),
            Value::Integer(i) => Some(i.to_string()),
            Value::Float(f) => Some(f.to_string()),
            _ => None,
        }
    };
    let mut argv = Vec::new();
    for (key, value) in table {
        // A key is an option's name and nothing else: `"out=/x.png" = true` would be
        // `--out=/x.png`, a value the checks below never see.
        let well_formed = key.starts_with(|c: char| c.is_ascii_lowercase())
            && key
                .chars()
                .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-');
        if !well_formed {
            bail!(
                "key {key:?} is not an option name (lower-case letters, digits, '_' or '-', starting with a letter)"
            );
        }
        let flag = format!("--{}", key.replace('_', "-"));
        let bad = || anyhow!("{key} = {value} is not a string, number, true/false or list");
        match (key.as_str(), value) {
            ("out", Value::Array(_) | Value::String(_)) => {
                let items = match value {
                    Value::Array(a) => a.clone(),
                    v => vec![v.clone()],
                };
                for item in items {
                    let p = PathBuf::from(scalar(&item).ok_or_else(bad)?);
                    inside_run_folder(&p)?;
                    argv.push(flag.clone());
                    argv.push(out_dir.join(p).to_string_lossy().into_owned());
                }
            }
            (_, Value::Boolean(true)) => argv.push(flag),
            (_, Value::Boolean(false)) => {}
            (_, Value::Array(items)) => {
                let parts: Vec<String> = items
                    .iter()
                    .map(scalar)
                    .collect::<Option<_>>()
                    .ok_or_else(bad)?;
                argv.push(format!("{flag}={}", parts.join(",")));
            }
            (_, v) => argv.push(format!("{flag}={}", scalar(v).ok_or_else(bad)?)),
        }
    }
    Ok(argv)
}

/// A step's `out` names a file in the run's folder: relative, with no `..` that
/// climbs out of it (a pipeline must not write over what lies beside its run).
pub fn inside_run_folder(p: &Path) -> Result<()> {
    use std::path::Component;
    if p.as_os_str().is_empty()
        || p.components()
            .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        bail!(
            "out = \"{}\" leaves the run's folder; give a name inside it (e.g. \"front.png\" or \"views/front.png\")",
            p.display()
        );
    }
    Ok(())
}

/// Parses a pipeline step with the command's own clap definition.
pub fn parse_step<T: clap::Args + clap::FromArgMatches>(
    command: &'static str,
    argv: Vec<String>,
) -> Result<T> {
    let cmd = T::augment_args(clap::Command::new(command).no_binary_name(true));
    let m = cmd.try_get_matches_from(argv).map_err(|e| {
        anyhow!(
            "[{command}]: {}",
            e.to_string().lines().next().unwrap_or("")
        )
    })?;
    T::from_arg_matches(&m).map_err(|e| anyhow!("[{command}]: {e}"))
}

/// `star_radec = "315.4,68.16"`, `star_radec = [315.4, 68.16]` or
/// `["21:01:36.9", "+68:09:48"]` in a pipeline file: all become the flag's text; a
/// list of such (`[[315.4, 68.16], "315.5,68.2"]`, or texts that each hold a comma)
/// gives several stars, the first the primary.
fn pair_text<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<String>, D::Error> {
    #[derive(serde::Deserialize)]
    #[serde(untagged)]
    enum Part {
        Num(f64),
        Text(String),
    }
    #[derive(serde::Deserialize)]
    #[serde(untagged)]
    enum Item {
        Num(f64),
        Text(String),
        List(Vec<Part>),
    }
    #[derive(serde::Deserialize)]
    #[serde(untagged)]
    enum Pair {
        Text(String),
        List(Vec<Item>),
    }
    let join = |parts: Vec<Part>| {
        parts
            .into_iter()
            .map(|x| match x {
                Part::Num(v) => v.to_string(),
                Part::Text(t) => t,
            })
            .collect::<Vec<_>>()
            .join(",")
    };
    let p: Option<Pair> = serde::Deserialize::deserialize(d)?;
    Ok(match p {
        None => vec![],
        Some(Pair::Text(s)) => vec![s],
        Some(Pair::List(items)) => {
            // One pair: two numbers or two texts without a comma.
            let one = items.iter().all(|i| match i {
                Item::Num(_) => true,
                Item::Text(t) => !t.contains(','),
                Item::List(_) => false,
            });
            if one {
                vec![join(
                    items
                        .into_iter()
                        .map(|i| match i {
                            Item::Num(v) => Part::Num(v),
                            Item::Text(t) => Part::Text(t),
                            Item::List(_) => unreachable!(),
                        })
                        .collect(),
                )]
            } else {
                items
                    .into_iter()
                    .map(|i| match i {
                        Item::Num(v) => v.to_string(),
                        Item::Text(t) => t,
                        Item::List(p) => join(p),
                    })
                    .collect()
            }
        }
    })
}

/// `star_luminosity = 1e4` or a list, one per star (`[1e4, "fit", 300]`). By hand, not
/// an untagged enum, whose error ("did not match any variant of untagged enum") names
/// nothing a user can act on.
fn luminosity_list<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<Luminosity>, D::Error> {
    struct V;
    impl<'de> serde::de::Visitor<'de> for V {
        type Value = Vec<Luminosity>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str(
                "star_luminosity: a number, \"auto\" or \"fit\", or a list of them (one per star)",
            )
        }
        fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<Self::Value, E> {
            LumVisitor.visit_f64(v).map(|l| vec![l])
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Self::Value, E> {
            LumVisitor.visit_i64(v).map(|l| vec![l])
        }
        fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Self::Value, E> {
            LumVisitor.visit_u64(v).map(|l| vec![l])
        }
        fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Self::Value, E> {
            LumVisitor.visit_str(v).map(|l| vec![l])
        }
        fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(vec![])
        }
        fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(vec![])
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(
            self,
            mut seq: A,
        ) -> Result<Self::Value, A::Error> {
            let mut out = vec![];
            while let Some(l) = seq.next_element::<Luminosity>()? {
                out.push(l);
            }
            Ok(out)
        }
    }
    d.deserialize_any(V)
}

/// One luminosity: a number, or the words auto and fit.
struct LumVisitor;

impl<'de> serde::de::Visitor<'de> for LumVisitor {
    type Value = Luminosity;
    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a star luminosity: a number, \"auto\" or \"fit\"")
    }
    fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<Luminosity, E> {
        Ok(Luminosity::Value(v))
    }
    fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Luminosity, E> {
        Ok(Luminosity::Value(v as f64))
    }
    fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Luminosity, E> {
        Ok(Luminosity::Value(v as f64))
    }
    fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Luminosity, E> {
        match v {
            "auto" => Ok(Luminosity::Word(AutoWord::Auto)),
            "fit" => Ok(Luminosity::Word(AutoWord::Fit)),
            other => Err(E::custom(format!(
                "star luminosity \"{other}\" is not a number, \"auto\" or \"fit\""
            ))),
        }
    }
}

impl<'de> serde::Deserialize<'de> for Luminosity {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(LumVisitor)
    }
}

/// `--star-luminosity`: a number (image units × length²), `auto` (the first star) or
/// `fit`; in a pipeline file a number or the string "auto" or "fit".
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(untagged)]
pub enum Luminosity {
    Value(f64),
    Word(AutoWord),
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AutoWord {
    Auto,
    Fit,
}

impl std::str::FromStr for Luminosity {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "auto" {
            return Ok(Self::Word(AutoWord::Auto));
        }
        if s == "fit" {
            return Ok(Self::Word(AutoWord::Fit));
        }
        let v = s
            .parse::<f64>()
            .map_err(|_| format!("'{s}' is not a number, auto or fit"))?;
        super::ranges::check("star-luminosity", v)
            .map(Self::Value)
            .map_err(|e| e.to_string())
    }
}

/// Options of `reconstruct` beyond `prepare`'s (also the [reconstruct] table of a pipeline).
#[derive(Args, Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReconstructArgs {
    /// Multiresolution levels (default: halving down to 8³).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::int_in::<usize>("levels"))]
    pub levels: Option<usize>,
    /// Star luminosity, image units × length², or auto (default): from the star's
    /// counts, from --star-mag with a zero point, else a guess the run warns about.
    /// With several stars, once per star in their order; `fit` fits one with the
    /// density (e.g. --star-luminosity auto --star-luminosity fit).
    #[arg(long, allow_hyphen_values = true, value_parser = clap::value_parser!(Luminosity), action = clap::ArgAction::Append)]
    #[serde(deserialize_with = "luminosity_list")]
    pub star_luminosity: Vec<Luminosity>,
    /// Ties a star's luminosity to the first star's: K=D makes star K (from 1) D
    /// magnitudes fainter (e.g. --star-dmag 2=1.3); may be given for several stars.
    #[arg(long, allow_hyphen_values = true, action = clap::ArgAction::Append)]
    pub star_dmag: Vec<String>,
    /// The star's magnitude in the frame's band (for --star-luminosity auto; default
    /// the --target's V magnitude).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("star-mag"))]
    pub star_mag: Option<f64>,
    /// Photometric zero point: magnitude of one count (default the header's PHOTZP,
    /// MAGZPT or MAGZERO).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("zero-point"))]
    pub zero_point: Option<f64>,
    /// What settles depth and hidden dust: smooth (default), tv, mass or none.
    #[arg(long, value_parser = clap::value_parser!(crate::fit::optimize::Prior))]
    pub prior: Option<crate::fit::optimize::Prior>,
    /// Weight of the prior (default: set from the data so chi² per pixel is about 1).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("prior-weight"))]
    pub prior_weight: Option<f64>,
    /// Start of the fit: uniform-start (default: the uniform-depth fit at the
    /// coarsest level, then per-voxel sweeps), flat, or uniform-depth (every level
    /// starts from columns constant along the line of sight: the baseline).
    #[arg(long, value_parser = clap::value_parser!(crate::fit::Init))]
    pub init: Option<crate::fit::Init>,
    /// Most per-voxel sweeps per level (default the preset's; 0 with --init
    /// uniform-depth gives the uniform-depth fit alone).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::int_in::<usize>("sweeps"))]
    pub sweeps: Option<usize>,
    /// Dust albedo (default 0.6).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("albedo"))]
    pub albedo: Option<f64>,
    /// Henyey-Greenstein g (default 0.6).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("g"))]
    pub g: Option<f64>,
    /// Extinction per density and length (default 1).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("kappa"))]
    pub kappa: Option<f64>,
    /// Side of the cube in length units (default 1).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("cube-side"))]
    pub cube_side: Option<f64>,
    /// Length unit name (default "cube"; pc, au, ly, km, m or cm make exports physical).
    #[arg(long, value_parser = super::ranges::length_unit)]
    pub length_unit: Option<String>,
    /// Visiting order: shells (default) or scanline.
    #[arg(long, value_parser = clap::value_parser!(crate::fit::optimize::Order))]
    pub order: Option<crate::fit::optimize::Order>,
    /// fast, balanced (default) or accurate.
    #[arg(long, value_parser = clap::value_parser!(crate::fit::Preset))]
    pub preset: Option<crate::fit::Preset>,
    /// Stop after this many seconds (a checkpoint lets `resume` go on).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("max-time"))]
    pub max_time: Option<f64>,
    /// Renderer for full re-renders and outputs: auto (default), cpu or opencl.
    #[arg(long)]
    pub backend: Option<String>,
    /// OpenCL device index from `nebula3d devices` (default: first GPU, else first device).
    #[arg(long)]
    pub device: Option<usize>,
    /// Seconds between checkpoints (at sweep boundaries; 0 = every sweep; default 60).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("checkpoint-every"))]
    pub checkpoint_every: Option<f64>,
    /// Gaussian sigma (new voxels) after splitting each voxel into 8 between levels,
    /// as the paper did (default 0.75; voxels within 4 of the star are kept; 0 = plain split).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("smooth"))]
    pub smooth: Option<f64>,
    /// Weight of masked pixels after they are filled in from their neighbours, as a
    /// fraction of the median weight (default 0.05; 0 = masked pixels do not count).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("masked-weight"))]
    pub masked_weight: Option<f64>,
    /// A nebula of catalogs/nebulae.toml: fills in the star's position and temperature.
    #[arg(long)]
    pub target: Option<String>,
    /// Star temperature in kelvin (recorded for spectral renders).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("teff"))]
    pub teff: Option<f64>,
    /// Per-voxel uncertainty: off (default, costs nothing), fast or full. With
    /// --prior field: posterior samples (4 refits of 12 sweeps, or 8 of 24); otherwise
    /// 3 noise-realisation fits of 1 sweep, or 12 of the preset's sweeps.
    #[arg(long, value_parser = clap::value_parser!(crate::fit::uncertainty::Mode))]
    pub uncertainty: Option<crate::fit::uncertainty::Mode>,
    /// Distance in pc (default the --target's): lengths in pc from the frame's WCS,
    /// and with a zero point the star in L_sun and the dust in g cm^-3 and M_sun.
    #[arg(long, conflicts_with_all = ["cube_side", "length_unit"], value_parser = super::ranges::real_in("distance"), allow_hyphen_values = true)]
    pub distance: Option<f64>,
    /// The frame's photometric band, U B V R I J H K (default the header's FILTER):
    /// turns a zero point into L_sun.
    #[arg(long)]
    pub band: Option<String>,
    /// Strategy: gradient (L-BFGS on the exact adjoint, every voxel at once; the
    /// default with --prior field), powell (the paper's shell-ordered per-voxel line
    /// searches) or newton (Gauss–Newton with conjugate gradients; --prior field only).
    #[arg(long, value_parser = clap::value_parser!(crate::fit::strategy::OptimizerKind))]
    pub optimizer: Option<crate::fit::strategy::OptimizerKind>,
    /// Illumination inside the gradient fit: exact, fast or auto (default: fast from
    /// 64³ voxels up).
    #[arg(long = "fit-illumination", value_parser = clap::value_parser!(crate::render::Illumination))]
    pub fit_illumination: Option<crate::render::Illumination>,
    /// Fit a residual sky plane (offset and gradient) with the density: on or off
    /// (default off; gradient fit only).
    #[arg(long, value_parser = clap::value_parser!(crate::fit::settings::Switch))]
    pub fit_sky: Option<crate::fit::settings::Switch>,
    /// Fit the central star's flux on the measured PSF with the density: on, off, or
    /// auto (default: on where prepare left the star's light in the target; gradient
    /// fit only).
    #[arg(long, value_parser = clap::value_parser!(crate::fit::settings::Switch))]
    pub fit_star_flux: Option<crate::fit::settings::Switch>,
}

impl ReconstructArgs {
    pub fn over(&self, b: &Self) -> Self {
        Self {
            levels: self.levels.or(b.levels),
            star_luminosity: if self.star_luminosity.is_empty() {
                b.star_luminosity.clone()
            } else {
                self.star_luminosity.clone()
            },
            star_dmag: if self.star_dmag.is_empty() {
                b.star_dmag.clone()
            } else {
                self.star_dmag.clone()
            },
            star_mag: self.star_mag.or(b.star_mag),
            zero_point: self.zero_point.or(b.zero_point),
            prior: self.prior.or(b.prior),
            prior_weight: self.prior_weight.or(b.prior_weight),
            init: self.init.or(b.init),
            sweeps: self.sweeps.or(b.sweeps),
            albedo: self.albedo.or(b.albedo),
            g: self.g.or(b.g),
            kappa: self.kappa.or(b.kappa),
            cube_side: self.cube_side.or(b.cube_side),
            length_unit: self.length_unit.clone().or(b.length_unit.clone()),
            order: self.order.or(b.order),
            preset: self.preset.or(b.preset),
            max_time: self.max_time.or(b.max_time),
            backend: self.backend.clone().or(b.backend.clone()),
            device: self.device.or(b.device),
            checkpoint_every: self.checkpoint_every.or(b.checkpoint_every),
            smooth: self.smooth.or(b.smooth),
            masked_weight: self.masked_weight.or(b.masked_weight),
            target: self.target.clone().or(b.target.clone()),
            teff: self.teff.or(b.teff),
            uncertainty: self.uncertainty.or(b.uncertainty),
            distance: self.distance.or(b.distance),
            band: self.band.clone().or(b.band.clone()),
            optimizer: self.optimizer.or(b.optimizer),
            fit_illumination: self.fit_illumination.or(b.fit_illumination),
            fit_sky: self.fit_sky.or(b.fit_sky),
            fit_star_flux: self.fit_star_flux.or(b.fit_star_flux),
        }
    }
}

/// Merges flags over a pipeline file over defaults, and checks every value; a refusal
/// exits with status 2, as clap's own do.
pub fn settings(
    input: &Path,
    out: &Path,
    prep: &PrepareArgs,
    rec: &ReconstructArgs,
    file: &PipelineFile,
) -> Result<crate::fit::Settings> {
    settings_checked(input, out, prep, rec, file).map_err(super::invalid)
}

/// An OpenCL device index the user gave exists (`auto` would otherwise quietly fall
/// back to the CPU).
pub fn check_device(cpu_only: bool, device: Option<usize>) -> Result<()> {
    let Some(i) = device else { return Ok(()) };
    if cpu_only {
        return Ok(());
    }
    let n = crate::render::opencl::list_devices().map_or(0, |d| d.len());
    if i >= n {
        bail!(
            "--device {i}: no such OpenCL device ({n} found, numbered from 0; see `nebula3d devices`)"
        );
    }
    Ok(())
}

fn settings_checked(
    input: &Path,
    out: &Path,
    prep: &PrepareArgs,
    rec: &ReconstructArgs,
    file: &PipelineFile,
) -> Result<crate::fit::Settings> {
    use crate::fit::{Preset, Settings, level_sizes_from};
    // Before anything opens them (the input's checksum is read first): a FIFO would
    // block for ever.
    crate::io::paths::input_file(input, "the input frame")?;
    let mut prep = prep.over(&file.prepare);
    if let Some(m) = &prep.mask {
        crate::io::paths::input_file(m, "--mask")?;
    }
    let mut rec = rec.over(&file.reconstruct);
    let mut teff = rec.teff;
    let mut star_mag = rec.star_mag;
    let mut distance = rec.distance;
    if let Some(name) = &rec.target {
        let neb = crate::model::catalog::find_nebula(name)?;
        if prep.star_radec.is_empty() && prep.star_pixel.is_empty() {
            prep.star_radec = neb.star_radecs();
            // The catalog's further stars: tied to the first by their V magnitudes
            // where no luminosity is given for them.
            for (k, s) in neb.other_stars.iter().enumerate() {
                if rec.star_luminosity.len() <= k + 1
                    && !rec
                        .star_dmag
                        .iter()
                        .any(|d| d.starts_with(&format!("{}=", k + 2)))
                {
                    rec.star_dmag
                        .push(format!("{}={}", k + 2, s.v_mag - neb.v_mag));
                }
            }
        }
        teff = teff.or(Some(neb.teff_k));
        star_mag = star_mag.or(Some(neb.v_mag));
        if rec.cube_side.is_none() && rec.length_unit.is_none() && neb.distance_pc > 0.0 {
            distance = distance.or(Some(neb.distance_pc));
        }
    }
    if distance.is_some() && (rec.cube_side.is_some() || rec.length_unit.is_some()) {
        bail!(
            "--distance sets the length unit (pc) and the cube's side; drop --cube-side and --length-unit"
        );
    }
    if let Some(b) = &rec.band
        && crate::model::units::phot_band(b).is_none()
    {
        bail!("--band '{b}' is not one of U, B, V, R, I, J, H, K");
    }
    rec.check_ranges()?;
    let preset = rec.preset.unwrap_or(Preset::Balanced);
    let finite = |v: Option<f64>, what: &str| -> Result<Option<f64>> {
        match v {
            Some(x) if !x.is_finite() => bail!("{what} must be a finite number (got {x})"),
            v => Ok(v),
        }
    };
    let resolution = match prep.resolution {
        Some(n) if n < 1 => bail!("--resolution must be at least 1 (got {n})"),
        Some(n) => n as usize,
        None => 64,
    };
    let positive = |v: Option<f64>, d: f64, what: &str| -> Result<f64> {
        let v = v.unwrap_or(d);
        if !(v.is_finite() && v > 0.0) {
            bail!("{what} must be a positive number (got {v})");
        }
        Ok(v)
    };
    let s = Settings {
        input: input.to_path_buf(),
        out: out.to_path_buf(),
        prepare: prep.options()?,
        resolution,
        levels: level_sizes_from(
            resolution,
            rec.levels,
            preset.coarsest_for(rec.prior.unwrap_or(crate::fit::optimize::Prior::Smooth)),
        )?,
        field: Default::default(),
        star_luminosity: match rec.star_luminosity.first() {
            Some(Luminosity::Value(l)) => positive(Some(*l), 1.0, "--star-luminosity")?,
            _ => 1.0,
        },
        star_luminosities: star_specs(&rec, prep.star_radec.len().max(prep.star_pixel.len()))?,
        albedo: rec.albedo.unwrap_or(DEFAULT_ALBEDO),
        g: rec.g.unwrap_or(DEFAULT_G),
        kappa: positive(rec.kappa, DEFAULT_KAPPA, "--kappa")?,
        cube_side: positive(rec.cube_side, 1.0, "--cube-side")?,
        length_unit: match &rec.length_unit {
            Some(u) => super::ranges::check_length_unit(u)?,
            None => "cube".into(),
        },
        order: rec.order.unwrap_or(crate::fit::optimize::Order::Shells),
        preset,
        max_time: match rec.max_time {
            Some(t) if !(t.is_finite() && t > 0.0) => {
                bail!("--max-time must be a positive number of seconds")
            }
            t => t,
        },
        backend: rec.backend.unwrap_or_else(|| "auto".into()),
        device: rec.device,
        checkpoint_every: match rec.checkpoint_every {
            Some(t) if !(t.is_finite() && t >= 0.0) => {
                bail!("--checkpoint-every must be >= 0 seconds")
            }
            t => t.unwrap_or(60.0),
        },
        smooth: match rec.smooth {
            Some(v) if !(v.is_finite() && v >= 0.0) => bail!("--smooth must be >= 0 voxels"),
            v => v.unwrap_or(0.75),
        },
        teff,
        target_name: rec.target,
        masked_weight: match rec.masked_weight {
            Some(v) if !(v.is_finite() && (0.0..=1.0).contains(&v)) => {
                bail!("--masked-weight must be in [0, 1]")
            }
            v => v.unwrap_or(0.05),
        },
        luminosity_default: false,
        luminosity_auto: !matches!(rec.star_luminosity.first(), Some(Luminosity::Value(_))),
        star_mag: finite(star_mag, "--star-mag")?,
        zero_point: finite(rec.zero_point, "--zero-point")?,
        prior: rec.prior.unwrap_or(crate::fit::optimize::Prior::Smooth),
        prior_weight: match rec.prior_weight {
            Some(w) if !(w.is_finite() && w >= 0.0) => {
                bail!("--prior-weight must be >= 0 (got {w})")
            }
            w => w,
        },
        init: rec.init.unwrap_or(crate::fit::settings::DEFAULT_INIT),
        sweeps: rec.sweeps,
        uncertainty: rec.uncertainty.unwrap_or_default(),
        // MGVI's samples are measured by `bench coverage --sampler mgvi` only: at the
        // fit they are not calibrated (docs/BENCHMARKS.md, "Newton–CG").
        sampler: Default::default(),
        distance_pc: match distance {
            Some(d) if !(d.is_finite() && d > 0.0) => {
                bail!("--distance must be a positive number of parsecs (got {d})")
            }
            d => d,
        },
        band: rec.band,
        // The random field is fitted in its whitened coordinates by L-BFGS: Newton–CG
        // reaches lower chi² but worse volumes on outside frames (docs/BENCHMARKS.md).
        optimizer: rec.optimizer.unwrap_or(
            if rec.prior == Some(crate::fit::optimize::Prior::Field) {
                crate::fit::strategy::OptimizerKind::Gradient
            } else {
                crate::fit::settings::DEFAULT_OPTIMIZER
            },
        ),
        fit_illumination: rec.fit_illumination.unwrap_or_default(),
        fit_sky: rec.fit_sky.unwrap_or(crate::fit::settings::Switch::Off),
        fit_star_flux: rec
            .fit_star_flux
            .unwrap_or(crate::fit::settings::Switch::Auto),
        input_absolute: std::fs::canonicalize(input)
            .or_else(|_| std::path::absolute(input))
            .ok(),
    };
    s.dust()?;
    if s.prior == crate::fit::optimize::Prior::Field {
        if !s.optimizer.is_gradient_based() {
            bail!(
                "--prior field is fitted in the field's own coordinates by gradient or \
                 newton; Powell's per-voxel line searches cannot take it (use \
                 --optimizer gradient, or leave --optimizer out)"
            );
        }
        if s.prior_weight.is_some() {
            bail!(
                "--prior-weight with --prior field: the field's weight is set by the noise \
                 and the field's own variance, not by a λ"
            );
        }
    }
    if s.optimizer == crate::fit::strategy::OptimizerKind::Newton
        && s.prior != crate::fit::optimize::Prior::Field
    {
        bail!(
            "--optimizer newton fits the random field only: add --prior field, or use \
             --optimizer gradient or powell"
        );
    }
    // The density of optical depth 1 across the box is 1/(kappa x side): it must stay
    // well inside float32 at every resolution.
    let tau_scale = s.kappa * s.cube_side;
    if !(1e-12..=1e12).contains(&tau_scale) {
        bail!(
            "--kappa {} x --cube-side {} = {tau_scale:e}: must be within [1e-12, 1e12] \
             (the optical depth of unit density across the box; beyond it densities \
             leave float32)",
            s.kappa,
            s.cube_side
        );
    }
    if s.albedo == 0.0 {
        bail!(
            "--albedo 0: dust that scatters nothing sends no starlight to the observer, so no \
             density can fit an image; give an albedo in (0, 1]"
        );
    }
    if let Some(t) = s.teff
        && !(t.is_finite() && t > 0.0)
    {
        bail!("--teff {t}: a star's temperature is a positive number of kelvin");
    }
    crate::model::volume::check_voxel_size(s.cube_side / s.resolution as f64).map_err(|e| {
        anyhow!(
            "--cube-side {} over --resolution {}: {e}",
            s.cube_side,
            s.resolution
        )
    })?;
    crate::model::volume::check_shape(s.resolution, s.resolution, s.resolution)
        .map_err(|e| anyhow!("--resolution {}: {e}", s.resolution))?;
    s.backend
        .parse::<BackendChoice>()
        .map_err(|e| anyhow!("--backend: {e}"))?;
    check_device(s.backend == "cpu", s.device)?;
    s.prepare_options()?;
    Ok(s)
}

/// The options of `prepare`, shared with `reconstruct` and pipeline files ([prepare]).
#[derive(Args, Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PrepareArgs {
    /// Output side in pixels (prepare: default the crop side; reconstruct: the final n, default 64).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::int_in::<i64>("resolution"))]
    pub resolution: Option<i64>,
    /// HDU to read: a number (0 = primary) or an EXTNAME (default: first image HDU).
    #[arg(long)]
    pub hdu: Option<String>,
    /// Plane of a 3-D cube, from 1 (default: a 3-plane cube becomes luminance).
    #[arg(long, value_parser = super::ranges::int_in::<usize>("plane"))]
    pub plane: Option<usize>,
    /// Illuminating star by ICRS sky position RA,DEC: degrees, or sexagesimal
    /// hours and degrees (21:01:36.9,+68:09:48); needs a WCS. Given again for each
    /// further star (the crop is centred on the first).
    #[arg(long, allow_hyphen_values = true, conflicts_with = "star_pixel", action = clap::ArgAction::Append)]
    #[serde(deserialize_with = "pair_text")]
    pub star_radec: Vec<String>,
    /// Illuminating star by FITS 1-based pixel X,Y; given again for each further star.
    #[arg(long, allow_hyphen_values = true, action = clap::ArgAction::Append)]
    #[serde(deserialize_with = "pair_text")]
    pub star_pixel: Vec<String>,
    /// Mask foreground stars, saturation and the central glare: on (default) or off.
    #[arg(long)]
    pub mask_stars: Option<String>,
    /// Multiplies every automatic mask radius (default 1).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("mask-radius-scale"))]
    pub mask_radius_scale: Option<f64>,
    /// Your own mask (FITS or picture of the frame's size; non-zero = masked).
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// Crop side in frame pixels (default: the largest square around the star).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::int_in::<i64>("crop"))]
    pub crop: Option<i64>,
    /// PSF FWHM in pixels (default: measured on the frame's stars).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("psf-fwhm"))]
    pub psf_fwhm: Option<f64>,
    /// Detection threshold for foreground stars, in sigma (default 5).
    #[arg(long, allow_hyphen_values = true, value_parser = super::ranges::real_in("detect-sigma"))]
    pub detect_sigma: Option<f64>,
    /// Sky model: auto (default: a mesh where the frame has a gradient, else constant), constant, plane, mesh or none.
    #[arg(long, value_parser = clap::value_parser!(crate::prepare::Background))]
    pub background: Option<crate::prepare::Background>,
    /// The central star's light: mask (default: its model subtracted and the star
    /// masked out to where its light falls below the noise, at most a quarter of the
    /// crop), subtract (masked only where the model's error exceeds the noise) or keep
    /// (left in the target for a fit that models it).
    #[arg(long, value_parser = clap::value_parser!(crate::prepare::CentralMode))]
    pub central_star: Option<crate::prepare::CentralMode>,
    /// Noise model of the weights: auto (default: picture for a processed picture, else
    /// sky), sky (the sky's sigma) or picture (the sky's sigma plus a fraction of the
    /// signal, measured on the nebula).
    #[arg(long, value_parser = clap::value_parser!(crate::prepare::NoiseModel))]
    pub noise: Option<crate::prepare::NoiseModel>,
}

impl PrepareArgs {
    /// These options where given, else `base`'s (command-line flags over a pipeline file).
    pub fn over(&self, base: &Self) -> Self {
        Self {
            resolution: self.resolution.or(base.resolution),
            hdu: self.hdu.clone().or(base.hdu.clone()),
            plane: self.plane.or(base.plane),
            star_radec: if !self.star_radec.is_empty() || !self.star_pixel.is_empty() {
                self.star_radec.clone()
            } else {
                base.star_radec.clone()
            },
            star_pixel: if !self.star_radec.is_empty() || !self.star_pixel.is_empty() {
                self.star_pixel.clone()
            } else {
                base.star_pixel.clone()
            },
            mask_stars: self.mask_stars.clone().or(base.mask_stars.clone()),
            mask_radius_scale: self.mask_radius_scale.or(base.mask_radius_scale),
            mask: self.mask.clone().or(base.mask.clone()),
            crop: self.crop.or(base.crop),
            psf_fwhm: self.psf_fwhm.or(base.psf_fwhm),
            detect_sigma: self.detect_sigma.or(base.detect_sigma),
            background: self.background.or(base.background),
            central_star: self.central_star.or(base.central_star),
            noise: self.noise.or(base.noise),
        }
    }
}

/// The largest `--star-dmag` D: the span of `--star-mag`'s range.
pub const STAR_DMAG_MAX: f64 = 70.0;

/// Each star's luminosity spec from `--star-luminosity` (one per star, in order)
/// and `--star-dmag K=D` (star K, from 1, D magnitudes fainter than the first);
/// empty for one star given or found the usual way (the settings of old runs).
fn star_specs(
    rec: &ReconstructArgs,
    stars: usize,
) -> Result<Vec<crate::fit::luminosity::StarLuminosity>> {
    use crate::fit::luminosity::StarLuminosity as S;
    let stars = stars.max(1);
    if rec.star_luminosity.len() > stars {
        bail!(
            "{} --star-luminosity values for {stars} star{} (one per star, in the order of --star-pixel/--star-radec)",
            rec.star_luminosity.len(),
            if stars == 1 { "" } else { "s" }
        );
    }
    let mut specs: Vec<Option<S>> = (0..stars)
        .map(|k| match rec.star_luminosity.get(k) {
            Some(Luminosity::Value(l)) => Some(S::Given(*l)),
            Some(Luminosity::Word(AutoWord::Fit)) => Some(S::Fit),
            Some(Luminosity::Word(AutoWord::Auto)) if k == 0 => Some(S::Given(1.0)),
            Some(Luminosity::Word(AutoWord::Auto)) => Some(S::Counts),
            None if k == 0 => Some(S::Given(1.0)),
            _ => None,
        })
        .collect();
    let mut seen: Vec<usize> = vec![];
    for d in &rec.star_dmag {
        let bad = || {
            anyhow!(
                "--star-dmag '{d}' is not K=D (star K, from 2, D magnitudes fainter than star 1; e.g. 2=1.3)"
            )
        };
        let (k, m) = d.split_once('=').ok_or_else(bad)?;
        let k: usize = k.trim().parse().map_err(|_| bad())?;
        let m: f64 = m.trim().parse().map_err(|_| bad())?;
        if !m.is_finite() {
            return Err(bad());
        }
        // A difference of two magnitudes in --star-mag's range [-30, 40]: beyond it the
        // tied luminosity leaves float range (1e300 made it 0).
        if m.abs() > STAR_DMAG_MAX {
            bail!(
                "--star-dmag {d}: {} magnitudes is outside [-{STAR_DMAG_MAX}, {STAR_DMAG_MAX}] (the difference of two --star-mag values)",
                crate::error::num(m)
            );
        }
        if seen.contains(&k) {
            bail!("--star-dmag {d}: star {k} is tied already by another --star-dmag; give it once");
        }
        seen.push(k);
        if k < 2 || k > stars {
            bail!(
                "--star-dmag {d}: there is no star {k} to tie (stars 2..{stars} can be tied to star 1)"
            );
        }
        if rec.star_luminosity.len() >= k {
            bail!(
                "--star-dmag {d}: star {k} has a --star-luminosity already; give one or the other"
            );
        }
        specs[k - 1] = Some(S::Tied { to: 0, dmag: m });
    }
    if let Some(k) = specs.iter().position(|s| s.is_none()) {
        bail!(
            "star {} has no luminosity: give --star-luminosity once per star (a number or fit) or --star-dmag {}=D",
            k + 1,
            k + 1
        );
    }
    let specs: Vec<S> = specs.into_iter().flatten().collect();
    Ok(if stars == 1 && specs[0] == S::Given(1.0) {
        vec![]
    } else {
        specs
    })
}

impl ReconstructArgs {
    /// The table's ranges for values that did not come through clap (pipeline files).
    pub fn check_ranges(&self) -> Result<()> {
        use super::ranges::{check, check_int, check_opt};
        check_int("levels", self.levels)?;
        check_int("sweeps", self.sweeps)?;
        for l in &self.star_luminosity {
            if let Luminosity::Value(l) = l {
                check("star-luminosity", *l)?;
            }
        }
        for (k, v) in [
            ("star-mag", self.star_mag),
            ("zero-point", self.zero_point),
            ("prior-weight", self.prior_weight),
            ("albedo", self.albedo),
            ("g", self.g),
            ("kappa", self.kappa),
            ("cube-side", self.cube_side),
            ("max-time", self.max_time),
            ("checkpoint-every", self.checkpoint_every),
            ("smooth", self.smooth),
            ("masked-weight", self.masked_weight),
            ("teff", self.teff),
            ("distance", self.distance),
        ] {
            check_opt(k, v)?;
        }
        if let Some(u) = &self.length_unit {
            super::ranges::check_length_unit(u)?;
        }
        Ok(())
    }
}

impl PrepareArgs {
    /// The table's ranges for values that did not come through clap (pipeline files).
    pub fn check_ranges(&self) -> Result<()> {
        use super::ranges::{check_int, check_opt};
        check_int("resolution", self.resolution)?;
        check_int("crop", self.crop)?;
        check_int("plane", self.plane)?;
        check_opt("mask-radius-scale", self.mask_radius_scale)?;
        check_opt("psf-fwhm", self.psf_fwhm)?;
        check_opt("detect-sigma", self.detect_sigma)?;
        Ok(())
    }

    pub fn options(&self) -> Result<crate::prepare::PrepareOptions> {
        self.check_ranges()?;
        use crate::ingest::{HduChoice, PlaneChoice, ReadOptions};
        use crate::prepare::{PrepareOptions, StarLocator};
        let positive = |v: Option<i64>, what: &str| -> Result<Option<usize>> {
            match v {
                Some(n) if n < 1 => bail!("{what} must be at least 1 pixel (got {n})"),
                Some(n) => Ok(Some(n as usize)),
                None => Ok(None),
            }
        };
        if !self.star_radec.is_empty() && !self.star_pixel.is_empty() {
            bail!("give every star by --star-radec or every star by --star-pixel, not both");
        }
        let mut stars = vec![];
        for s in &self.star_radec {
            let (ra, dec) = parse_radec(s, "--star-radec")?;
            stars.push(StarLocator::RaDec(ra, dec));
        }
        for p in &self.star_pixel {
            let (x, y) = parse_pair(p, "--star-pixel")?;
            stars.push(StarLocator::Pixel(x, y));
        }
        let star = stars.first().copied().unwrap_or(StarLocator::Auto);
        let other_stars = stars.iter().skip(1).copied().collect();
        let mask_stars = match self.mask_stars.as_deref().unwrap_or("on") {
            "on" => true,
            "off" => false,
            other => bail!("--mask-stars '{other}' is not on or off"),
        };
        let detect_sigma = self.detect_sigma.unwrap_or(5.0);
        if !(detect_sigma.is_finite() && detect_sigma > 0.0) {
            bail!("--detect-sigma must be positive");
        }
        if let Some(f) = self.psf_fwhm
            && !(f.is_finite() && f > 0.0)
        {
            bail!("--psf-fwhm must be positive");
        }
        Ok(PrepareOptions {
            read: ReadOptions {
                hdu: match &self.hdu {
                    Some(h) => h.parse::<HduChoice>().map_err(|e| anyhow!("--hdu: {e}"))?,
                    None => HduChoice::FirstImage,
                },
                plane: match self.plane {
                    Some(0) => bail!("--plane counts from 1"),
                    Some(k) => PlaneChoice::Plane(k),
                    None => PlaneChoice::Auto,
                },
            },
            star,
            mask_stars,
            mask_radius_scale: self.mask_radius_scale.unwrap_or(1.0),
            user_mask: self.mask.clone(),
            crop: positive(self.crop, "--crop")?,
            resolution: positive(self.resolution, "--resolution")?,
            psf_fwhm: self.psf_fwhm,
            detect_sigma,
            background: self.background.unwrap_or(crate::prepare::Background::Auto),
            central_star: self
                .central_star
                .unwrap_or(PrepareOptions::default().central_star),
            other_stars,
            noise: self.noise.unwrap_or(crate::prepare::NoiseModel::Auto),
        })
    }
}

pub fn parse_pair(s: &str, what: &str) -> Result<(f64, f64)> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow!("{what} '{s}' is not two numbers"))?;
    if v.len() != 2 || v.iter().any(|x| !x.is_finite()) {
        bail!("{what} '{s}' is not two finite numbers");
    }
    Ok((v[0], v[1]))
}

/// RA,DEC in degrees from decimal degrees ("315.40383,68.16328") or sexagesimal
/// ("21:01:36.9,+68:09:48" or "21h01m36.9s,+68d09m48s": RA in hours, Dec in degrees).
pub fn parse_radec(s: &str, what: &str) -> Result<(f64, f64)> {
    let parts: Vec<&str> = if s.contains(',') {
        s.split(',').map(str::trim).collect()
    } else {
        s.split_whitespace().collect()
    };
    let [ra, dec] = parts[..] else {
        bail!("{what} '{s}' is not two coordinates RA,DEC");
    };
    let sexagesimal = |t: &str| t.contains(':') || t.contains(['h', 'd', 'm']);
    let ra_deg = if sexagesimal(ra) {
        15.0 * sexagesimal_value(ra, what, s)?
    } else {
        ra.parse::<f64>()
            .map_err(|_| anyhow!("{what} '{s}': RA '{ra}' is not a number"))?
    };
    let dec_deg = if sexagesimal(dec) {
        sexagesimal_value(dec, what, s)?
    } else {
        dec.parse::<f64>()
            .map_err(|_| anyhow!("{what} '{s}': Dec '{dec}' is not a number"))?
    };
    if !ra_deg.is_finite() || !(0.0..360.0).contains(&ra_deg.rem_euclid(360.0)) {
        bail!("{what} '{s}': RA is not finite");
    }
    if !(dec_deg.is_finite() && (-90.0..=90.0).contains(&dec_deg)) {
        bail!("{what}: declination {dec_deg} is outside [-90, 90]");
    }
    Ok((ra_deg, dec_deg))
}

/// "+68:09:48" or "68d09m48s" -> 68.1633: sign, then units, 1/60 and 1/3600 of one.
fn sexagesimal_value(t: &str, what: &str, whole: &str) -> Result<f64> {
    let bad = || anyhow!("{what} '{whole}': '{t}' is not sexagesimal (H:M:S or D:M:S)");
    let t = t.trim();
    let (sign, body) = match t.strip_prefix('-').or_else(|| t.strip_prefix('\u{2212}')) {
        Some(rest) => (-1.0, rest),
        None => (1.0, t.strip_prefix('+').unwrap_or(t)),
    };
    let fields: Vec<&str> = body
        .split([':', 'h', 'd', 'm', 's'])
        .filter(|f| !f.is_empty())
        .collect();
    if fields.is_empty() || fields.len() > 3 {
        return Err(bad());
    }
    let mut value = 0.0;
    for (k, f) in fields.iter().enumerate() {
        let v: f64 = f.trim().parse().map_err(|_| bad())?;
        if !(v.is_finite() && v >= 0.0) || (k > 0 && v >= 60.0) {
            return Err(bad());
        }
        value += v / 60f64.powi(k as i32);
    }
    Ok(sign * value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sky_positions_in_degrees_or_sexagesimal() {
        let (ra, dec) = parse_radec("21:01:36.9,+68:09:48", "x").unwrap();
        assert!(
            (ra - 315.40375).abs() < 1e-9
                && (dec - (68.0 + 9.0 / 60.0 + 48.0 / 3600.0)).abs() < 1e-12
        );
        let (ra2, dec2) = parse_radec("21h01m36.9s, 68d09m48s", "x").unwrap();
        assert!((ra2 - ra).abs() < 1e-12 && (dec2 - dec).abs() < 1e-12);
        let (_, d) = parse_radec("05:35:17.3 -05:23:28", "x").unwrap();
        assert!((d + 5.391_111_111_111_111).abs() < 1e-12);
        assert_eq!(parse_radec("315.4,68.16", "x").unwrap(), (315.4, 68.16));
        for bad in ["21:61:00,10", "1,2,3", "abc,1", "10,95", "21:01:36.9"] {
            assert!(parse_radec(bad, "--star-radec").is_err(), "{bad}");
        }
    }

    #[test]
    fn pipeline_pairs_and_steps() {
        let f: PipelineFile = toml::from_str(
            "[prepare]\nstar_radec = [315.4, 68.16]\n[[render]]\nout = [\"a.png\", \"a.fits\"]\nbands = [\"B\", \"V\", \"R\"]\nrecord_bands = true\n[export]\nformat = \"fits\"\nout = \"d.fits\"\n",
        )
        .unwrap();
        assert_eq!(f.prepare.star_radec, vec!["315.4,68.16".to_string()]);
        // Several stars: a list of pairs or of texts, and luminosities one per star.
        let g: PipelineFile = toml::from_str(
            "[prepare]\nstar_pixel = [[24.5, 32.5], \"40.5,32.5\"]\n[reconstruct]\nstar_luminosity = [1.0, \"fit\"]\nstar_dmag = [\"3=1.2\"]\n",
        )
        .unwrap();
        assert_eq!(
            g.prepare.star_pixel,
            vec!["24.5,32.5".to_string(), "40.5,32.5".into()]
        );
        assert_eq!(
            g.reconstruct.star_luminosity,
            vec![Luminosity::Value(1.0), Luminosity::Word(AutoWord::Fit)]
        );
        let g: PipelineFile =
            toml::from_str("[prepare]\nstar_radec = [\"21:01:36.9\", \"+68:09:48\"]\n").unwrap();
        assert_eq!(
            g.prepare.star_radec,
            vec!["21:01:36.9,+68:09:48".to_string()]
        );
        assert_eq!(f.render.len(), 1);
        assert_eq!(f.export.len(), 1);
        let argv = step_argv(&f.render[0], Path::new("run")).unwrap();
        let joined = argv.join(" ");
        assert!(
            joined.contains("--bands=B,V,R") && joined.contains("--record-bands"),
            "{joined}"
        );
        assert_eq!(argv.iter().filter(|a| *a == "--out").count(), 2);
        assert!(
            joined.contains(
                &Path::new("run")
                    .join("a.png")
                    .to_string_lossy()
                    .into_owned()
            )
        );
    }
}
