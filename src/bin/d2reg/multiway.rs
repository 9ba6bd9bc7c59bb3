//! `d2reg multiway SCANS...` and `d2reg batch PAIRS.jsonl`.
//!
//! The pairwise stage can leave the process: `multiway --pairs-out PAIRS.jsonl` writes the
//! pairs it would register (one JSON object per line, with both scans' paths), `batch` registers
//! every N-th of them (`--shard K/N`, so a job array of N tasks covers them all) into an edges
//! file, and `multiway --edges EDGES*.jsonl` assembles edges from any number of such files.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use d2reg::multiway::{self, EdgeFate, Loops, Multiway, MultiwayOptions, PairEdge};
use d2reg::{io, se3, BackendChoice, Error, Metric, PointCloud};

/// Arguments of `d2reg multiway`.
#[derive(clap::Args)]
pub struct MultiwayArgs {
    /// The scans, in order (consecutive scans give the odometry edges).
    pub scans: Vec<PathBuf>,
    /// A text file naming the scans instead, one path per line (relative to the file's
    /// directory; blank lines and `#` comments skipped).
    #[arg(long, conflicts_with = "scans")]
    pub manifest: Option<PathBuf>,
    /// T_world_scan of every scan to start from: a JSON array of 4x4 matrices, or a `.log`
    /// trajectory (an `i i n` line, then the 4x4 rows, per scan). Without it every pair is
    /// registered by the global search.
    #[arg(long)]
    pub initial_poses: Option<PathBuf>,
    /// Loop pairs: all, overlap (bounding boxes under the initial poses) or none.
    #[arg(long, default_value = "all")]
    pub loops: Loops,
    /// Downsample every scan to this voxel first.
    #[arg(long)]
    pub voxel: Option<f64>,
    /// Keep an edge whose registration converged with at least this fitness.
    #[arg(long, default_value_t = 0.3)]
    pub min_fitness: f64,
    /// Refinement rounds (kept edges registered again from the graph's poses).
    #[arg(long, default_value_t = 1)]
    pub refine: usize,
    /// Error metric of the pairwise registrations.
    #[arg(long, default_value = "quadric")]
    pub metric: Metric,
    /// Backend: auto, cpu or gpu.
    #[arg(long, default_value = "auto")]
    pub backend: BackendChoice,
    /// CPU threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Seed of the global searches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Skip the pairwise stage: assemble the edges of these `d2reg batch` files.
    #[arg(long, num_args = 1..)]
    pub edges: Vec<PathBuf>,
    /// Write the pairs to register as JSON lines for `d2reg batch`, and stop.
    #[arg(long)]
    pub pairs_out: Option<PathBuf>,
    /// Write the result (poses, components, left-out scans, every edge and its fate) as JSON
    /// (`-`: standard output).
    #[arg(long)]
    pub json: Option<String>,
    /// Write the poses as a `.log` trajectory.
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Write every scan moved by its pose into one cloud (.ply or .pcd), downsampled to
    /// `--merge-voxel` (default: `--voxel`, if given).
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Voxel of the merged cloud.
    #[arg(long)]
    pub merge_voxel: Option<f64>,
}

/// Arguments of `d2reg batch`.
#[derive(clap::Args)]
pub struct BatchArgs {
    /// The pairs (`d2reg multiway --pairs-out`).
    pub pairs: PathBuf,
    /// Register the pairs of shard K of N: the lines whose index mod N is K − 1.
    #[arg(long, default_value = "1/1")]
    pub shard: String,
    /// Where to write the edges (JSON lines).
    #[arg(long)]
    pub out: PathBuf,
    /// CPU threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

fn scans_of(args: &MultiwayArgs) -> Result<Vec<PathBuf>, Error> {
    let paths = match &args.manifest {
        None => args.scans.clone(),
        Some(m) => {
            let text = std::fs::read_to_string(m)
                .map_err(|e| Error::InvalidInput(format!("--manifest {}: {e}", m.display())))?;
            let dir = crate::parent_dir(m).to_path_buf();
            let mut out = Vec::new();
            for (n, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() || line.starts_with('#') {
                    continue;
                }
                let p = dir.join(line);
                if !p.is_file() {
                    return Err(Error::InvalidInput(format!(
                        "--manifest {} line {}: {} does not exist",
                        m.display(),
                        n + 1,
                        p.display()
                    )));
                }
                out.push(p);
            }
            out
        }
    };
    if paths.len() < 2 {
        return Err(Error::InvalidInput(format!(
            "multiway needs at least 2 scans, got {}",
            paths.len()
        )));
    }
    for (a, pa) in paths.iter().enumerate() {
        if let Some(b) = paths[..a]
            .iter()
            .position(|pb| crate::resolved(pb) == crate::resolved(pa))
        {
            return Err(Error::InvalidInput(format!(
                "scans {b} and {a} are the same file ({}); each scan once",
                pa.display()
            )));
        }
    }
    Ok(paths)
}

fn read_poses(path: &Path, n: usize) -> Result<Vec<nalgebra::Isometry3<f64>>, Error> {
    let poses = if crate::extension(path).as_deref() == Some("log") {
        let entries = d2reg::eval::gtlog::read_gt_log(path)?;
        let mut poses = vec![None; n];
        for e in entries {
            if e.i >= n {
                return Err(Error::InvalidInput(format!(
                    "--initial-poses {}: scan {} of {n}",
                    path.display(),
                    e.i
                )));
            }
            poses[e.i] = Some(e.transform);
        }
        poses
            .into_iter()
            .enumerate()
            .map(|(k, p)| {
                p.ok_or_else(|| {
                    Error::InvalidInput(format!(
                        "--initial-poses {}: no pose for scan {k}",
                        path.display()
                    ))
                })
            })
            .collect::<Result<Vec<_>, Error>>()?
    } else {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::InvalidInput(format!("--initial-poses {}: {e}", path.display())))?;
        let m: Vec<[[f64; 4]; 4]> = serde_json::from_str(&text).map_err(|e| {
            Error::InvalidInput(format!(
                "--initial-poses {}: not a JSON array of 4x4 matrices: {e}",
                path.display()
            ))
        })?;
        m.iter()
            .enumerate()
            .map(|(k, m)| {
                se3::from_matrix(m, 1e-4)
                    .map_err(|e| e.context(format!("--initial-poses {} [{k}]", path.display())))
            })
            .collect::<Result<Vec<_>, Error>>()?
    };
    if poses.len() != n {
        return Err(Error::InvalidInput(format!(
            "--initial-poses {}: {} poses for {n} scans",
            path.display(),
            poses.len()
        )));
    }
    Ok(poses)
}

fn options(args: &MultiwayArgs, threads: Option<usize>) -> MultiwayOptions {
    let mut o = MultiwayOptions::default();
    o.loops = args.loops;
    o.preparation.voxel = args.voxel;
    o.min_fitness = args.min_fitness;
    o.refine = args.refine;
    o.seed = args.seed;
    o.registration.metric = args.metric;
    o.registration.backend = args.backend;
    o.registration.threads = threads;
    o
}

fn load(paths: &[PathBuf]) -> Result<Vec<PointCloud>, Error> {
    paths.iter().map(|p| Ok(io::read(p)?.cloud)).collect()
}

fn read_edges(files: &[PathBuf]) -> Result<Vec<PairEdge>, Error> {
    let mut out = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f)
            .map_err(|e| Error::InvalidInput(format!("--edges {}: {e}", f.display())))?;
        for (n, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            out.push(serde_json::from_str(line).map_err(|e| {
                Error::InvalidInput(format!("--edges {} line {}: {e}", f.display(), n + 1))
            })?);
        }
    }
    // Shards finish in any order: the pairs' order makes the result independent of it.
    out.sort_by_key(|e: &PairEdge| (e.j - e.i != 1, e.i, e.j));
    Ok(out)
}

pub fn run(args: &MultiwayArgs) -> Result<ExitCode, Error> {
    let threads = crate::clamp_threads(args.threads)?;
    let paths = scans_of(args)?;
    let mut outputs: Vec<(&str, &Path)> = Vec::new();
    if let Some(j) = args.json.as_deref().filter(|j| *j != "-") {
        outputs.push(("--json", Path::new(j)));
    }
    for (flag, p) in [
        ("--log", &args.log),
        ("--output", &args.output),
        ("--pairs-out", &args.pairs_out),
    ] {
        if let Some(p) = p {
            outputs.push((flag, p.as_path()));
        }
    }
    let inputs: Vec<&Path> = paths.iter().map(|p| p.as_path()).collect();
    crate::check_outputs(&outputs, &inputs)?;
    let mut opts = options(args, threads);
    if let Some(p) = &args.initial_poses {
        opts.initial_poses = Some(read_poses(p, paths.len())?);
    }
    let pool = d2reg::cpu::backend::thread_pool(threads)?;
    let work = || -> Result<Option<Multiway>, Error> {
        if let Some(out) = &args.pairs_out {
            let scans = load(&paths)?;
            let absolute: Vec<PathBuf> = paths.iter().map(|p| crate::resolved(p)).collect();
            let mut text = String::new();
            for job in multiway::jobs(&absolute, &scans, &opts)? {
                text +=
                    &serde_json::to_string(&job).map_err(|e| Error::InvalidInput(e.to_string()))?;
                text.push('\n');
            }
            io::write_file_atomic(out, text.as_bytes())?;
            eprintln!("wrote {} pairs to {}", text.lines().count(), out.display());
            return Ok(None);
        }
        if !args.edges.is_empty() {
            let edges = read_edges(&args.edges)?;
            return multiway::solve(paths.len(), edges, &opts).map(Some);
        }
        let scans = load(&paths)?;
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} pairs [{elapsed} / ~{eta}]",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let progress = |done: usize, all: usize| {
            bar.set_length(all as u64);
            bar.set_position(done as u64);
        };
        let m = multiway::register_scans(&scans, &opts, &progress)?;
        bar.finish_and_clear();
        Ok(Some(m))
    };
    let result = match &pool {
        Some(p) => p.install(work)?,
        None => work()?,
    };
    let Some(m) = result else {
        return Ok(ExitCode::SUCCESS);
    };
    report(&m, &paths);
    write_outputs(args, &m, &paths)?;
    Ok(ExitCode::SUCCESS)
}

fn report(m: &Multiway, paths: &[PathBuf]) {
    let count = |f: EdgeFate| m.edges.iter().filter(|e| e.fate == f).count();
    eprintln!(
        "{} pairs: {} kept, {} below the fitness threshold, {} rejected by cycles, {} switched \
         off by the line process, {} loop closures in no cycle left unverified (tau {:.4})",
        m.edges.len(),
        count(EdgeFate::Kept),
        count(EdgeFate::LowFitness),
        count(EdgeFate::Cycle),
        count(EdgeFate::LineProcess),
        count(EdgeFate::Unverified),
        m.tau
    );
    for (c, comp) in m.components.iter().enumerate() {
        eprintln!("component {c}: {} scans {:?}", comp.len(), comp);
    }
    for &k in &m.left_out {
        eprintln!(
            "warning: scan {k} ({}) has no checked edge to any other scan: left out",
            paths[k].display()
        );
    }
    if m.components.len() > 1 {
        eprintln!(
            "warning: the scans form {} separate maps; each component's poses are in the frame \
             of its first scan",
            m.components.len()
        );
    }
}

fn write_outputs(args: &MultiwayArgs, m: &Multiway, paths: &[PathBuf]) -> Result<(), Error> {
    if let Some(j) = &args.json {
        let mut doc = serde_json::to_value(m).map_err(|e| Error::InvalidInput(e.to_string()))?;
        if let Some(o) = doc.as_object_mut() {
            o.insert(
                "scans".into(),
                serde_json::json!(paths
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()),
            );
        }
        let text =
            serde_json::to_string_pretty(&doc).map_err(|e| Error::InvalidInput(e.to_string()))?;
        if j == "-" {
            println!("{text}");
        } else {
            io::write_file_atomic(Path::new(j), (text + "\n").as_bytes())?;
        }
    }
    if let Some(log) = &args.log {
        let n = m.poses.len();
        let mut text = String::new();
        for (k, p) in m.poses.iter().enumerate() {
            let Some(p) = p else { continue };
            text += &format!("{k} {k} {n}\n");
            for row in se3::to_matrix(p) {
                text += &format!("{} {} {} {}\n", row[0], row[1], row[2], row[3]);
            }
        }
        io::write_file_atomic(log, text.as_bytes())?;
    }
    if let Some(out) = &args.output {
        let voxel = args.merge_voxel.or(args.voxel);
        let mut world: Vec<[f64; 3]> = Vec::new();
        for (k, p) in m.poses.iter().enumerate() {
            let Some(p) = p else { continue };
            let c = io::read(&paths[k])?.cloud;
            for i in 0..c.len() {
                let q = c.world(i);
                let w = p * nalgebra::Point3::new(q.x, q.y, q.z);
                world.push([w.x, w.y, w.z]);
            }
        }
        let mut merged = PointCloud::from_world(&world).cloud;
        if let Some(v) = voxel {
            merged = d2reg::preprocess::voxel_downsample(&merged, v)?;
        }
        match crate::extension(out).as_deref() {
            Some("pcd") => io::write_pcd(out, &merged, io::PcdEncoding::Binary)?,
            _ => io::write_ply(out, &merged)?,
        }
        eprintln!("wrote {} points to {}", merged.len(), out.display());
    }
    let _ = std::io::stdout().flush();
    Ok(())
}

pub fn run_batch(args: &BatchArgs) -> Result<ExitCode, Error> {
    let threads = crate::clamp_threads(args.threads)?;
    let (k, n) = args
        .shard
        .split_once('/')
        .and_then(|(k, n)| Some((k.parse::<usize>().ok()?, n.parse::<usize>().ok()?)))
        .filter(|&(k, n)| n >= 1 && (1..=n).contains(&k))
        .ok_or_else(|| {
            Error::InvalidInput(format!(
                "--shard {}: expected K/N with 1 <= K <= N",
                args.shard
            ))
        })?;
    crate::check_outputs(&[("--out", &args.out)], &[&args.pairs])?;
    let text = std::fs::read_to_string(&args.pairs)
        .map_err(|e| Error::InvalidInput(format!("{}: {e}", args.pairs.display())))?;
    let jobs: Vec<multiway::PairJob> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(line, l)| {
            serde_json::from_str(l).map_err(|e| {
                Error::InvalidInput(format!("{} line {}: {e}", args.pairs.display(), line + 1))
            })
        })
        .collect::<Result<_, _>>()?;
    let total = jobs.len();
    let mine: Vec<multiway::PairJob> = jobs
        .into_iter()
        .enumerate()
        .filter(|(idx, _)| idx % n == k - 1)
        .map(|(_, j)| j)
        .collect();
    // One call, so that each scan is read and prepared once for the whole shard.
    let mut out = String::new();
    for edge in multiway::run_jobs(&mine, threads)? {
        out += &serde_json::to_string(&edge).map_err(|e| Error::InvalidInput(e.to_string()))?;
        out.push('\n');
    }
    io::write_file_atomic(&args.out, out.as_bytes())?;
    eprintln!(
        "shard {k}/{n}: {} of {} pairs registered into {}",
        mine.len(),
        total,
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
