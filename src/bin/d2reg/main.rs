//! The `d2reg` command line: `info`, `register`, `demo`, `funnel`, `cameras`, `fit`, `eval`,
//! `multiway`, `batch`.

mod cameras;
mod demo;
mod eval;
mod fit;
mod fit_initial;
mod funnel;
mod info;
mod multiway;
mod register;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// GPU-accelerated registration of point clouds in the squared distance field.
#[derive(Parser)]
#[command(name = "d2reg", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print a point cloud file's format, point count, fields, bounds, spacing and normals.
    Info(info::InfoArgs),
    /// Register SOURCE to TARGET and print T_target_source.
    #[command(allow_negative_numbers = true)]
    Register(register::RegisterArgs),
    /// Register a built-in partial, noisy scan of a curved surface with each metric (no files).
    #[command(allow_negative_numbers = true)]
    Demo(demo::DemoArgs),
    /// Convergence funnel: register from a grid or random set of starts around a known truth.
    #[command(allow_negative_numbers = true)]
    Funnel(funnel::FunnelArgs),
    /// Relative poses of depth cameras that watch one moving object: simulate, estimate, table.
    Cameras(cameras::CamerasArgs),
    /// Fit a B-spline curve or surface to a point cloud in the squared distance (optionally
    /// enclosing the data and keeping out of obstacles).
    Fit(fit::FitArgs),
    /// Benchmarks with ground truth: `eval 3dmatch DIR` runs global registration over the
    /// 3DMatch / 3DLoMatch pair lists.
    Eval(eval::EvalArgs),
    /// Register many scans into one map: pairwise registrations, cycle checks and a robust pose
    /// graph; poses as JSON or a .log trajectory, a merged cloud.
    Multiway(multiway::MultiwayArgs),
    /// Register one shard of a pairs file (`multiway --pairs-out`) into an edges file, for job
    /// arrays; `multiway --edges` assembles them.
    Batch(multiway::BatchArgs),
}

/// `p` made absolute and free of `.`, `..` and links as far as it exists: the file itself, or
/// (for a file still to be written) its directory joined with its name.
fn resolved(p: &Path) -> PathBuf {
    if let Ok(c) = p.canonicalize() {
        return c;
    }
    match (parent_dir(p).canonicalize(), p.file_name()) {
        (Ok(d), Some(name)) => d.join(name),
        _ => p.to_path_buf(),
    }
}

/// Whether `a` and `b` both exist and are one file (the same device and inode: hard links, bind
/// mounts), which comparing resolved paths does not see. Outputs are written through a
/// temporary file and a rename, which leaves another link's contents alone, but an output
/// that is an input is refused all the same.
fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (std::fs::metadata(a), std::fs::metadata(b)) {
            (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    {
        let _ = (a, b);
        false
    }
}

/// The directory `p` lies in (`.` for a bare file name).
fn parent_dir(p: &Path) -> &Path {
    match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// Checks, before any work, the files a command will write (`outputs`, each with the flag that
/// named it): none may be one of the `inputs` or another output, and each must be a file in an
/// existing directory. Nothing the user gave is overwritten, and a bad path fails at once
/// rather than after the registration.
pub(crate) fn check_outputs(
    outputs: &[(&str, &Path)],
    inputs: &[&Path],
) -> Result<(), d2reg::Error> {
    let bad = |msg: String| Err(d2reg::Error::InvalidInput(msg));
    for (i, &(flag, out)) in outputs.iter().enumerate() {
        let r = resolved(out);
        if inputs
            .iter()
            .any(|input| resolved(input) == r || same_file(input, out))
        {
            return bad(format!(
                "{flag} {} is an input file; refusing to overwrite it",
                out.display()
            ));
        }
        if let Some(&(other, _)) = outputs[..i]
            .iter()
            .find(|(_, o)| resolved(o) == r || same_file(o, out))
        {
            return bad(format!(
                "{other} and {flag} both name {}; each needs a file of its own",
                out.display()
            ));
        }
        if out.is_dir() {
            return bad(format!("{flag} {} is a directory", out.display()));
        }
        let dir = parent_dir(out);
        if !dir.is_dir() {
            return bad(format!(
                "{flag} {}: directory {} does not exist",
                out.display(),
                dir.display()
            ));
        }
    }
    Ok(())
}

/// `--threads` as a bound: clamped to the CPUs this process may run on, with a warning. The
/// stages are compute-bound, so more threads than CPUs only add scheduling and per-thread
/// set-up (1000 threads on two CPUs made a LiDAR registration 90 times slower). The library
/// starts as many threads as it is asked for; the command line clamps.
pub(crate) fn clamp_threads(threads: Option<usize>) -> Result<Option<usize>, d2reg::Error> {
    let Some(asked) = threads else {
        return Ok(None);
    };
    if asked == 0 {
        return Err(d2reg::Error::InvalidInput(
            "--threads must be at least 1, got 0".into(),
        ));
    }
    let cpus = std::thread::available_parallelism().map_or(asked, |c| c.get());
    if asked > cpus {
        log::warn!("--threads {asked}: {cpus} CPUs available, using {cpus}");
        return Ok(Some(cpus));
    }
    Ok(Some(asked))
}

/// A unit enum's name as the JSON spells it (`no_decrease`, `fpfh_ransac`), so that the text
/// output and the JSON use the same words.
pub(crate) fn label<T: serde::Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        Ok(other) => other.to_string(),
        Err(e) => e.to_string(),
    }
}

/// The lower-case extension of `p`, if any.
pub(crate) fn extension(p: &Path) -> Option<String> {
    p.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}

/// On a machine without a desktop session (no `XDG_RUNTIME_DIR`), Mesa's implicit Vulkan layer
/// `VK_LAYER_MESA_device_select` tries to reach a Wayland compositor when the GPU context is
/// made, and libwayland prints "error: XDG_RUNTIME_DIR is invalid or not set in the
/// environment." twice: harmless, but it reads like a failure of d2reg. The layer only orders
/// the devices for applications that take the first one; d2reg picks its adapter itself, so
/// the CLI turns the layer off there with its documented switch (`NODEVICE_SELECT=1`), before
/// any thread starts. A desktop session, or a user who set either variable, is left alone.
fn quiet_mesa_device_select() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none()
        && std::env::var_os("NODEVICE_SELECT").is_none()
    {
        // Sound here: `main` has not started any thread yet.
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

fn main() -> ExitCode {
    quiet_mesa_device_select();
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Info(args) => info::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Register(args) => register::run(&args),
        Command::Demo(args) => demo::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Funnel(args) => funnel::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Cameras(args) => cameras::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Fit(args) => fit::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Eval(args) => eval::run(&args).map(|()| ExitCode::SUCCESS),
        Command::Multiway(args) => multiway::run(&args),
        Command::Batch(args) => multiway::run_batch(&args),
    };
    // The backends are gone; destroy the shared GPU device before the process exits rather
    // than leave it to the driver's exit handlers.
    d2reg::gpu::GpuContext::release_shared();
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
