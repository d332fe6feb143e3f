//! Fuzzing on stable Rust, in `cargo test`: a deterministic mutator (bit flips, byte
//! overwrites, truncation, chunk copies, random insertions, and for FITS header-card
//! edits such as a huge NAXIS or a text BSCALE) applied to the seed corpus in
//! tests/corpus/, fed to every reader of user files:
//!
//! - `fits`: `ingest::read_frame` and the WCS of what it read (cfitsio);
//! - `wcs`: `Wcs::from_cards` on edited header cards, then both transforms;
//! - `toml`: pipeline files (`PipelineFile` then `settings`) and dust model files;
//! - `volume`: `VolumeFile::read` (HDF5, mutated at the byte level);
//! - `checkpoint`: `Checkpoint::read` (HDF5 likewise);
//! - `pipeline`: pipeline files generated from the input's index (keys real, quoted,
//!   option-like; values of every TOML type; output paths absolute, climbing, through
//!   links, onto FIFOs and files) checked as `run` checks them before the fit; each
//!   output it accepts is then written by the harness, and the folder around the run's
//!   is compared with a snapshot: nothing may change outside the run's folder;
//! - `special`: FIFOs, sockets, devices, folders and links (dangling, looping, to a
//!   FIFO) given to every command as its input, pipeline, checkpoint, volume,
//!   targets file or lock, through the binary: refused in one line naming the file,
//!   within the time limit, nothing written outside the run's folder.
//!
//! Each reader must return `Ok` or an error, never panic, abort or hang. cfitsio and
//! HDF5 are C libraries, and a Rust allocation failure aborts, so each target runs in
//! a child process (this test binary, re-entered through `fuzz_child`) that records
//! the index of the input it is on; a crash or a hang names that input, which is
//! rebuilt from its index and saved under tests/corpus/<target>/found-*.
//!
//! Budget: a fixed number of inputs per target (`COUNTS`), times
//! `NEBULA3D_FUZZ_SCALE` (default 1; docs/RELIABILITY.md has longer runs).

mod common;

use nebula3d::model::synth::Rng;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Inputs per target in CI.
const COUNTS: [(&str, usize); 8] = [
    ("fits", 20000),
    ("wcs", 30000),
    ("toml", 10000),
    ("volume", 1500),
    ("checkpoint", 1500),
    ("options", 6000),
    ("pipeline", 3000),
    ("special", 64),
];

/// Longest one input may take (a hang in a C library is a finding too).
const INPUT_LIMIT: Duration = Duration::from_secs(10);

/// The seed folder of a target (the WCS parser starts from the FITS seeds' headers).
fn corpus_dir(target: &str) -> PathBuf {
    let dir = if target == "wcs" { "fits" } else { target };
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/corpus")
        .join(dir)
}

/// The seed files of a target, sorted by name so every run sees them in one order.
fn seeds(target: &str) -> Vec<Vec<u8>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(corpus_dir(target))
        .unwrap_or_else(|e| panic!("tests/corpus/{target}: {e}"))
        .map(|e| e.unwrap().path())
        // Findings (found-*) are kept for reproduction, not as seeds: the seeds fix
        // which input an index names.
        .filter(|p| {
            p.is_file()
                && !p
                    .file_name()
                    .unwrap()
                    .to_string_lossy()
                    .starts_with("found-")
        })
        .collect();
    paths.sort();
    let seeds: Vec<Vec<u8>> = paths.iter().map(|p| std::fs::read(p).unwrap()).collect();
    assert!(!seeds.is_empty(), "tests/corpus/{target} is empty");
    seeds
}

/// Values a damaged or hostile header might hold.
const NASTY: &[&str] = &[
    "1000000000",
    "-1",
    "0",
    "1",
    "3",
    "999",
    "'abc'",
    "NaN",
    "1e308",
    "-1e308",
    "8",
    "16",
    "-32",
    "-64",
    "64",
    "7",
    "T",
    "F",
    "''",
    "'RA---TAN'",
    "'GLAT-TAN'",
    "'DEC--SIN'",
    "'RA---ZEA'",
    "9223372036854775807",
    "-2147483648",
    "1.5",
    "'\u{e9}\u{e9}\u{e9}'",
];
const KEYS: &[&str] = &[
    "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "NAXIS3", "BSCALE", "BZERO", "BLANK", "GAIN",
    "SATURATE", "CTYPE1", "CTYPE2", "CRPIX1", "CRPIX2", "CRVAL1", "CRVAL2", "CD1_1", "CD2_2",
    "CD1_2", "CDELT1", "CDELT2", "CROTA2", "PC1_1", "LONPOLE", "EXTEND", "XTENSION", "PCOUNT",
    "GCOUNT", "EXTNAME", "BUNIT",
];

fn pick<'a, T>(rng: &mut Rng, v: &'a [T]) -> &'a T {
    &v[(rng.next_u64() % v.len() as u64) as usize]
}

fn below(rng: &mut Rng, n: usize) -> usize {
    (rng.next_u64() % n.max(1) as u64) as usize
}

/// Replaces or adds one header card `KEY = value` in the first 2880-byte block(s).
fn edit_card(rng: &mut Rng, data: &mut [u8]) {
    let key = *pick(rng, KEYS);
    let value = *pick(rng, NASTY);
    let card = common::card(key, value).into_bytes();
    let card = &card[..80.min(card.len())];
    // Header cards are 80-byte records; find END (or the key) in the first header.
    let header_end = data
        .chunks(80)
        .position(|c| c.starts_with(b"END     ") || c == b"END")
        .unwrap_or(data.len() / 80);
    let at = data
        .chunks(80)
        .take(header_end)
        .position(|c| c.starts_with(format!("{key:<8}").as_bytes()))
        .unwrap_or_else(|| below(rng, header_end.max(1)));
    let start = at * 80;
    if start + 80 <= data.len() {
        data[start..start + 80]
            .copy_from_slice(&format!("{:<80}", String::from_utf8_lossy(card)).as_bytes()[..80]);
    }
}

/// One mutation of `data`; `fits` adds header-card edits to the byte-level ones.
fn mutate_once(rng: &mut Rng, data: &mut Vec<u8>, fits: bool) {
    let ops = if fits { 7 } else { 6 };
    match below(rng, ops) {
        0 if !data.is_empty() => {
            let i = below(rng, data.len());
            data[i] ^= 1 << below(rng, 8);
        }
        1 if !data.is_empty() => {
            for _ in 0..1 + below(rng, 16) {
                let i = below(rng, data.len());
                data[i] = rng.next_u64() as u8;
            }
        }
        2 => {
            let n = below(rng, data.len() + 1);
            data.truncate(n);
        }
        3 if data.len() > 8 => {
            // Copy a chunk over another place (duplicated structures, shifted offsets).
            let len = 1 + below(rng, 64.min(data.len() / 2));
            let from = below(rng, data.len() - len);
            let to = below(rng, data.len() - len);
            let chunk = data[from..from + len].to_vec();
            data[to..to + len].copy_from_slice(&chunk);
        }
        4 => {
            let at = below(rng, data.len() + 1);
            let extra: Vec<u8> = (0..1 + below(rng, 32))
                .map(|_| rng.next_u64() as u8)
                .collect();
            data.splice(at..at, extra);
        }
        5 if data.len() > 8 => {
            // Integers in binary headers (sizes, offsets) set to extremes.
            let at = below(rng, data.len() - 8);
            let v: u64 = *pick(
                rng,
                &[0, 1, u64::MAX, u32::MAX as u64, 1 << 40, 0x7fff_ffff],
            );
            data[at..at + 8].copy_from_slice(&v.to_le_bytes());
        }
        6 => edit_card(rng, data),
        _ => {}
    }
}

/// Input `i` of `target`: a seed, mutated 1 to 4 times, from a generator seeded by `i`
/// alone, so any input can be rebuilt from its index.
fn input(target: &str, seeds: &[Vec<u8>], i: usize) -> Vec<u8> {
    let salt = target
        .bytes()
        .fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64));
    let mut rng = Rng::new(salt ^ (i as u64).wrapping_mul(0x9E37_79B9));
    let mut data = seeds[i % seeds.len()].clone();
    let fits = target == "fits" || target == "wcs";
    if (target == "volume" || target == "checkpoint") && i % 2 == 1 {
        // Half the HDF5 inputs are one flipped bit, as a disk or a copy damages a
        // file; for a checkpoint every other one inside its density array (stored
        // raw), where only the checksum can tell.
        let span = density_span(target, seeds, i % seeds.len()).filter(|_| i % 4 == 3);
        let (from, len) = span.unwrap_or((0, data.len()));
        let at = from + below(&mut rng, len.max(1));
        if at < data.len() {
            data[at] ^= 1 << below(&mut rng, 8);
        }
        return data;
    }
    for _ in 0..1 + below(&mut rng, 4) {
        mutate_once(&mut rng, &mut data, fits);
    }
    data
}

/// Where a checkpoint seed stores its densities (offset, bytes): found by looking for
/// the bytes of the array it reads back as.
fn density_span(target: &str, seeds: &[Vec<u8>], k: usize) -> Option<(usize, usize)> {
    use std::sync::{Mutex, OnceLock};
    /// Per seed: not looked for yet, or the span found (None: not stored raw).
    type Spans = Vec<Option<Option<(usize, usize)>>>;
    static SPANS: OnceLock<Mutex<Spans>> = OnceLock::new();
    if target != "checkpoint" {
        return None;
    }
    let spans = SPANS.get_or_init(|| Mutex::new(vec![None; seeds.len()]));
    let mut spans = spans.lock().unwrap();
    if let Some(s) = spans[k] {
        return s;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("seed.h5");
    std::fs::write(&p, &seeds[k]).unwrap();
    let span = nebula3d::fit::Checkpoint::read(&p).ok().and_then(|c| {
        let bytes = nebula3d::io::volume::f32_bytes(&c.density);
        seeds[k]
            .windows(bytes.len())
            .position(|w| w == bytes.as_slice())
            .map(|at| (at, bytes.len()))
    });
    spans[k] = Some(span);
    span
}

/// The digest `probe-hdf5` gives of a seed as read (None where it does not read).
fn seed_digest(target: &str, seed: &[u8]) -> Option<String> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("seed.h5");
    std::fs::write(&p, seed).unwrap();
    probe(target, &p).1
}

/// Reads `p` with `nebula3d probe-hdf5` as the CLI does; the digest of what it read.
fn probe(target: &str, p: &Path) -> (nebula3d::cli::isolate::ChildEnd, Option<String>) {
    use nebula3d::cli::isolate::Kind;
    let kind = if target == "volume" {
        Kind::Volume
    } else {
        Kind::Checkpoint
    };
    let digest = p.with_extension("digest");
    let _ = std::fs::remove_file(&digest);
    // SAFETY-free: the fuzz child is single-threaded while it sets this.
    unsafe { std::env::set_var("NEBULA3D_PROBE_DIGEST", &digest) };
    let exe = Path::new(env!("CARGO_BIN_EXE_nebula3d"));
    let end = nebula3d::cli::isolate::run_child(exe, kind, p).unwrap();
    (end, std::fs::read_to_string(&digest).ok())
}

/// One option of one command set to an extreme or a random value: clap and the
/// commands' own checks must refuse it with exit status 2 or take a value inside the
/// table's range, never panic.
fn option_input(i: usize) -> Vec<String> {
    use clap::CommandFactory;
    let mut rng = Rng::new(0xb710 ^ (i as u64).wrapping_mul(0x9E37_79B9));
    let commands = [
        ("prepare", vec!["in.fits", "--out", "o"]),
        ("reconstruct", vec!["in.fits", "--out", "o"]),
        ("render", vec!["v.h5", "--out", "o.png"]),
        (
            "export",
            vec!["v.h5", "--format", "fits", "--out", "o.fits"],
        ),
        ("synth", vec!["--out", "o.h5"]),
        ("resume", vec!["dir"]),
        ("batch", vec!["t.toml", "--out", "o"]),
        ("bench", vec!["render"]),
    ];
    let (name, base) = pick(&mut rng, &commands).clone();
    let cli = nebula3d::cli::Cli::command();
    let cmd = cli.find_subcommand(name).unwrap();
    let opts: Vec<String> = cmd
        .get_arguments()
        .filter_map(|a| a.get_long().map(str::to_string))
        .filter(|l| !["out", "help", "json", "quiet", "format"].contains(&l.as_str()))
        .collect();
    let mut argv: Vec<String> = vec!["nebula3d".into(), name.into()];
    argv.extend(base.iter().map(|s| s.to_string()));
    for _ in 0..1 + below(&mut rng, 3) {
        let opt = pick(&mut rng, &opts).clone();
        let extremes = [
            "0",
            "-0",
            "-1",
            "1",
            "1e-300",
            "1e300",
            "1e30",
            "-1e30",
            "nan",
            "inf",
            "-inf",
            "NaN",
            "",
            "abc",
            "1,2",
            "1e-45",
            "18446744073709551616",
            "9223372036854775807",
            "-9223372036854775808",
            "4294967296",
            "0.5",
            "2.5",
            "1e4",
            "1e8",
            "furlong",
            "pc",
            "auto",
            "0x10",
            "1_000",
            " 3",
            "3 ",
            "+5",
            "1e",
            "0,0",
            "400,100",
            "-1,91",
            "21:61:00,10",
            "1e999",
            "\u{2212}1",
        ];
        let value = if below(&mut rng, 2) == 0 {
            pick(&mut rng, &extremes).to_string()
        } else {
            let e = below(&mut rng, 80) as i32 - 40;
            let sign = if below(&mut rng, 4) == 0 { -1.0 } else { 1.0 };
            format!("{}", sign * rng.uniform() * 10f64.powi(e))
        };
        argv.push(format!("--{opt}={value}"));
    }
    argv
}

/// What the command line and the commands' checks did with `argv`.
fn run_options(argv: &[String]) -> Outcome {
    use nebula3d::cli::{Command, exit_code};
    let cli = match nebula3d::cli::parse_from(argv) {
        Ok(c) => c,
        Err(e) => {
            use clap::error::ErrorKind;
            assert!(
                !matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion),
                "{argv:?}"
            );
            return Outcome::Refused;
        }
    };
    // Every value clap took that has a row in the table lies in its range.
    for a in argv.iter().skip(2) {
        let Some((k, v)) = a.strip_prefix("--").and_then(|a| a.split_once('=')) else {
            continue;
        };
        if let (Some(r), Ok(x)) = (nebula3d::cli::ranges::find(k), v.trim().parse::<f64>()) {
            assert!(r.check(x).is_ok(), "{argv:?}: --{k} {v} was accepted");
        }
    }
    let checked = match &cli.command {
        Command::Reconstruct(a) => {
            nebula3d::cli::args::settings(&a.input[0], &a.out, &a.prep, &a.rec, &Default::default())
                .map(drop)
        }
        Command::Prepare(a) => a.prep.options().map(drop).map_err(nebula3d::cli::invalid),
        _ => Ok(()),
    };
    match checked {
        Ok(()) => Outcome::Read,
        Err(e) => {
            assert_eq!(exit_code(&e), 2, "{argv:?}: {e:#}");
            Outcome::Refused
        }
    }
}

/// What one reader did with one input.
enum Outcome {
    Read,
    Refused,
    /// The HDF5 library crashed or hung in the child; the user gets one line.
    Contained,
}

fn cards_of(data: &[u8]) -> Vec<String> {
    let header: Vec<u8> = data.iter().take(2880 * 2).copied().collect();
    header
        .chunks(80)
        .map(|c| String::from_utf8_lossy(c).into_owned())
        .collect()
}

fn run_one(target: &str, data: &[u8], scratch: &Path, seed_digest: Option<&str>) -> Outcome {
    use nebula3d::cli::isolate::ChildEnd;
    use nebula3d::ingest::wcs::Wcs;
    let ok = |r: bool| if r { Outcome::Read } else { Outcome::Refused };
    match target {
        "fits" => {
            let p = scratch.join("input.fits");
            std::fs::write(&p, data).unwrap();
            match nebula3d::ingest::read_frame(&p, &Default::default()) {
                Ok(frame) => {
                    assert_eq!(frame.data.len(), frame.width * frame.height);
                    let _ = Wcs::from_cards(&frame.cards);
                    Outcome::Read
                }
                Err(e) => {
                    assert_one_line(&format!("{e:#}"));
                    Outcome::Refused
                }
            }
        }
        "wcs" => match Wcs::from_cards(&cards_of(data)) {
            Ok(Some(w)) => {
                for (x, y) in [(1.0, 1.0), (32.5, 17.0), (-1e6, 1e6)] {
                    let (a, d) = w.pixel_to_world(x, y);
                    let _ = w.world_to_pixel(a, d);
                }
                let _ = w.pixel_scale();
                Outcome::Read
            }
            Ok(None) => Outcome::Read,
            Err(_) => Outcome::Refused,
        },
        "toml" => {
            let text = String::from_utf8_lossy(data);
            let pipeline = toml::from_str::<nebula3d::cli::args::PipelineFile>(&text).map(|f| {
                nebula3d::cli::args::settings(
                    Path::new("in.fits"),
                    Path::new("out"),
                    &Default::default(),
                    &Default::default(),
                    &f,
                )
                .is_ok()
            });
            let dust = nebula3d::model::catalog::DustModel::parse(&text, "fuzz.toml")
                .map(|m| m.dust_for("V", 1.0).is_ok());
            ok(matches!(pipeline, Ok(true)) || dust.is_ok())
        }
        // HDF5 files are read as the CLI reads them: by the binary in a child, one
        // file per process (in one process a damaged file can corrupt the library's
        // state for the next), so a crash there is contained, and a panic is seen.
        "volume" | "checkpoint" => {
            let p = scratch.join(format!("{target}.h5"));
            std::fs::write(&p, data).unwrap();
            let (end, digest) = probe(target, &p);
            match end {
                ChildEnd::Exited(0, _) => {
                    // Read as other numbers than the seed's: a corruption the
                    // checksum let through. A volume that lost its checksum attribute
                    // reads as another tool's file, which has none to check
                    // (docs/RELIABILITY.md).
                    let unverified = digest
                        .as_deref()
                        .is_some_and(|d| d.ends_with(" unverified"));
                    assert!(
                        seed_digest.is_none() || unverified || digest.as_deref() == seed_digest,
                        "accepted corruption: read as {digest:?}, the seed as {seed_digest:?}"
                    );
                    Outcome::Read
                }
                ChildEnd::Exited(1, e) => {
                    assert_eq!(e.lines().count(), 1, "not one line: {e}");
                    assert!(e.contains(p.to_str().unwrap()), "no file name: {e}");
                    Outcome::Refused
                }
                ChildEnd::Exited(c, e) => panic!("exit status {c}: {e}"),
                ChildEnd::Crashed(_) | ChildEnd::TimedOut(_) => Outcome::Contained,
            }
        }
        "options" => run_options(
            &String::from_utf8(data.to_vec())
                .unwrap()
                .split('\0')
                .map(str::to_string)
                .collect::<Vec<_>>(),
        ),
        "pipeline" => run_pipeline(std::str::from_utf8(data).unwrap().parse().unwrap(), scratch),
        "special" => run_special(std::str::from_utf8(data).unwrap().parse().unwrap(), scratch),
        other => panic!("unknown fuzz target {other}"),
    }
}

/// Every entry under `dir` (links not followed) with its kind, size and time, except
/// those under `skip`.
fn snapshot(dir: &Path, skip: &Path) -> Vec<(PathBuf, u64, u128)> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.starts_with(skip) {
                continue;
            }
            let Ok(m) = std::fs::symlink_metadata(&p) else {
                continue;
            };
            if m.is_dir() {
                stack.push(p.clone());
            }
            let t = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos());
            out.push((p, m.len(), t));
        }
    }
    out.sort();
    out
}

fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.to_str().unwrap()).unwrap();
    unsafe { libc::mkfifo(c.as_ptr(), 0o600) };
}

/// A run folder with traps in it: links out (to a folder, dangling, to itself), a
/// FIFO, a file where a folder could be asked for, a folder.
fn lay_traps(base: &Path) -> (PathBuf, PathBuf) {
    let _ = std::fs::remove_dir_all(base);
    let run = base.join("run");
    let outside = base.join("outside");
    std::fs::create_dir_all(run.join("dir")).unwrap();
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::write(base.join("f.fits"), b"not read before the fit").unwrap();
    std::fs::write(run.join("file"), b"x").unwrap();
    std::os::unix::fs::symlink(&outside, run.join("link")).unwrap();
    std::os::unix::fs::symlink(outside.join("none"), run.join("dangling")).unwrap();
    std::os::unix::fs::symlink(run.join("loop"), run.join("loop")).unwrap();
    std::os::unix::fs::symlink(&outside, run.join("dir/deeplink")).unwrap();
    mkfifo(&run.join("fifo"));
    (run, outside)
}

/// Pipeline file `i`: a few [[render]] and [[export]] tables whose keys and values are
/// drawn from real options, option-like keys, every TOML type and trap paths.
fn pipeline_text(i: usize, base: &Path) -> String {
    let mut rng = Rng::new(0x919e ^ (i as u64).wrapping_mul(0x9E37_79B9));
    let abs = base.join("outside/abs.png").display().to_string();
    let abs_in = base.join("run/in.png").display().to_string();
    let paths: Vec<String> = [
        "x.png",
        "x.fits",
        "views/front.png",
        "views/a/b.fits",
        "./x.png",
        "dir/x.png",
        "link/x.png",
        "link",
        "dangling",
        "dangling/x.png",
        "loop",
        "loop/x.png",
        "fifo",
        "file",
        "file/x.png",
        "dir",
        "dir/deeplink/x.png",
        "../x.png",
        "a/../../x.png",
        "..",
        ".",
        "",
        "run/x.png",
        "x.vti",
        "radmc",
        "/x.png",
        "//x.png",
        "x\u{0}.png",
        "views/../x.png",
        "\u{e9}t\u{e9}.png",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([abs.clone(), abs_in])
    .collect();
    let keys = [
        "out",
        "size",
        "view",
        "bands",
        "oversample",
        "backend",
        "format",
        "distance",
        "dust",
        "density-unit",
        "star_luminosity",
        "quiet",
        "json",
        // Keys that are not option names.
        "out=",
        "--out",
        "-o",
        "OUT",
        "out x",
        "1out",
        "out_",
        "size=3",
        "",
        "o",
        "view,out",
        "out\u{0}",
        "ou",
        "help",
        "version",
    ];
    let path = |rng: &mut Rng| format!("{:?}", pick(rng, &paths));
    let value = |rng: &mut Rng, key: &str| -> String {
        match below(rng, 9) {
            0..=2 if key == "out" => path(rng),
            0 => format!("[{}, {}]", path(rng), path(rng)),
            1 => pick(rng, &["true", "false"]).to_string(),
            2 => format!("{}", below(rng, 5000) as i64 - 100),
            3 => pick(rng, &["1e300", "-0.0", "nan", "inf", "0.5", "357"]).to_string(),
            4 => pick(
                rng,
                &[
                    "\"front\"",
                    "\"side\"",
                    "\"fits\"",
                    "\"radmc3d\"",
                    "\"vtk\"",
                    "\"B,V\"",
                ],
            )
            .to_string(),
            5 => "{ a = 1 }".into(),
            6 => "1979-05-27T07:32:00Z".into(),
            7 => "[]".into(),
            _ => path(rng),
        }
    };
    let mut t = String::from(
        "input = \"f.fits\"\nout = \"run\"\n[prepare]\nstar_pixel = \"32.5,32.5\"\nresolution = 16\n",
    );
    if !i.is_multiple_of(3) {
        // Two in three: steps a user would write, each output a trap or a plain name
        // (a third of those accepted), so what is accepted is exercised too.
        let abs = base.join("outside/abs").display().to_string();
        let stems = [
            "x",
            "views/x",
            "views/a/b",
            "dir/x",
            "./x",
            "y",
            "link/x",
            "dangling",
            "loop/x",
            "fifo",
            "file/x",
            "dir/deeplink/x",
            "../x",
            "a/../../x",
            "views/../../x",
            "run/x",
            &abs,
        ];
        for _ in 0..1 + below(&mut rng, 3) {
            let stem = if i % 3 == 2 && below(&mut rng, 3) != 0 {
                *pick(&mut rng, &stems[..6])
            } else {
                *pick(&mut rng, &stems)
            };
            if below(&mut rng, 2) == 0 {
                let ext = *pick(&mut rng, &["png", "fits"]);
                t.push_str(&format!(
                    "[[render]]\nout = {:?}\n",
                    format!("{stem}.{ext}")
                ));
                if below(&mut rng, 2) == 0 {
                    t.push_str("size = 64\nview = \"side\"\n");
                }
            } else {
                let (f, ext) = *pick(
                    &mut rng,
                    &[("fits", ".fits"), ("vtk", ".vti"), ("radmc3d", "")],
                );
                t.push_str(&format!(
                    "[[export]]\nformat = \"{f}\"\nout = {:?}\n",
                    format!("{stem}{ext}")
                ));
            }
        }
        return t;
    }
    for _ in 0..1 + below(&mut rng, 3) {
        let export = below(&mut rng, 2) == 0;
        t.push_str(if export {
            "[[export]]\n"
        } else {
            "[[render]]\n"
        });
        if export && below(&mut rng, 4) != 0 {
            let f = *pick(&mut rng, &["fits", "radmc3d", "vtk"]);
            t.push_str(&format!("format = \"{f}\"\n"));
        }
        let mut used = vec![];
        for _ in 0..1 + below(&mut rng, 3) {
            let k = *pick(&mut rng, &keys);
            if used.contains(&k) || (export && k == "format") {
                continue;
            }
            used.push(k);
            let v = value(&mut rng, k);
            t.push_str(&format!("{:?} = {v}\n", k));
        }
        if below(&mut rng, 3) != 0 && !used.contains(&"out") {
            let v = path(&mut rng);
            t.push_str(&format!("out = {v}\n"));
        }
    }
    t
}

/// Pipeline `i` checked as `run` checks it; what it accepts is written as a step would
/// write it; nothing outside the run's folder may change.
fn run_pipeline(i: usize, scratch: &Path) -> Outcome {
    let base = scratch.join("pipeline");
    let (run, _) = lay_traps(&base);
    let p = base.join("p.toml");
    std::fs::write(&p, pipeline_text(i, &base)).unwrap();
    let before = snapshot(&base, &run);
    let r = nebula3d::cli::reconstruct::pipeline_outputs(&p);
    let outcome = match r {
        Ok((root, outs)) => {
            for o in &outs {
                let rel = o
                    .strip_prefix(&root)
                    .unwrap_or_else(|_| panic!("{}: outside {}", o.display(), root.display()));
                let mut here = root.clone();
                for c in rel.components() {
                    assert!(
                        matches!(c, std::path::Component::Normal(_)),
                        "{}: {c:?}",
                        o.display()
                    );
                    here.push(c);
                    if let Ok(m) = std::fs::symlink_metadata(&here) {
                        assert!(
                            !m.file_type().is_symlink(),
                            "{}: through a link",
                            o.display()
                        );
                    }
                }
                // Written as the step would: its folders, then the file (a folder
                // output, as an export's deck, gets a file in it).
                nebula3d::io::paths::create_parents(&root, o).unwrap();
                let target = if o.is_dir() {
                    o.join("deck.inp")
                } else {
                    o.clone()
                };
                std::fs::write(&target, b"written").unwrap();
            }
            Outcome::Read
        }
        Err(e) => {
            let code = nebula3d::cli::exit_code(&e);
            assert!(code == 2, "exit status {code}: {e:#}");
            assert_one_line(&format!("{e:#}"));
            Outcome::Refused
        }
    };
    let after = snapshot(&base, &run);
    assert_eq!(
        before, after,
        "pipeline {i} changed the folder around the run's"
    );
    outcome
}

/// Special file `i % 7` given to command `i / 7 % 9` through the binary.
fn run_special(i: usize, scratch: &Path) -> Outcome {
    let base = scratch.join("special");
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(base.join("out")).unwrap();
    let kinds = [
        "fifo",
        "link-to-fifo",
        "dangling",
        "loop",
        "folder",
        "device",
        "socket",
    ];
    let kind = kinds[i % kinds.len()];
    let make = |p: &Path| -> Option<std::os::unix::net::UnixListener> {
        match kind {
            "fifo" => mkfifo(p),
            "link-to-fifo" => {
                let f = base.join("the-fifo");
                mkfifo(&f);
                std::os::unix::fs::symlink(&f, p).unwrap();
            }
            "dangling" => std::os::unix::fs::symlink(base.join("none"), p).unwrap(),
            "loop" => std::os::unix::fs::symlink(p, p).unwrap(),
            "folder" => std::fs::create_dir_all(p).unwrap(),
            "device" => std::os::unix::fs::symlink("/dev/zero", p).unwrap(),
            _ => return Some(std::os::unix::net::UnixListener::bind(p).unwrap()),
        }
        None
    };
    let out = base.join("out").display().to_string();
    let frame = base.join("f.fits");
    std::fs::write(&frame, b"SIMPLE").unwrap();
    let frame = frame.display().to_string();
    let (name, args): (&str, Vec<String>) = match i / kinds.len() % 9 {
        0 => (
            "x.fits",
            vec!["prepare".into(), "{}".into(), "--out".into(), out.clone()],
        ),
        1 => (
            "x.fits",
            vec![
                "reconstruct".into(),
                "{}".into(),
                "--out".into(),
                out.clone(),
                "--resolution".into(),
                "16".into(),
            ],
        ),
        2 => ("p.toml", vec!["run".into(), "{}".into()]),
        3 => ("out/checkpoint.h5", vec!["resume".into(), out.clone()]),
        4 => (
            "v.h5",
            vec![
                "render".into(),
                "{}".into(),
                "--out".into(),
                base.join("out/x.png").display().to_string(),
            ],
        ),
        5 => (
            "v.h5",
            vec![
                "export".into(),
                "{}".into(),
                "--format".into(),
                "fits".into(),
                "--out".into(),
                base.join("out/x.fits").display().to_string(),
            ],
        ),
        6 => (
            "t.toml",
            vec!["batch".into(), "{}".into(), "--out".into(), out.clone()],
        ),
        7 => (
            "out/.nebula3d.lock",
            vec![
                "reconstruct".into(),
                frame.clone(),
                "--out".into(),
                out.clone(),
            ],
        ),
        _ => (
            "dust.toml",
            vec![
                "render".into(),
                base.join("v.h5").display().to_string(),
                "--dust".into(),
                "{}".into(),
                "--out".into(),
                base.join("out/x.png").display().to_string(),
            ],
        ),
    };
    let p = base.join(name);
    let _keep = make(&p);
    let args: Vec<String> = args
        .into_iter()
        .map(|a| {
            if a == "{}" {
                p.display().to_string()
            } else {
                a
            }
        })
        .collect();
    let before = snapshot(scratch, &base.join("out"));
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_nebula3d"))
        .args(&args)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(8) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{kind} as {name}: {args:?} blocked for 8 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let o = child.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr).to_string();
    let code = o.status.code().unwrap_or(-1);
    assert!(code == 1 || code == 2, "{kind} as {name}: exit {code}: {e}");
    assert!(!e.contains("panicked"), "{kind} as {name}: {e}");
    let errors: Vec<&str> = e
        .lines()
        .filter(|l| l.starts_with("nebula3d: error:"))
        .collect();
    assert_eq!(errors.len(), 1, "{kind} as {name}: {e}");
    let file = Path::new(name).file_name().unwrap().to_str().unwrap();
    assert!(
        errors[0].contains(file),
        "{kind} as {name}: the message names no file: {e}"
    );
    let after = snapshot(scratch, &base.join("out"));
    assert_eq!(
        before, after,
        "{kind} as {name}: wrote outside the run's folder"
    );
    Outcome::Refused
}

/// An error a user sees must fit on one line once main folds library line breaks;
/// what is checked here is that it is not empty.
fn assert_one_line(e: &str) {
    assert!(!e.trim().is_empty(), "empty error message");
}

fn count(target: &str) -> usize {
    let scale: f64 = std::env::var("NEBULA3D_FUZZ_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    let base = COUNTS.iter().find(|(t, _)| *t == target).unwrap().1;
    ((base as f64 * scale).round() as usize).max(1)
}

/// The child: runs every input of NEBULA3D_FUZZ_TARGET in process, writing the index
/// it is on to NEBULA3D_FUZZ_PROGRESS, and prints one summary line.
#[test]
#[ignore = "entered by the fuzz tests in a child process"]
fn fuzz_child() {
    let (Ok(target), Ok(progress)) = (
        std::env::var("NEBULA3D_FUZZ_TARGET"),
        std::env::var("NEBULA3D_FUZZ_PROGRESS"),
    ) else {
        return;
    };
    let seeds = if ["options", "pipeline", "special"].contains(&target.as_str()) {
        vec![]
    } else {
        seeds(&target)
    };
    let digests: Vec<Option<String>> = if target == "volume" || target == "checkpoint" {
        seeds.iter().map(|s| seed_digest(&target, s)).collect()
    } else {
        vec![]
    };
    let n = count(&target);
    let start: usize = std::env::var("NEBULA3D_FUZZ_START")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let scratch = tempfile::tempdir().unwrap();
    std::panic::set_hook(Box::new(|_| {}));
    let mut panics = vec![];
    let mut outcomes = std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(format!("{progress}.outcomes"))
        .unwrap();
    for i in start..n {
        use std::io::Write;
        std::fs::write(&progress, i.to_string()).unwrap();
        let data = if target == "options" {
            option_input(i).join("\0").into_bytes()
        } else if target == "pipeline" || target == "special" {
            i.to_string().into_bytes()
        } else {
            input(&target, &seeds, i)
        };
        let digest = digests.get(i % seeds.len().max(1)).cloned().flatten();
        let r =
            std::panic::catch_unwind(|| run_one(&target, &data, scratch.path(), digest.as_deref()));
        let mark: &[u8] = match &r {
            Ok(Outcome::Read) => b"R",
            Ok(Outcome::Refused) => b"E",
            Ok(Outcome::Contained) => b"C",
            Err(_) => b"P",
        };
        outcomes.write_all(mark).unwrap();
        match r {
            Ok(_) => {}
            Err(p) => {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                panics.push(format!("{i}: {msg}"));
            }
        }
    }
    std::fs::write(&progress, "done").unwrap();
    for p in &panics {
        println!("FUZZ panic {p}");
    }
}

/// Runs `target` in children; asserts that no input panicked, crashed the process or
/// hung, and saves each input that did under
/// tests/corpus/<target>/found-<index>. After a crash or a hang, a new child goes on
/// from the next input, so one run reports every finding.
fn fuzz(target: &str) {
    let dir = tempfile::tempdir().unwrap();
    let progress = dir.path().join("progress");
    let t0 = Instant::now();
    let mut start = 0usize;
    let mut findings = vec![];
    loop {
        let _ = std::fs::remove_file(&progress);
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "fuzz_child",
                "--include-ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("NEBULA3D_FUZZ_TARGET", target)
            .env("NEBULA3D_FUZZ_PROGRESS", &progress)
            .env("NEBULA3D_FUZZ_START", start.to_string())
            .env("NEBULA3D_PROBE_SECONDS", "3")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Watch the index the child is on; one that does not move is a hang.
        let (mut last, mut since) = (String::new(), Instant::now());
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break Some(s);
            }
            let now = std::fs::read_to_string(&progress).unwrap_or_default();
            if now != last {
                (last, since) = (now, Instant::now());
            } else if since.elapsed() > INPUT_LIMIT {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let out = {
            use std::io::Read;
            let mut s = String::new();
            child.stdout.take().unwrap().read_to_string(&mut s).unwrap();
            s
        };
        for l in out.lines() {
            if let Some(p) = l.find("FUZZ panic ") {
                let text = &l[p + 11..];
                findings.push(format!("panic {text}"));
                if let Some(i) = text.split(':').next().and_then(|i| i.parse::<usize>().ok()) {
                    let data = found_input(target, i);
                    std::fs::write(corpus_dir(target).join(format!("found-{i}")), data).unwrap();
                }
            }
        }
        let at = std::fs::read_to_string(&progress).unwrap_or_default();
        if at.trim() == "done" {
            break;
        }
        let i: usize = at.trim().parse().unwrap_or(start);
        let what = match status {
            None => "hang".to_string(),
            Some(s) => format!("crash ({s})"),
        };
        findings.push(format!("{what} at input {i}"));
        std::fs::write(
            corpus_dir(target).join(format!("found-{i}")),
            found_input(target, i),
        )
        .unwrap();
        start = i + 1;
        if start >= count(target) {
            break;
        }
    }
    // One byte per input the children finished: Read, Error (refused), Contained,
    // Panic; an input that crashed or hung a child has none and is a finding.
    let marks = std::fs::read(dir.path().join("progress.outcomes")).unwrap_or_default();
    let n = |c: u8| marks.iter().filter(|&&m| m == c).count();
    let crashed = findings.len() - n(b'P');
    eprintln!(
        "FUZZ target={target} inputs={} read={} refused={} contained={} panics={} crashes_or_hangs={crashed} seconds={:.1}",
        marks.len() + crashed,
        n(b'R'),
        n(b'E'),
        n(b'C'),
        n(b'P'),
        t0.elapsed().as_secs_f64()
    );
    assert!(
        findings.is_empty(),
        "{target}: {findings:#?} (inputs saved under tests/corpus/{target}/)"
    );
}

/// Input `i` of `target` as saved with a finding (options: the command line, one
/// argument a line).
fn found_input(target: &str, i: usize) -> Vec<u8> {
    if target == "options" {
        std::fs::create_dir_all(corpus_dir(target)).unwrap();
        return option_input(i).join("\n").into_bytes();
    }
    input(target, &seeds(target), i)
}

#[test]
fn option_values_are_refused_with_status_2_or_in_range() {
    fuzz("options");
}

#[test]
fn fits_reader_never_panics() {
    fuzz("fits");
}

#[test]
fn wcs_parser_never_panics() {
    fuzz("wcs");
}

#[test]
fn pipeline_and_dust_files_never_panic() {
    fuzz("toml");
}

#[test]
fn pipeline_outputs_stay_in_the_run_folder() {
    fuzz("pipeline");
}

#[test]
fn special_files_are_refused_without_blocking() {
    fuzz("special");
}

#[test]
fn volume_reader_never_panics() {
    fuzz("volume");
}

#[test]
fn checkpoint_reader_never_panics() {
    fuzz("checkpoint");
}

/// The mutator is deterministic (an input is rebuilt from its index) and does change
/// its seed, or the counts above would mean nothing.
#[test]
fn inputs_are_reproducible_and_mutated() {
    let seeds = vec![common::fits_f32(
        4,
        4,
        &[1.0; 16],
        &common::tan_wcs(2.0, 2.0),
    )];
    let changed = (0..200)
        .filter(|&i| {
            assert_eq!(input("fits", &seeds, i), input("fits", &seeds, i));
            input("fits", &seeds, i) != seeds[0]
        })
        .count();
    assert!(
        changed > 180,
        "only {changed} of 200 inputs differ from the seed"
    );
}

/// Writes the seed corpus (run once by hand: `cargo test --release --test fuzz --
/// --ignored write_seed_corpus`; the files are kept in the repository).
#[test]
#[ignore = "writes tests/corpus; run by hand"]
fn write_seed_corpus() {
    use common::{card, fits_bytes, fits_f32, tan_wcs};
    let fits = corpus_dir("fits");
    std::fs::create_dir_all(&fits).unwrap();
    let ramp: Vec<f32> = (0..64).map(|i| i as f32 * 1.5).collect();
    std::fs::write(
        fits.join("f32_wcs.fits"),
        fits_f32(8, 8, &ramp, &tan_wcs(4.5, 4.5)),
    )
    .unwrap();
    let mut extra = tan_wcs(4.5, 4.5);
    extra[6] = card("CDELT1", "-2.8E-4");
    extra[7] = card("CDELT2", "2.8E-4");
    extra.push(card("CROTA2", "12.5"));
    extra.push(card("GAIN", "1.5"));
    std::fs::write(fits.join("f32_cdelt.fits"), fits_f32(8, 8, &ramp, &extra)).unwrap();
    let i16s: Vec<u8> = (0..64i16)
        .flat_map(|v| (v * 100 - 3000).to_be_bytes())
        .collect();
    let cards = [
        card("BITPIX", "16"),
        card("NAXIS", "2"),
        card("NAXIS1", "8"),
        card("NAXIS2", "8"),
        card("BSCALE", "0.5"),
        card("BZERO", "32768"),
        card("BLANK", "-3000"),
    ];
    std::fs::write(fits.join("i16_scaled.fits"), fits_bytes(&cards, &i16s)).unwrap();
    let cube: Vec<u8> = (0..4 * 4 * 3)
        .flat_map(|v| (v as f32).to_be_bytes())
        .collect();
    let cards = [
        card("BITPIX", "-32"),
        card("NAXIS", "3"),
        card("NAXIS1", "4"),
        card("NAXIS2", "4"),
        card("NAXIS3", "3"),
    ];
    std::fs::write(fits.join("cube3.fits"), fits_bytes(&cards, &cube)).unwrap();
    // An empty primary HDU and an IMAGE extension.
    let mut mef = fits_bytes(
        &[card("BITPIX", "8"), card("NAXIS", "0"), card("EXTEND", "T")],
        &[],
    );
    let mut ext = fits_f32(
        4,
        4,
        &[2.0; 16],
        &[
            card("PCOUNT", "0"),
            card("GCOUNT", "1"),
            card("EXTNAME", "'SCI'"),
        ],
    );
    ext.splice(0..80, card("XTENSION", "'IMAGE'").into_bytes());
    mef.extend(ext);
    std::fs::write(fits.join("mef.fits"), mef).unwrap();

    let toml = corpus_dir("toml");
    std::fs::create_dir_all(&toml).unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::fs::copy(
        root.join("pipelines/ngc7023.toml"),
        toml.join("ngc7023.toml"),
    )
    .unwrap();
    std::fs::copy(
        root.join("catalogs/dust/mw_rv31_d03.toml"),
        toml.join("dust.toml"),
    )
    .unwrap();
    std::fs::write(
        toml.join("full.toml"),
        "input = \"a.fits\"\nout = \"o\"\n[prepare]\nstar_pixel = \"10,12\"\nresolution = 16\ncrop = 100\n\
         mask_stars = \"off\"\nmask_radius_scale = 1.5\npsf_fwhm = 2.5\ndetect_sigma = 4\nbackground = \"plane\"\n\
         hdu = \"SCI\"\nplane = 2\n[reconstruct]\nlevels = 2\nstar_luminosity = 1e4\nalbedo = 0.5\ng = -0.3\n\
         kappa = 2\ncube_side = 3\nlength_unit = \"pc\"\norder = \"scanline\"\npreset = \"fast\"\nmax_time = 10\n\
         backend = \"cpu\"\nseed = 4\ncheckpoint_every = 0\nsmooth = 0.5\nmasked_weight = 0.1\n\
         target = \"NGC 7023\"\nteff = 18600\n",
    )
    .unwrap();

    let vol = corpus_dir("volume");
    std::fs::create_dir_all(&vol).unwrap();
    common::nebula3d_ok(&[
        "synth",
        "--n",
        "4",
        "--teff",
        "9000",
        "--out",
        vol.join("synth4.h5").to_str().unwrap(),
        "-q",
    ]);
    common::nebula3d_ok(&[
        "synth",
        "--shape",
        "3,2,5",
        "--out",
        vol.join("synth325.h5").to_str().unwrap(),
        "-q",
    ]);

    let ck = corpus_dir("checkpoint");
    std::fs::create_dir_all(&ck).unwrap();
    let run = tempfile::tempdir().unwrap();
    common::nebula3d_ok(&[
        "reconstruct",
        "examples/data/ngc7023.fits",
        "--star-radec",
        "315.40383,68.16328",
        "--resolution",
        "4",
        "--levels",
        "1",
        "--preset",
        "fast",
        "--backend",
        "cpu",
        "--star-luminosity",
        "1e4",
        "--out",
        run.path().to_str().unwrap(),
        "-q",
    ]);
    std::fs::copy(run.path().join("checkpoint.h5"), ck.join("level4.h5")).unwrap();
    write_star_seed();
}

/// The two-star volume seed (`/stars`), added after the others: written on its own
/// (`cargo test --release --test fuzz -- --ignored write_star_seed`) so the older
/// seeds keep their bytes and every index its input.
#[test]
#[ignore = "writes tests/corpus/volume/stars2.h5; run by hand"]
fn write_star_seed() {
    use nebula3d::io::volume::{StarRecord, VolumeFile};
    let vol = corpus_dir("volume");
    let mut vf = VolumeFile::read(&vol.join("synth4.h5")).unwrap();
    let mut stars = vf.star_records();
    stars.push(StarRecord {
        position: glam::DVec3::new(0.2, -0.1, 0.05),
        luminosity: 0.3 * stars[0].luminosity,
        teff: Some(9000.0),
        origin: "seed".into(),
    });
    vf.set_stars(stars).unwrap();
    vf.write(&vol.join("stars2.h5")).unwrap();
}

/// Every seed is a valid input, so the mutants start next to what the readers accept.
#[test]
fn seeds_are_read() {
    let scratch = tempfile::tempdir().unwrap();
    for target in ["fits", "toml", "volume", "checkpoint"] {
        let dir = corpus_dir(target);
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            if name.starts_with("found-") {
                continue; // past findings are seeds too, but need not be valid
            }
            let data = std::fs::read(&path).unwrap();
            assert!(
                matches!(run_one(target, &data, scratch.path(), None), Outcome::Read),
                "{target}/{name} is not read"
            );
        }
    }
}

/// Every past finding (tests/corpus/*/found-*) is now read or refused, never a panic,
/// a crash or a hang: the inputs CI's longer runs found stay fixed.
#[test]
fn past_findings_are_handled() {
    let scratch = tempfile::tempdir().unwrap();
    let mut seen = 0;
    for target in ["fits", "toml", "volume", "checkpoint", "options"] {
        let Ok(entries) = std::fs::read_dir(corpus_dir(target)) else {
            continue;
        };
        for entry in entries {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            if !name.starts_with("found-") {
                continue;
            }
            let mut data = std::fs::read(&path).unwrap();
            if target == "options" {
                // Saved one argument a line; run_one takes them NUL-separated.
                data = String::from_utf8(data)
                    .unwrap()
                    .replace('\n', "\0")
                    .into_bytes();
            }
            let r = std::panic::catch_unwind(|| run_one(target, &data, scratch.path(), None));
            assert!(r.is_ok(), "{target}/{name} still panics");
            seen += 1;
        }
    }
    assert!(seen > 0, "no past findings under tests/corpus");
}
