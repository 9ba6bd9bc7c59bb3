//! B-spline bases, curves and tensor-product surfaces: evaluation with derivatives, curvature,
//! knot insertion, and the Gram matrices of basis derivatives (exact smoothing energies).
//!
//! A [`KnotVector`] is either *clamped* (open curve: the first and last knot repeated
//! `degree + 1` times, so the curve starts and ends at its end control points) or *periodic*
//! (closed curve: `n` break points `τ₀ < … < τₙ = τ₀ + T`, extended by periodic copies, and the
//! control points used cyclically, so the curve closes with `degree − 1` continuous
//! derivatives). Basis functions are evaluated with the Cox–de Boor recurrence; derivatives
//! apply `N'ᵢ,ₖ = k (Nᵢ,ₖ₋₁/(tᵢ₊ₖ − tᵢ) − Nᵢ₊₁,ₖ₋₁/(tᵢ₊ₖ₊₁ − tᵢ₊₁))` to the lower-degree values.

use nalgebra::SVector;

use super::FitError;

/// Highest supported degree.
pub const MAX_DEGREE: usize = 7;
const M: usize = MAX_DEGREE + 1;

/// The knots of one parameter direction.
#[derive(Clone, Debug, PartialEq)]
pub struct KnotVector {
    degree: usize,
    /// Number of distinct control points (coefficients).
    n: usize,
    periodic: bool,
    /// Clamped: the `n + degree + 1` knots. Periodic: the `n + 2·degree + 1` knots of the
    /// unrolled curve (`n + degree` control points, the last `degree` repeating the first).
    knots: Vec<f64>,
    /// `1/(t[i+k] − t[i])` (0 where the knots coincide) at `inv[k * len + i]`, `k = 0..=degree`:
    /// the recurrences multiply instead of divide (the divisions were half of a foot-point
    /// pass).
    inv: Vec<f64>,
    /// Periodic uniform cubic knots: `(τ₀, 1/h)`, for the closed-form basis (the default
    /// closed curve, and the foot-point pass's hot path).
    uniform_cubic: Option<(f64, f64)>,
}

/// The non-zero basis functions at one parameter: `values[r][j]` is the `r`-th derivative of
/// the basis function of control point `index(j)`, `j = 0..=degree`.
#[derive(Clone, Copy, Debug)]
pub struct BasisValues {
    /// Unrolled index of the first non-zero basis function (`span − degree`).
    pub first: usize,
    /// Value, first and second derivative of the `degree + 1` non-zero functions.
    pub values: [[f64; M]; 3],
}

impl KnotVector {
    /// Clamped uniform knots on `[0, 1]` for `n` control points.
    pub fn clamped_uniform(n: usize, degree: usize) -> Result<Self, FitError> {
        check_degree(degree)?;
        if n < degree + 1 {
            return Err(FitError::TooFewControlPoints {
                given: n,
                needed: degree + 1,
                degree,
            });
        }
        let spans = n - degree;
        let mut knots = vec![0.0; degree + 1];
        knots.extend((1..spans).map(|i| i as f64 / spans as f64));
        knots.extend(std::iter::repeat_n(1.0, degree + 1));
        Ok(Self {
            degree,
            n,
            periodic: false,
            knots,
            inv: Vec::new(),
            uniform_cubic: None,
        }
        .finish())
    }

    /// Clamped knots from the full vector (`n + degree + 1` non-decreasing values, the first and
    /// last `degree + 1` equal, no interior knot repeated more than `degree` times).
    pub fn clamped(knots: Vec<f64>, degree: usize) -> Result<Self, FitError> {
        check_degree(degree)?;
        let bad = |why: String| Err(FitError::BadKnots { why });
        if knots.len() < 2 * (degree + 1) {
            return bad(format!(
                "{} knots for degree {degree}: need at least {}",
                knots.len(),
                2 * (degree + 1)
            ));
        }
        if let Some(i) = knots.iter().position(|k| !k.is_finite()) {
            return bad(format!("knot {i} is {}", knots[i]));
        }
        if let Some(i) = (1..knots.len()).find(|&i| knots[i] < knots[i - 1]) {
            return bad(format!(
                "knot {i} ({}) < knot {} ({})",
                knots[i],
                i - 1,
                knots[i - 1]
            ));
        }
        let p = degree;
        let (k0, k1) = (knots[0], knots[knots.len() - 1]);
        if knots[..=p].iter().any(|&k| k != k0)
            || knots[knots.len() - p - 1..].iter().any(|&k| k != k1)
        {
            return bad(format!(
                "the first and last {} knots must be equal (clamped)",
                p + 1
            ));
        }
        if !(k1 > k0) {
            return bad(format!("empty parameter range [{k0}, {k1}]"));
        }
        let interior = &knots[p + 1..knots.len() - p - 1];
        let mut run = 1;
        for w in interior.windows(2) {
            run = if w[1] == w[0] { run + 1 } else { 1 };
            if run > p {
                return bad(format!(
                    "interior knot {} repeated more than {p} times",
                    w[0]
                ));
            }
        }
        Ok(Self {
            degree,
            n: knots.len() - p - 1,
            periodic: false,
            knots,
            inv: Vec::new(),
            uniform_cubic: None,
        }
        .finish())
    }

    /// Periodic uniform knots on `[0, 1)` for `n` control points (a closed curve).
    pub fn periodic_uniform(n: usize, degree: usize) -> Result<Self, FitError> {
        let breaks: Vec<f64> = (0..=n).map(|i| i as f64 / n as f64).collect();
        Self::periodic(&breaks, degree)
    }

    /// Periodic knots from the `n + 1` strictly increasing break points `τ₀ < … < τₙ` (the
    /// period is `τₙ − τ₀`; `n` control points).
    pub fn periodic(breaks: &[f64], degree: usize) -> Result<Self, FitError> {
        check_degree(degree)?;
        let n = breaks.len().saturating_sub(1);
        if n < degree + 1 {
            return Err(FitError::TooFewControlPoints {
                given: n,
                needed: degree + 1,
                degree,
            });
        }
        if let Some(i) = breaks.iter().position(|k| !k.is_finite()) {
            return Err(FitError::BadKnots {
                why: format!("break point {i} is {}", breaks[i]),
            });
        }
        if let Some(i) = (1..breaks.len()).find(|&i| !(breaks[i] > breaks[i - 1])) {
            return Err(FitError::BadKnots {
                why: format!(
                    "periodic break points must increase strictly: {} then {}",
                    breaks[i - 1],
                    breaks[i]
                ),
            });
        }
        let period = breaks[n] - breaks[0];
        let p = degree as i64;
        let knots = (0..(n as i64 + 2 * p + 1))
            .map(|j| {
                let i = j - p;
                let (q, r) = (i.div_euclid(n as i64), i.rem_euclid(n as i64));
                breaks[r as usize] + q as f64 * period
            })
            .collect();
        Ok(Self {
            degree,
            n,
            periodic: true,
            knots,
            inv: Vec::new(),
            uniform_cubic: None,
        }
        .finish())
    }

    /// Fills the reciprocal knot differences.
    fn finish(mut self) -> Self {
        let len = self.knots.len();
        self.inv = vec![0.0; (self.degree + 1) * len];
        for k in 1..=self.degree {
            for i in 0..len {
                if i + k < len {
                    let d = self.knots[i + k] - self.knots[i];
                    if d > 0.0 {
                        self.inv[k * len + i] = 1.0 / d;
                    }
                }
            }
        }
        if self.periodic && self.degree == 3 {
            let p = self.degree;
            let (lo, hi) = (self.knots[p], self.knots[self.n + p]);
            let h = (hi - lo) / self.n as f64;
            let uniform = (0..self.n)
                .all(|i| ((self.knots[p + i + 1] - self.knots[p + i]) - h).abs() <= 1e-12 * h);
            if uniform {
                self.uniform_cubic = Some((lo, 1.0 / h));
            }
        }
        self
    }

    /// The uniform cubic B-spline's four non-zero functions and two derivatives at local
    /// coordinate `t ∈ [0, 1)` of a span of width `1/s`.
    #[inline]
    fn uniform_cubic_basis(t: f64, s: f64, nd: usize) -> [[f64; M]; 3] {
        let (t2, t3) = (t * t, t * t * t);
        let w = 1.0 - t;
        let mut v = [[0.0f64; M]; 3];
        v[0][0] = w * w * w / 6.0;
        v[0][1] = (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0;
        v[0][2] = (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0;
        v[0][3] = t3 / 6.0;
        if nd >= 1 {
            v[1][0] = -0.5 * w * w * s;
            v[1][1] = (1.5 * t2 - 2.0 * t) * s;
            v[1][2] = (-1.5 * t2 + t + 0.5) * s;
            v[1][3] = 0.5 * t2 * s;
        }
        if nd >= 2 {
            let s2 = s * s;
            v[2][0] = w * s2;
            v[2][1] = (3.0 * t - 2.0) * s2;
            v[2][2] = (-3.0 * t + 1.0) * s2;
            v[2][3] = t * s2;
        }
        v
    }

    /// Periodic uniform cubic knots: `(τ₀, 1/h)` (the closed form's parameters), else `None`.
    #[inline]
    pub(crate) fn uniform_cubic(&self) -> Option<(f64, f64)> {
        self.uniform_cubic
    }

    /// The degree.
    pub fn degree(&self) -> usize {
        self.degree
    }

    /// Number of (distinct) control points.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Always false (a knot vector has at least `degree + 1` control points).
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Whether the basis is periodic (closed curves).
    pub fn is_periodic(&self) -> bool {
        self.periodic
    }

    /// The stored knots (clamped: all; periodic: the unrolled, extended vector).
    pub fn knots(&self) -> &[f64] {
        &self.knots
    }

    /// The parameter domain `[lo, hi]` (periodic: `[τ₀, τ₀ + T)`).
    pub fn domain(&self) -> (f64, f64) {
        let p = self.degree;
        let last = if self.periodic { self.n + p } else { self.n };
        (self.knots[p], self.knots[last])
    }

    /// Number of unrolled control points (`n` clamped, `n + degree` periodic).
    fn unrolled(&self) -> usize {
        if self.periodic {
            self.n + self.degree
        } else {
            self.n
        }
    }

    /// The control point of unrolled index `i`.
    #[inline]
    pub fn index(&self, i: usize) -> usize {
        // Unrolled indices stay below n + degree ≤ 2n: one subtraction, no division.
        if self.periodic && i >= self.n {
            i - self.n
        } else {
            i
        }
    }

    /// `u` brought into the domain: wrapped on periodic knots, clamped otherwise.
    #[inline]
    pub fn normalize(&self, u: f64) -> f64 {
        let (lo, hi) = self.domain();
        if self.periodic {
            let t = hi - lo;
            let w = lo + (u - lo).rem_euclid(t);
            if w >= hi {
                lo
            } else {
                w
            }
        } else {
            u.clamp(lo, hi)
        }
    }

    /// The span `k` with `t_k ≤ u < t_{k+1}` (the last non-empty span at the upper end).
    #[inline]
    pub fn span(&self, u: f64) -> usize {
        let p = self.degree;
        let hi_idx = self.unrolled(); // domain is [t_p, t_hi_idx]
        let u = self.normalize(u);
        if u >= self.knots[hi_idx] {
            let mut k = hi_idx - 1;
            while k > p && self.knots[k] == self.knots[k + 1] {
                k -= 1;
            }
            return k;
        }
        // Binary search in [p, hi_idx).
        let (mut lo, mut hi) = (p, hi_idx);
        while hi - lo > 1 {
            let mid = (lo + hi) / 2;
            if u < self.knots[mid] {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        lo
    }

    /// The non-zero basis functions at `u` and their first `nd ≤ 2` derivatives.
    pub fn eval(&self, u: f64, nd: usize) -> BasisValues {
        let u = self.normalize(u);
        if let Some((lo, s)) = self.uniform_cubic {
            let x = (u - lo) * s;
            let k = (x.floor() as usize).min(self.n - 1);
            return BasisValues {
                first: k,
                values: Self::uniform_cubic_basis(x - k as f64, s, nd),
            };
        }
        let span = self.span(u);
        self.eval_span(span, u, nd)
    }

    /// [`Self::eval`] in a known span.
    pub fn eval_span(&self, span: usize, u: f64, nd: usize) -> BasisValues {
        let p = self.degree;
        let t = &self.knots;
        let len = t.len();
        let inv = |k: usize, i: usize| self.inv[k * len + i];
        // b[k][j] = N_{span-k+j, k}(u).
        let mut b = [[0.0f64; M]; M];
        b[0][0] = 1.0;
        for k in 1..=p {
            for j in 0..=k {
                let i = span + j - k;
                let mut v = 0.0;
                if j >= 1 {
                    v += b[k - 1][j - 1] * (u - t[i]) * inv(k, i);
                }
                if j < k {
                    v += b[k - 1][j] * (t[i + k + 1] - u) * inv(k, i + 1);
                }
                b[k][j] = v;
            }
        }
        let mut values = [[0.0f64; M]; 3];
        values[0][..=p].copy_from_slice(&b[p][..=p]);
        // Derivatives from the lower-degree values: N'ᵢ,ₖ = k (Nᵢ,ₖ₋₁/(tᵢ₊ₖ − tᵢ) −
        // Nᵢ₊₁,ₖ₋₁/(tᵢ₊ₖ₊₁ − tᵢ₊₁)), applied to values (first derivative) or to the first
        // derivatives of degree k − 1 (second derivative).
        let deriv = |lower: &[f64; M], k: usize| -> [f64; M] {
            let mut out = [0.0f64; M];
            for (j, o) in out.iter_mut().enumerate().take(k + 1) {
                let i = span + j - k;
                let mut v = 0.0;
                if j >= 1 {
                    v += lower[j - 1] * inv(k, i);
                }
                if j < k {
                    v -= lower[j] * inv(k, i + 1);
                }
                *o = k as f64 * v;
            }
            out
        };
        if nd >= 1 && p >= 1 {
            values[1] = deriv(&b[p - 1], p);
        }
        if nd >= 2 && p >= 2 {
            let d1_lower = deriv(&b[p - 2], p - 1);
            values[2] = deriv(&d1_lower, p);
        }
        BasisValues {
            first: span - p,
            values,
        }
    }

    /// The non-empty spans `(k, t_k, t_{k+1})` of the domain.
    pub fn spans(&self) -> Vec<(usize, f64, f64)> {
        let p = self.degree;
        (p..self.unrolled())
            .filter(|&k| self.knots[k + 1] > self.knots[k])
            .map(|k| (k, self.knots[k], self.knots[k + 1]))
            .collect()
    }

    /// Greville abscissae (the parameters at which linear functions are reproduced): the
    /// average of each control point's `degree` inner knots.
    pub fn greville(&self) -> Vec<f64> {
        let p = self.degree;
        (0..self.n)
            .map(|i| {
                if p == 0 {
                    self.knots[i]
                } else {
                    self.knots[i + 1..=i + p].iter().sum::<f64>() / p as f64
                }
            })
            .collect()
    }

    /// The `n × n` Gram matrix `Gᵢⱼ = ∫ N⁽ʳ⁾ᵢ N⁽ʳ⁾ⱼ du` over the domain (row-major), exact:
    /// Gauss–Legendre with `degree + 1` nodes per span integrates the products (degree
    /// `2(degree − r)`) exactly.
    pub fn gram(&self, r: usize) -> Vec<f64> {
        let n = self.n;
        let p = self.degree;
        let mut g = vec![0.0; n * n];
        if r > p {
            return g;
        }
        let (nodes, weights) = gauss_legendre(p + 1);
        for (k, a, b) in self.spans() {
            let half = 0.5 * (b - a);
            for (&x, &w) in nodes.iter().zip(&weights) {
                let u = a + half * (x + 1.0);
                let bv = self.eval_span(k, u, r);
                for i in 0..=p {
                    let ci = self.index(bv.first + i);
                    let vi = bv.values[r][i] * w * half;
                    for j in 0..=p {
                        let cj = self.index(bv.first + j);
                        g[ci * n + cj] += vi * bv.values[r][j];
                    }
                }
            }
        }
        g
    }

    /// The knots after inserting `u` once (Boehm), and the blend of the old control points
    /// each new one is: `new[i] = Σ (old index, weight)`.
    fn insertion(&self, u: f64) -> Result<(KnotVector, Vec<Blend>), FitError> {
        let p = self.degree;
        let (lo, hi) = self.domain();
        if !(u > lo && u < hi) {
            return Err(FitError::BadKnots {
                why: format!("knot {u} to insert lies outside the open domain ({lo}, {hi})"),
            });
        }
        let mult = self.knots.iter().filter(|&&k| k == u).count();
        if mult >= p {
            return Err(FitError::BadKnots {
                why: format!("knot {u} already has multiplicity {mult} (degree {p})"),
            });
        }
        if !self.periodic {
            let k = self.span(u);
            let t = &self.knots;
            let mut blend = Vec::with_capacity(self.n + 1);
            for i in 0..=self.n {
                if i + p <= k {
                    blend.push(vec![(i, 1.0)]);
                } else if i > k {
                    blend.push(vec![(i - 1, 1.0)]);
                } else {
                    let a = (u - t[i]) / (t[i + p] - t[i]);
                    blend.push(vec![(i, a), (i - 1, 1.0 - a)]);
                }
            }
            let mut knots = self.knots.clone();
            knots.insert(k + 1, u);
            let kv = KnotVector {
                degree: p,
                n: self.n + 1,
                periodic: false,
                knots,
                inv: Vec::new(),
                uniform_cubic: None,
            }
            .finish();
            return Ok((kv, blend));
        }
        // Periodic: insert u and all its periodic copies into the bi-infinite knot sequence.
        // With t(i) = τ_{i mod n} + T⌊i/n⌋ and control P_{(i + p) mod n} on N_i (the
        // unrolled layout of `periodic`), Boehm's rule applied to one period gives the n + 1
        // new control points; they are then renumbered so that the new layout holds.
        let n = self.n as i64;
        let pi = p as i64;
        let breaks: Vec<f64> = (0..=self.n).map(|i| self.knots[i + p]).collect();
        let period = breaks[self.n] - breaks[0];
        let t = |i: i64| -> f64 {
            let (q, r) = (i.div_euclid(n), i.rem_euclid(n));
            breaks[r as usize] + q as f64 * period
        };
        // Break index s with τ_s ≤ u < τ_{s+1} (in bi-infinite numbering, span s).
        let s = (0..self.n).rfind(|&i| breaks[i] <= u).unwrap_or(0) as i64;
        let ctrl = |i: i64| -> usize { (i + pi).rem_euclid(n) as usize };
        // New bi-infinite control Q_i (i ∈ Z): Q_i = P_i for i ≤ s − p, blend for
        // s − p + 1 ≤ i ≤ s, P_{i−1} for i ≥ s + 1 (within this period's reach).
        let new_n = self.n + 1;
        let mut new_breaks: Vec<f64> = breaks[..self.n].to_vec();
        new_breaks.insert(s as usize + 1, u);
        new_breaks.push(new_breaks[0] + period);
        let kv = KnotVector::periodic(&new_breaks, p)?;
        // New control index c (0..new_n) sits on bi-infinite N'_{c − p}; pick the
        // representative i ≡ c − p (mod n + 1) in [s − p + 1, s − p + 1 + n].
        let mut blend = vec![Vec::new(); new_n];
        for (c, slot) in blend.iter_mut().enumerate() {
            let base = c as i64 - pi;
            let lo_i = s - pi + 1;
            let i = lo_i + (base - lo_i).rem_euclid(new_n as i64);
            *slot = if i <= s {
                let a = (u - t(i)) / (t(i + pi) - t(i));
                vec![(ctrl(i), a), (ctrl(i - 1), 1.0 - a)]
            } else {
                vec![(ctrl(i - 1), 1.0)]
            };
        }
        Ok((kv, blend))
    }
}

/// One new control point as a weighted sum of old ones: `(old index, weight)`.
type Blend = Vec<(usize, f64)>;

fn check_degree(degree: usize) -> Result<(), FitError> {
    if degree == 0 || degree > MAX_DEGREE {
        return Err(FitError::BadDegree { degree });
    }
    Ok(())
}

/// Gauss–Legendre nodes and weights on `[−1, 1]` (Newton on the Legendre polynomial).
pub(crate) fn gauss_legendre(k: usize) -> (Vec<f64>, Vec<f64>) {
    let mut nodes = vec![0.0; k];
    let mut weights = vec![0.0; k];
    for i in 0..k {
        let mut x = (std::f64::consts::PI * (i as f64 + 0.75) / (k as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (mut p0, mut p1) = (1.0, x);
            for j in 2..=k {
                let p2 = ((2 * j - 1) as f64 * x * p1 - (j - 1) as f64 * p0) / j as f64;
                p0 = p1;
                p1 = p2;
            }
            // p1 = P_k(x), p0 = P_{k−1}(x).
            dp = k as f64 * (x * p1 - p0) / (x * x - 1.0);
            let dx = p1 / dp;
            x -= dx;
            if dx.abs() < 1e-15 {
                break;
            }
        }
        nodes[i] = x;
        weights[i] = 2.0 / ((1.0 - x * x) * dp * dp);
    }
    (nodes, weights)
}

/// A B-spline curve `x(u) = Σ Nᵢ(u) dᵢ` in `D` dimensions.
#[derive(Clone, Debug, PartialEq)]
pub struct BSplineCurve<const D: usize> {
    /// The knots.
    pub knots: KnotVector,
    /// The control points `dᵢ` (one per basis function).
    pub control: Vec<SVector<f64, D>>,
}

/// A curve point with its first two derivatives.
#[derive(Clone, Copy, Debug)]
pub struct CurvePoint<const D: usize> {
    /// `x(u)`.
    pub x: SVector<f64, D>,
    /// `x'(u)`.
    pub d1: SVector<f64, D>,
    /// `x''(u)`.
    pub d2: SVector<f64, D>,
}

impl<const D: usize> BSplineCurve<D> {
    /// A curve from knots and control points (as many as the knots have basis functions).
    pub fn new(knots: KnotVector, control: Vec<SVector<f64, D>>) -> Result<Self, FitError> {
        if control.len() != knots.len() {
            return Err(FitError::ControlCount {
                given: control.len(),
                expected: knots.len(),
            });
        }
        if let Some(i) = control
            .iter()
            .position(|c| c.iter().any(|v| !v.is_finite()))
        {
            return Err(FitError::NonFinite {
                what: "control point",
                index: i,
            });
        }
        Ok(Self { knots, control })
    }

    /// Whether the curve is closed (periodic knots).
    pub fn is_closed(&self) -> bool {
        self.knots.is_periodic()
    }

    /// The point, first and second derivative at `u`.
    pub fn eval(&self, u: f64) -> CurvePoint<D> {
        let b = self.knots.eval(u, 2);
        self.combine(&b)
    }

    /// The curve point for given basis values.
    #[inline]
    pub fn combine(&self, b: &BasisValues) -> CurvePoint<D> {
        let mut x = SVector::<f64, D>::zeros();
        let mut d1 = SVector::<f64, D>::zeros();
        let mut d2 = SVector::<f64, D>::zeros();
        for j in 0..=self.knots.degree() {
            let c = &self.control[self.knots.index(b.first + j)];
            x += c * b.values[0][j];
            d1 += c * b.values[1][j];
            d2 += c * b.values[2][j];
        }
        CurvePoint { x, d1, d2 }
    }

    /// Curvature `|x' × x''| / |x'|³` at `u` (2D: signed, positive where the curve turns
    /// left, i.e. towards its left normal `(−x'_y, x'_x)`).
    pub fn curvature(&self, u: f64) -> f64 {
        let c = self.eval(u);
        curvature_of(&c.d1, &c.d2)
    }

    /// `count` points at uniform parameters over the domain (a closed curve's last point is
    /// not repeated; an open curve's includes both ends).
    pub fn sample(&self, count: usize) -> Vec<(f64, SVector<f64, D>)> {
        let (lo, hi) = self.knots.domain();
        let count = count.max(2);
        let div = if self.is_closed() {
            count as f64
        } else {
            (count - 1) as f64
        };
        (0..count)
            .map(|i| {
                let u = lo + (hi - lo) * i as f64 / div;
                (u, self.eval(u).x)
            })
            .collect()
    }

    /// The same curve with the knot `u` inserted (Boehm's algorithm; clamped and periodic).
    pub fn insert_knot(&self, u: f64) -> Result<Self, FitError> {
        let (knots, blend) = self.knots.insertion(u)?;
        let control = blend
            .iter()
            .map(|terms| {
                terms
                    .iter()
                    .fold(SVector::<f64, D>::zeros(), |acc, &(i, w)| {
                        acc + self.control[i] * w
                    })
            })
            .collect();
        Ok(Self { knots, control })
    }

    /// `∫ |x''(u)|² du` (the bending energy the smoothing term penalises).
    pub fn bending_energy(&self) -> f64 {
        let g = self.knots.gram(2);
        let n = self.control.len();
        let mut e = 0.0;
        for i in 0..n {
            for j in 0..n {
                e += g[i * n + j] * self.control[i].dot(&self.control[j]);
            }
        }
        e
    }
}

/// Curvature from the first two derivatives: 2D signed (left turn positive), otherwise
/// `|x' × x''| / |x'|³ ≥ 0`.
pub fn curvature_of<const D: usize>(d1: &SVector<f64, D>, d2: &SVector<f64, D>) -> f64 {
    let s2 = d1.norm_squared();
    if D == 2 {
        (d1[0] * d2[1] - d1[1] * d2[0]) / (s2 * s2.sqrt())
    } else {
        // |x' × x''|² = |x'|²|x''|² − (x'·x'')².
        let c = (s2 * d2.norm_squared() - d1.dot(d2).powi(2))
            .max(0.0)
            .sqrt();
        c / (s2 * s2.sqrt())
    }
}

/// A tensor-product B-spline surface `x(u, v) = Σ Nᵢ(u) Mⱼ(v) dᵢⱼ` in 3D.
#[derive(Clone, Debug, PartialEq)]
pub struct BSplineSurface {
    /// Knots in `u`.
    pub knots_u: KnotVector,
    /// Knots in `v`.
    pub knots_v: KnotVector,
    /// Control points, `u` index major: `d[i * nv + j]`.
    pub control: Vec<SVector<f64, 3>>,
}

/// A surface point with its partial derivatives up to second order.
#[derive(Clone, Copy, Debug)]
pub struct SurfacePoint {
    /// `x(u, v)`.
    pub x: SVector<f64, 3>,
    /// `x_u`.
    pub du: SVector<f64, 3>,
    /// `x_v`.
    pub dv: SVector<f64, 3>,
    /// `x_uu`.
    pub duu: SVector<f64, 3>,
    /// `x_uv`.
    pub duv: SVector<f64, 3>,
    /// `x_vv`.
    pub dvv: SVector<f64, 3>,
}

/// The principal frame of a surface point (Weingarten map of the first and second
/// fundamental forms).
#[derive(Clone, Copy, Debug)]
pub struct PrincipalFrame {
    /// Unit normal `x_u × x_v / |x_u × x_v|`.
    pub n: SVector<f64, 3>,
    /// Principal directions (unit, tangent).
    pub e1: SVector<f64, 3>,
    /// Second principal direction.
    pub e2: SVector<f64, 3>,
    /// Principal curvature along `e1`, positive where the surface bends towards `n`.
    pub k1: f64,
    /// Principal curvature along `e2` (`k1 ≥ k2`).
    pub k2: f64,
}

impl SurfacePoint {
    /// Normal, principal directions and curvatures (sign: positive bending towards `n`, the
    /// convention of [`crate::Curvature`]).
    pub fn principal_frame(&self) -> PrincipalFrame {
        let nrm = self.du.cross(&self.dv);
        let n = nrm / nrm.norm().max(1e-300);
        let (e, f, g) = (
            self.du.dot(&self.du),
            self.du.dot(&self.dv),
            self.dv.dot(&self.dv),
        );
        let (l, m, nn) = (self.duu.dot(&n), self.duv.dot(&n), self.dvv.dot(&n));
        // Shape operator S = I⁻¹ II in the (x_u, x_v) basis.
        let det = e * g - f * f;
        let s11 = (g * l - f * m) / det;
        let s12 = (g * m - f * nn) / det;
        let s21 = (e * m - f * l) / det;
        let s22 = (e * nn - f * m) / det;
        let tr = s11 + s22;
        let dis = ((s11 - s22).powi(2) + 4.0 * s12 * s21).max(0.0).sqrt();
        let k1 = 0.5 * (tr + dis);
        let k2 = 0.5 * (tr - dis);
        // Eigenvector of S for k1: (S − k1 I) w = 0, w in (u, v) coordinates.
        let w = if (s12).abs() > 1e-14 * (s11.abs() + s22.abs() + 1e-300) {
            (s12, k1 - s11)
        } else if s21.abs() > 1e-14 * (s11.abs() + s22.abs() + 1e-300) {
            (k1 - s22, s21)
        } else if s11 >= s22 {
            (1.0, 0.0)
        } else {
            (0.0, 1.0)
        };
        let mut e1 = self.du * w.0 + self.dv * w.1;
        let len = e1.norm();
        e1 = if len > 0.0 {
            e1 / len
        } else {
            self.du.normalize()
        };
        let e2 = n.cross(&e1);
        PrincipalFrame { n, e1, e2, k1, k2 }
    }
}

impl BSplineSurface {
    /// A surface from its knots and `nu × nv` control points (`u` index major).
    pub fn new(
        knots_u: KnotVector,
        knots_v: KnotVector,
        control: Vec<SVector<f64, 3>>,
    ) -> Result<Self, FitError> {
        let expected = knots_u.len() * knots_v.len();
        if control.len() != expected {
            return Err(FitError::ControlCount {
                given: control.len(),
                expected,
            });
        }
        if let Some(i) = control
            .iter()
            .position(|c| c.iter().any(|v| !v.is_finite()))
        {
            return Err(FitError::NonFinite {
                what: "control point",
                index: i,
            });
        }
        Ok(Self {
            knots_u,
            knots_v,
            control,
        })
    }

    /// Control points in `u` and `v`.
    pub fn size(&self) -> (usize, usize) {
        (self.knots_u.len(), self.knots_v.len())
    }

    /// The point and its partial derivatives at `(u, v)`.
    pub fn eval(&self, u: f64, v: f64) -> SurfacePoint {
        let bu = self.knots_u.eval(u, 2);
        let bv = self.knots_v.eval(v, 2);
        self.combine(&bu, &bv)
    }

    /// The surface point for given basis values.
    pub fn combine(&self, bu: &BasisValues, bv: &BasisValues) -> SurfacePoint {
        let nv = self.knots_v.len();
        let z = SVector::<f64, 3>::zeros();
        let mut s = SurfacePoint {
            x: z,
            du: z,
            dv: z,
            duu: z,
            duv: z,
            dvv: z,
        };
        for a in 0..=self.knots_u.degree() {
            let i = self.knots_u.index(bu.first + a);
            let (n0, n1, n2) = (bu.values[0][a], bu.values[1][a], bu.values[2][a]);
            for b in 0..=self.knots_v.degree() {
                let j = self.knots_v.index(bv.first + b);
                let c = &self.control[i * nv + j];
                let (m0, m1, m2) = (bv.values[0][b], bv.values[1][b], bv.values[2][b]);
                s.x += c * (n0 * m0);
                s.du += c * (n1 * m0);
                s.dv += c * (n0 * m1);
                s.duu += c * (n2 * m0);
                s.duv += c * (n1 * m1);
                s.dvv += c * (n0 * m2);
            }
        }
        s
    }

    /// The thin-plate energy `∫∫ |x_uu|² + 2|x_uv|² + |x_vv|² du dv`.
    pub fn thin_plate_energy(&self) -> f64 {
        let g = thin_plate_gram(&self.knots_u, &self.knots_v);
        let n = self.control.len();
        let mut e = 0.0;
        for i in 0..n {
            for j in 0..n {
                e += g[i * n + j] * self.control[i].dot(&self.control[j]);
            }
        }
        e
    }
}

/// The Gram matrix of the thin-plate energy over the tensor-product basis (index
/// `i * nv + j`): `G₂ᵘ ⊗ G₀ᵛ + 2 G₁ᵘ ⊗ G₁ᵛ + G₀ᵘ ⊗ G₂ᵛ`.
pub fn thin_plate_gram(ku: &KnotVector, kv: &KnotVector) -> Vec<f64> {
    let (nu, nv) = (ku.len(), kv.len());
    let gu: Vec<Vec<f64>> = (0..3).map(|r| ku.gram(r)).collect();
    let gv: Vec<Vec<f64>> = (0..3).map(|r| kv.gram(r)).collect();
    let n = nu * nv;
    let mut g = vec![0.0; n * n];
    for i in 0..nu {
        for k in 0..nu {
            let (a2, a1, a0) = (gu[2][i * nu + k], gu[1][i * nu + k], gu[0][i * nu + k]);
            if a2 == 0.0 && a1 == 0.0 && a0 == 0.0 {
                continue;
            }
            for j in 0..nv {
                for l in 0..nv {
                    let v = a2 * gv[0][j * nv + l]
                        + 2.0 * a1 * gv[1][j * nv + l]
                        + a0 * gv[2][j * nv + l];
                    g[(i * nv + j) * n + k * nv + l] = v;
                }
            }
        }
    }
    g
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    fn finite_diff_check(kv: &KnotVector) {
        let (lo, hi) = kv.domain();
        let h = 1e-6;
        for s in 0..37 {
            let u = lo + (hi - lo) * (s as f64 + 0.37) / 37.0;
            let b = kv.eval(u, 2);
            let sum: f64 = b.values[0][..=kv.degree()].iter().sum();
            assert!(
                (sum - 1.0).abs() < 1e-12,
                "partition of unity at {u}: {sum}"
            );
            assert!(
                b.values[0].iter().all(|&v| v >= -1e-15),
                "negative basis at {u}"
            );
            let bp = kv.eval(u + h, 2);
            let bm = kv.eval(u - h, 2);
            if bp.first != b.first || bm.first != b.first {
                continue; // straddles a knot
            }
            for j in 0..=kv.degree() {
                let d1 = (bp.values[0][j] - bm.values[0][j]) / (2.0 * h);
                let d2 = (bp.values[1][j] - bm.values[1][j]) / (2.0 * h);
                assert!(
                    (d1 - b.values[1][j]).abs() < 1e-5 * (1.0 + d1.abs()),
                    "N' at {u}"
                );
                assert!(
                    (d2 - b.values[2][j]).abs() < 1e-4 * (1.0 + d2.abs()),
                    "N'' at {u}"
                );
            }
        }
    }

    #[test]
    fn basis_is_a_partition_of_unity_with_correct_derivatives() {
        for p in 1..=5 {
            finite_diff_check(&KnotVector::clamped_uniform(p + 4, p).unwrap());
            finite_diff_check(&KnotVector::periodic_uniform(p + 3, p).unwrap());
        }
        let nonuniform = KnotVector::clamped(
            vec![0.0, 0.0, 0.0, 0.0, 0.1, 0.15, 0.5, 0.5, 1.0, 1.0, 1.0, 1.0],
            3,
        )
        .unwrap();
        finite_diff_check(&nonuniform);
        let periodic = KnotVector::periodic(&[0.0, 0.2, 0.3, 0.7, 0.8, 1.3, 2.0], 3).unwrap();
        finite_diff_check(&periodic);
    }

    #[test]
    fn uniform_cubic_matches_the_cardinal_b_spline() {
        // The uniform cubic's value at a knot is (1/6, 4/6, 1/6).
        let kv = KnotVector::periodic_uniform(8, 3).unwrap();
        let b = kv.eval(0.25, 0);
        let v = &b.values[0];
        assert!((v[0] - 1.0 / 6.0).abs() < 1e-14 && (v[1] - 4.0 / 6.0).abs() < 1e-14);
        assert!((v[2] - 1.0 / 6.0).abs() < 1e-14 && v[3].abs() < 1e-14);
    }

    #[test]
    fn uniform_cubic_fast_path_equals_the_recurrence() {
        let kv = KnotVector::periodic_uniform(11, 3).unwrap();
        assert!(kv.uniform_cubic.is_some());
        for k in 0..200 {
            let u = (k as f64 * 0.6180339887) % 1.0;
            let fast = kv.eval(u, 2);
            let slow = kv.eval_span(kv.span(u), u, 2);
            assert_eq!(fast.first, slow.first, "u = {u}");
            for r in 0..3 {
                for j in 0..4 {
                    let (a, b) = (fast.values[r][j], slow.values[r][j]);
                    assert!(
                        (a - b).abs() <= 1e-9 * (1.0 + b.abs()),
                        "u={u} r={r} j={j}: {a} {b}"
                    );
                }
            }
        }
        // Non-uniform periodic knots keep the recurrence.
        assert!(KnotVector::periodic(&[0.0, 0.1, 0.5, 0.6, 1.0], 3)
            .unwrap()
            .uniform_cubic
            .is_none());
    }

    #[test]
    fn closed_curve_closes_smoothly() {
        let kv = KnotVector::periodic_uniform(6, 3).unwrap();
        let ctrl: Vec<_> = (0..6)
            .map(|i| {
                let a = i as f64;
                Vector2::new(a.cos() * (1.0 + 0.1 * a), (2.0 * a).sin())
            })
            .collect();
        let c = BSplineCurve::new(kv, ctrl).unwrap();
        let a = c.eval(0.0);
        let b = c.eval(1.0 - 1e-12);
        assert!((a.x - b.x).norm() < 1e-9 && (a.d1 - b.d1).norm() < 1e-8);
        assert!((a.d2 - b.d2).norm() < 1e-6);
    }

    #[test]
    fn circle_curvature() {
        // A closed cubic through a fine control polygon on a circle of radius 2 has curvature
        // close to 1/2, positive for a counter-clockwise curve.
        let n = 64;
        let kv = KnotVector::periodic_uniform(n, 3).unwrap();
        let h = 2.0 * std::f64::consts::PI / n as f64;
        let r = 2.0 * 3.0 / (2.0 + h.cos());
        let ctrl = (0..n)
            .map(|i| {
                let a = (i as f64 + 1.0) * h; // the cubic's peak sits one index later
                Vector2::new(r * a.cos(), r * a.sin())
            })
            .collect();
        let c = BSplineCurve::new(kv, ctrl).unwrap();
        for s in 0..10 {
            let k = c.curvature(s as f64 / 10.0 + 0.013);
            assert!((k - 0.5).abs() < 2e-3, "curvature {k}");
            let x = c.eval(s as f64 / 10.0).x;
            assert!((x.norm() - 2.0).abs() < 1e-3, "radius {}", x.norm());
        }
    }

    #[test]
    fn knot_insertion_keeps_the_curve() {
        let ctrl: Vec<_> = (0..7)
            .map(|i| Vector2::new(i as f64, ((i * i) % 5) as f64))
            .collect();
        let open =
            BSplineCurve::new(KnotVector::clamped_uniform(7, 3).unwrap(), ctrl.clone()).unwrap();
        let closed = BSplineCurve::new(
            KnotVector::periodic(&[0.0, 0.1, 0.3, 0.4, 0.6, 0.85, 0.9, 1.0], 3).unwrap(),
            ctrl,
        )
        .unwrap();
        for c in [open, closed] {
            for &u in &[0.05, 0.2, 0.33, 0.77, 0.95] {
                let d = c.insert_knot(u).unwrap();
                assert_eq!(d.control.len(), c.control.len() + 1);
                for s in 0..50 {
                    let t = s as f64 / 50.0 * 0.999;
                    let e = (c.eval(t).x - d.eval(t).x).norm();
                    assert!(e < 1e-12, "closed={} u={u} t={t}: {e}", c.is_closed());
                }
            }
        }
    }

    #[test]
    fn gram_matrix_integrates_the_bending_energy() {
        // A clamped cubic with control points on a parabola y = x² reproduces it: x'' = (0, 2)
        // over u ∈ [0, 1] when x = u (Greville placement): energy 4.
        let kv = KnotVector::clamped_uniform(6, 3).unwrap();
        let ctrl = kv
            .greville()
            .iter()
            .map(|&g| Vector2::new(g, 0.0))
            .collect::<Vec<_>>();
        let mut c = BSplineCurve::new(kv.clone(), ctrl).unwrap();
        assert!(
            c.bending_energy().abs() < 1e-10,
            "a line has no bending energy: {}",
            c.bending_energy()
        );
        // Quadratic y = u²: control points from a least-squares interpolation are exact, so
        // compare with a numerical integral instead.
        for (i, p) in c.control.iter_mut().enumerate() {
            p[1] = ((i * 7) % 3) as f64;
        }
        let num: f64 = (0..20000)
            .map(|s| {
                let u = (s as f64 + 0.5) / 20000.0;
                c.eval(u).d2.norm_squared() / 20000.0
            })
            .sum();
        let e = c.bending_energy();
        assert!((e - num).abs() < 1e-6 * num, "{e} vs {num}");
    }

    #[test]
    fn gauss_legendre_is_exact_for_polynomials() {
        let (x, w) = gauss_legendre(4);
        let i: f64 = x.iter().zip(&w).map(|(x, w)| w * x.powi(6)).sum();
        assert!((i - 2.0 / 7.0).abs() < 1e-14);
    }

    #[test]
    fn sphere_patch_principal_frame() {
        // A bicubic patch interpolating nothing in particular still gives k1 ≥ k2 and an
        // orthonormal frame; on a graph z = (x² + y²)/2 near the origin both curvatures are 1
        // towards +z (the normal points up: x_u × x_v with u = x, v = y).
        let ku = KnotVector::clamped_uniform(4, 2).unwrap();
        let kv = KnotVector::clamped_uniform(4, 2).unwrap();
        // Quadratic B-spline with Greville x, control z chosen so z = (x² + y²)/2 exactly:
        // for a clamped quadratic on [0,1] with 2 spans, knots 0,0,0,.5,1,1,1; x² has control
        // values g_i g_{i+1}-like blossoms: blossom of x² is x₁x₂ with knot pairs.
        let blossom = |k: &KnotVector, i: usize| k.knots()[i + 1] * k.knots()[i + 2];
        let mut ctrl = Vec::new();
        let (gu, gv) = (ku.greville(), kv.greville());
        for i in 0..4 {
            for j in 0..4 {
                let z = 0.5 * (blossom(&ku, i) + blossom(&kv, j));
                ctrl.push(SVector::<f64, 3>::new(gu[i], gv[j], z));
            }
        }
        let s = BSplineSurface::new(ku, kv, ctrl).unwrap();
        let p = s.eval(0.3, 0.6);
        assert!(
            (p.x[2] - 0.5 * (0.09 + 0.36)).abs() < 1e-12,
            "blossom control gives the graph"
        );
        let f = s.eval(0.0, 0.0).principal_frame();
        assert!(
            (f.k1 - 1.0).abs() < 1e-9 && (f.k2 - 1.0).abs() < 1e-9,
            "{f:?}"
        );
        let f = s.eval(0.5, 0.2).principal_frame();
        assert!(f.k1 >= f.k2 && f.k1 > 0.0);
        assert!(f.n.dot(&f.e1).abs() < 1e-12 && f.e1.dot(&f.e2).abs() < 1e-12);
        // Gaussian curvature of the paraboloid at (x, y): 1/(1 + x² + y²)².
        let kk = f.k1 * f.k2;
        let expect = 1.0 / (1.0f64 + 0.25 + 0.04).powi(2);
        assert!((kk - expect).abs() < 1e-9, "{kk} vs {expect}");
    }
}
