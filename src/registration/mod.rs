//! The registration loop in the squared distance field.
//!
//! ```text
//! data points (source, centred) ─┐
//! model (target) → field per stage ─→ linearize → (H, b, cost) → damped GN step → pose update
//!                                   ↑______________________________________________|
//! ```
//! A coarse-to-fine schedule of maximum correspondence distances drives it: each stage has its
//! own field (coarser cells for wider bands), and the last stage admits only pairs a few point
//! spacings apart, so that partial overlap does not bias the result. Each step is accepted only
//! if the truncated cost (inliers' robust cost plus `ρ(max distance)` for every point without a
//! correspondence) decreases; otherwise the damping grows. This rules out cycling between two
//! correspondence sets: when no step decreases the cost the stage stops on its best pose.
//!
//! The module is split along its seams: `options` (what the caller sets), `result` (what comes
//! back), `validate` (the checks of the inputs), `schedule` (the stages' distances, fields and
//! tolerances), `setup` (what a loop derives once), `run` (the stage loop), `evaluate` (scoring
//! a pose without the field); the public items are all re-exported here, at
//! `d2reg::registration::X`.

use std::sync::Arc;
use std::time::Instant;

use glam::{DVec3, Vec3};
use nalgebra::{Isometry3, Matrix6, Translation3};
use serde::Serialize;

use crate::backend::{make_backend, recoverable_on_cpu, Backend, BackendChoice, BackendReport};
use crate::cloud::PointCloud;
use crate::cpu::backend::in_pool;
use crate::error::Error;
use crate::field::{FieldOptions, Model, SquaredDistanceField};
use crate::metric::{robust_weight_cost, Metric, RobustKernel};
use crate::se3;
use crate::solver::{degeneracy, solve_step, Degeneracy, DofMask};
use crate::stage::{LinearSystem, LinearizeParams};

mod evaluate;
mod options;
mod result;
mod run;
mod schedule;
mod setup;
mod validate;

pub use evaluate::{correspondences, evaluate, Correspondence, Evaluation};
pub use options::{
    auto_coarse_stride, OnStage, RegistrationOptions, StageProgress, COARSE_MIN_POINTS,
    COARSE_MIN_POINTS_GIVEN,
};
pub use result::{IterationRecord, Registration, StageReport, StopReason, Timings};
#[cfg(test)]
use run::run_stage;
pub use run::{mad_scale, register_with};
pub(crate) use run::{run_schedule, StageRules, StageRun, StageSource};
pub(crate) use schedule::{field_plan, schedule, stage_plan, stage_tolerance};
#[cfg(test)]
use setup::coarse_first;
pub(crate) use setup::{setup, setup_target, Outcome, Setup, TargetSetup};
pub use validate::{check_cloud, usable_direction};
pub(crate) use validate::{check_pose, describe_frames, frame_problem, unusable_frames};

/// Estimates what `metric` needs on the target and is missing: normals (oriented toward the
/// cloud's recorded viewpoint when it has one; the quadric form does not depend on their sign)
/// and principal curvatures. Normals or curvature frames the target carries but `metric`
/// cannot use (NaN, zero length) are handled first, with a warning: up to a tenth of the
/// points, those points are removed from `target`; beyond, those entries are estimated anew
/// for every point. Returns the milliseconds spent.
///
/// Runs on the caller's current rayon pool (rayon's global pool unless the caller is inside
/// another); [`prepare_target_with`] runs it on a pool of [`RegistrationOptions::threads`].
pub fn prepare_target(target: &mut PointCloud, metric: Metric) -> Result<f64, Error> {
    use crate::preprocess::{estimate_curvatures, CurvatureOptions, NormalOptions, Orientation};
    let t = Instant::now();
    let normals = NormalOptions {
        orientation: if target.viewpoint().is_some() {
            Orientation::FileViewpoint
        } else {
            Orientation::None
        },
        ..Default::default()
    };
    // Unusable normals or frames in the input (NaN, zero): a few points that carry them are
    // left out, as PCL's removeNaNNormalsFromPointCloud does, which keeps the file's other
    // normals; past a tenth of the points they are all estimated anew, as if absent.
    let normals_only = if metric == Metric::Point {
        Metric::Point
    } else {
        Metric::Plane
    };
    for m in [normals_only, metric] {
        let Some((what, bad)) = unusable_frames(target, m) else {
            continue;
        };
        let problem = describe_frames(target, what, &bad);
        let n = target.len();
        if bad.len() * 10 <= n {
            log::warn!("{problem}: leaving those {} target points out", bad.len());
            let mut bad = bad.into_iter().peekable();
            let keep: Vec<usize> = (0..n)
                .filter(|&i| {
                    let drop = bad.peek() == Some(&i);
                    if drop {
                        bad.next();
                    }
                    !drop
                })
                .collect();
            *target = target.gather(&keep);
        } else {
            log::warn!("{problem}: estimating the target's {what}s from its points instead");
            if what == "normal" {
                target.set_normals(None)?;
            }
            target.set_curvatures(None)?;
        }
    }
    match metric {
        Metric::Point => {}
        // The passes keep their neighbour graph for the model `setup` packs next.
        Metric::Plane if target.normals().is_none() => {
            crate::preprocess::normals::estimate_normals_for_model(target, &normals)?;
        }
        Metric::Quadric if target.normals().is_none() => {
            crate::preprocess::curvature::estimate_normals_and_curvatures_for_model(
                target,
                &normals,
                &CurvatureOptions::default(),
            )?;
        }
        Metric::Quadric if target.curvatures().is_none() => {
            estimate_curvatures(target, &CurvatureOptions::default())?;
        }
        _ => {}
    }
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

/// [`prepare_target`] for `opts.metric`, on a pool of `opts.threads` threads (see
/// [`RegistrationOptions::threads`]).
pub fn prepare_target_with(
    target: &mut PointCloud,
    opts: &RegistrationOptions,
) -> Result<f64, Error> {
    in_pool(opts.threads, || prepare_target(target, opts.metric))?
}

/// Registers `source` to `target`, first estimating the target normals and curvatures the
/// metric needs, on the backend that `opts.backend` asks for (`Auto`: a GPU if one is present,
/// else the CPU). For full control build a backend and call [`register_with`].
///
/// # Example
/// ```
/// use d2reg::{register, se3, synthetic, BackendChoice, Metric, RegistrationOptions};
/// let target = synthetic::model(60);
/// let motion = se3::exp(&nalgebra::Vector6::new(0.05, 0.0, 0.02, 0.03, 0.0, 0.0));
/// let source = synthetic::scan(3000, -0.5, 0.0, &motion, 1);
/// let opts = RegistrationOptions::default().metric(Metric::Plane).backend(BackendChoice::Cpu);
/// let r = register(&source, &target, &opts)?;
/// let (rot, trans) = se3::distance(&r.transform, &motion.inverse());
/// assert!(r.converged && rot < 1e-3 && trans < 1e-3);
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    // One pool for the preparation and the registration: the bound holds for the whole call.
    in_pool(opts.threads, || {
        let mut target = target.clone();
        let pre = prepare_target(&mut target, opts.metric)?;
        let mut r = register_prepared(source, &target, opts)?;
        r.timings.preprocess += pre;
        r.timings.total += pre;
        Ok(r)
    })?
}

/// [`register`] for a target that already carries what the metric needs. Under
/// `BackendChoice::Auto`, a GPU that runs out of memory, is lost, or cannot hold the inputs
/// mid-registration is replaced by the CPU, which reruns the registration; the result says so
/// in `backend.fallback` ([`crate::backend::recoverable_on_cpu`]).
pub fn register_prepared(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    in_pool(opts.threads, || {
        register_prepared_here(source, target, opts)
    })?
}

/// [`register_prepared`] on the calling thread's current pool.
fn register_prepared_here(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    let mut backend = make_backend(opts.backend, opts.threads)?;
    match register_with(backend.as_mut(), source, target, opts) {
        Err(e) if opts.backend == BackendChoice::Auto && recoverable_on_cpu(&e) => {
            log::warn!("GPU registration failed ({e}); rerunning on the CPU");
            let mut cpu = crate::cpu::CpuBackend::new(opts.threads)?
                .with_fallback(format!("the GPU failed: {e}"));
            register_with(&mut cpu, source, target, opts)
        }
        r => r,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_ends_at_the_last_distance() {
        let s = schedule(1.0, 0.01, 3.0);
        assert_eq!(*s.last().unwrap(), 0.01);
        assert!(s.windows(2).all(|w| w[0] > w[1]));
        assert_eq!(schedule(0.01, 0.01, 3.0), vec![0.01]);
    }

    #[test]
    fn mad_of_a_gaussian_is_its_sigma() {
        // Half-normal magnitudes of N(0, 0.5): median of |e| ≈ 0.6745 σ.
        let v: Vec<f32> = (1..2000)
            .map(|i| {
                let u = i as f64 / 2000.0;
                // Inverse CDF of the half-normal at u, by bisection on erf.
                let (mut lo, mut hi) = (0.0f64, 10.0f64);
                for _ in 0..60 {
                    let m = 0.5 * (lo + hi);
                    if libm_erf(m / 2f64.sqrt()) < u {
                        lo = m
                    } else {
                        hi = m
                    }
                }
                (0.5 * lo) as f32
            })
            .collect();
        let s = mad_scale(&v).unwrap();
        assert!((s - 0.5).abs() < 0.01, "{s}");
    }

    // Abramowitz–Stegun 7.1.26 (|error| < 1.5e-7), enough for the test above.
    fn libm_erf(x: f64) -> f64 {
        let t = 1.0 / (1.0 + 0.3275911 * x);
        1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t
            + 0.254829592)
            * t
            * (-x * x).exp()
    }

    /// A normal-equation model along x: H = I, b_x = `overshoot` · t (so the Gauss–Newton step
    /// is −overshoot · t), with the cost that `cost(t)` reports at the pose's translation t.
    fn stage_on(
        overshoot: f64,
        cost: impl Fn(f64) -> f64,
        tol: (f64, f64),
    ) -> (StopReason, usize, Vec<IterationRecord>, f64) {
        stage_with(overshoot, cost, tol, &RegistrationOptions::default())
    }

    /// [`stage_on`] under `opts` (its iteration cap and cost tolerance).
    fn stage_with(
        overshoot: f64,
        cost: impl Fn(f64) -> f64,
        tol: (f64, f64),
        opts: &RegistrationOptions,
    ) -> (StopReason, usize, Vec<IterationRecord>, f64) {
        let sys = |t: f64| LinearSystem {
            h: nalgebra::Matrix6::identity(),
            b: nalgebra::Vector6::new(0.0, 0.0, 0.0, overshoot * t, 0.0, 0.0),
            cost: cost(t),
            inliers: 100,
            sq_dist: 0.0,
        };
        let mut lin = |p: &Isometry3<f64>| Ok(sys(p.translation.vector.x));
        let mut pose = Isometry3::translation(1.0, 0.0, 0.0);
        let mut history = Vec::new();
        let (reason, _, iters) =
            run_stage(&mut lin, &mut pose, 0, 100, 0.0, tol, opts, &mut history).unwrap();
        (reason, iters, history, pose.translation.vector.x)
    }

    #[test]
    fn a_step_below_the_tolerances_stops_the_stage() {
        // Gauss–Newton on t²: the first step lands on t ≈ 0 (1.0 long, less the 1e-6 damping,
        // far above the tolerance); the second is about 1e-6 and settles the stage.
        let (reason, iters, h, t) = stage_on(1.0, |t| t * t, (1e-5, 1e-5));
        assert_eq!(reason, StopReason::SmallStep);
        assert_eq!(iters, 2);
        assert!((h[0].translation_step - 1.0).abs() < 1e-5);
        assert!(h[1].translation_step < 1e-5);
        assert!(t.abs() < 1e-9);
        // The same steps under a tolerance of 2 settle at once.
        let (reason, iters, _, _) = stage_on(1.0, |t| t * t, (1e-5, 2.0));
        assert_eq!((reason, iters), (StopReason::SmallStep, 1));
    }

    #[test]
    fn three_small_cost_changes_in_a_row_stop_the_stage() {
        // Steps halve t (0.5, 0.25, 0.125: far above the step tolerance), but the cost barely
        // moves: after the third such step the stage stops as converged.
        let flat = |t: f64| 1.0 + 1e-9 * t * t;
        let (reason, iters, h, _) = stage_on(0.5, flat, (1e-9, 1e-9));
        assert_eq!(reason, StopReason::SmallCostChange);
        assert!(reason.converged());
        assert_eq!(iters, 3);
        assert!(h.iter().all(|r| r.accepted && r.translation_step > 0.1));
        // The rule counts relative changes: the same curve under a tolerance below them runs on.
        let opts = RegistrationOptions::default()
            .cost_tolerance(1e-12)
            .max_iterations(6);
        let (reason, iters, _, _) = stage_with(0.5, flat, (1e-9, 1e-9), &opts);
        assert_eq!((reason, iters), (StopReason::IterationCap, 6));
    }

    #[test]
    fn the_iteration_cap_stops_a_stage_that_still_descends() {
        // A tenth of the way to t = 0 per step: the cost falls by 19% each time, so only the cap
        // ends the stage, which is then not converged.
        let opts = RegistrationOptions::default().max_iterations(5);
        let (reason, iters, h, t) = stage_with(0.1, |t| t * t, (1e-9, 1e-9), &opts);
        assert_eq!(reason, StopReason::IterationCap);
        assert!(!reason.converged());
        assert_eq!((iters, h.len()), (5, 5));
        assert!((t - 0.9f64.powi(5)).abs() < 1e-5, "{t}");
    }

    #[test]
    fn on_stage_reports_every_stage_in_order() {
        use crate::cpu::CpuBackend;
        use std::sync::{Arc, Mutex};
        let target = crate::synthetic::model(80);
        let motion = se3::exp(&nalgebra::Vector6::new(0.1, 0.0, 0.05, 0.02, 0.0, 0.0));
        let source = crate::synthetic::scan(5_000, -0.6, 0.0, &motion, 3);
        let seen = Arc::new(Mutex::new(Vec::new()));
        let log = seen.clone();
        let opts = RegistrationOptions::default()
            .metric(Metric::Plane)
            .on_stage(Some(OnStage::new(move |p: &StageProgress| {
                let s = p.report;
                log.lock()
                    .unwrap()
                    .push((p.index, p.count, s.iterations, s.reason));
            })));
        let r =
            register_with(&mut CpuBackend::new(None).unwrap(), &source, &target, &opts).unwrap();
        let seen = seen.lock().unwrap();
        let n = r.stages.len();
        assert!(n > 1, "a schedule of one stage tests little");
        let want: Vec<_> = (r.stages.iter().enumerate())
            .map(|(i, s)| (i, n, s.iterations, s.reason))
            .collect();
        assert_eq!(*seen, want);
    }

    #[test]
    fn a_registration_that_hits_the_cap_says_so() {
        use crate::cpu::CpuBackend;
        let target = crate::synthetic::model(80);
        let motion = se3::exp(&nalgebra::Vector6::new(0.1, 0.0, 0.05, 0.02, 0.0, 0.0));
        let source = crate::synthetic::scan(5_000, -0.6, 0.0, &motion, 3);
        let run = |max_iterations: usize| {
            let opts = RegistrationOptions::default()
                .metric(Metric::Plane)
                .max_iterations(max_iterations);
            register_with(&mut CpuBackend::new(None).unwrap(), &source, &target, &opts).unwrap()
        };
        let capped = run(1);
        assert!(capped.hit_iteration_cap);
        assert!(capped.stages.iter().all(|s| s.iterations == 1));
        assert_eq!(capped.reason, StopReason::IterationCap);
        assert!(!capped.converged);
        let free = run(50);
        assert!(!free.hit_iteration_cap, "{:?}", free.stages);
        assert!(free.converged);
    }

    #[test]
    fn a_rejected_step_is_retried_shorter_not_proposed_again() {
        // The full step overshoots to t = −1.5 (cost 2.25 > 1) and is rejected; the retry must
        // be a different, halved step (to t = −0.25), which is accepted.
        let (_, _, h, _) = stage_on(2.5, |t| t * t, (1e-9, 1e-9));
        assert!(!h[0].accepted);
        assert!((h[0].translation_step - 2.5).abs() < 1e-4);
        assert!(h[1].accepted, "the halved step is accepted");
        assert!(
            (h[1].translation_step - 1.25).abs() < 1e-4,
            "retry step {} is not half of 2.5",
            h[1].translation_step
        );
    }

    #[test]
    fn a_stage_whose_steps_all_fail_stops_after_two_evaluations() {
        // Every move raises the cost (alternating correspondences): the full and the halved step
        // both fail, and the stage stops on the starting pose.
        let (reason, iters, h, t) =
            stage_on(2.5, |t| if t == 1.0 { 1.0 } else { 5.0 }, (1e-9, 1e-9));
        assert_eq!(reason, StopReason::NoDecrease);
        assert_eq!(iters, 2);
        assert!(h.iter().all(|r| !r.accepted));
        assert_eq!(t, 1.0);
        // A failed step already within ten times the tolerance ends the stage at once.
        let (reason, iters, _, _) =
            stage_on(2.5, |t| if t == 1.0 { 1.0 } else { 5.0 }, (1e-9, 1.0));
        assert_eq!(reason, StopReason::NoDecrease);
        assert_eq!(iters, 1);
    }

    #[test]
    fn one_field_per_cell_with_the_widest_band() {
        let (w, sf) = field_plan(&[(2.0, 0.5), (0.7, 0.5), (0.2, 0.1)], 99);
        let got: Vec<(f32, f32, u64)> = w.iter().map(|o| (o.cell, o.band, o.max_bytes)).collect();
        assert_eq!(got, [(0.5, 2.0, 99), (0.1, 0.2, 99)]);
        assert_eq!(sf, [0, 0, 1]);
        let (w, sf) = field_plan(&[(0.3, 0.1), (1.0, 0.1)], 1);
        assert_eq!((w.len(), w[0].band, sf), (1, 1.0, vec![0, 0]));
    }

    #[test]
    fn the_coarse_subset_leads_the_data_and_the_rest_follows_in_order() {
        let pts: Vec<Vec3> = (0..11).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
        let (d, n) = coarse_first(&pts, Vec3::new(1.0, 0.0, 0.0), 4);
        let x: Vec<f32> = d.iter().map(|p| p.x + 1.0).collect();
        assert_eq!(n, 3);
        assert_eq!(x, [0., 4., 8., 1., 2., 3., 5., 6., 7., 9., 10.]);
        let (d1, n1) = coarse_first(&pts, Vec3::ZERO, 1);
        assert_eq!((d1, n1), (pts.clone(), 11));
        assert_eq!(auto_coarse_stride(4095), 1);
        assert_eq!(auto_coarse_stride(3 * COARSE_MIN_POINTS), 3);
        assert_eq!(auto_coarse_stride(100 * COARSE_MIN_POINTS), 4);
    }

    #[test]
    fn coarse_stages_linearize_the_subset_and_the_last_stage_every_point() {
        use crate::cpu::CpuBackend;
        let target = crate::synthetic::model(120);
        let motion = se3::exp(&nalgebra::Vector6::new(
            0.05, -0.03, 0.02, 0.03, 0.01, -0.02,
        ));
        let source = crate::synthetic::scan(20_000, -0.6, 0.0, &motion, 3);
        let run = |stride: Option<usize>| {
            let opts = RegistrationOptions::default()
                .metric(Metric::Plane)
                .coarse_stride(stride);
            register_with(&mut CpuBackend::new(None).unwrap(), &source, &target, &opts).unwrap()
        };
        let auto = run(None);
        let every = run(Some(1));
        let last = auto.stages.len() - 1;
        assert!(last > 0, "the schedule has coarse stages");
        for h in &auto.history {
            if h.stage < last {
                assert!(
                    h.inliers <= 5_000,
                    "coarse stage matched {} points",
                    h.inliers
                );
            } else {
                assert!(
                    h.inliers > 15_000,
                    "last stage matched {} points",
                    h.inliers
                );
            }
        }
        assert!(every.history[0].inliers > 15_000);
        for r in [&auto, &every] {
            let (rot, tr) = se3::distance(&r.transform, &motion.inverse());
            assert!(r.converged && rot < 1e-4 && tr < 1e-4, "{rot} {tr}");
            assert!(r.fitness > 0.9, "fitness {}", r.fitness);
        }
        let bad = RegistrationOptions::default().coarse_stride(0);
        let e = register_with(&mut CpuBackend::new(None).unwrap(), &source, &target, &bad);
        assert!(matches!(e, Err(Error::InvalidInput(m)) if m.contains("coarse stride")));
        // A stride that would leave the coarse stages a handful of points is refused by name,
        // rather than ending the schedule in a coarse stage without correspondences.
        let n = source.len();
        let most = n / COARSE_MIN_POINTS_GIVEN;
        let sparse = |stride| RegistrationOptions::default().coarse_stride(stride);
        let e = register_with(
            &mut CpuBackend::new(None).unwrap(),
            &source,
            &target,
            &sparse(most + 1),
        );
        assert!(
            matches!(&e, Err(Error::InvalidInput(m)) if m.contains(&format!("at most {most}"))),
            "{e:?}"
        );
        let r = register_with(
            &mut CpuBackend::new(None).unwrap(),
            &source,
            &target,
            &sparse(most),
        )
        .unwrap();
        assert!(r.converged && r.stages.len() == auto.stages.len());
    }
}
