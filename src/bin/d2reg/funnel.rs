//! `d2reg funnel SOURCE TARGET --truth FILE ...`

use std::path::{Path, PathBuf};

use d2reg::funnel::{bunny_conf_truth, render_png, run_funnel, FunnelOptions, Sweep};
use d2reg::io;
use d2reg::preprocess::{remove_zeros, voxel_downsample};
use d2reg::{se3, Error, Metric, RegistrationOptions};

/// Arguments of `d2reg funnel`.
#[derive(clap::Args)]
pub struct FunnelArgs {
    /// The data cloud.
    pub source: PathBuf,
    /// The model cloud.
    pub target: PathBuf,
    /// The true T_target_source: a 4x4 text matrix.
    #[arg(long, conflicts_with = "truth_bunny_conf")]
    pub truth: Option<PathBuf>,
    /// Or a Stanford bun.conf: the truth is computed from the `bmesh` lines of the source's and
    /// target's file names.
    #[arg(long)]
    pub truth_bunny_conf: Option<PathBuf>,
    /// point, plane, quadric or all.
    #[arg(long, default_value = "all")]
    pub metric: String,
    /// Grid steps per axis (xz-ry sweep).
    #[arg(long, default_value_t = 15)]
    pub grid: usize,
    /// xz-ry (translations in x–z against rotations about y) or so3 (random axes).
    #[arg(long, default_value = "xz-ry")]
    pub sweep: String,
    /// xz-ry: the largest angle (one value); so3: the angles (comma-separated), in degrees.
    #[arg(long, default_value = "60")]
    pub angles: String,
    /// Largest translation of a start (target units).
    #[arg(long, default_value_t = 0.05)]
    pub max_translation: f64,
    /// so3: starts per angle; xz-ry: translation directions per cell in the x–z plane.
    #[arg(long)]
    pub starts: Option<usize>,
    /// Seed of the so3 sweep.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Success tolerance on rotation (degrees).
    #[arg(long, default_value_t = 0.5)]
    pub rotation_tolerance: f64,
    /// Success tolerance on translation (target units).
    #[arg(long, default_value_t = 1e-3)]
    pub translation_tolerance: f64,
    /// Write the full result as JSON here (`-`: standard output).
    #[arg(long)]
    pub json: Option<String>,
    /// Draw the funnel into this PNG file.
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Voxel size to downsample both clouds first.
    #[arg(long)]
    pub voxel: Option<f64>,
    /// Threads over starts (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Backend: cpu (starts in parallel), gpu (starts in lockstep batches) or auto.
    #[arg(long, default_value = "cpu")]
    pub backend: d2reg::BackendChoice,
}

fn file_name(p: &std::path::Path) -> Result<String, Error> {
    p.file_name()
        .and_then(|n| n.to_str())
        .map(str::to_owned)
        .ok_or_else(|| Error::InvalidInput(format!("{}: no file name", p.display())))
}

pub fn run(args: &FunnelArgs) -> Result<(), Error> {
    let threads = crate::clamp_threads(args.threads)?;
    let mut outputs: Vec<(&str, &Path)> = Vec::new();
    if let Some(j) = args.json.as_deref().filter(|j| *j != "-") {
        outputs.push(("--json", Path::new(j)));
    }
    if let Some(png) = &args.png {
        if crate::extension(png).as_deref() != Some("png") {
            return Err(Error::InvalidInput(format!(
                "--png {}: the picture is written as PNG; name it .png",
                png.display()
            )));
        }
        outputs.push(("--png", png));
    }
    let mut inputs = vec![args.source.as_path(), args.target.as_path()];
    inputs.extend(args.truth.as_deref());
    inputs.extend(args.truth_bunny_conf.as_deref());
    crate::check_outputs(&outputs, &inputs)?;
    let truth = match (&args.truth, &args.truth_bunny_conf) {
        (Some(p), _) => se3::from_matrix(&io::read_matrix4(p)?, 1e-4)
            .map_err(|e| e.context(format!("--truth {}", p.display())))?,
        (None, Some(conf)) => {
            bunny_conf_truth(conf, &file_name(&args.source)?, &file_name(&args.target)?)?
        }
        (None, None) => {
            return Err(Error::InvalidInput(
                "the funnel needs --truth FILE or --truth-bunny-conf FILE".into(),
            ))
        }
    };
    let metrics = match args.metric.as_str() {
        "all" => vec![Metric::Point, Metric::Plane, Metric::Quadric],
        m => vec![m.parse::<Metric>().map_err(|_| {
            Error::InvalidInput(format!(
                "--metric: unknown metric '{m}' (expected point, plane, quadric or all)"
            ))
        })?],
    };
    let angles = args
        .angles
        .split(',')
        .map(|a| {
            a.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(|| {
                    Error::InvalidInput(format!(
                        "--angles: '{a}' is not a non-negative number of degrees"
                    ))
                })
        })
        .collect::<Result<Vec<f64>, Error>>()?;
    let sweep = match args.sweep.as_str() {
        "xz-ry" => {
            if angles.len() != 1 {
                return Err(Error::InvalidInput(format!(
                    "--angles: the xz-ry sweep takes one largest angle, got {}",
                    angles.len()
                )));
            }
            Sweep::XzRy {
                n: args.grid,
                max_translation: args.max_translation,
                max_angle_deg: angles[0],
                directions: args.starts.unwrap_or(2),
            }
        }
        "so3" => Sweep::So3 {
            angles_deg: angles,
            starts: args.starts.unwrap_or(20),
            max_translation: args.max_translation,
            seed: args.seed,
        },
        s => {
            return Err(Error::InvalidInput(format!(
                "--sweep: unknown sweep '{s}' (expected xz-ry or so3)"
            )))
        }
    };
    let mut source = remove_zeros(&io::read(&args.source)?.cloud).0;
    let mut target = remove_zeros(&io::read(&args.target)?.cloud).0;
    if let Some(v) = args.voxel {
        source = voxel_downsample(&source, v)?;
        target = voxel_downsample(&target, v)?;
    }
    let opts = FunnelOptions::default()
        .metrics(metrics)
        .sweep(sweep)
        .rotation_tolerance_deg(args.rotation_tolerance)
        .translation_tolerance(args.translation_tolerance)
        .registration(RegistrationOptions::default())
        .threads(threads);
    let mut backend = d2reg::make_backend(args.backend, threads)?;
    // One metric at a time, so that a run of minutes says where it is; the results are those of
    // one call over every metric (tests/funnel_cli.rs). The target is prepared for every metric
    // once, in that call's order (the normals, then the curvatures on them), not per call.
    for &m in &opts.metrics {
        d2reg::registration::prepare_target(&mut target, m)?;
    }
    let mut result: Option<d2reg::funnel::FunnelResult> = None;
    for (k, &metric) in opts.metrics.iter().enumerate() {
        eprintln!(
            "funnel: metric {metric} ({} of {})",
            k + 1,
            opts.metrics.len()
        );
        let one = opts.clone().metrics(vec![metric]);
        let r = run_funnel(backend.as_mut(), &source, &target, &truth, &one)?;
        match &mut result {
            None => result = Some(r),
            Some(all) => all.metrics.extend(r.metrics),
        }
    }
    let result = result.ok_or_else(|| Error::InvalidInput("--metric names no metric".into()))?;
    if let Some(png) = &args.png {
        render_png(&result, png)?;
    }
    if let Some(j) = &args.json {
        let text = serde_json::to_string_pretty(&result)
            .map_err(|e| Error::InvalidInput(e.to_string()))?;
        if j == "-" {
            println!("{text}");
        } else {
            d2reg::io::write_file_atomic(Path::new(j), (text + "\n").as_bytes())
                .map_err(|e| Error::InvalidInput(format!("cannot write --json: {e}")))?;
        }
    }
    if args.json.as_deref() != Some("-") {
        println!(
            "{} starts per metric on {} threads, backend {}{} ({} source, {} target points)",
            result.starts.len(),
            result.threads,
            result.backend.kind,
            result
                .backend
                .adapter
                .as_deref()
                .map(|a| format!(" ({a})"))
                .unwrap_or_default(),
            result.points[0],
            result.points[1]
        );
        for m in &result.metrics {
            let area = m
                .funnel_area
                .map(|a| format!(", funnel area {:.2} mm·deg", a * 1e3))
                .unwrap_or_default();
            println!(
                "{:>8}: {:>5.1}% succeeded{area}, {:.1} starts/s",
                m.metric.to_string(),
                m.success_rate * 100.0,
                m.starts_per_second
            );
            for (a, r) in &m.rate_by_angle {
                println!("          {a:>6.1}°: {:>5.1}%", r * 100.0);
            }
        }
    }
    Ok(())
}
