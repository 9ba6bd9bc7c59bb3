//! Strictly convex quadratic programmes with inequality constraints, solved through the dual
//! by the active-set method of Goldfarb and Idnani (1983).
//!
//! ```text
//! minimise   ½ xᵀ H x + gᵀ x
//! subject to A x ≤ b          (H symmetric positive definite, A is m × n)
//! ```
//!
//! The fitting steps of [`crate::fit`] produce exactly this shape: few variables (the
//! control-point displacements, tens to a few hundred) and many constraints (one per data point
//! that must stay inside, one per curve sample near an obstacle). A dual method suits it: it
//! starts at the unconstrained minimum `x = −H⁻¹g`, which the fit has anyway, and adds one
//! violated constraint at a time, so its work grows with the number of constraints that end up
//! active, not with `m`. No well-kept Rust crate offers a dense dual active-set solver;
//! interior-point solvers (Clarabel) need `m + n` sized factorisations per iteration.
//!
//! # The method
//! With `H = L Lᵀ` (Cholesky) and the active constraints' normals `N` (columns), the solver keeps
//! `J = L⁻ᵀ Q` and the upper triangular `R` of `L⁻¹ N = Q [R; 0]`. Writing constraint `j` in the
//! paper's form `nⱼᵀ x ≥ b'ⱼ` (`nⱼ = −aⱼ`, `b'ⱼ = −bⱼ`), each iteration
//! 1. picks the most violated constraint `p` (largest `(aₚᵀx − bₚ)/|aₚ|`); none left: optimal;
//! 2. computes `d = Jᵀ nₚ`, the primal direction `z = J₂ d₂` (the columns of `J` past the active
//!    ones) and the dual direction `r = R⁻¹ d₁`;
//! 3. steps `t = min(t₁, t₂)`: `t₂ = −sₚ/(zᵀnₚ)` makes `p` active (full step), `t₁` is the
//!    largest step keeping every active multiplier non-negative (partial step, the constraint
//!    whose multiplier reaches zero is dropped and step 2 repeats for the same `p`);
//!    with `z = 0` and no `t₁` the constraints are infeasible.
//!
//! Adding a constraint appends `d₁` (after Givens rotations that zero `d₂`, applied to `J`) as a
//! column of `R`; dropping one deletes its column and restores `R`'s triangle with Givens
//! rotations, again applied to `J`. Nothing is refactorised.
//!
//! **Warm start.** [`QpOptions::warm_start`] lists constraints (the previous fitting step's
//! active set) to try first: while one of them is violated, the most violated of them is added
//! before the whole set is scanned. The result is the same optimum (the dual method's
//! correctness does not depend on the order of violated constraints); what changes is which
//! path it takes, usually a shorter one since those constraints end up active again.
//!
//! Multipliers follow the Lagrangian `½xᵀHx + gᵀx + λᵀ(Ax − b)`: at the solution
//! `Hx + g + Aᵀλ = 0`, `λ ≥ 0`, `Ax ≤ b` and `λⱼ(Ax − b)ⱼ = 0`.

use thiserror::Error;

/// Why a QP has no solution, or was given in a form the solver refuses.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum QpError {
    /// The arrays do not have the shapes the problem's dimension says.
    #[error("QP dimensions: {what}")]
    Dimension {
        /// Which array, and the sizes found and expected.
        what: String,
    },
    /// An entry of `H`, `g`, `A` or `b` is NaN or infinite.
    #[error("QP input {array}[{index}] is not finite ({value})")]
    NonFinite {
        /// `H`, `g`, `A` or `b`.
        array: &'static str,
        /// Flat index of the entry (row-major for matrices).
        index: usize,
        /// Its value.
        value: f64,
    },
    /// `H` is not (numerically) positive definite: the Cholesky pivot of this column was not
    /// positive. The dual method needs a strictly convex objective.
    #[error(
        "QP Hessian is not positive definite: Cholesky pivot {pivot} of column {column} \
         (add a proximal or smoothing term)"
    )]
    NotPositiveDefinite {
        /// Column whose pivot failed.
        column: usize,
        /// The pivot value (≤ 0 or tiny relative to the diagonal).
        pivot: f64,
    },
    /// No point satisfies all constraints: constraint `constraint` cannot be satisfied together
    /// with the ones active when it was tried (its normal lies in their span and no multiplier
    /// can be released).
    #[error(
        "QP is infeasible: constraint {constraint} stays violated by {violation:e} with \
         {active} constraints active"
    )]
    Infeasible {
        /// Index (row of `A`) of the constraint that could not be satisfied.
        constraint: usize,
        /// Its violation `aᵀx − b` at that point.
        violation: f64,
        /// How many constraints were active then.
        active: usize,
    },
    /// The iteration limit was reached (cycling on a degenerate problem).
    #[error("QP did not finish within {iterations} iterations (max violation {violation:e})")]
    MaxIterations {
        /// The limit.
        iterations: usize,
        /// Largest scaled violation when it stopped.
        violation: f64,
    },
}

/// Settings of [`solve`].
///
/// `#[non_exhaustive]`: outside d2reg start from `QpOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Debug)]
#[non_exhaustive]
pub struct QpOptions {
    /// A constraint counts as violated when `(aᵀx − b)/|a| > feasibility_tol · (1 + |b|/|a|)`.
    pub feasibility_tol: f64,
    /// Iteration limit (adds plus drops); `0` means `10 · (n + m) + 100`.
    pub max_iterations: usize,
    /// Constraints to try first (see the module docs); indices outside `0..m` are ignored.
    pub warm_start: Vec<usize>,
}

impl Default for QpOptions {
    fn default() -> Self {
        Self {
            feasibility_tol: 1e-12,
            max_iterations: 0,
            warm_start: Vec::new(),
        }
    }
}

crate::options::setters!(QpOptions {
    feasibility_tol: f64,
    max_iterations: usize,
    warm_start: Vec<usize>,
} optional {
});

/// A QP `min ½xᵀHx + gᵀx s.t. Ax ≤ b`, borrowed. Matrices are dense and row-major.
#[derive(Clone, Copy, Debug)]
pub struct Qp<'a> {
    /// Number of variables.
    pub n: usize,
    /// `H`, `n × n`, symmetric positive definite (only the lower triangle is read).
    pub h: &'a [f64],
    /// `g`, length `n`.
    pub g: &'a [f64],
    /// `A`, `m × n`.
    pub a: &'a [f64],
    /// `b`, length `m`.
    pub b: &'a [f64],
}

impl Qp<'_> {
    /// Number of constraints.
    pub fn m(&self) -> usize {
        self.b.len()
    }

    /// The objective `½xᵀHx + gᵀx` (symmetric `H` assumed).
    pub fn objective(&self, x: &[f64]) -> f64 {
        let n = self.n;
        let mut v = 0.0;
        for i in 0..n {
            let hx: f64 = (0..n).map(|j| self.h[i * n + j] * x[j]).sum();
            v += x[i] * (0.5 * hx + self.g[i]);
        }
        v
    }

    /// Largest violation `max(0, max_j (aⱼᵀx − bⱼ))` (unscaled).
    pub fn max_violation(&self, x: &[f64]) -> f64 {
        let n = self.n;
        (0..self.m())
            .map(|j| dot(&self.a[j * n..(j + 1) * n], x) - self.b[j])
            .fold(0.0, f64::max)
    }

    fn check(&self) -> Result<(), QpError> {
        let (n, m) = (self.n, self.m());
        let dim = |what: String| Err(QpError::Dimension { what });
        if n == 0 {
            return dim("no variables (n = 0)".into());
        }
        if self.h.len() != n * n {
            return dim(format!(
                "H has {} entries, expected n² = {}",
                self.h.len(),
                n * n
            ));
        }
        if self.g.len() != n {
            return dim(format!("g has {} entries, expected n = {n}", self.g.len()));
        }
        if self.a.len() != m * n {
            return dim(format!(
                "A has {} entries, expected m·n = {m}·{n} = {}",
                self.a.len(),
                m * n
            ));
        }
        for (array, v) in [("H", self.h), ("g", self.g), ("A", self.a), ("b", self.b)] {
            if let Some((index, &value)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                return Err(QpError::NonFinite {
                    array,
                    index,
                    value,
                });
            }
        }
        Ok(())
    }
}

/// An owned QP (what the fits hand to the benches and the peer scripts, as JSON).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OwnedQp {
    /// Number of variables.
    pub n: usize,
    /// `H`, row-major `n × n`.
    pub h: Vec<f64>,
    /// `g`.
    pub g: Vec<f64>,
    /// `A`, row-major `m × n`.
    pub a: Vec<f64>,
    /// `b`.
    pub b: Vec<f64>,
}

impl OwnedQp {
    /// The borrowed form [`solve`] takes.
    pub fn as_qp(&self) -> Qp<'_> {
        Qp {
            n: self.n,
            h: &self.h,
            g: &self.g,
            a: &self.a,
            b: &self.b,
        }
    }
}

/// The solution of a QP.
#[derive(Clone, Debug, PartialEq)]
pub struct QpSolution {
    /// The minimiser.
    pub x: Vec<f64>,
    /// The objective `½xᵀHx + gᵀx` at `x`.
    pub objective: f64,
    /// Active constraints (rows of `A`), in the order they were added.
    pub active: Vec<usize>,
    /// Their multipliers `λ ≥ 0`, in the order of `active`; every other `λⱼ` is zero.
    pub multipliers: Vec<f64>,
    /// Constraints added plus dropped.
    pub iterations: usize,
}

impl QpSolution {
    /// The full multiplier vector of length `m`.
    pub fn lambda(&self, m: usize) -> Vec<f64> {
        let mut l = vec![0.0; m];
        for (&j, &u) in self.active.iter().zip(&self.multipliers) {
            l[j] = u;
        }
        l
    }
}

#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Lower Cholesky factor of the `n × n` row-major `h` (lower triangle read), row-major.
fn cholesky(n: usize, h: &[f64]) -> Result<Vec<f64>, QpError> {
    let mut l = vec![0.0; n * n];
    let scale = (0..n).map(|i| h[i * n + i].abs()).fold(0.0, f64::max);
    for j in 0..n {
        let mut s = h[j * n + j];
        for k in 0..j {
            s -= l[j * n + k] * l[j * n + k];
        }
        if !(s > 1e-14 * scale) {
            return Err(QpError::NotPositiveDefinite {
                column: j,
                pivot: s,
            });
        }
        let d = s.sqrt();
        l[j * n + j] = d;
        for i in j + 1..n {
            let mut s = h[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + j] = s / d;
        }
    }
    Ok(l)
}

/// `(c, s, r)` with `c a + s b = r`, `−s a + c b = 0`.
#[inline]
fn givens(a: f64, b: f64) -> (f64, f64, f64) {
    let r = a.hypot(b);
    if r == 0.0 {
        (1.0, 0.0, 0.0)
    } else {
        (a / r, b / r, r)
    }
}

/// The dual active-set state: `J` column-major (`j[c * n + r]`), `R` column-major upper
/// triangular, the active list and its multipliers.
struct State {
    n: usize,
    j: Vec<f64>,
    r: Vec<f64>,
    active: Vec<usize>,
    u: Vec<f64>,
}

impl State {
    fn q(&self) -> usize {
        self.active.len()
    }

    /// Rotates columns `c` and `c + 1` of `J`.
    fn rotate_j(&mut self, c: usize, cs: f64, sn: f64) {
        let n = self.n;
        let (lo, hi) = self.j.split_at_mut((c + 1) * n);
        let a = &mut lo[c * n..];
        let b = &mut hi[..n];
        for (x, y) in a.iter_mut().zip(b.iter_mut()) {
            let (xa, yb) = (*x, *y);
            *x = cs * xa + sn * yb;
            *y = -sn * xa + cs * yb;
        }
    }

    /// Adds the constraint whose `d = Jᵀ n⁺` is given: zeroes `d[q+1..]` by rotations of `J`
    /// and appends `d[..=q]` as `R`'s next column. Returns false when the new column's pivot is
    /// negligible (the normal depends on the active ones).
    fn add(&mut self, idx: usize, d: &mut [f64], u_new: f64) -> bool {
        let (n, q) = (self.n, self.q());
        for i in (q + 1..n).rev() {
            let (cs, sn, r) = givens(d[i - 1], d[i]);
            if sn != 0.0 {
                d[i - 1] = r;
                d[i] = 0.0;
                self.rotate_j(i - 1, cs, sn);
            }
        }
        let norm = d[..=q].iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(d[q].abs() > 1e-13 * norm.max(1e-300)) {
            return false;
        }
        self.r[q * n..q * n + q + 1].copy_from_slice(&d[..=q]);
        self.active.push(idx);
        self.u.push(u_new);
        true
    }

    /// Drops the active constraint at position `l`, restoring `R`'s triangle.
    fn drop(&mut self, l: usize) {
        let (n, q) = (self.n, self.q());
        // Shift columns l+1.. of R left by one.
        for c in l..q - 1 {
            let (lo, hi) = self.r.split_at_mut((c + 1) * n);
            lo[c * n..c * n + n].copy_from_slice(&hi[..n]);
        }
        for v in &mut self.r[(q - 1) * n..q * n] {
            *v = 0.0;
        }
        // Columns l..q-2 now have a subdiagonal entry at row c + 1.
        for c in l..q - 1 {
            let (cs, sn, r) = givens(self.r[c * n + c], self.r[c * n + c + 1]);
            self.r[c * n + c] = r;
            self.r[c * n + c + 1] = 0.0;
            for k in c + 1..q - 1 {
                let (a, b) = (self.r[k * n + c], self.r[k * n + c + 1]);
                self.r[k * n + c] = cs * a + sn * b;
                self.r[k * n + c + 1] = -sn * a + cs * b;
            }
            self.rotate_j(c, cs, sn);
        }
        self.active.remove(l);
        self.u.remove(l);
    }
}

/// Solves `min ½xᵀHx + gᵀx s.t. Ax ≤ b` (see the module docs for the method).
///
/// # Errors
/// [`QpError::Dimension`] and [`QpError::NonFinite`] for malformed input,
/// [`QpError::NotPositiveDefinite`] when `H` has no Cholesky factor, [`QpError::Infeasible`] when
/// the constraints exclude each other, [`QpError::MaxIterations`] on cycling.
///
/// # Example
/// ```
/// use d2reg::qp::{solve, Qp, QpOptions};
/// // min ½|x|² − x₀ − x₁  s.t.  x₀ + x₁ ≤ 1: the optimum is (½, ½) with λ = ½.
/// let h = [1.0, 0.0, 0.0, 1.0];
/// let qp = Qp { n: 2, h: &h, g: &[-1.0, -1.0], a: &[1.0, 1.0], b: &[1.0] };
/// let s = solve(&qp, &QpOptions::default()).unwrap();
/// assert!((s.x[0] - 0.5).abs() < 1e-12 && (s.multipliers[0] - 0.5).abs() < 1e-12);
/// ```
pub fn solve(qp: &Qp<'_>, options: &QpOptions) -> Result<QpSolution, QpError> {
    qp.check()?;
    let (n, m) = (qp.n, qp.m());
    let l = cholesky(n, qp.h)?;
    // J = L⁻ᵀ, column-major: column c of L⁻ᵀ is row c of L⁻¹; compute L⁻¹ by forward
    // substitution on the identity, column by column (L⁻¹ e_k is column k of L⁻¹, i.e. its
    // entries are J[k][·] — store transposed accordingly).
    let mut j = vec![0.0; n * n];
    {
        // inv[row][col] of L⁻¹, lower triangular.
        let mut inv = vec![0.0; n * n];
        for k in 0..n {
            for i in k..n {
                let mut s = if i == k { 1.0 } else { 0.0 };
                for t in k..i {
                    s -= l[i * n + t] * inv[t * n + k];
                }
                inv[i * n + k] = s / l[i * n + i];
            }
        }
        // J = (L⁻¹)ᵀ: J[r][c] = inv[c][r]; column-major storage j[c * n + r] = inv[c * n + r].
        j.copy_from_slice(&inv);
    }
    // x = −H⁻¹ g = −J Jᵀ g.
    let mut x = vec![0.0; n];
    {
        let jtg: Vec<f64> = (0..n).map(|c| dot(&j[c * n..c * n + n], qp.g)).collect();
        for c in 0..n {
            let col = &j[c * n..c * n + n];
            for r in 0..n {
                x[r] -= col[r] * jtg[c];
            }
        }
    }
    let mut st = State {
        n,
        j,
        r: vec![0.0; n * n],
        active: Vec::new(),
        u: Vec::new(),
    };
    let norms: Vec<f64> = (0..m)
        .map(|k| dot(&qp.a[k * n..k * n + n], &qp.a[k * n..k * n + n]).sqrt())
        .collect();
    let mut is_active = vec![false; m];
    let warm: Vec<usize> = options
        .warm_start
        .iter()
        .copied()
        .filter(|&k| k < m)
        .collect();
    let max_iter = if options.max_iterations == 0 {
        10 * (n + m) + 100
    } else {
        options.max_iterations
    };
    let tol = options.feasibility_tol;
    // Scaled violation of constraint k at x (positive: violated beyond the tolerance).
    let violation = |k: usize, x: &[f64]| -> f64 {
        let nk = norms[k];
        if nk == 0.0 {
            // 0 ≤ b: a violated empty row is caught below as infeasible.
            return -qp.b[k] - tol * (1.0 + qp.b[k].abs());
        }
        (dot(&qp.a[k * n..k * n + n], x) - qp.b[k]) / nk - tol * (1.0 + qp.b[k].abs() / nk)
    };
    let mut iterations = 0usize;
    let mut d = vec![0.0; n];
    let mut z = vec![0.0; n];
    let mut rr = vec![0.0; n];
    loop {
        // Step 1: the most violated constraint, the warm-start list first.
        let pick = |set: &mut dyn Iterator<Item = usize>, x: &[f64]| {
            let mut best: Option<(usize, f64)> = None;
            for k in set {
                let v = violation(k, x);
                if v > 0.0 && best.is_none_or(|(_, bv)| v > bv) {
                    best = Some((k, v));
                }
            }
            best
        };
        let candidate = pick(&mut warm.iter().copied().filter(|&k| !is_active[k]), &x)
            .or_else(|| pick(&mut (0..m).filter(|&k| !is_active[k]), &x));
        let Some((p, _)) = candidate else {
            let objective = qp.objective(&x);
            return Ok(QpSolution {
                x,
                objective,
                active: st.active,
                multipliers: st.u,
                iterations,
            });
        };
        if norms[p] == 0.0 {
            return Err(QpError::Infeasible {
                constraint: p,
                violation: -qp.b[p],
                active: st.q(),
            });
        }
        let ap = &qp.a[p * n..p * n + n];
        // GI form: n⁺ = −aₚ, s = b'ₚ-form slack: s = bₚ − aₚᵀx < 0.
        let mut u_new = 0.0;
        loop {
            iterations += 1;
            if iterations > max_iter {
                let worst = (0..m).map(|k| violation(k, &x)).fold(0.0, f64::max);
                return Err(QpError::MaxIterations {
                    iterations: max_iter,
                    violation: worst,
                });
            }
            let q = st.q();
            // d = Jᵀ n⁺ = −Jᵀ aₚ.
            for c in 0..n {
                d[c] = -dot(&st.j[c * n..c * n + n], ap);
            }
            // z = J₂ d₂.
            z.iter_mut().for_each(|v| *v = 0.0);
            for c in q..n {
                let col = &st.j[c * n..c * n + n];
                let dc = d[c];
                for r in 0..n {
                    z[r] += col[r] * dc;
                }
            }
            // r = R⁻¹ d₁ (back substitution).
            for i in (0..q).rev() {
                let mut s = d[i];
                for k in i + 1..q {
                    s -= st.r[k * n + i] * rr[k];
                }
                rr[i] = s / st.r[i * n + i];
            }
            // Partial step t₁.
            let mut t1 = f64::INFINITY;
            let mut drop_at = None;
            for i in 0..q {
                if rr[i] > 0.0 {
                    let t = st.u[i] / rr[i];
                    if t < t1 {
                        t1 = t;
                        drop_at = Some(i);
                    }
                }
            }
            // Full step t₂ = −s / (zᵀ n⁺), with zᵀn⁺ = |d₂|².
            let ztn: f64 = d[q..].iter().map(|v| v * v).sum();
            let dnorm2: f64 = d.iter().map(|v| v * v).sum();
            let s = qp.b[p] - dot(ap, &x);
            let z_zero = !(ztn > 1e-24 * dnorm2.max(1e-300));
            let t2 = if z_zero { f64::INFINITY } else { -s / ztn };
            if !t1.is_finite() && !t2.is_finite() {
                return Err(QpError::Infeasible {
                    constraint: p,
                    violation: -s,
                    active: q,
                });
            }
            if !t2.is_finite() || t1 < t2 {
                // Partial (or dual-only) step: release the constraint whose multiplier hits 0.
                if !z_zero {
                    for r in 0..n {
                        x[r] += t1 * z[r];
                    }
                }
                for i in 0..q {
                    st.u[i] -= t1 * rr[i];
                }
                u_new += t1;
                // t₁ finite always comes with the index that set it.
                let Some(l) = drop_at else {
                    return Err(QpError::Infeasible {
                        constraint: p,
                        violation: -s,
                        active: q,
                    });
                };
                is_active[st.active[l]] = false;
                st.drop(l);
                continue;
            }
            // Full step: p becomes active.
            for r in 0..n {
                x[r] += t2 * z[r];
            }
            for i in 0..q {
                st.u[i] -= t2 * rr[i];
            }
            u_new += t2;
            if !st.add(p, &mut d, u_new) {
                return Err(QpError::Infeasible {
                    constraint: p,
                    violation: dot(ap, &x) - qp.b[p],
                    active: q,
                });
            }
            is_active[p] = true;
            break;
        }
    }
}

// The Clarabel reference the integration tests and benches use too.
#[cfg(test)]
#[path = "../../tests/clarabel_qp/mod.rs"]
mod clarabel_qp;

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A random SPD H (n × n), g, and m constraints around a feasible point.
    pub(crate) fn random_qp(
        n: usize,
        m: usize,
        seed: u64,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut b_mat = vec![0.0; n * n];
        for v in &mut b_mat {
            *v = rng.random_range(-1.0..1.0);
        }
        let mut h = vec![0.0; n * n];
        for i in 0..n {
            for k in 0..n {
                h[i * n + k] = (0..n)
                    .map(|t| b_mat[i * n + t] * b_mat[k * n + t])
                    .sum::<f64>();
            }
            h[i * n + i] += 0.1;
        }
        let g: Vec<f64> = (0..n).map(|_| rng.random_range(-5.0..5.0)).collect();
        let a: Vec<f64> = (0..m * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        // x = 0 strictly feasible: b > 0.
        let b: Vec<f64> = (0..m).map(|_| rng.random_range(0.1..1.0)).collect();
        (h, g, a, b)
    }

    /// KKT residuals: (stationarity ∞-norm, primal violation, min multiplier, complementarity).
    pub(crate) fn kkt(qp: &Qp<'_>, s: &QpSolution) -> (f64, f64, f64, f64) {
        let (n, m) = (qp.n, qp.m());
        let lambda = s.lambda(m);
        let mut stat = 0.0f64;
        for i in 0..n {
            let mut v = qp.g[i] + dot(&qp.h[i * n..i * n + n], &s.x);
            for k in 0..m {
                v += qp.a[k * n + i] * lambda[k];
            }
            stat = stat.max(v.abs());
        }
        let viol = qp.max_violation(&s.x);
        let min_l = lambda.iter().copied().fold(0.0, f64::min);
        let comp = (0..m)
            .map(|k| (lambda[k] * (dot(&qp.a[k * n..k * n + n], &s.x) - qp.b[k])).abs())
            .fold(0.0, f64::max);
        (stat, viol, min_l, comp)
    }

    #[test]
    fn random_qps_satisfy_kkt() {
        for (seed, (n, m)) in [(3, 5), (10, 40), (32, 500), (64, 1000)].iter().enumerate() {
            let (h, g, a, b) = random_qp(*n, *m, seed as u64);
            let qp = Qp {
                n: *n,
                h: &h,
                g: &g,
                a: &a,
                b: &b,
            };
            let s = solve(&qp, &QpOptions::default()).unwrap();
            let (stat, viol, min_l, comp) = kkt(&qp, &s);
            assert!(
                !s.active.is_empty(),
                "n={n} m={m}: the test needs active constraints"
            );
            assert!(stat < 1e-9, "n={n} m={m}: stationarity {stat}");
            assert!(viol < 1e-10, "n={n} m={m}: violation {viol}");
            assert!(min_l >= 0.0, "n={n} m={m}: negative multiplier {min_l}");
            assert!(comp < 1e-10, "n={n} m={m}: complementarity {comp}");
        }
    }

    #[test]
    fn unconstrained_optimum_when_nothing_is_violated() {
        // min ½(x−1)² + ½(y+2)²: x ≤ 5 is inactive.
        let qp = Qp {
            n: 2,
            h: &[1.0, 0.0, 0.0, 1.0],
            g: &[-1.0, 2.0],
            a: &[1.0, 0.0],
            b: &[5.0],
        };
        let s = solve(&qp, &QpOptions::default()).unwrap();
        assert_eq!(s.active, Vec::<usize>::new());
        assert!((s.x[0] - 1.0).abs() < 1e-14 && (s.x[1] + 2.0).abs() < 1e-14);
    }

    #[test]
    fn a_constraint_that_must_be_dropped_again() {
        // min ½|x − (2, 2)|² s.t. x ≤ 1, y ≤ 1, x + y ≤ 1.5. Adding x ≤ 1 and y ≤ 1 first and
        // then x + y ≤ 1.5 forces drops; the optimum is (0.75, 0.75) with only the last active.
        let qp = Qp {
            n: 2,
            h: &[1.0, 0.0, 0.0, 1.0],
            g: &[-2.0, -2.0],
            a: &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0],
            b: &[1.0, 1.0, 1.5],
        };
        let opts = QpOptions {
            warm_start: vec![0, 1],
            ..QpOptions::default()
        };
        let s = solve(&qp, &opts).unwrap();
        assert!(
            (s.x[0] - 0.75).abs() < 1e-12 && (s.x[1] - 0.75).abs() < 1e-12,
            "{:?}",
            s.x
        );
        assert_eq!(s.active, vec![2]);
        assert!((s.multipliers[0] - 1.25).abs() < 1e-12);
        assert!(s.iterations > 3, "the warm start should have forced drops");
    }

    #[test]
    fn warm_start_gives_the_same_optimum() {
        let (h, g, a, b) = random_qp(20, 300, 7);
        let qp = Qp {
            n: 20,
            h: &h,
            g: &g,
            a: &a,
            b: &b,
        };
        let cold = solve(&qp, &QpOptions::default()).unwrap();
        let warm = solve(
            &qp,
            &QpOptions {
                warm_start: cold.active.clone(),
                ..QpOptions::default()
            },
        )
        .unwrap();
        let diff = cold
            .x
            .iter()
            .zip(&warm.x)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(diff < 1e-10, "warm and cold optima differ by {diff}");
        assert!(warm.iterations <= cold.iterations);
    }

    #[test]
    fn degenerate_duplicate_constraints_are_handled() {
        // The same constraint three times, and one parallel and weaker: one stays active.
        let qp = Qp {
            n: 2,
            h: &[2.0, 0.0, 0.0, 2.0],
            g: &[-4.0, 0.0],
            a: &[1.0, 0.0, 1.0, 0.0, 2.0, 0.0, 1.0, 0.0],
            b: &[1.0, 1.0, 2.0, 1.5],
        };
        let s = solve(&qp, &QpOptions::default()).unwrap();
        assert!((s.x[0] - 1.0).abs() < 1e-12, "{:?}", s.x);
        let (stat, viol, min_l, comp) = kkt(&qp, &s);
        assert!(stat < 1e-12 && viol < 1e-12 && min_l >= 0.0 && comp < 1e-12);
    }

    #[test]
    fn infeasible_constraints_are_an_error_naming_one() {
        // x ≤ 0 and −x ≤ −1 (x ≥ 1).
        let qp = Qp {
            n: 1,
            h: &[1.0],
            g: &[0.0],
            a: &[1.0, -1.0],
            b: &[0.0, -1.0],
        };
        match solve(&qp, &QpOptions::default()) {
            Err(QpError::Infeasible { constraint, .. }) => assert!(constraint < 2),
            other => panic!("expected Infeasible, got {other:?}"),
        }
        // A zero row with negative b: 0 ≤ −1.
        let qp = Qp {
            n: 1,
            h: &[1.0],
            g: &[0.0],
            a: &[0.0],
            b: &[-1.0],
        };
        assert!(matches!(
            solve(&qp, &QpOptions::default()),
            Err(QpError::Infeasible { constraint: 0, .. })
        ));
    }

    #[test]
    fn malformed_problems_are_typed_errors() {
        let h = [1.0, 0.0, 0.0, -1.0];
        let qp = Qp {
            n: 2,
            h: &h,
            g: &[0.0, 0.0],
            a: &[],
            b: &[],
        };
        assert!(matches!(
            solve(&qp, &QpOptions::default()),
            Err(QpError::NotPositiveDefinite { column: 1, .. })
        ));
        let qp = Qp {
            n: 2,
            h: &[1.0, 0.0, 0.0, 1.0],
            g: &[0.0, f64::NAN],
            a: &[],
            b: &[],
        };
        assert!(matches!(
            solve(&qp, &QpOptions::default()),
            Err(QpError::NonFinite {
                array: "g",
                index: 1,
                ..
            })
        ));
        let qp = Qp {
            n: 2,
            h: &[1.0, 0.0, 0.0, 1.0],
            g: &[0.0, 0.0],
            a: &[1.0],
            b: &[1.0],
        };
        assert!(matches!(
            solve(&qp, &QpOptions::default()),
            Err(QpError::Dimension { .. })
        ));
    }

    /// Solves with Clarabel (interior point) at tight tolerances; fails unless Clarabel solved it.
    pub(crate) fn clarabel_solve(qp: &Qp<'_>) -> Vec<f64> {
        let tol = super::clarabel_qp::Tolerances {
            gap: 1e-13,
            ktratio: 1e-10,
            max_iter: 200,
        };
        let (x, status) = super::clarabel_qp::solve(qp.n, qp.h, qp.g, qp.a, qp.b, Some(tol));
        use clarabel::solver::SolverStatus;
        assert!(
            matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved),
            "clarabel: {status:?}"
        );
        x
    }

    #[test]
    fn agrees_with_clarabel_on_random_qps() {
        for (seed, (n, m)) in [(5, 20), (32, 500), (64, 2000)].iter().enumerate() {
            let (h, g, a, b) = random_qp(*n, *m, 100 + seed as u64);
            let qp = Qp {
                n: *n,
                h: &h,
                g: &g,
                a: &a,
                b: &b,
            };
            let ours = solve(&qp, &QpOptions::default()).unwrap();
            let theirs = clarabel_solve(&qp);
            let scale = ours.x.iter().map(|v| v.abs()).fold(1.0, f64::max);
            let diff = ours
                .x
                .iter()
                .zip(&theirs)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(
                diff <= 1e-8 * scale,
                "n={n} m={m}: |x − x_clarabel| = {diff:e}"
            );
            // Clarabel's optimum is not better than ours.
            let (fo, ft) = (qp.objective(&ours.x), qp.objective(&theirs));
            assert!(
                fo <= ft + 1e-9 * ft.abs().max(1.0),
                "objective {fo} vs {ft}"
            );
        }
    }

    #[test]
    fn iteration_limit_is_reported() {
        let (h, g, a, b) = random_qp(10, 100, 3);
        let qp = Qp {
            n: 10,
            h: &h,
            g: &g,
            a: &a,
            b: &b,
        };
        let full = solve(&qp, &QpOptions::default()).unwrap();
        assert!(full.iterations > 2);
        let r = solve(
            &qp,
            &QpOptions {
                max_iterations: 1,
                ..QpOptions::default()
            },
        );
        assert!(
            matches!(r, Err(QpError::MaxIterations { iterations: 1, .. })),
            "{r:?}"
        );
    }
}
