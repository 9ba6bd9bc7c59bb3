//! `d2reg eval 3dmatch DIR ...`: the registration benchmark over a directory in 3DMatch's
//! layout (see `d2reg::eval`).

use std::path::PathBuf;

use d2reg::eval::{self, Benchmark, Criteria, PairResult, Selection, Summary};
use d2reg::global::{FeatureNormals, GlobalMethod, GlobalOptions, Ranking};
use d2reg::{BackendChoice, Error, RegistrationOptions};
use serde_json::json;

/// Arguments of `d2reg eval`.
#[derive(clap::Args)]
pub struct EvalArgs {
    #[command(subcommand)]
    pub what: EvalWhat,
}

/// What to evaluate.
#[derive(clap::Subcommand)]
pub enum EvalWhat {
    /// Global registration on the 3DMatch / 3DLoMatch pairs of DIR: registration recall
    /// (rotation ≤ 15° and translation ≤ 30 cm), the original protocol's RMSE recall (≤ 0.2 m,
    /// from gt.info), median errors of the successes, the matches' inlier ratio and the time
    /// per pair (everything but reading the files), per scene and overall.
    #[command(name = "3dmatch")]
    ThreeDMatch(ThreeDMatchArgs),
}

/// Which pair lists.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Lists {
    /// Overlap > 30%.
    #[value(name = "3dmatch")]
    ThreeDMatch,
    /// Overlap 10-30%.
    #[value(name = "3dlomatch")]
    ThreeDLoMatch,
    /// Both.
    Both,
}

/// Arguments of `d2reg eval 3dmatch`.
#[derive(clap::Args)]
pub struct ThreeDMatchArgs {
    /// The benchmark directory: DIR/fragments/<scene>/cloud_bin_<k>.ply and
    /// DIR/benchmarks/<3DMatch|3DLoMatch>/<scene>/gt.log.
    pub dir: PathBuf,
    /// Pair lists to run.
    #[arg(long, value_enum, default_value = "both")]
    pub benchmark: Lists,
    /// Only this scene (repeatable; default: every scene).
    #[arg(long)]
    pub scene: Vec<String>,
    /// At most N pairs per scene and list, spread evenly over the list.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Backend: auto, cpu or gpu.
    #[arg(long, default_value = "auto")]
    pub backend: BackendChoice,
    /// Threads of the CPU backend (default: all CPUs).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Global searches: both (FPFH + SC², and the SO(3) multi-start), sc2, fpfh (FPFH + RANSAC),
    /// multistart or all.
    #[arg(long, default_value = "both")]
    pub global_method: GlobalMethod,
    /// Voxel size of the global searches (default: the voxel that leaves about 4,000 points of
    /// the larger cloud).
    #[arg(long)]
    pub global_voxel: Option<f64>,
    /// Seed of the global RANSAC.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// FPFH radius, in global voxels (default: the library's).
    #[arg(long)]
    pub feature_radius: Option<f64>,
    /// Inlier distance of SC² and RANSAC, in global voxels (default: the library's).
    #[arg(long)]
    pub inlier_distance: Option<f64>,
    /// Verified candidates refined coarsely (default: the library's).
    #[arg(long)]
    pub refine: Option<usize>,
    /// SC² seeds (default: the library's).
    #[arg(long)]
    pub seeds: Option<usize>,
    /// Of the SC² seeds, those from the most distinctive matches (default: the library's).
    #[arg(long)]
    pub distinctive_seeds: Option<usize>,
    /// How candidates are ranked: plane-fit (the default) or fitness (d2reg's ranking before
    /// 2026-12-22).
    #[arg(long, default_value = "plane-fit")]
    pub ranking: Ranking,
    /// Where the features' normals point: sensor (the default: the cloud's viewpoint, else the
    /// origin of its coordinates) or centroid (d2reg's convention before 2026-12-22).
    #[arg(long, default_value = "sensor")]
    pub feature_normals: FeatureNormals,
    /// The most FPFH matches (default: the library's).
    #[arg(long)]
    pub max_matches: Option<usize>,
    /// Write the results (every pair and the summaries) as JSON to this file, or - for stdout
    /// (the table then goes to stderr).
    #[arg(long)]
    pub json: Option<String>,
}

pub fn run(args: &EvalArgs) -> Result<(), Error> {
    match &args.what {
        EvalWhat::ThreeDMatch(a) => three_d_match(a),
    }
}

fn table(summaries: &[Summary]) -> String {
    let mut s = String::from(
        "list       scene                                       pairs  recall  rmse-recall  med RE  med TE   inlier%  med ms\n",
    );
    let opt = |v: Option<f64>, scale: f64, prec: usize| {
        v.map_or_else(|| "-".to_string(), |x| format!("{:.*}", prec, x * scale))
    };
    for x in summaries {
        s.push_str(&format!(
            "{:<10} {:<43} {:>5}  {:>5.1}%  {:>11}  {:>6}  {:>6}  {:>7.1}  {:>6.0}\n",
            x.benchmark.dir_name(),
            x.scene,
            x.pairs,
            100.0 * x.recall,
            opt(x.rmse_recall, 100.0, 1).to_string() + "%",
            opt(x.median_rotation_error_deg, 1.0, 2),
            opt(x.median_translation_error, 100.0, 1),
            100.0 * x.median_match_inlier_ratio,
            x.median_time_ms
        ));
    }
    s.push_str("(RE degrees, TE cm, medians of the successes; inlier%: median share of FPFH matches within 10 cm of the truth)\n");
    s
}

fn three_d_match(args: &ThreeDMatchArgs) -> Result<(), Error> {
    let threads = crate::clamp_threads(args.threads)?;
    if let Some(j) = args.json.as_deref().filter(|j| *j != "-") {
        crate::check_outputs(&[("--json", std::path::Path::new(j))], &[])?;
    }
    if args.limit == Some(0) {
        return Err(Error::InvalidInput("--limit must be at least 1".into()));
    }
    let selection = Selection {
        benchmarks: match args.benchmark {
            Lists::ThreeDMatch => vec![Benchmark::ThreeDMatch],
            Lists::ThreeDLoMatch => vec![Benchmark::ThreeDLoMatch],
            Lists::Both => Vec::new(),
        },
        scenes: args.scene.clone(),
        limit: args.limit,
    };
    let pairs = eval::discover(&args.dir, &selection)?;
    let criteria = Criteria::default();
    let d = GlobalOptions::default();
    let opts = GlobalOptions::default()
        .feature_radius_voxels(args.feature_radius.unwrap_or(d.feature_radius_voxels))
        .inlier_distance_voxels(args.inlier_distance.unwrap_or(d.inlier_distance_voxels))
        .refine(args.refine.unwrap_or(d.refine))
        .max_matches(args.max_matches.unwrap_or(d.max_matches))
        .seeds(args.seeds.unwrap_or(d.seeds))
        .distinctive_seeds(args.distinctive_seeds.unwrap_or(d.distinctive_seeds))
        .ranking(args.ranking)
        .feature_normals(args.feature_normals)
        .method(args.global_method)
        .voxel(args.global_voxel)
        .seed(args.seed)
        .registration(
            RegistrationOptions::default()
                .backend(args.backend)
                .threads(threads),
        );
    let pool = d2reg::cpu::backend::thread_pool(threads)?;
    let work = || -> Result<Vec<PairResult>, Error> {
        let mut backend = d2reg::make_backend(args.backend, threads)?;
        let bar = indicatif::ProgressBar::new(pairs.len() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} pairs, {msg} [{elapsed} / ~{eta}]",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let mut results = Vec::with_capacity(pairs.len());
        let mut ok = 0usize;
        for p in &pairs {
            let r = eval::evaluate_pair(backend.as_mut(), p, &opts, &criteria)?;
            ok += r.success as usize;
            if let Some(e) = &r.error {
                bar.suspend(|| log::warn!("{} ({}, {}): {e}", p.scene, p.i, p.j));
            }
            results.push(r);
            bar.set_message(format!(
                "recall {:.1}%",
                100.0 * ok as f64 / results.len() as f64
            ));
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok(results)
    };
    let results = match &pool {
        Some(p) => p.install(work)?,
        None => work()?,
    };
    let summaries = eval::summarize(&results, &criteria);
    let text = table(&summaries);
    let to_stdout = args.json.as_deref() == Some("-");
    if to_stdout {
        eprint!("{text}");
    } else {
        print!("{text}");
    }
    if let Some(j) = &args.json {
        let doc = json!({
            "dir": args.dir.display().to_string(),
            "criteria": criteria,
            "threads": threads,
            "backend": crate::label(&args.backend),
            "global_method": crate::label(&args.global_method),
            "ranking": crate::label(&args.ranking),
            "feature_normals": crate::label(&args.feature_normals),
            "summaries": summaries,
            "pairs": results,
        });
        let s =
            serde_json::to_string_pretty(&doc).map_err(|e| Error::InvalidInput(e.to_string()))?;
        if to_stdout {
            println!("{s}");
        } else {
            std::fs::write(j, s + "\n")
                .map_err(|e| Error::InvalidInput(format!("--json {j}: {e}")))?;
        }
    }
    Ok(())
}
