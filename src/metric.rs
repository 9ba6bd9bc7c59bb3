//! The per-point error forms (metrics) and robust kernels, shared by the CPU and GPU twins.
//!
//! Every metric is one quadratic form `Σ_k λ_k ((x − f)·a_k)²` with at most three rows
//! (Pottmann and Hofer 2003, section 4): point-to-point (`a_k` the axes, `λ_k = 1`),
//! point-to-plane (`a = n`, `λ = 1`) and the curvature-aware quadric (`a = e1, e2, n` with
//! `λ_j = |dκ_j| / (1 + |dκ_j|)` where `dκ_j ≤ 0`, else 0, and `λ_n = 1`).

use crate::lanes::Lane;
use serde::Serialize;

/// Which approximation of the squared distance field `F` to minimise.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// `|x − f|²`: good far from the surface, slow near it.
    Point,
    /// `((x − f)·n)²`: good near the surface.
    Plane,
    /// The curvature-aware quadratic form of the squared distance (needs curvature frames).
    #[default]
    Quadric,
}

impl Metric {
    /// Code used in the shader's uniform (`LinearizeParams::metric`).
    pub fn code(self) -> u32 {
        match self {
            Metric::Point => 0,
            Metric::Plane => 1,
            Metric::Quadric => 2,
        }
    }

    /// The metric of a shader code ([`Self::code`]), `None` for a code no metric has.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.code() == code)
    }

    /// All metrics, in order point, plane, quadric.
    pub const ALL: [Metric; 3] = [Metric::Point, Metric::Plane, Metric::Quadric];
}

impl std::str::FromStr for Metric {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "point" => Ok(Metric::Point),
            "plane" => Ok(Metric::Plane),
            "quadric" => Ok(Metric::Quadric),
            _ => Err(crate::error::Error::InvalidInput(format!(
                "unknown metric '{s}' (expected point, plane or quadric)"
            ))),
        }
    }
}

impl std::fmt::Display for Metric {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Metric::Point => "point",
            Metric::Plane => "plane",
            Metric::Quadric => "quadric",
        })
    }
}

/// Robust kernel applied to each data point's residual norm `e = √(Σ r_k²)`, with scale `s`.
///
/// Iteratively reweighted least squares: each point's rows get weight `w(e) = ρ'(e) / (2e)`,
/// and the reported cost is `Σ ρ(e)` with `ρ(e) = e²` for [`RobustKernel::None`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RobustKernel {
    /// Plain least squares.
    #[default]
    None,
    /// Quadratic below `s`, linear above.
    Huber,
    /// Redescending; zero weight beyond `s`.
    Tukey,
    /// `s² ln(1 + (e/s)²)`.
    Cauchy,
    /// `s² e² / (s² + e²)`.
    #[serde(rename = "geman-mcclure")] // as `FromStr` and the command line spell it
    GemanMcClure,
}

impl RobustKernel {
    /// Code used in the shader's uniform (`LinearizeParams::kernel`).
    pub fn code(self) -> u32 {
        match self {
            RobustKernel::None => 0,
            RobustKernel::Huber => 1,
            RobustKernel::Tukey => 2,
            RobustKernel::Cauchy => 3,
            RobustKernel::GemanMcClure => 4,
        }
    }

    /// All kernels, in code order.
    pub const ALL: [RobustKernel; 5] = [
        RobustKernel::None,
        RobustKernel::Huber,
        RobustKernel::Tukey,
        RobustKernel::Cauchy,
        RobustKernel::GemanMcClure,
    ];

    /// The kernel of a shader code ([`Self::code`]), `None` for a code no kernel has.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.code() == code)
    }
}

impl std::str::FromStr for RobustKernel {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(Self::None),
            "huber" => Ok(Self::Huber),
            "tukey" => Ok(Self::Tukey),
            "cauchy" => Ok(Self::Cauchy),
            "geman-mcclure" | "gm" => Ok(Self::GemanMcClure),
            _ => Err(crate::error::Error::InvalidInput(format!(
                "unknown robust kernel '{s}' (expected none, huber, tukey, cauchy, geman-mcclure)"
            ))),
        }
    }
}

impl std::fmt::Display for RobustKernel {
    /// The name [`FromStr`](std::str::FromStr) reads and the JSON output writes.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::None => "none",
            Self::Huber => "huber",
            Self::Tukey => "tukey",
            Self::Cauchy => "cauchy",
            Self::GemanMcClure => "geman-mcclure",
        })
    }
}

/// `λ` of one principal direction for signed distance `d` and curvature `κ` (the
/// Pottmann–Hofer weight written with κ so that it stays finite on flat regions).
#[inline]
pub fn quadric_lambda(d: f32, kappa: f32) -> f32 {
    quadric_lambda_lanes(d, kappa)
}

/// [`quadric_lambda`] in lanes (one definition for the scalar and the 8-lane CPU paths).
#[inline(always)]
pub(crate) fn quadric_lambda_lanes<T: Lane>(d: T, kappa: T) -> T {
    let dk = d * kappa;
    let a = -dk;
    T::select(dk.le(T::splat(0.0)), a / (T::splat(1.0) + a), T::splat(0.0))
}

/// IRLS weight `w(e)` and cost `ρ(e)` of a residual norm `e ≥ 0` under `kernel` with scale `s`.
#[inline]
pub fn robust_weight_cost(kernel: RobustKernel, e: f32, s: f32) -> (f32, f32) {
    robust_weight_cost_lanes(kernel.code(), e, s)
}

/// [`robust_weight_cost`] in lanes. Both branches of a kernel are evaluated and one is selected,
/// so a lane's result is the scalar one bit for bit.
#[inline(always)]
pub(crate) fn robust_weight_cost_lanes<T: Lane>(kernel: u32, e: T, s: T) -> (T, T) {
    let e2 = e * e;
    let s2 = s * s;
    let one = T::splat(1.0);
    match kernel {
        1 => {
            let inner = e.le(s);
            (
                T::select(inner, one, s / e),
                T::select(inner, e2, T::splat(2.0) * s * e - s2),
            )
        }
        2 => {
            let inner = e.le(s);
            let u = one - e2 / s2;
            let s23 = s2 / T::splat(3.0);
            (
                T::select(inner, u * u, T::splat(0.0)),
                T::select(inner, s23 * (one - u * u * u), s23),
            )
        }
        3 => {
            let u = e2 / s2;
            (one / (one + u), s2 * (one + u).ln())
        }
        4 => {
            let d = s2 + e2;
            (s2 * s2 / (d * d), s2 * e2 / d)
        }
        _ => (one, e2),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_names_are_invalid_input_naming_the_value() {
        assert_eq!("plane".parse::<Metric>().unwrap(), Metric::Plane);
        assert_eq!(
            "gm".parse::<RobustKernel>().unwrap(),
            RobustKernel::GemanMcClure
        );
        for e in [
            "planar".parse::<Metric>().unwrap_err(),
            "planar".parse::<RobustKernel>().unwrap_err(),
        ] {
            assert!(
                matches!(&e, crate::Error::InvalidInput(m) if m.contains("'planar'")),
                "{e}"
            );
        }
    }

    #[test]
    fn weights_are_the_derivative_of_the_cost() {
        // w(e) = ρ'(e) / (2e), checked by central differences for every kernel.
        for kernel in RobustKernel::ALL {
            for &e in &[0.05f32, 0.3, 0.9, 1.7, 4.0] {
                let s = 1.0;
                let h = 1e-3;
                let (w, _) = robust_weight_cost(kernel, e, s);
                let d = (robust_weight_cost(kernel, e + h, s).1
                    - robust_weight_cost(kernel, e - h, s).1)
                    / (2.0 * h);
                assert!(
                    (w - d / (2.0 * e)).abs() < 2e-3,
                    "kernel {kernel} e {e}: {w} vs {}",
                    d / (2.0 * e)
                );
            }
        }
    }

    #[test]
    fn quadric_lambda_limits() {
        // On the surface it is point-to-plane, far away on the convex side point-to-point.
        assert_eq!(quadric_lambda(0.0, 10.0), 0.0);
        assert!(quadric_lambda(100.0, -10.0) > 0.99);
        // Toward the centre of curvature the tangential terms vanish.
        assert_eq!(quadric_lambda(0.05, 10.0), 0.0);
        // Flat: zero for any distance.
        assert_eq!(quadric_lambda(3.0, 0.0), 0.0);
        // d/(d + ρ) outside a sphere of radius ρ = 0.1 at distance 0.1: 0.5.
        assert!((quadric_lambda(0.1, -10.0) - 0.5).abs() < 1e-6);
    }
}
