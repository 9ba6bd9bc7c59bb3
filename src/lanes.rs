//! Eight f32 lanes for the CPU kernels that do the same arithmetic for many points.
//!
//! The per-correspondence arithmetic of the linearize stage (metric form, robust weight, the 27
//! terms of `H` and `b`) is written once, generic over [`Lane`], and instantiated twice: with
//! `f32` for one point (classic ICP, the remainder of a chunk) and with [`F8`] for eight points at
//! a time. Each [`F8`] operation is an element-wise loop over a fixed-size array, which LLVM turns
//! into one vector instruction (SSE on the x86-64 baseline, AVX where the caller is compiled
//! with it). Both instantiations perform the same IEEE operations in the same order, so a point
//! gets bit-identical terms whichever path takes it.
//!
//! Written here rather than taken from a crate: `std::simd` is not stable, and the portable SIMD
//! crates (`wide`, `pulp`) would add an API for what these twenty lines of element-wise loops
//! already give, with no runtime dispatch of their own to gain from.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// Lanes in an [`F8`].
pub const LANES: usize = 8;

/// Arithmetic on one value (`f32`) or on [`LANES`] values ([`F8`]) alike.
pub trait Lane:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
{
    /// Per-lane truth values of a comparison.
    type Mask: Copy;
    /// Every lane set to `v`.
    fn splat(v: f32) -> Self;
    /// Square root.
    fn sqrt(self) -> Self;
    /// Natural logarithm.
    fn ln(self) -> Self;
    /// Larger of `self` and `o` (`o` where `self` is NaN, like `f32::max`).
    fn max(self, o: Self) -> Self;
    /// Smaller of `self` and `o` (`o` where `self` is NaN, like `f32::min`).
    fn min(self, o: Self) -> Self;
    /// `self <= o`.
    fn le(self, o: Self) -> Self::Mask;
    /// `a` where `m` holds, else `b`.
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
}

impl Lane for f32 {
    type Mask = bool;
    #[inline(always)]
    fn splat(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    #[inline(always)]
    fn ln(self) -> Self {
        f32::ln(self)
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        f32::max(self, o)
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        f32::min(self, o)
    }
    #[inline(always)]
    fn le(self, o: Self) -> bool {
        self <= o
    }
    #[inline(always)]
    fn select(m: bool, a: Self, b: Self) -> Self {
        if m {
            a
        } else {
            b
        }
    }
}

/// [`LANES`] f32 values, operated on lane by lane.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(32))]
pub struct F8(pub [f32; LANES]);

impl F8 {
    /// Applies `f` lane by lane.
    #[inline(always)]
    fn map(self, f: impl Fn(f32) -> f32) -> Self {
        F8(std::array::from_fn(|l| f(self.0[l])))
    }

    /// Combines `self` and `o` lane by lane.
    #[inline(always)]
    fn zip(self, o: Self, f: impl Fn(f32, f32) -> f32) -> Self {
        F8(std::array::from_fn(|l| f(self.0[l], o.0[l])))
    }

    /// The smallest lane, reduced as a tree of pairwise minima so that it stays in vector
    /// registers. Meant for lanes without NaN (with a NaN lane the result is +∞ or a lane's
    /// value, never NaN).
    #[inline(always)]
    pub fn min_lane(self) -> f32 {
        let mn = |a: f32, b: f32| if b < a { b } else { a };
        let a = self.0;
        let m4: [f32; 4] = std::array::from_fn(|l| mn(a[l], a[l + 4]));
        let m2: [f32; 2] = std::array::from_fn(|l| mn(m4[l], m4[l + 2]));
        mn(f32::INFINITY, mn(m2[0], m2[1]))
    }

    /// The smallest of `v[l]` over the lanes `l` equal to `m` (`u32::MAX` if none).
    #[inline(always)]
    pub fn min_where_eq(self, m: f32, v: [u32; LANES]) -> u32 {
        let k: [u32; LANES] = std::array::from_fn(|l| if self.0[l] == m { v[l] } else { u32::MAX });
        let m4: [u32; 4] = std::array::from_fn(|l| k[l].min(k[l + 4]));
        let m2: [u32; 2] = std::array::from_fn(|l| m4[l].min(m4[l + 2]));
        m2[0].min(m2[1])
    }

    /// Adds every lane, widened to f64, to the matching lane of `acc`.
    #[inline(always)]
    pub fn add_to(self, acc: &mut [f64; LANES]) {
        for (a, v) in acc.iter_mut().zip(self.0) {
            *a += v as f64;
        }
    }
}

macro_rules! f8_binop {
    ($tr:ident, $f:ident, $op:tt) => {
        impl $tr for F8 {
            type Output = F8;
            #[inline(always)]
            fn $f(self, o: F8) -> F8 {
                self.zip(o, |a, b| a $op b)
            }
        }
    };
}
f8_binop!(Add, add, +);
f8_binop!(Sub, sub, -);
f8_binop!(Mul, mul, *);
f8_binop!(Div, div, /);

impl Neg for F8 {
    type Output = F8;
    #[inline(always)]
    fn neg(self) -> F8 {
        self.map(|a| -a)
    }
}

impl Lane for F8 {
    type Mask = [bool; LANES];
    #[inline(always)]
    fn splat(v: f32) -> Self {
        F8([v; LANES])
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        self.map(f32::sqrt)
    }
    #[inline(always)]
    fn ln(self) -> Self {
        self.map(f32::ln)
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        self.zip(o, f32::max)
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        self.zip(o, f32::min)
    }
    #[inline(always)]
    fn le(self, o: Self) -> [bool; LANES] {
        std::array::from_fn(|l| self.0[l] <= o.0[l])
    }
    #[inline(always)]
    fn select(m: [bool; LANES], a: Self, b: Self) -> Self {
        F8(std::array::from_fn(|l| if m[l] { a.0[l] } else { b.0[l] }))
    }
}

/// A 3-vector of lanes.
#[derive(Clone, Copy, Debug)]
pub struct V3<T> {
    /// x.
    pub x: T,
    /// y.
    pub y: T,
    /// z.
    pub z: T,
}

impl<T: Lane> V3<T> {
    /// `(x, y, z)`.
    #[inline(always)]
    pub fn new(x: T, y: T, z: T) -> Self {
        Self { x, y, z }
    }
    /// `x·o`, summed left to right.
    #[inline(always)]
    pub fn dot(self, o: Self) -> T {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    /// `x × o`.
    #[inline(always)]
    pub fn cross(self, o: Self) -> Self {
        Self::new(
            self.y * o.z - o.y * self.z,
            self.z * o.x - o.z * self.x,
            self.x * o.y - o.x * self.y,
        )
    }
    /// `self − o`.
    #[inline(always)]
    pub fn minus(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
    /// `self · s`.
    #[inline(always)]
    pub fn scale(self, s: T) -> Self {
        Self::new(self.x * s, self.y * s, self.z * s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f8_lanes_equal_scalar_arithmetic() {
        // Every operation, lane by lane, against the f32 one, bit for bit (NaN lanes included).
        let a = F8([0.5, -2.0, 3.25, 0.0, -0.0, 1e-30, 7.0, f32::NAN]);
        let b = F8([1.5, 4.0, -3.25, 2.0, 1.0, 3e-30, -0.5, 1.0]);
        type Pair = (fn(F8, F8) -> F8, fn(f32, f32) -> f32);
        let ops: [Pair; 8] = [
            (|a, b| a + b, |a, b| a + b),
            (|a, b| a - b, |a, b| a - b),
            (|a, b| a * b, |a, b| a * b),
            (|a, b| a / b, |a, b| a / b),
            (|a, b| a.max(b), |a, b| a.max(b)),
            (|a, b| a.min(b), |a, b| a.min(b)),
            (|a, _| -a, |a, _| -a),
            (
                |a, b| F8::select(a.le(b), a, b),
                |a, b| if a <= b { a } else { b },
            ),
        ];
        for (k, (v, s)) in ops.iter().enumerate() {
            let r = v(a, b);
            for l in 0..LANES {
                assert_eq!(
                    r.0[l].to_bits(),
                    s(a.0[l], b.0[l]).to_bits(),
                    "op {k} lane {l}"
                );
            }
        }
        let r = a.sqrt() + b.ln();
        for l in 0..LANES {
            let s = a.0[l].sqrt() + b.0[l].ln();
            assert_eq!(r.0[l].to_bits(), s.to_bits(), "sqrt/ln lane {l}");
        }
        let mut acc = [1.0f64; LANES];
        b.add_to(&mut acc);
        for l in 0..LANES {
            assert_eq!(acc[l], 1.0 + b.0[l] as f64);
        }
    }
}
