//! Command line: turns arguments into typed values at the boundary, then calls the
//! stages. Nothing below this module knows about clap or the terminal.

pub mod args;
pub mod batch;
pub mod bench;
pub mod devices;
pub mod export;
pub mod isolate;
pub mod prepare;
pub mod ranges;
pub mod reconstruct;
pub mod render;
pub mod synth;

use anyhow::{Result, anyhow, bail};
use batch::{BatchCmd, batch_cmd};
use bench::BenchArgs;
use clap::{Parser, Subcommand};
use devices::devices;
use export::{ExportArgs, export_cmd};
use glam::DVec3;
use prepare::{PrepareCmd, prepare_cmd};
use reconstruct::{ReconstructCmd, ResumeCmd, RunCmd, fit_cmd, resume_cmd, run_cmd};
use render::{RenderArgs, render};
use synth::{SynthArgs, synth_cmd};

const EXAMPLES: &str = "\
Examples:
  nebula3d render examples/synthetic_nebula.h5 --out front.png --out front.fits
  nebula3d render examples/synthetic_nebula.h5 --view side --out side.png
  nebula3d render examples/synthetic_nebula.h5 --view 30,15 --size 512 --out tilt.png
  nebula3d devices
  nebula3d synth --n 64 --seed 7 --out cloud.h5
  nebula3d bench render --sizes 32,64,128";

#[derive(Parser, Debug)]
#[command(
    name = "nebula3d",
    version,
    about = "3D dust volumes of reflection nebulae from a single telescope image",
    after_help = EXAMPLES
)]
pub struct Cli {
    /// Print nothing but errors and warnings (a warning changes what a result means).
    #[arg(long, short, global = true)]
    pub quiet: bool,
    /// Print one JSON object per result on standard output (machine-readable log).
    #[arg(long, global = true)]
    pub json: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Render a volume file to FITS (float32, model in the header) or PNG (asinh stretch).
    #[command(after_help = "Examples:
  nebula3d render vol.h5 --out front.fits --out front.png
  nebula3d render vol.h5 --view side --backend cpu --out side.png
  nebula3d render vol.h5 --view 45,20 --size 256 --out tilt.fits")]
    Render(RenderArgs),
    /// Turn a telescope frame or photograph into the target image the optimizer fits.
    #[command(after_help = "Examples:
  nebula3d prepare examples/data/ngc7023.fits --star-radec 315.40383,68.16328 --out prep
  nebula3d prepare frame.fits.fz --hdu SCI --resolution 64 --out prep
  nebula3d prepare photo.jpg --star-pixel 812,600 --crop 900 --out prep")]
    Prepare(PrepareCmd),
    /// Reconstruct the 3D dust density from one image (prepare + multiresolution fit).
    #[command(after_help = "Examples:
  nebula3d reconstruct examples/data/ngc7023.fits --star-radec 315.40383,68.16328 --star-luminosity 2e6 --resolution 32 --out ngc7023-out
  nebula3d reconstruct frame.fits --target 'NGC 2023' --preset accurate --max-time 3600 --checkpoint-every 300 --out run/
  nebula3d resume run/")]
    Reconstruct(ReconstructCmd),
    /// Run a pipeline file (pipelines/NAME.toml); flags given here override it.
    #[command(
        after_help = "Example:\n  nebula3d run pipelines/ngc7023.toml\n  nebula3d run pipelines/ngc7023.toml --preset fast --out quick/"
    )]
    Run(RunCmd),
    /// Continue a reconstruction from DIR/checkpoint.h5 (refused if the input changed).
    #[command(after_help = "Examples:
  nebula3d resume run/
  nebula3d resume run/ --max-time 3600 --backend opencl
  nebula3d resume run/ --input /new/place/frame.fits")]
    Resume(ResumeCmd),
    /// Run many targets (a targets file or catalog + frames), here or on Slurm; `batch status DIR`.
    #[command(after_help = "Examples:
  nebula3d batch examples/batch.toml --out survey/
  nebula3d batch examples/batch.toml --out survey/ --engine slurm --time-limit 60 --wait
  nebula3d batch --catalog catalogs/nebulae.toml --frames frames/ --resolution 32 --out survey/
  nebula3d batch status survey/ --json")]
    Batch(BatchCmd),
    /// Export a volume for other tools: FITS cube, RADMC-3D input, or VTK ImageData.
    #[command(after_help = "Examples:
  nebula3d export vol.h5 --format fits --out density.fits
  nebula3d export vol.h5 --format radmc3d --out radmc/
  nebula3d export vol.h5 --format vtk --out density.vti")]
    Export(ExportArgs),
    /// List the OpenCL platforms and devices (index for --device).
    Devices,
    /// Write a synthetic nebula volume file (for demos, tests and benchmarks).
    Synth(SynthArgs),
    /// Time the renderer: `nebula3d bench render` (results go in docs/BENCHMARKS.md).
    Bench(BenchArgs),
    /// Internal: reads an HDF5 file in a child process (see cli/isolate.rs).
    #[command(name = "probe-hdf5", hide = true)]
    ProbeHdf5 {
        kind: isolate::Kind,
        path: std::path::PathBuf,
    },
}

/// Messages for a person go to standard error, unless --quiet.
pub struct Reporter {
    quiet: bool,
    json: bool,
    /// The `type` of this reporter's result lines: "result", or "step" inside a
    /// command that prints its own result (`run`), so every command ends with one.
    result_type: &'static str,
}

impl Reporter {
    pub fn new(quiet: bool, json: bool) -> Self {
        Self {
            quiet,
            json,
            result_type: "result",
        }
    }

    /// The same reporter for a part of a command: its results are `step` lines.
    pub fn step(&self) -> Self {
        Self {
            result_type: "step",
            ..*self
        }
    }

    pub fn say(&self, msg: impl AsRef<str>) {
        if !self.quiet {
            eprintln!("{}", msg.as_ref());
        }
    }

    /// A warning changes what a result means: it is printed even with --quiet, and
    /// with --json it is also a `{"type": "warning", "message": ...}` line.
    pub fn warn(&self, msg: impl AsRef<str>) {
        let msg = msg.as_ref();
        let msg = msg.strip_prefix("warning: ").unwrap_or(msg);
        eprintln!("warning: {msg}");
        if self.json {
            println!("{}", serde_json::json!({"type": "warning", "message": msg}));
        }
    }

    /// One JSON line on standard output with --json. Every line has a `type`: the
    /// caller's ("sweep", "device"), else "result" (a command's final line; "step"
    /// for a part of a command).
    pub fn json(&self, mut value: serde_json::Value) {
        if self.json {
            if let Some(obj) = value.as_object_mut() {
                obj.entry("type").or_insert_with(|| self.result_type.into());
            }
            println!("{value}");
        }
    }

    pub fn is_json(&self) -> bool {
        self.json
    }
}

/// Exit status of a refused option value, as clap gives its own usage errors.
pub const EXIT_INVALID_VALUE: u8 = 2;
/// Exit status of a fit that ran to the end but explains almost nothing of the target
/// (its outputs are written, for inspection).
pub const EXIT_POOR_FIT: u8 = 3;

/// An error with the exit status it should give (others give 1).
#[derive(Debug)]
pub struct Coded {
    pub code: u8,
    pub error: anyhow::Error,
}

impl std::fmt::Display for Coded {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#}", self.error)
    }
}

impl std::error::Error for Coded {}

/// Marks `error` as a refused option value (exit status 2).
pub fn invalid(error: anyhow::Error) -> anyhow::Error {
    anyhow::Error::new(Coded {
        code: EXIT_INVALID_VALUE,
        error,
    })
}

/// The exit status for `e`: its `Coded` status, 2 for a library's [`Refused`], 75 for
/// a stop by a signal, else 1.
pub fn exit_code(e: &anyhow::Error) -> u8 {
    if crate::fit::interrupt::is_stop(e) {
        return crate::fit::interrupt::EXIT_INTERRUPTED;
    }
    e.chain()
        .find_map(|c| {
            c.downcast_ref::<Coded>().map(|c| c.code).or_else(|| {
                c.downcast_ref::<crate::error::Refused>()
                    .map(|_| EXIT_INVALID_VALUE)
            })
        })
        .unwrap_or(1)
}

/// Parses the command line. Negative numbers are values (`--albedo -1` reaches the
/// option's own check and its message, not "unexpected argument").
pub fn parse() -> std::result::Result<Cli, clap::Error> {
    use clap::FromArgMatches;
    Cli::from_arg_matches(&command().try_get_matches()?)
}

/// Parses `args` (with the program name first) as the command line.
pub fn parse_from<I, T>(args: I) -> std::result::Result<Cli, clap::Error>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    use clap::FromArgMatches;
    Cli::from_arg_matches(&command().try_get_matches_from(args)?)
}

/// The command line's definition, with negative numbers as values (`--albedo -1`
/// reaches the option's own check) and every range in its option's help.
pub fn command() -> clap::Command {
    use clap::CommandFactory;
    Cli::command().mut_subcommands(|c| {
        c.allow_negative_numbers(true)
            .mut_args(ranges::annotate)
            .mut_subcommands(|s| s.mut_args(ranges::annotate))
    })
}

/// A clap error in one line: its first line, with the tip and the command's help.
pub fn clap_error_line(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let (mut what, mut extra) = (vec![], vec![]);
    for l in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        if let Some(tip) = l.strip_prefix("tip:") {
            extra.push(tip.trim().to_string());
        } else if let Some(usage) = l.strip_prefix("Usage:") {
            extra.push(format!("usage: {}", usage.trim()));
        } else if !l.starts_with("For more information") {
            // The message and the items it lists (missing arguments, possible values).
            what.push(l.trim_start_matches("error:").trim());
        }
    }
    let mut out = what.join(" ");
    for x in extra {
        out.push_str("; ");
        out.push_str(&x);
    }
    out
}

pub fn main() -> Result<()> {
    run(parse().map_err(|e| invalid(anyhow!(clap_error_line(&e))))?)
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    let rep = Reporter::new(cli.quiet, cli.json);
    match cli.command {
        Command::Render(a) => render(&a, &rep),
        Command::Prepare(a) => prepare_cmd(&a, &rep),
        Command::Reconstruct(a) => fit_cmd(&a, &rep),
        Command::Run(a) => run_cmd(&a, &rep),
        Command::Resume(a) => resume_cmd(&a, &rep),
        Command::Batch(a) => batch_cmd(&a, &rep),
        Command::Export(a) => export_cmd(&a, &rep),
        Command::Devices => devices(&rep),
        Command::Synth(a) => synth_cmd(&a, &rep),
        Command::ProbeHdf5 { kind, path } => isolate::probe_cmd(kind, &path),
        Command::Bench(a) => {
            bench_cmd(&a, &rep)?;
            rep.json(serde_json::json!({"command": "bench", "what": a.what, "sizes": a.sizes}));
            Ok(())
        }
    }
}

fn bench_cmd(a: &BenchArgs, rep: &Reporter) -> Result<()> {
    let rep = &rep.step();
    match a.what.as_str() {
        "render" => bench::render(
            &a.sizes,
            a.runs,
            &a.backends,
            a.device,
            &a.illumination,
            rep,
        ),
        "illumination" => bench::illumination(&a.sizes, &a.backends, a.device, rep),
        "adjoint" => bench::adjoint(
            &a.sizes,
            a.runs,
            &a.backends,
            a.device,
            &a.illumination,
            rep,
        ),
        "reconstruct" => bench::reconstruct(&a.sizes, rep),
        "depth" => bench::depth(&a.sizes, &a.kinds, &a.variants, a.seeds, rep),
        "stars" => bench::stars(&a.sizes, &a.kinds, &a.variants, a.seeds, rep),
        "presets" => bench::presets(&a.sizes, rep),
        "coverage" => {
            crate::fit::calibration::run(&a.sizes, a.seeds, a.uncertainty, a.sampler, |l| {
                println!("{l}")
            })
        }
        other => Err(invalid(anyhow!(
            "unknown benchmark '{other}'; available: render, illumination, adjoint, reconstruct, depth, stars, presets, coverage"
        ))),
    }
}

/// Parses "X,Y,Z" into a vector of finite numbers.
pub fn parse_vec3(s: &str, what: &str) -> Result<DVec3> {
    let parts: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow!("{what} '{s}' is not three numbers X,Y,Z"))?;
    if parts.len() != 3 || parts.iter().any(|v| !v.is_finite()) {
        bail!("{what} '{s}' is not three finite numbers X,Y,Z");
    }
    Ok(DVec3::new(parts[0], parts[1], parts[2]))
}

/// A progress bar on a terminal; hidden with --quiet or when stderr is not a terminal.
pub fn progress_bar(rep: &Reporter, len: u64, what: &str) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if rep.quiet || !std::io::stderr().is_terminal() || len < 2 {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} ETA {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}
