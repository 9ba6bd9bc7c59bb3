//! A dense QP `min ½xᵀHx + gᵀx s.t. Ax ≤ b` handed to Clarabel (interior point), the solver the
//! unit tests of `d2reg::qp`, `tests/fit.rs` and `benches/fit.rs` check the dual active-set
//! solver against. Plain slices (row-major `H` and `A`), so that the crate's own tests can
//! include this file as well as the integration tests and benches.
#![allow(dead_code)]

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};

/// Clarabel's stopping tolerances: the duality gap (absolute and relative) and feasibility,
/// the KKT ratio, and the iteration cap.
#[derive(Clone, Copy, Debug)]
pub struct Tolerances {
    pub gap: f64,
    pub ktratio: f64,
    pub max_iter: u32,
}

/// Solves the QP of `n` unknowns and `b.len()` constraints with Clarabel, at `tol` (`None`:
/// Clarabel's defaults, 1e-8); the solution and Clarabel's status.
pub fn solve(
    n: usize,
    h: &[f64],
    g: &[f64],
    a: &[f64],
    b: &[f64],
    tol: Option<Tolerances>,
) -> (Vec<f64>, SolverStatus) {
    let m = b.len();
    // P: upper triangle, column by column.
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for c in 0..n {
        for r in 0..=c {
            let v = h[r * n + c];
            if v != 0.0 {
                rowval.push(r);
                nzval.push(v);
            }
        }
        colptr.push(rowval.len());
    }
    let p = CscMatrix::new(n, n, colptr, rowval, nzval);
    let rows: Vec<&[f64]> = (0..m).map(|k| &a[k * n..k * n + n]).collect();
    let a = CscMatrix::from(rows);
    let mut settings = DefaultSettingsBuilder::default();
    settings.verbose(false);
    if let Some(t) = tol {
        settings
            .tol_gap_abs(t.gap)
            .tol_gap_rel(t.gap)
            .tol_feas(t.gap)
            .tol_ktratio(t.ktratio)
            .max_iter(t.max_iter)
            // The KKT system's static regularisation (1e-8 by default) moves Clarabel's
            // solution by about that much, relative: as far as the check allows between it and
            // an exact solver's. Iterative refinement removes what a 1e-12 one leaves.
            .static_regularization_constant(1e-12);
    }
    let settings = settings.build().expect("clarabel settings");
    let cones = [SupportedConeT::NonnegativeConeT(m)];
    let mut solver = DefaultSolver::new(&p, g, &a, b, &cones, settings).expect("clarabel setup");
    solver.solve();
    (solver.solution.x.clone(), solver.solution.status)
}
