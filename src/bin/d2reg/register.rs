//! `d2reg register SOURCE TARGET ...`

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use d2reg::global::{register_global_unprepared, GlobalOptions, GlobalRegistration};
use d2reg::io::{self, PcdEncoding};
use d2reg::{se3, BackendChoice, Error, Metric, PointCloud, Registration, RegistrationOptions};
use serde_json::json;

/// Arguments of `d2reg register`.
#[derive(clap::Args)]
#[command(
    after_help = "Exit status: 0 when the registration ran (a warning says so when it did \
not converge), 1 on an error, 2 on a usage error, 3 when too few source points came near the \
target at the initial pose to register anything (the text and --json are written, --output is \
not)."
)]
pub struct RegisterArgs {
    /// The data cloud, moved onto the target.
    pub source: PathBuf,
    /// The model cloud.
    pub target: PathBuf,
    /// Initial T_target_source: a 4x4 text matrix.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Error metric: point, plane or quadric.
    #[arg(long, default_value = "quadric")]
    pub metric: Metric,
    /// Backend: auto (GPU if present, else CPU), cpu or gpu.
    #[arg(long, default_value = "auto")]
    pub backend: BackendChoice,
    /// Robust kernel: none, huber, tukey, cauchy or geman-mcclure.
    #[arg(long, default_value = "none")]
    pub kernel: d2reg::metric::RobustKernel,
    /// Scale of the robust kernel, in target units (default: per stage, 1.4826 x the median
    /// residual).
    #[arg(long, allow_hyphen_values = true)]
    pub kernel_scale: Option<f64>,
    /// Voxel size to downsample both clouds first.
    #[arg(long, allow_hyphen_values = true)]
    pub voxel: Option<f64>,
    /// Maximum correspondence distance of the last stage (default: 3 target point spacings).
    #[arg(long, allow_hyphen_values = true)]
    pub max_distance: Option<f64>,
    /// Cell size of the finest squared distance field, in target units (default: 2 target
    /// point spacings, at least 1/1000 of its extent). A cell too small for the extent is
    /// refused with the grid's dimensions and the memory it would need.
    #[arg(long, allow_hyphen_values = true)]
    pub cell: Option<f64>,
    /// Iteration cap per stage.
    #[arg(long, default_value_t = 50)]
    pub max_iterations: usize,
    /// CPU threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// The coarse stages use every N-th source point (Z-order), the last stage all of them
    /// (default: by the source's size, 1 to 4; 1 = every point in every stage).
    #[arg(long)]
    pub coarse_stride: Option<usize>,
    /// Write the result as JSON to this file, or `-` for standard output.
    #[arg(long)]
    pub json: Option<String>,
    /// Write the source, moved into the target frame, to this cloud file (.ply or .pcd).
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Find the initial pose globally first (FPFH + RANSAC and an SO(3) multi-start; --init is
    /// then ignored). The JSON gains a "global" object whose "initial_from" says which produced it.
    #[arg(long)]
    pub global: bool,
    /// Global searches: both (FPFH + SC², and the SO(3) multi-start), sc2, fpfh (FPFH + RANSAC),
    /// multistart or all.
    #[arg(long, default_value = "both", requires = "global")]
    pub global_method: d2reg::global::GlobalMethod,
    /// Voxel size of the global searches (default: the voxel that leaves about 4,000 points of
    /// the larger cloud, within 1/200 and 1/50 of its diagonal).
    #[arg(long, requires = "global")]
    pub global_voxel: Option<f64>,
    /// Where the global search's feature normals point: sensor (the cloud's viewpoint, else the
    /// origin of its coordinates, where scans keep their sensor) or centroid (for clouds moved
    /// out of their sensor's frame).
    #[arg(long, default_value = "sensor", requires = "global")]
    pub global_normals: d2reg::global::FeatureNormals,
    /// Seed of the global RANSAC.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Keep points at exactly (0, 0, 0) (LiDAR drivers mark invalid returns so; dropped by default).
    #[arg(long)]
    pub keep_zeros: bool,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Exit status of a registration that ran but whose first stage found too few correspondences
/// to take a step (the clouds do not overlap at the initial pose): its result is the initial
/// pose, which a script must not take for a registration. 1 is an error before or during the
/// run; 2 is a usage error (clap).
pub const NO_CORRESPONDENCES_EXIT: u8 = 3;

pub fn run(args: &RegisterArgs) -> Result<ExitCode, Error> {
    let t_total = Instant::now();
    let threads = crate::clamp_threads(args.threads)?;
    let mut outputs: Vec<(&str, &Path)> = Vec::new();
    if let Some(out) = &args.output {
        if !matches!(crate::extension(out).as_deref(), Some("ply" | "pcd")) {
            return Err(Error::InvalidInput(format!(
                "--output {}: unknown extension (expected .ply or .pcd)",
                out.display()
            )));
        }
        outputs.push(("--output", out));
    }
    if let Some(j) = args.json.as_deref().filter(|j| *j != "-") {
        outputs.push(("--json", Path::new(j)));
    }
    let mut inputs = vec![args.source.as_path(), args.target.as_path()];
    inputs.extend(args.init.as_deref());
    crate::check_outputs(&outputs, &inputs)?;
    if let Some(v) = args.voxel {
        if !(v > 0.0 && v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "--voxel must be positive, got {v}"
            )));
        }
    }
    if args.coarse_stride == Some(0) {
        return Err(Error::InvalidInput(
            "--coarse-stride must be at least 1, got 0".into(),
        ));
    }
    for (flag, v) in [
        ("--max-distance", args.max_distance),
        ("--kernel-scale", args.kernel_scale),
        ("--cell", args.cell),
    ] {
        if let Some(d) = v {
            if !(d > 0.0 && d.is_finite()) {
                return Err(Error::InvalidInput(format!(
                    "{flag} must be positive, got {d}"
                )));
            }
        }
    }
    if args.kernel_scale.is_some() && args.kernel == d2reg::metric::RobustKernel::None {
        return Err(Error::InvalidInput(
            "--kernel-scale needs a --kernel other than none".into(),
        ));
    }
    let initial = match &args.init {
        None => nalgebra::Isometry3::identity(),
        Some(p) => {
            let m = io::read_matrix4(p).map_err(|e| Error::InvalidInput(format!("--init: {e}")))?;
            if let Some(t) = (0..3).map(|i| m[i][3]).find(|t| t.abs() > io::MAX_COORD) {
                return Err(Error::InvalidInput(format!(
                    "--init {}: translation {t:e} is beyond +-{:e}, the largest coordinate \
                     a cloud may have",
                    p.display(),
                    io::MAX_COORD
                )));
            }
            se3::from_matrix(&m, 1e-4).map_err(|e| e.context(format!("--init {}", p.display())))?
        }
    };
    if args.global && args.init.is_some() {
        log::warn!("--global finds its own initial pose: --init is ignored");
    }
    let pool = d2reg::cpu::backend::thread_pool(threads)?;
    let work = || -> Result<(Registration, Option<GlobalRegistration>, PointCloud, f64, f64), Error> {
        eprintln!(
            "loading {} and {}",
            args.source.display(),
            args.target.display()
        );
        let t = Instant::now();
        let loaded = io::read(&args.source)?;
        if loaded.dropped > 0 {
            log::warn!(
                "{}: {} points with a non-finite coordinate are left out{}",
                args.source.display(),
                loaded.dropped,
                if args.output.is_some() {
                    " (of --output too)"
                } else {
                    ""
                }
            );
        }
        let source_full = loaded.cloud;
        let target = io::read(&args.target)?.cloud;
        let load = ms(t);
        let t = Instant::now();
        eprintln!(
            "preprocessing; estimating target {}{}",
            match args.metric {
                Metric::Point => "nothing",
                Metric::Plane => "normals",
                Metric::Quadric => "normals and curvatures",
            },
            if args.global && args.metric != Metric::Point {
                " beside the global search"
            } else {
                ""
            }
        );
        let names = [
            format!("source {}", args.source.display()),
            format!("target {}", args.target.display()),
        ];
        // With --global the target's normals and curvatures are estimated beside the search
        // (`register_global_unprepared`), not here.
        let pair = d2reg::pipeline::prepare_pair(
            &source_full,
            &target,
            if args.global {
                Metric::Point
            } else {
                args.metric
            },
            &d2reg::pipeline::PairPreparation::default()
                .keep_zeros(args.keep_zeros)
                .voxel(args.voxel),
            [&names[0], &names[1]],
        )?;
        let (source, target) = (pair.source, pair.target);
        eprintln!(
            "preprocessed: {} source and {} target points",
            source.len(),
            target.len()
        );
        let pre = ms(t);
        let opts = RegistrationOptions::default()
            .metric(args.metric)
            .kernel(args.kernel)
            .kernel_scale(args.kernel_scale)
            .initial(initial)
            .max_distance(args.max_distance)
            .cell(args.cell)
            .max_iterations(args.max_iterations)
            .backend(args.backend)
            .threads(threads)
            .coarse_stride(args.coarse_stride)
            // A line per stage of the schedule on stderr, as each ends.
            .on_stage(Some(d2reg::registration::OnStage::new(
                |p: &d2reg::registration::StageProgress| {
                    let s = p.report;
                    eprintln!(
                        "  stage {}/{}: max distance {:.4}, cell {:.4}: {} iteration{} ({})",
                        p.index + 1,
                        p.count,
                        s.max_distance,
                        s.cell,
                        s.iterations,
                        if s.iterations == 1 { "" } else { "s" },
                        crate::label(&s.reason)
                    )
                },
            )));
        eprintln!("registering ({} metric)", args.metric);
        if args.global {
            let mut backend = d2reg::make_backend(args.backend, threads)?;
            eprintln!("global search ({})", crate::label(&args.global_method));
            let (g, _) = register_global_unprepared(
                backend.as_mut(),
                &source,
                &target,
                &GlobalOptions::default()
                    .method(args.global_method)
                    .voxel(args.global_voxel)
                    .feature_normals(args.global_normals)
                    .seed(args.seed)
                    .registration(opts),
            )?;
            return Ok((g.registration.clone(), Some(g), source_full, load, pre));
        }
        let r = d2reg::register_prepared(&source, &target, &opts)?;
        Ok((r, None, source_full, load, pre))
    };
    let (mut r, global, source_full, load, pre) = match &pool {
        Some(p) => p.install(work)?,
        None => work()?,
    };
    r.timings.preprocess += pre;
    let total = ms(t_total);
    // Nothing registered: the first stage found too few correspondences to take a step, so the
    // result is the initial pose. (A later stage that finds too few ends a registration that
    // has moved: that is "not converged", with its pose written.)
    let nothing =
        r.reason == d2reg::registration::StopReason::NoCorrespondences && r.iterations == 0;

    if let Some(out) = args.output.as_ref().filter(|_| !nothing) {
        let mut moved = source_full.transformed(&r.transform);
        if !args.keep_zeros {
            // The invalid returns at exactly (0, 0, 0) took no part in the registration: they
            // stay at (0, 0, 0), where downstream tools recognise them, instead of moving with
            // the cloud into a spike of points at the source origin's image.
            let zero = (-moved.origin()).as_vec3();
            let zeros: Vec<usize> = (0..source_full.len())
                .filter(|&i| source_full.world(i) == glam::DVec3::ZERO)
                .collect();
            let positions = moved.positions_mut();
            for i in zeros {
                positions[i] = zero;
            }
        }
        match crate::extension(out).as_deref() {
            Some("pcd") => io::write_pcd(out, &moved, PcdEncoding::Binary)?,
            _ => io::write_ply(out, &moved)?,
        }
    }
    let m = se3::to_matrix(&r.transform);
    let global_doc = global.as_ref().map(|g| {
        json!({
            "initial_from": g.initial_from,
            "initial": se3::to_matrix(&g.initial),
            "winner": g.winner,
            "candidates": g.candidates,
            "correspondences": g.correspondences,
            "inliers": g.inliers,
            "confidence": g.confidence,
            "voxel": g.voxel,
            "downsampled": g.downsampled,
            "timings_ms": g.timings,
        })
    });
    let mut doc = json!({
        "transform": m,
        "converged": r.converged,
        "reason": r.reason,
        "iterations": r.iterations,
        "hit_iteration_cap": r.hit_iteration_cap,
        "fitness": r.fitness,
        "rmse": r.rmse,
        "metric": r.metric,
        "kernel": args.kernel,
        "backend": r.backend,
        "stages": r.stages,
        "degeneracy": r.degeneracy,
        "information": r.information.row_iter().map(|row| row.iter().copied().collect::<Vec<f64>>()).collect::<Vec<_>>(),
        "history": r.history,
        "timings_ms": {
            "load": load,
            "preprocess": r.timings.preprocess,
            "field": r.timings.field,
            "register": r.timings.register,
            "total": total,
        },
    });
    if let (Some(g), Some(obj)) = (global_doc, doc.as_object_mut()) {
        obj.insert("global".into(), g);
    }
    let text =
        serde_json::to_string_pretty(&doc).map_err(|e| Error::InvalidInput(e.to_string()))?;
    match args.json.as_deref() {
        Some("-") => println!("{text}"),
        Some(path) => d2reg::io::write_file_atomic(Path::new(path), (text + "\n").as_bytes())
            .map_err(|e| Error::InvalidInput(format!("cannot write --json: {e}")))?,
        None => {}
    }
    if args.json.as_deref() != Some("-") {
        println!("T_target_source:");
        for row in &m {
            println!(
                "  {:>12.8} {:>12.8} {:>12.8} {:>14.8}",
                row[0], row[1], row[2], row[3]
            );
        }
        let (rot, tr) = se3::magnitude(&r.transform);
        println!("motion: {:.4} deg, {:.5} units", rot.to_degrees(), tr);
        println!(
            "converged: {} ({}), iterations: {}, fitness: {:.4}, inlier rmse: {:.6}",
            r.converged,
            crate::label(&r.reason),
            r.iterations,
            r.fitness,
            r.rmse
        );
        if let Some(g) = &global {
            println!(
                "global: initial pose from {} (candidate {} of {}), {} of {} FPFH matches \
                 inliers, confidence {:.3} (plane fit), voxel {:.4}, {:.1} ms",
                crate::label(&g.initial_from),
                g.winner,
                g.candidates.len(),
                g.inliers,
                g.correspondences,
                g.confidence,
                g.voxel,
                g.timings.total
            );
        }
        println!(
            "condition of H: {:.3e}, weak directions: {}",
            r.degeneracy.condition,
            r.degeneracy.weak_directions.len()
        );
        println!(
            "backend: {}{}",
            r.backend.kind,
            r.backend
                .adapter
                .as_deref()
                .map(|a| format!(" ({a})"))
                .unwrap_or_default()
        );
        if let Some(f) = &r.backend.fallback {
            println!("  why not a GPU: {f}");
        }
        if r.backend.software {
            println!(
                "  (a software GPU, which runs on this machine's CPU; --backend cpu or the \
                 default auto is usually faster here)"
            );
        }
        println!(
            "timings ms: load {:.1}, preprocess {:.1}, field {:.1}, register {:.1}, total {:.1}",
            load, r.timings.preprocess, r.timings.field, r.timings.register, total
        );
    }
    if nothing {
        eprintln!(
            "error: fewer than 6 source points came within {:.6} of the target at the {}: \
             nothing was registered{} ({})",
            r.stages.first().map_or(f64::NAN, |s| s.max_distance),
            if global.is_some() {
                "global search's pose"
            } else {
                "initial pose"
            },
            if args.output.is_some() {
                ", and --output was not written"
            } else {
                ""
            },
            if global.is_some() {
                "the global candidates do not overlap the target; try another --global-voxel"
            } else {
                "do the clouds overlap? try --init or --global"
            }
        );
        return Ok(ExitCode::from(NO_CORRESPONDENCES_EXIT));
    }
    if !r.converged {
        log::warn!(
            "the registration did not converge ({} after {} iterations): the pose is the last one",
            crate::label(&r.reason),
            r.iterations
        );
    }
    Ok(ExitCode::SUCCESS)
}
