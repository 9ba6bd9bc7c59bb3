//! Putative correspondences from descriptors: nearest neighbours both ways in descriptor space,
//! ranked by Lowe's ratio test, for estimators that want many matches of mixed quality (SC²
//! finds its consensus among thousands).
//!
//! Each source descriptor's nearest target and each target descriptor's nearest source give a
//! match; a match found both ways is **mutual**. A match's ratio is the distance to the
//! nearest neighbour over the distance to the second nearest, on the side that proposed it
//! (the smaller of the two when mutual): near 1 means ambiguous (repetitive structure, flat
//! walls), small means distinctive. The output is mutual matches first, then the rest, each
//! by ratio (ties by index), cut at [`MatchOptions::max`].
//!
//! The searches are exhaustive: a k-d tree prunes nothing in 33 dimensions at a few thousand
//! points (its depth covers a dozen of them), so the squared distances come from
//! `‖a‖² + ‖b‖² − 2 a·b` with the dot products as blocks of one matrix product (matrixmultiply's
//! sgemm, which picks AVX2/FMA or AVX-512 at run time), each block scanned for every row's two
//! nearest and every column's two nearest. Blocks run in parallel and merge in order, ties to
//! the lower index, so the result does not depend on the thread count. Descriptors that are
//! all zero (points without a usable neighbour pair) match nothing.

use rayon::prelude::*;

use super::fpfh::{Fpfh, FPFH_LEN};

/// One putative correspondence.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    /// Source point index.
    pub source: u32,
    /// Target point index.
    pub target: u32,
    /// Nearest over second-nearest descriptor distance (in [0, 1]; lower is more distinctive).
    pub ratio: f32,
    /// Found from both sides.
    pub mutual: bool,
}

/// Options of [`match_features`].
///
/// `#[non_exhaustive]`: outside d2reg start from `MatchOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub struct MatchOptions {
    /// The most matches returned.
    pub max: usize,
    /// Only mutual matches.
    pub mutual_only: bool,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            max: 5000,
            mutual_only: false,
        }
    }
}

crate::options::setters!(MatchOptions {
    max: usize,
    mutual_only: bool,
} optional {
});

/// The two nearest of one query: (index, squared distance) of the first and the second
/// distance; index `u32::MAX` while empty.
#[derive(Clone, Copy, Debug)]
struct Best2 {
    i: u32,
    d1: f32,
    d2: f32,
}

impl Best2 {
    const EMPTY: Self = Self {
        i: u32::MAX,
        d1: f32::INFINITY,
        d2: f32::INFINITY,
    };
    /// Offers candidate `j` at distance `d`; candidates come in ascending index order, so a
    /// tie keeps the earlier (lower) index.
    #[inline]
    fn offer(&mut self, j: u32, d: f32) {
        if d < self.d1 {
            self.d2 = self.d1;
            self.d1 = d;
            self.i = j;
        } else if d < self.d2 {
            self.d2 = d;
        }
    }
    /// Merges the result over a later range of candidates.
    fn merge(&mut self, later: &Best2) {
        if later.d1 < self.d1 {
            self.d2 = self.d1.min(later.d2);
            self.d1 = later.d1;
            self.i = later.i;
        } else {
            self.d2 = self.d2.min(later.d1);
        }
    }
    /// Merges the result over another set of candidates, in any order of indices: the same
    /// two distances as [`Self::merge`], and of equal nearest distances the lower index.
    fn merge_any(&mut self, other: &Best2) {
        if other.d1 < self.d1 || (other.d1 == self.d1 && other.i < self.i) {
            self.d2 = self.d1.min(other.d2);
            self.d1 = other.d1;
            self.i = other.i;
        } else {
            self.d2 = self.d2.min(other.d1);
        }
    }

    /// (nearest, ratio of distances), or `None` when nothing was offered.
    fn result(&self) -> Option<(u32, f32)> {
        (self.i != u32::MAX).then(|| {
            let ratio = if self.d2.is_finite() && self.d2 > 0.0 {
                (self.d1.max(0.0) / self.d2).sqrt().min(1.0)
            } else if self.d2.is_finite() {
                1.0
            } else {
                0.0
            };
            (self.i, ratio)
        })
    }
}

/// Rows of 33 floats and their squared norms, the all-zero descriptors left out (`index` maps
/// back to the point).
struct Packed {
    rows: Vec<f32>,
    norms: Vec<f32>,
    index: Vec<u32>,
}

fn pack(d: &[Fpfh]) -> Packed {
    let index: Vec<u32> = (0..d.len() as u32)
        .filter(|&i| d[i as usize].iter().any(|&x| x != 0.0))
        .collect();
    let rows: Vec<f32> = index.iter().flat_map(|&i| d[i as usize]).collect();
    let norms = index
        .iter()
        .map(|&i| d[i as usize].iter().map(|x| x * x).sum())
        .collect();
    Packed { rows, norms, index }
}

/// The two nearest of every column, one array per field, so that offering a whole row is one
/// pass of selects over plain arrays; with a [`Best2::offer`] per entry of the block the scan,
/// not the product, was most of the matching's time (a quarter fewer cycles for the matching
/// of two 3DMatch fragments this way, one thread).
struct Cols {
    i: Vec<u32>,
    d1: Vec<f32>,
    d2: Vec<f32>,
}

impl Cols {
    fn new(n: usize) -> Self {
        Self {
            i: vec![u32::MAX; n],
            d1: vec![f32::INFINITY; n],
            d2: vec![f32::INFINITY; n],
        }
    }

    /// [`Best2::offer`] of row `r`'s distance `d[j]` to every column `j`.
    fn offer_row(&mut self, r: u32, d: &[f32]) {
        // Selects only, over zipped slices (no bounds checks). Without a new nearest, `x < d2`
        // picks the new second, as `Best2::offer` does.
        let cols = self
            .i
            .iter_mut()
            .zip(self.d1.iter_mut())
            .zip(self.d2.iter_mut());
        for (((i, d1), d2), &x) in cols.zip(d) {
            let lt1 = x < *d1;
            let second = if x < *d2 { x } else { *d2 };
            *d2 = if lt1 { *d1 } else { second };
            *d1 = if lt1 { x } else { *d1 };
            *i = if lt1 { r } else { *i };
        }
    }

    fn into_best2(self) -> Vec<Best2> {
        (0..self.i.len())
            .map(|j| Best2 {
                i: self.i[j],
                d1: self.d1[j],
                d2: self.d2[j],
            })
            .collect()
    }
}

/// The [`Best2`] of offering `d[0], d[1], ...` in order: eight interleaved lanes (lane `l`
/// sees `j ≡ l mod 8`, in order), merged with ties to the lower index, which is what the
/// sequential offers keep.
fn two_nearest(d: &[f32]) -> Best2 {
    let full = d.len() / 8 * 8;
    let (mut i1, mut d1, mut d2) = ([u32::MAX; 8], [f32::INFINITY; 8], [f32::INFINITY; 8]);
    for (c, chunk) in d[..full].chunks_exact(8).enumerate() {
        for l in 0..8 {
            let x = chunk[l];
            let lt1 = x < d1[l];
            let second = if x < d2[l] { x } else { d2[l] };
            d2[l] = if lt1 { d1[l] } else { second };
            d1[l] = if lt1 { x } else { d1[l] };
            i1[l] = if lt1 { (c * 8 + l) as u32 } else { i1[l] };
        }
    }
    let mut lane: [Best2; 8] = std::array::from_fn(|l| Best2 {
        i: i1[l],
        d1: d1[l],
        d2: d2[l],
    });
    for (l, &x) in d[full..].iter().enumerate() {
        lane[l].offer((full + l) as u32, x);
    }
    let mut best = Best2::EMPTY;
    for b in &lane {
        best.merge_any(b);
    }
    best
}

/// The two nearest of every row and every column of one block: `dots[r * nb + j]` is row
/// `r0 + r`'s dot product with column `j`, `row_norms` and `col_norms` the squared norms.
fn scan_block(dots: &[f32], row_norms: &[f32], col_norms: &[f32], r0: u32) -> (Vec<Best2>, Cols) {
    let nb = col_norms.len();
    let mut rows = Vec::with_capacity(row_norms.len());
    let mut cols = Cols::new(nb);
    let mut d = vec![0.0f32; nb];
    for (r, (row, &nr)) in dots.chunks_exact(nb).zip(row_norms).enumerate() {
        for ((x, &dot), &n) in d.iter_mut().zip(row).zip(col_norms) {
            *x = nr + n - 2.0 * dot;
        }
        rows.push(two_nearest(&d));
        cols.offer_row(r0 + r as u32, &d);
    }
    (rows, cols)
}

/// Rows of `a` per block of the product.
const BLOCK: usize = 128;

/// The two nearest `b` of every `a` and the two nearest `a` of every `b`.
fn nearest_both_ways(a: &Packed, b: &Packed) -> (Vec<Best2>, Vec<Best2>) {
    let (na, nb) = (a.norms.len(), b.norms.len());
    let blocks: Vec<(Vec<Best2>, Vec<Best2>)> = (0..na.div_ceil(BLOCK))
        .into_par_iter()
        .map(|blk| {
            let r0 = blk * BLOCK;
            let m = BLOCK.min(na - r0);
            let mut g = vec![0.0f32; m * nb];
            // SAFETY: A is m x 33 row-major at rows[r0 * 33..], Bᵀ is 33 x nb read from b's
            // row-major nb x 33 with strides (1, 33), C is m x nb row-major and distinct: all
            // in bounds of their vectors.
            unsafe {
                matrixmultiply::sgemm(
                    m,
                    FPFH_LEN,
                    nb,
                    1.0,
                    a.rows[r0 * FPFH_LEN..].as_ptr(),
                    FPFH_LEN as isize,
                    1,
                    b.rows.as_ptr(),
                    1,
                    FPFH_LEN as isize,
                    0.0,
                    g.as_mut_ptr(),
                    nb as isize,
                    1,
                );
            }
            let (rows, cols) = scan_block(&g, &a.norms[r0..r0 + m], &b.norms, r0 as u32);
            let cols = cols.into_best2();
            (rows, cols)
        })
        .collect();
    let mut rows = Vec::with_capacity(na);
    let mut cols = vec![Best2::EMPTY; nb];
    for (r, c) in blocks {
        rows.extend(r);
        for (x, y) in cols.iter_mut().zip(&c) {
            x.merge(y);
        }
    }
    (rows, cols)
}

/// Matches between `source` and `target` descriptors as the module docs describe.
pub fn match_features(source: &[Fpfh], target: &[Fpfh], opts: &MatchOptions) -> Vec<Match> {
    if source.is_empty() || target.is_empty() || opts.max == 0 {
        return Vec::new();
    }
    let (ps, pt) = (pack(source), pack(target));
    if ps.index.is_empty() || pt.index.is_empty() {
        return Vec::new();
    }
    let (rows, cols) = nearest_both_ways(&ps, &pt);
    // Back to point indices, one entry per point (None: all-zero descriptor).
    let mut st: Vec<Option<(u32, f32)>> = vec![None; source.len()];
    for (k, b) in rows.iter().enumerate() {
        st[ps.index[k] as usize] = b.result().map(|(j, r)| (pt.index[j as usize], r));
    }
    let mut ts_: Vec<Option<(u32, f32)>> = vec![None; target.len()];
    for (k, b) in cols.iter().enumerate() {
        ts_[pt.index[k] as usize] = b.result().map(|(i, r)| (ps.index[i as usize], r));
    }
    let mut out: Vec<Match> = Vec::new();
    for (i, m) in st.iter().enumerate() {
        if let Some((j, r)) = *m {
            let back = ts_[j as usize];
            let mutual = back.is_some_and(|(b, _)| b as usize == i);
            let ratio = match back {
                Some((_, rb)) if mutual => r.min(rb),
                _ => r,
            };
            out.push(Match {
                source: i as u32,
                target: j,
                ratio,
                mutual,
            });
        }
    }
    if !opts.mutual_only {
        for (j, m) in ts_.iter().enumerate() {
            if let Some((i, r)) = *m {
                let mutual = st[i as usize].is_some_and(|(f, _)| f as usize == j);
                if !mutual {
                    out.push(Match {
                        source: i,
                        target: j as u32,
                        ratio: r,
                        mutual: false,
                    });
                }
            }
        }
    } else {
        out.retain(|m| m.mutual);
    }
    out.sort_by(|a, b| {
        b.mutual
            .cmp(&a.mutual)
            .then(a.ratio.total_cmp(&b.ratio))
            .then(a.source.cmp(&b.source))
            .then(a.target.cmp(&b.target))
    });
    out.truncate(opts.max);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(n: usize, seed: u64) -> Vec<Fpfh> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| std::array::from_fn(|_| rng.random_range(0.0..10.0)))
            .collect()
    }

    /// Brute-force nearest (ties: lowest index).
    fn brute(q: &Fpfh, d: &[Fpfh]) -> u32 {
        let d2 = |a: &Fpfh, b: &Fpfh| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>();
        (0..d.len())
            .min_by(|&a, &b| d2(q, &d[a]).total_cmp(&d2(q, &d[b])).then(a.cmp(&b)))
            .unwrap() as u32
    }

    #[test]
    fn lane_scans_equal_the_sequential_offers_ties_included() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for len in [1usize, 2, 7, 8, 9, 17, 64, 203] {
            for _ in 0..50 {
                // Few distinct values, so that ties (first and second equal, repeated minima
                // in different lanes) are common.
                let d: Vec<f32> = (0..len).map(|_| rng.random_range(0..6) as f32).collect();
                let mut want = Best2::EMPTY;
                for (j, &x) in d.iter().enumerate() {
                    want.offer(j as u32, x);
                }
                let got = two_nearest(&d);
                assert_eq!((got.i, got.d1, got.d2), (want.i, want.d1, want.d2), "{d:?}");
                // The same values offered to columns, one row each.
                let mut cols = Cols::new(1);
                for (r, &x) in d.iter().enumerate() {
                    cols.offer_row(r as u32, &[x]);
                }
                let c = cols.into_best2()[0];
                assert_eq!((c.i, c.d1, c.d2), (want.i, want.d1, want.d2), "{d:?}");
            }
        }
    }

    #[test]
    fn matches_are_the_brute_force_nearest_neighbours() {
        let (s, t) = (random(300, 1), random(250, 2));
        let m = match_features(&s, &t, &MatchOptions::default());
        for x in &m {
            let from_source = brute(&s[x.source as usize], &t) == x.target;
            let from_target = brute(&t[x.target as usize], &s) == x.source;
            assert!(from_source || from_target, "{x:?}");
            assert_eq!(x.mutual, from_source && from_target, "{x:?}");
            assert!((0.0..=1.0).contains(&x.ratio));
        }
        // Every source point and every target point proposes one match (mutual ones once).
        let mutual = m.iter().filter(|x| x.mutual).count();
        assert_eq!(m.len(), 300 + 250 - mutual);
        // Mutual first, then by ratio.
        assert!(m.windows(2).all(|w| (w[0].mutual && !w[1].mutual)
            || (w[0].mutual == w[1].mutual && w[0].ratio <= w[1].ratio)));
    }

    #[test]
    fn shifted_copies_match_themselves_mutually() {
        let s = random(200, 3);
        let t: Vec<Fpfh> = s.iter().rev().map(|d| d.map(|x| x + 0.01)).collect();
        let m = match_features(
            &s,
            &t,
            &MatchOptions {
                max: 1000,
                mutual_only: true,
            },
        );
        assert_eq!(m.len(), 200);
        assert!(m.iter().all(|x| x.source + x.target == 199));
    }

    #[test]
    fn zero_descriptors_match_nothing() {
        let mut s = random(50, 4);
        s[7] = [0.0; FPFH_LEN];
        let t = random(40, 5);
        let m = match_features(&s, &t, &MatchOptions::default());
        assert!(m.iter().all(|x| x.source != 7));
        assert!(match_features(&[], &t, &MatchOptions::default()).is_empty());
    }
}
