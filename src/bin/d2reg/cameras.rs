//! `d2reg cameras simulate|estimate|table`: relative poses of depth cameras that watch one moving
//! object (see `d2reg::cameras`).

use std::path::{Path, PathBuf};

use d2reg::cameras::{
    eval, filter, ml, simulate, table, CamerasError, FilterOptions, MlOptions, Noise, Observations,
    ParticleFilter, RelativePose, Robust, SimOptions, Truth,
};
use d2reg::{se3, BackendChoice, Error};

/// Arguments of `d2reg cameras`.
#[derive(clap::Args)]
pub struct CamerasArgs {
    #[command(subcommand)]
    command: CamerasCommand,
}

#[derive(clap::Subcommand)]
enum CamerasCommand {
    /// Simulate the paper's room (4 cameras in the corners, an object carried through it) and
    /// write the observations (CSV) and the truth (JSON, beside them).
    Simulate(SimulateArgs),
    /// Estimate every relative pose from an observation file.
    #[command(allow_negative_numbers = true)]
    Estimate(EstimateArgs),
    /// Reproduce the paper's grid (3 σ_depth x 3 σ_image x 4 checkpoints) for the filter, the
    /// filter without the constraint, ML and the Kabsch start.
    Table(TableArgs),
}

/// `d2reg cameras simulate`.
#[derive(clap::Args)]
pub struct SimulateArgs {
    /// Standard deviation of the range, metres.
    #[arg(long, default_value_t = 0.2, allow_negative_numbers = true)]
    sigma_depth: f64,
    /// Standard deviation of the normalised image coordinates.
    #[arg(long, default_value_t = 0.05, allow_negative_numbers = true)]
    sigma_image: f64,
    /// Steps of the robot's walk.
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Seed of the walk and the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The observation file to write (CSV: step,camera,x,y,depth).
    #[arg(long)]
    out: PathBuf,
    /// The truth file to write (default: OUT with the extension `.truth.json`).
    #[arg(long)]
    truth: Option<PathBuf>,
}

/// `d2reg cameras estimate`.
#[derive(clap::Args)]
pub struct EstimateArgs {
    /// The observation file (CSV with the header step,camera,x,y,depth).
    obs: PathBuf,
    /// ml (maximum likelihood from weighted Kabsch), pf (the particle filter) or pf+ml (the
    /// filter's poses refined by ML).
    #[arg(long, default_value = "ml")]
    method: String,
    /// Particles per camera pair (pf).
    #[arg(long, default_value_t = 2000)]
    particles: usize,
    /// Turn the filter's three-camera constraint off (pf).
    #[arg(long)]
    no_constraint: bool,
    /// Standard deviation of the range, metres (default: from --truth).
    #[arg(long, allow_negative_numbers = true)]
    sigma_depth: Option<f64>,
    /// Standard deviation of the normalised image coordinates (default: from --truth).
    #[arg(long, allow_negative_numbers = true)]
    sigma_image: Option<f64>,
    /// Robust kernel of ML: none (Gaussian maximum likelihood), huber or cauchy.
    #[arg(long, default_value = "none")]
    robust: String,
    /// Scale of the robust kernel, in standard deviations.
    #[arg(long, default_value_t = 3.0, allow_negative_numbers = true)]
    robust_scale: f64,
    /// A truth file (as `simulate` writes): print each pose's error.
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Write the result as JSON here (`-`: standard output).
    #[arg(long)]
    json: Option<String>,
    /// Where the filter's likelihood runs: auto (a hardware GPU, else the CPU), cpu or gpu.
    #[arg(long, default_value = "auto")]
    backend: BackendChoice,
    /// Seed of the filter.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

/// `d2reg cameras table`.
#[derive(clap::Args)]
pub struct TableArgs {
    /// Seeds per cell for the two filters.
    #[arg(long, default_value_t = 5)]
    seeds: usize,
    /// Seeds per cell for ML and Kabsch.
    #[arg(long, default_value_t = 20)]
    ml_seeds: usize,
    /// Particles per pair.
    #[arg(long, default_value_t = 2000)]
    particles: usize,
    /// Steps of each run (checkpoints at a quarter, half, three quarters and all of it).
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Write the grid as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Draw position error against steps per cell into this PNG.
    #[arg(long)]
    png: Option<PathBuf>,
    /// Threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

/// Runs `d2reg cameras ...`.
pub fn run(args: &CamerasArgs) -> Result<(), Error> {
    match &args.command {
        CamerasCommand::Simulate(a) => run_simulate(a),
        CamerasCommand::Estimate(a) => {
            let threads = crate::clamp_threads(a.threads)?;
            in_pool(threads, || run_estimate(a))
        }
        CamerasCommand::Table(a) => {
            let threads = crate::clamp_threads(a.threads)?;
            in_pool(threads, || run_table(a))
        }
    }
}

/// Runs `f` on a pool of `threads` (all cores when `None`).
fn in_pool<T: Send>(
    threads: Option<usize>,
    f: impl FnOnce() -> Result<T, Error> + Send,
) -> Result<T, Error> {
    match threads {
        None => f(),
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .map_err(|e| Error::InvalidInput(format!("cannot start {n} threads: {e}")))?
            .install(f),
    }
}

fn default_truth_path(out: &Path) -> PathBuf {
    out.with_extension("truth.json")
}

fn write(path: &Path, text: &str) -> Result<(), Error> {
    d2reg::io::write_file_atomic(path, text.as_bytes())?;
    Ok(())
}

fn run_simulate(a: &SimulateArgs) -> Result<(), Error> {
    let truth_path = a
        .truth
        .clone()
        .unwrap_or_else(|| default_truth_path(&a.out));
    crate::check_outputs(&[("--out", &a.out), ("--truth", &truth_path)], &[])?;
    let noise = Noise {
        sigma_image: a.sigma_image,
        sigma_depth: a.sigma_depth,
    };
    let (obs, truth) = simulate(
        &SimOptions::default()
            .steps(a.steps)
            .noise(noise)
            .seed(a.seed),
    )?;
    write(&a.out, &obs.to_csv())?;
    write(&truth_path, &truth.to_json())?;
    let rows: usize = obs.at.iter().map(|r| r.iter().flatten().count()).sum();
    println!(
        "{} steps, {} observations by {} cameras (σ_depth {} m, σ_image {}, seed {})",
        a.steps, rows, obs.n_cameras, a.sigma_depth, a.sigma_image, a.seed
    );
    for c in 0..obs.n_cameras {
        println!("  camera {c}: saw the object at {} steps", obs.count(c));
    }
    println!("observations: {}", a.out.display());
    println!("truth:        {}", truth_path.display());
    Ok(())
}

/// One relative pose for the report.
struct Row {
    i: usize,
    j: usize,
    pose: RelativePose,
}

fn matrix_json(t: &nalgebra::Isometry3<f64>) -> serde_json::Value {
    serde_json::json!(se3::to_matrix(t))
}

fn cov_json(c: &nalgebra::Matrix6<f64>) -> serde_json::Value {
    let rows: Vec<Vec<f64>> = (0..6)
        .map(|r| (0..6).map(|k| c[(r, k)]).collect())
        .collect();
    serde_json::json!(rows)
}

/// The text report goes to standard output, or to standard error when `--json -` takes
/// standard output (so that the JSON there parses).
macro_rules! say {
    ($to_err:expr, $($t:tt)*) => {
        if $to_err { eprintln!($($t)*) } else { println!($($t)*) }
    };
}
macro_rules! say_part {
    ($to_err:expr, $($t:tt)*) => {
        if $to_err { eprint!($($t)*) } else { print!($($t)*) }
    };
}

fn run_estimate(a: &EstimateArgs) -> Result<(), Error> {
    if let Some(j) = &a.json {
        if j != "-" {
            let mut inputs: Vec<&Path> = vec![&a.obs];
            if let Some(t) = &a.truth {
                inputs.push(t);
            }
            crate::check_outputs(&[("--json", Path::new(j))], &inputs)?;
        }
    }
    let to_err = a.json.as_deref() == Some("-");
    let truth = a.truth.as_deref().map(Truth::read).transpose()?;
    let noise = match (a.sigma_depth, a.sigma_image, &truth) {
        (Some(d), Some(i), _) => Noise {
            sigma_image: i,
            sigma_depth: d,
        },
        (d, i, Some(t)) => Noise {
            sigma_image: i.unwrap_or(t.noise.sigma_image),
            sigma_depth: d.unwrap_or(t.noise.sigma_depth),
        },
        _ => {
            return Err(Error::InvalidInput(
                "give your cameras' noise with --sigma-depth S (metres) and --sigma-image S \
                 (normalised image units: pixels / focal length), or a --truth file that holds it"
                    .into(),
            ))
        }
    };
    noise.check()?;
    let obs = Observations::read(&a.obs, truth.as_ref().map(|t| t.cameras.len()))?;
    obs.check_connected()?;
    let robust = match a.robust.as_str() {
        "none" => Robust::None,
        "huber" => Robust::Huber(a.robust_scale),
        "cauchy" => Robust::Cauchy(a.robust_scale),
        other => {
            return Err(Error::InvalidInput(format!(
                "--robust {other}: expected none, huber or cauchy"
            )))
        }
    };
    let mo = MlOptions::default().noise(noise).robust(robust);
    let n = obs.n_cameras;
    eprintln!(
        "{}: {} cameras, {} steps with observations",
        a.obs.display(),
        n,
        obs.steps.len()
    );
    let t0 = std::time::Instant::now();
    let mut backend = serde_json::Value::Null;
    let mut ml_solution = None;
    let mut pf_poses: Option<Vec<nalgebra::Isometry3<f64>>> = None;
    let mut refined_from = if a.method == "pf+ml" {
        "filter"
    } else {
        "kabsch"
    };
    let rows: Vec<Row> = match a.method.as_str() {
        "ml" => {
            let sol = ml::estimate(&obs, &mo)?;
            let rows = ml_rows(&sol, n);
            ml_solution = Some(sol);
            rows
        }
        "pf" | "pf+ml" => {
            let (engine, why) = d2reg::cameras::engine_for(a.backend)?;
            backend = serde_json::json!({"kind": engine.kind(), "fallback": why});
            let fo = FilterOptions::default()
                .particles(a.particles)
                .beta(if a.no_constraint { 0.0 } else { 0.01 })
                .noise(noise)
                .seed(a.seed);
            let mut pf = ParticleFilter::new(n, fo, engine)?;
            if a.backend == BackendChoice::Auto {
                pf = pf.with_cpu_fallback();
            }
            let every = (obs.at.len() / 10).max(1);
            for (k, row) in obs.at.iter().enumerate() {
                pf.step(row)?;
                if (k + 1) % every == 0 {
                    eprintln!("  filter: step {} of {}", k + 1, obs.at.len());
                }
            }
            if let Some(why) = pf.fallback() {
                backend = serde_json::json!({"kind": "cpu", "fallback": why});
            }
            let from_zero = pf.poses_from_zero();
            if a.method == "pf" {
                pf.estimates()
                    .into_iter()
                    .filter_map(|(i, j, e)| e.map(|pose| Row { i, j, pose }))
                    .collect()
            } else {
                let init: Vec<_> = from_zero
                    .iter()
                    .map(|p| {
                        p.ok_or_else(|| {
                            Error::InvalidInput("the filter left a camera without a pose".into())
                        })
                    })
                    .collect::<Result<_, _>>()?;
                pf_poses = Some(init.clone());
                let sol = match ml::refine(&obs, &init, &mo) {
                    Err(CamerasError::InvalidParameter(why)) if why.contains("behind a camera") => {
                        eprintln!(
                            "warning: the filter's poses put the object behind a camera ({why}); \
                             refining from weighted Kabsch instead (the filter has not converged: \
                             more steps or --particles may help)"
                        );
                        refined_from = "kabsch";
                        ml::estimate(&obs, &mo)?
                    }
                    r => r?,
                };
                let rows = ml_rows(&sol, n);
                ml_solution = Some(sol);
                rows
            }
        }
        other => {
            return Err(Error::InvalidInput(format!(
                "--method {other}: expected ml, pf or pf+ml"
            )))
        }
    };
    let solve_ms = t0.elapsed().as_secs_f64() * 1e3;
    // Text report.
    say!(
        to_err,
        "relative poses (camera-i-from-camera-j), method {}:",
        a.method
    );
    let mut json_rows = Vec::new();
    for r in &rows {
        let t = &r.pose.transform;
        let (axis_angle, v) = (t.rotation.scaled_axis(), t.translation.vector);
        let c = &r.pose.covariance;
        let sd_rot = ((c[(0, 0)] + c[(1, 1)] + c[(2, 2)]).max(0.0))
            .sqrt()
            .to_degrees();
        let sd_t = ((c[(3, 3)] + c[(4, 4)] + c[(5, 5)]).max(0.0)).sqrt() * 1e3;
        say_part!(to_err,
            "  {}<-{}: t = ({:.4}, {:.4}, {:.4}) m, rotation {:.3}° about ({:.3}, {:.3}, {:.3}); 1σ {:.1} mm, {:.3}°",
            r.i,
            r.j,
            v.x,
            v.y,
            v.z,
            axis_angle.norm().to_degrees(),
            axis_angle.x / axis_angle.norm().max(1e-300),
            axis_angle.y / axis_angle.norm().max(1e-300),
            axis_angle.z / axis_angle.norm().max(1e-300),
            sd_t,
            sd_rot
        );
        let mut row = serde_json::json!({
            "i": r.i, "j": r.j,
            "transform": matrix_json(t),
            "covariance": cov_json(c),
        });
        if let Some(truth) = &truth {
            let e = eval::pose_error(t, &truth.relative(r.i, r.j));
            say_part!(
                to_err,
                "; error {:.1} mm, z axis {:.3}°, rotation {:.3}°",
                e.position_mm,
                e.z_axis_deg,
                e.rotation_deg
            );
            row["error"] = serde_json::to_value(e).unwrap_or_default();
        }
        say!(to_err,);
        json_rows.push(row);
    }
    let mut out = serde_json::json!({
        "observations": a.obs.display().to_string(),
        "method": a.method,
        "sigma_depth": noise.sigma_depth,
        "sigma_image": noise.sigma_image,
        "relative_poses": json_rows,
        "solve_ms": solve_ms,
        "backend": backend,
    });
    if let Some(sol) = &ml_solution {
        out["initial_poses"] =
            serde_json::json!(sol.initial.iter().map(se3::to_matrix).collect::<Vec<_>>());
        // χ² per degree of freedom: about 1 when the noise given is the noise in the data.
        let dof = (3 * sol.observations).saturating_sub(3 * sol.points + 6 * (n - 1));
        let chi2_dof = sol.cost / dof.max(1) as f64;
        out["ml"] = serde_json::json!({
            "cost": sol.cost, "initial_cost": sol.initial_cost, "iterations": sol.iterations,
            "converged": sol.converged, "points": sol.points, "observations": sol.observations,
            "chi2_per_dof": chi2_dof, "started_from": refined_from,
        });
        if matches!(mo.robust, Robust::None) && chi2_dof > 3.0 {
            eprintln!(
                "warning: the residuals are {:.1} times the noise given explains (χ²/dof \
                 {chi2_dof:.1}): check --sigma-depth and --sigma-image, that depth is the range \
                 along the ray (not z), that x and y are normalised (not pixels), and for \
                 outliers try --robust huber; the covariances assume the noise given",
                chi2_dof.sqrt()
            );
        }
        say!(to_err,
            "ML: cost {:.6e} (from {:.6e}, {}), {} iterations{}, {} object positions, {} observations",
            sol.cost,
            sol.initial_cost,
            if refined_from == "filter" { "the filter's poses" } else { "weighted Kabsch" },
            sol.iterations,
            if sol.converged {
                ""
            } else {
                " (not converged)"
            },
            sol.points,
            sol.observations
        );
    }
    if let Some(p) = &pf_poses {
        out["filter_poses"] = serde_json::json!(p.iter().map(se3::to_matrix).collect::<Vec<_>>());
    }
    if let Some(truth) = &truth {
        let from_zero: Vec<Option<nalgebra::Isometry3<f64>>> = (0..n)
            .map(|j| {
                if j == 0 {
                    return Some(nalgebra::Isometry3::identity());
                }
                rows.iter()
                    .find(|r| r.i == 0 && r.j == j)
                    .map(|r| r.pose.transform)
            })
            .collect();
        if let Some(e) = eval::mean_error(&from_zero, truth) {
            say!(
                to_err,
                "mean error of the poses to camera 0: {:.1} mm, z axis {:.3}°",
                e.position_mm,
                e.z_axis_deg
            );
            out["mean_error"] = serde_json::to_value(e).unwrap_or_default();
        }
    }
    say!(to_err, "time: {solve_ms:.1} ms");
    if let Some(j) = &a.json {
        let text = serde_json::to_string_pretty(&out).unwrap_or_default();
        if j == "-" {
            println!("{text}");
        } else {
            write(Path::new(j), &text)?;
        }
    }
    Ok(())
}

/// Every pair `(i, j)`, `i < j`, of an ML solution.
fn ml_rows(sol: &ml::MlSolution, n: usize) -> Vec<Row> {
    filter::pairs(n)
        .into_iter()
        .map(|(i, j)| Row {
            i,
            j,
            pose: sol.relative(i, j),
        })
        .collect()
}

fn run_table(a: &TableArgs) -> Result<(), Error> {
    let mut outputs = Vec::new();
    if let Some(j) = &a.json {
        outputs.push(("--json", j.as_path()));
    }
    if let Some(p) = &a.png {
        outputs.push(("--png", p.as_path()));
    }
    crate::check_outputs(&outputs, &[])?;
    if a.steps < 4 {
        return Err(Error::InvalidInput(format!(
            "--steps {}: at least 4 (one per checkpoint)",
            a.steps
        )));
    }
    let opts = table::TableOptions::default()
        .filter_seeds(a.seeds)
        .ml_seeds(a.ml_seeds)
        .particles(a.particles)
        .checkpoints((1..=4).map(|k| a.steps * k / 4).collect());
    let t0 = std::time::Instant::now();
    let results = table::run_table(&opts, &|done, all| {
        eprintln!(
            "  cell {done} of {all} done ({:.0} s)",
            t0.elapsed().as_secs_f64()
        );
    })?;
    println!(
        "errors of the relative poses to camera 0 (median over seeds [min, max]): position mm / z axis deg"
    );
    println!(
        "{:<18} {:>7} {:>7} {:>6}  {:>28}  {:>24}  {:>8}",
        "estimator", "σ_depth", "σ_image", "steps", "position mm", "z axis deg", "ms"
    );
    for r in &results {
        println!(
            "{:<18} {:>7} {:>7} {:>6}  {:>9.1} [{:>7.1}, {:>7.1}]  {:>7.3} [{:>6.3}, {:>6.3}]  {:>8.2}",
            r.estimator,
            r.sigma_depth,
            r.sigma_image,
            r.steps,
            r.median_position_mm,
            r.range_position_mm[0],
            r.range_position_mm[1],
            r.median_z_axis_deg,
            r.range_z_axis_deg[0],
            r.range_z_axis_deg[1],
            r.ms
        );
    }
    if let Some(j) = &a.json {
        let v = serde_json::json!({
            "filter_seeds": a.seeds, "ml_seeds": a.ml_seeds, "particles": a.particles,
            "steps": a.steps, "cells": results,
        });
        write(j, &serde_json::to_string_pretty(&v).unwrap_or_default())?;
    }
    if let Some(p) = &a.png {
        d2reg::cameras::png::render_table(&results, p)?;
        println!("picture: {}", p.display());
    }
    Ok(())
}
