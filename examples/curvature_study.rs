//! Do the target's curvature estimates change what the quadric metric gives? The quadric's
//! tangential rows are weighted by the principal curvatures of the model sample, so a noisier
//! or a more smoothed estimate changes every step. This study registers the bunny pairs with
//! `Metric::Quadric` from the starts of `examples/metric_study.rs` (plus 60°, 75° and 90°, where
//! starts begin to fail), the target's curvatures estimated with several neighbourhoods on the
//! same normals. Two controls: the curvatures set to zero (the quadric's tangential weights
//! vanish and it is point-to-plane in three rows) and point-to-plane itself. It prints the
//! estimate of each variant (median |k1|, |k2|, fit residual, stability) and, per pair, variant
//! and start angle, successes / median iterations of the successes / cap hits, as markdown.
//!
//!     cargo run --release --example curvature_study [-- --voxel 0.003]

use std::time::Instant;

use d2reg::cpu::CpuBackend;
use d2reg::preprocess::{
    estimate_curvatures, CurvatureOptions, CurvatureReport, Neighborhood, ResolvedNeighborhood,
};
use d2reg::registration::prepare_target;
use d2reg::{register_with, Metric, PointCloud, RegistrationOptions};

#[path = "common/bunny.rs"]
mod bunny;
use bunny::{load, pose, starts, voxel_arg, Tally};

/// How the target's curvatures are made for one row of the study.
#[derive(Clone, Copy)]
enum Variant {
    /// `estimate_curvatures` with this neighbourhood, registered with the quadric.
    Estimated(Neighborhood),
    /// Every curvature zero, registered with the quadric.
    Zero,
    /// No curvatures, registered with point-to-plane.
    Plane,
}

impl Variant {
    fn label(self) -> String {
        match self {
            Variant::Estimated(Neighborhood::Knn(k)) => format!("quadric, {k}-NN"),
            Variant::Estimated(Neighborhood::Spacings(s)) => format!("quadric, {s} spacings"),
            Variant::Estimated(Neighborhood::Radius(r)) => format!("quadric, r = {r}"),
            Variant::Estimated(Neighborhood::Auto) => "quadric, Auto (default)".into(),
            Variant::Zero => "quadric, κ = 0".into(),
            Variant::Plane => "plane".into(),
        }
    }

    fn metric(self) -> Metric {
        match self {
            Variant::Plane => Metric::Plane,
            _ => Metric::Quadric,
        }
    }
}

/// The target of one variant: `base` (normals estimated as the registration's default does)
/// with the variant's curvatures, and the report of their estimate.
fn target_for(
    base: &PointCloud,
    variant: Variant,
) -> Result<(PointCloud, Option<CurvatureReport>), d2reg::Error> {
    let mut t = base.clone();
    let report = match variant {
        Variant::Estimated(neighborhood) => Some(estimate_curvatures(
            &mut t,
            &CurvatureOptions::default().neighborhood(neighborhood),
        )?),
        Variant::Zero => {
            // The frames are kept from the default estimate: with κ = 0 their weights are zero,
            // so only the normal row acts and the frames cannot matter.
            estimate_curvatures(&mut t, &CurvatureOptions::default())?;
            let flat = t
                .curvatures()
                .expect("just estimated")
                .iter()
                .map(|c| d2reg::Curvature {
                    k1: 0.0,
                    k2: 0.0,
                    ..*c
                })
                .collect();
            t.set_curvatures(Some(flat))?;
            None
        }
        Variant::Plane => None,
    };
    Ok((t, report))
}

fn neighborhood_text(n: ResolvedNeighborhood) -> String {
    match n {
        ResolvedNeighborhood::Knn(k) => format!("{k}-NN"),
        ResolvedNeighborhood::Radius(r) => format!("r = {:.1} mm", r * 1e3),
    }
}

fn main() -> Result<(), d2reg::Error> {
    let voxel = voxel_arg();
    let starts_per_angle = 8;
    // 5° to 45° as in metric_study, where every metric succeeds; 60° to 90° where starts
    // begin to fail, so that a difference in basin can show.
    let angles = [5.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0];
    let variants = [
        Variant::Estimated(Neighborhood::Knn(10)),
        Variant::Estimated(Neighborhood::Knn(15)),
        Variant::Estimated(Neighborhood::Auto),
        Variant::Estimated(Neighborhood::Knn(60)),
        Variant::Estimated(Neighborhood::Spacings(10.0)),
        Variant::Zero,
        Variant::Plane,
    ];

    // Normals once, as the registration's default makes them, so the variants differ only in
    // their curvatures.
    let mut base = load("bun000.ply", voxel)?;
    prepare_target(&mut base, Metric::Plane)?;

    // Is the Auto row the quadric that metric_study measures? prepare_target(Quadric) runs
    // normals and curvatures in one shared pass; check that it gives the same numbers.
    let mut default = load("bun000.ply", voxel)?;
    prepare_target(&mut default, Metric::Quadric)?;
    let (auto, _) = target_for(&base, Variant::Estimated(Neighborhood::Auto))?;
    let same = default.normals() == auto.normals() && default.curvatures() == auto.curvatures();
    println!(
        "bun000: {} points{}; Auto equals prepare_target(Quadric): {}\n",
        base.len(),
        voxel.map_or(String::new(), |v| format!(" ({} mm voxel)", v * 1e3)),
        if same { "yes" } else { "no" }
    );

    let mut targets = Vec::new();
    println!("| variant | neighbourhood | median radius | median \\|k1\\| | median \\|k2\\| | median fit residual | stability | degenerate |");
    println!("|---|---|---|---|---|---|---|---|");
    for &v in &variants {
        let (t, report) = target_for(&base, v)?;
        if let Some(r) = report {
            println!(
                "| {} | {} | {:.2} mm | {:.1} /m | {:.1} /m | {:.1} µm | {:.2} | {} |",
                v.label(),
                neighborhood_text(r.neighborhood),
                r.median_radius * 1e3,
                r.median_abs_k1,
                r.median_abs_k2,
                r.median_residual_rms * 1e6,
                r.stability,
                r.degenerate
            );
        }
        targets.push((v, t));
    }
    println!();

    let header: String = angles.iter().map(|a| format!(" {a}° |")).collect();
    println!(
        "Cells: successes (of {starts_per_angle}) · median iterations of the successes · cap hits.\n"
    );
    println!("| pair | variant |{header} seconds |");
    println!("|---|---|{}---|", "---|".repeat(angles.len()));
    for src_name in ["bun045.ply", "bun315.ply"] {
        let source = load(src_name, voxel)?;
        let truth = pose("bun000.ply").inverse() * pose(src_name);
        // All targets share positions, so the starts are the same poses for every variant.
        let all_starts: Vec<_> = angles
            .iter()
            .map(|&deg| starts(&base, &truth, deg, starts_per_angle))
            .collect();
        for (v, target) in &targets {
            let clock = Instant::now();
            let mut row = String::new();
            for starts in &all_starts {
                let mut t = Tally::default();
                for init in starts {
                    let mut be = CpuBackend::new(None)?;
                    let opts = RegistrationOptions::default()
                        .metric(v.metric())
                        .initial(*init)
                        .max_iterations(100);
                    t.add(&register_with(&mut be, &source, target, &opts)?, &truth);
                }
                let (ok, cap, med) = (t.ok, t.cap, t.median());
                row.push_str(&format!(" {ok} · {med} · {cap} |"));
            }
            let secs = clock.elapsed().as_secs_f64();
            println!("| {src_name} → bun000 | {} |{row} {secs:.1} |", v.label());
        }
    }
    Ok(())
}
