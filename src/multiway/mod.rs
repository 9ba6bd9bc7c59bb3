//! Multiway registration: many scans into one consistent map.
//!
//! ```text
//! scans ─prepare (zeros, voxel, normals, curvatures; once per scan)─▶ pairs (odometry k→k+1,
//!   loops: all pairs) ─register each pair (global search, or local from the initial poses)─▶
//!   edges kept by fitness ─cycles of three that do not close─▶ rejected loop edges
//!   ─components─▶ per component: spanning-tree initial poses (vouched edges first, those
//!   two triangles vouch for before the rest) ─pose graph (LM, line process on every edge)─▶
//!   poses, with the edges switched off reported ─loop edges no cycle checked (bridges)─▶
//!   unverified, the component split ─refinement rounds (kept edges registered again from
//!   the graph's poses, solved again)─▶ the result
//! ```
//!
//! **Which edges are believed.** Every edge is a registration that may have converged to a
//! wrong alignment (repeated structure, low overlap), and at the fitness threshold loop
//! closures are wrong about as often as right (on 3DMatch's home_at, 135 right and 214 wrong
//! at fitness 0.3 or more). An edge is believed only when something checks it: a cycle
//! through it that closes or fails (the cycle test, [`posegraph::cycle_test`], then the line
//! process of [`posegraph::optimize`], which weighs every cycle at once). A bridge of the graph
//! is in no cycle, so it always agrees with the graph and no test can reject it: a loop
//! closure left as a bridge is dropped ([`EdgeFate::Unverified`]) and the scans beyond it form
//! their own component or are left out, a result the caller sees, instead of a map silently
//! bent by a coin toss. An odometry bridge is kept: consecutive scans overlap by construction,
//! and that prior is the only evidence there is for them.
//! The pairwise stage ([`register_pair`]) is independent per pair: [`register_scans`] runs it
//! here, one pair after another (each with every thread); a cluster runs it elsewhere and
//! hands the edges to [`solve`] (the Python package's Ray executor, `d2reg batch`) through the
//! self-contained jobs of [`mod@jobs`].

pub mod jobs;
pub mod posegraph;

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use crate::cloud::PointCloud;
use crate::error::Error;
use crate::global::{register_global_scans, GlobalOptions, GlobalScan};
use crate::pipeline::{prepare_cloud, PairPreparation};
use crate::registration::prepare_target;
use crate::se3;
use crate::RegistrationOptions;
pub use jobs::{jobs, refinement_jobs, run_job, run_jobs, ExactPose, PairJob};
pub use posegraph::{Edge, EdgeKind, GraphOptions, GraphReport};

/// Which pairs besides the consecutive ones are registered.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Loops {
    /// Every pair (n(n−1)/2 registrations).
    All,
    /// Pairs whose bounding boxes overlap under the initial poses (needs initial poses).
    Overlap,
    /// Consecutive scans only.
    None,
}

impl std::str::FromStr for Loops {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "all" => Ok(Self::All),
            "overlap" => Ok(Self::Overlap),
            "none" => Ok(Self::None),
            _ => Err(Error::InvalidInput(format!(
                "unknown loop selection '{s}' (expected all, overlap or none)"
            ))),
        }
    }
}

/// Options of [`register_scans`].
#[derive(Clone, Debug)]
#[non_exhaustive]
pub struct MultiwayOptions {
    /// Which loop pairs to register.
    pub loops: Loops,
    /// `T_world_scan` of every scan to start from (local registrations); `None`: every pair
    /// by the global search.
    pub initial_poses: Option<Vec<Isometry3<f64>>>,
    /// Zero filter and voxel size applied to every scan first.
    pub preparation: PairPreparation,
    /// An edge is kept when its registration converged with at least this fitness (share of
    /// source points within the final correspondence distance).
    pub min_fitness: f64,
    /// Distance scale of the line process and of the cycle test (world units); `None`: the
    /// median final correspondence distance of the kept edges.
    pub tau: Option<f64>,
    /// Options of each pairwise registration (metric, backend, threads, ...).
    pub registration: RegistrationOptions,
    /// Seed of the global searches.
    pub seed: u64,
    /// Rounds of refinement: every kept edge registered again, locally, from the relative pose
    /// the graph gives its two scans, then the graph solved again from its poses. A pairwise
    /// result that sits in a nearby wrong minimum (a low-overlap pair pulled by its boundary)
    /// is moved to the one consistent with the other scans.
    pub refine: usize,
}

crate::options::setters!(MultiwayOptions {
    loops: Loops,
    preparation: PairPreparation,
    min_fitness: f64,
    registration: RegistrationOptions,
    seed: u64,
    refine: usize,
} optional {
    initial_poses: Vec<Isometry3<f64>>,
    tau: f64,
});

impl Default for MultiwayOptions {
    fn default() -> Self {
        Self {
            loops: Loops::All,
            initial_poses: None,
            preparation: PairPreparation::default(),
            min_fitness: 0.3,
            tau: None,
            registration: RegistrationOptions::default(),
            seed: 0,
            refine: 1,
        }
    }
}

/// One registered pair, kept or not.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PairEdge {
    /// Target scan.
    pub i: usize,
    /// Source scan.
    pub j: usize,
    /// Consecutive scans.
    pub odometry: bool,
    /// `T_i_j` as a row-major 4x4 matrix.
    pub transform: [[f64; 4]; 4],
    /// The 6x6 information about frame i's origin, row-major.
    pub information: [[f64; 6]; 6],
    /// Whether the registration converged.
    pub converged: bool,
    /// Its fitness.
    pub fitness: f64,
    /// Its inlier RMSE.
    pub rmse: f64,
    /// Source points within the final correspondence distance.
    pub inliers: f64,
    /// The final correspondence distance.
    pub max_distance: f64,
    /// Milliseconds of the registration.
    pub ms: f64,
}

/// What became of an edge.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeFate {
    /// In the final graph.
    Kept,
    /// Its registration did not converge or fell below the fitness threshold.
    LowFitness,
    /// A cycle of three through it does not close while the other two edges are vouched for.
    Cycle,
    /// The line process switched it off.
    LineProcess,
    /// A loop edge no cycle of the final graph contains (a bridge): nothing checked it, so it
    /// is not trusted, and the scans on its two sides are in separate components.
    Unverified,
}

/// An edge and its fate.
#[derive(Clone, Debug, Serialize)]
pub struct EdgeReport {
    /// The pairwise result.
    #[serde(flatten)]
    pub edge: PairEdge,
    /// What became of it.
    pub fate: EdgeFate,
    /// RMS displacement of its points to agree with the result (world units), for edges in
    /// the final optimisation.
    pub residual: Option<f64>,
}

/// The result of [`register_scans`] or [`solve`].
#[derive(Clone, Debug, Serialize)]
pub struct Multiway {
    /// `T_world_scan` of every scan (world: the frame of its component's first scan), `None`
    /// for a scan no kept edge links to any other.
    #[serde(serialize_with = "ser_poses")]
    pub poses: Vec<Option<Isometry3<f64>>>,
    /// Connected components of the kept edges, each ascending, the largest first; scans
    /// alone in theirs are in `left_out`.
    pub components: Vec<Vec<usize>>,
    /// Scans that no kept edge links to another (none overlaps them, or only edges the tests
    /// rejected or could not check), ascending.
    pub left_out: Vec<usize>,
    /// Every registered pair and its fate.
    pub edges: Vec<EdgeReport>,
    /// The distance scale used.
    pub tau: f64,
    /// Milliseconds: preparing the scans, the pairwise stage, the graph.
    pub timings: MultiwayTimings,
}

/// Milliseconds per phase of a multiway registration.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MultiwayTimings {
    /// Filtering, downsampling, normals and curvatures of every scan.
    pub prepare: f64,
    /// Every pairwise registration.
    pub pairs: f64,
    /// Cycle test and pose graph.
    pub graph: f64,
}

fn ser_poses<S: serde::Serializer>(p: &[Option<Isometry3<f64>>], s: S) -> Result<S::Ok, S::Error> {
    let m: Vec<Option<[[f64; 4]; 4]>> = p.iter().map(|t| t.as_ref().map(se3::to_matrix)).collect();
    m.serialize(s)
}

/// The pairs [`register_scans`] registers for `n` scans: `(k, k+1)` for every k, then the loop
/// pairs `loops` asks for (`(i, j)` with `i < j`, not consecutive), in order.
pub fn pairs(
    scans: &[PointCloud],
    loops: Loops,
    initial: Option<&[Isometry3<f64>]>,
) -> Result<Vec<(usize, usize)>, Error> {
    let n = scans.len();
    let mut out: Vec<(usize, usize)> = (1..n).map(|k| (k - 1, k)).collect();
    match loops {
        Loops::None => {}
        Loops::All => {
            for i in 0..n {
                for j in i + 2..n {
                    out.push((i, j));
                }
            }
        }
        Loops::Overlap => {
            let initial = initial.ok_or_else(|| {
                Error::InvalidInput(
                    "loops = overlap compares the scans' bounding boxes under the initial \
                     poses: give initial poses, or use loops = all"
                        .into(),
                )
            })?;
            let boxes: Vec<Option<([f64; 3], [f64; 3])>> = scans
                .iter()
                .zip(initial)
                .map(|(c, t)| world_box(c, t))
                .collect();
            for i in 0..n {
                for j in i + 2..n {
                    if let (Some(a), Some(b)) = (boxes[i], boxes[j]) {
                        if (0..3).all(|k| a.0[k] <= b.1[k] && b.0[k] <= a.1[k]) {
                            out.push((i, j));
                        }
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The axis-aligned box of `cloud`'s bounding box corners moved by `t`.
fn world_box(cloud: &PointCloud, t: &Isometry3<f64>) -> Option<([f64; 3], [f64; 3])> {
    let (lo, hi) = cloud.bounds()?;
    let o = cloud.origin();
    let mut bmin = [f64::INFINITY; 3];
    let mut bmax = [f64::NEG_INFINITY; 3];
    for c in 0..8 {
        let p = nalgebra::Point3::new(
            o.x + if c & 1 == 0 { lo.x } else { hi.x } as f64,
            o.y + if c & 2 == 0 { lo.y } else { hi.y } as f64,
            o.z + if c & 4 == 0 { lo.z } else { hi.z } as f64,
        );
        let q = t * p;
        for k in 0..3 {
            bmin[k] = bmin[k].min(q[k]);
            bmax[k] = bmax[k].max(q[k]);
        }
    }
    Some((bmin, bmax))
}

/// Prepares every scan once (the zero filter and voxel of `opts.preparation`, then the
/// normals and curvatures the metric needs), so that each serves as source and target.
pub fn prepare_scans(
    scans: &[PointCloud],
    opts: &MultiwayOptions,
) -> Result<Vec<PointCloud>, Error> {
    scans
        .iter()
        .enumerate()
        .map(|(k, c)| prepare_scan(c, opts, &format!("scan {k}")))
        .collect()
}

/// One scan of [`prepare_scans`], named `what` in errors.
pub fn prepare_scan(
    scan: &PointCloud,
    opts: &MultiwayOptions,
    what: &str,
) -> Result<PointCloud, Error> {
    let (mut c, _) = prepare_cloud(scan, &opts.preparation, what)?;
    prepare_target(&mut c, opts.registration.metric)?;
    Ok(c)
}

/// The options of the global search of every pair of a run under `opts`.
pub(super) fn global_options(opts: &MultiwayOptions) -> GlobalOptions {
    GlobalOptions {
        seed: opts.seed,
        registration: opts.registration.clone(),
        ..Default::default()
    }
}

/// Each prepared scan's part of the global search ([`GlobalScan`]: its voxel, downsampled
/// cloud and FPFH), made once so that the n − 1 searches a scan takes part in share it.
pub fn global_scans(
    prepared: &[PointCloud],
    opts: &MultiwayOptions,
) -> Result<Vec<GlobalScan>, Error> {
    let g = global_options(opts);
    prepared.iter().map(|c| GlobalScan::new(c, &g)).collect()
}

/// Registers scan `j` (source) to scan `i` (target), both prepared ([`prepare_scans`]): from
/// `initial` (`T_i_j`, see [`initial_of`]) when given, else by the global search.
///
/// `global` holds, by the same index, each scan's part of the global search made beforehand
/// ([`global_scans`]; empty or `None`: made here), which the search uses where it can.
pub fn register_pair(
    prepared: &[PointCloud],
    global: &[Option<GlobalScan>],
    i: usize,
    j: usize,
    initial: Option<Isometry3<f64>>,
    opts: &MultiwayOptions,
) -> Result<PairEdge, Error> {
    let t = std::time::Instant::now();
    let (source, target) = (&prepared[j], &prepared[i]);
    let r = match initial {
        Some(t_ij) => {
            let mut o = opts.registration.clone();
            o.initial = t_ij;
            crate::register_prepared(source, target, &o)?
        }
        None => {
            let mut backend =
                crate::make_backend(opts.registration.backend, opts.registration.threads)?;
            let scan = |k: usize| global.get(k).and_then(Option::as_ref);
            register_global_scans(
                backend.as_mut(),
                source,
                target,
                [scan(j), scan(i)],
                &global_options(opts),
            )?
            .registration
        }
    };
    let h = r.information_about([0.0, 0.0, 0.0]);
    Ok(PairEdge {
        i,
        j,
        odometry: j == i + 1,
        transform: se3::to_matrix(&r.transform),
        information: std::array::from_fn(|a| std::array::from_fn(|b| h[(a, b)])),
        converged: r.converged,
        fitness: r.fitness,
        rmse: r.rmse,
        inliers: r.fitness * source.len() as f64,
        max_distance: r.stages.last().map_or(0.0, |s| s.max_distance),
        ms: t.elapsed().as_secs_f64() * 1e3,
    })
}

/// Connected components of `n` nodes under `edges`, each ascending, the largest first (ties by
/// their first node).
pub fn components(n: usize, edges: impl IntoIterator<Item = (usize, usize)>) -> Vec<Vec<usize>> {
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut x: usize) -> usize {
        while p[x] != x {
            p[x] = p[p[x]];
            x = p[x];
        }
        x
    }
    for (a, b) in edges {
        if a < n && b < n {
            let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
            if ra != rb {
                parent[ra.max(rb)] = ra.min(rb);
            }
        }
    }
    let mut groups: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for k in 0..n {
        let r = find(&mut parent, k);
        groups.entry(r).or_default().push(k);
    }
    let mut out: Vec<Vec<usize>> = groups.into_values().collect();
    out.sort_by(|a, b| b.len().cmp(&a.len()).then(a[0].cmp(&b[0])));
    out
}

/// Which of `edges` (between `n` nodes) are bridges: edges whose removal separates their two
/// ends, that is edges in no cycle. A second edge between the same two nodes makes a cycle.
/// By an iterative depth-first search (Tarjan's low-link), in the order given.
pub fn bridges(n: usize, edges: impl IntoIterator<Item = (usize, usize)>) -> Vec<bool> {
    let edges: Vec<(usize, usize)> = edges.into_iter().collect();
    let mut adjacent: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
    for (k, &(a, b)) in edges.iter().enumerate() {
        if a < n && b < n && a != b {
            adjacent[a].push((b, k));
            adjacent[b].push((a, k));
        }
    }
    let mut bridge = vec![false; edges.len()];
    // Discovery order and low-link of every node (usize::MAX: not yet reached).
    let mut order = vec![usize::MAX; n];
    let mut low = vec![usize::MAX; n];
    let mut time = 0;
    for root in 0..n {
        if order[root] != usize::MAX {
            continue;
        }
        order[root] = time;
        low[root] = time;
        time += 1;
        // (node, the edge it was reached by, next neighbour to look at)
        let mut stack: Vec<(usize, usize, usize)> = vec![(root, usize::MAX, 0)];
        while let Some(top) = stack.last_mut() {
            let (v, via) = (top.0, top.1);
            if let Some(&(w, k)) = adjacent[v].get(top.2) {
                top.2 += 1;
                if k == via {
                    continue;
                }
                if order[w] == usize::MAX {
                    order[w] = time;
                    low[w] = time;
                    time += 1;
                    stack.push((w, k, 0));
                } else {
                    low[v] = low[v].min(order[w]);
                }
            } else {
                stack.pop();
                if let Some(&(parent, _, _)) = stack.last() {
                    low[parent] = low[parent].min(low[v]);
                    if low[v] > order[parent] {
                        bridge[via] = true;
                    }
                }
            }
        }
    }
    bridge
}

/// Registers `scans` into one map (see the module docs); `progress` is told after each pair
/// (pairs done, pairs in all).
pub fn register_scans(
    scans: &[PointCloud],
    opts: &MultiwayOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Multiway, Error> {
    if scans.len() < 2 {
        return Err(Error::InvalidInput(format!(
            "multiway registration needs at least 2 scans, got {}",
            scans.len()
        )));
    }
    if let Some(p) = &opts.initial_poses {
        if p.len() != scans.len() {
            return Err(Error::InvalidInput(format!(
                "{} initial poses for {} scans",
                p.len(),
                scans.len()
            )));
        }
        for t in p {
            crate::registration::check_pose(t, "initial pose")?;
        }
    }
    let t = std::time::Instant::now();
    let prepared = crate::cpu::in_pool(opts.registration.threads, || prepare_scans(scans, opts))??;
    // Without initial poses every pair runs the global search.
    let global: Vec<Option<GlobalScan>> = if opts.initial_poses.is_none() {
        global_scans(&prepared, opts)?
            .into_iter()
            .map(Some)
            .collect()
    } else {
        Vec::new()
    };
    let prepare = t.elapsed().as_secs_f64() * 1e3;
    let t = std::time::Instant::now();
    let todo = pairs(&prepared, opts.loops, opts.initial_poses.as_deref())?;
    let mut edges = Vec::with_capacity(todo.len());
    for (k, &(i, j)) in todo.iter().enumerate() {
        let initial = initial_of(opts, i, j);
        edges.push(crate::cpu::in_pool(opts.registration.threads, || {
            register_pair(&prepared, &global, i, j, initial, opts)
        })??);
        progress(k + 1, todo.len());
    }
    let mut m = solve(scans.len(), edges.clone(), opts)?;
    let mut graph = m.timings.graph;
    for _ in 0..opts.refine {
        let r = refinement(&m, opts);
        for &(k, t_ij) in &r.pairs {
            let (i, j) = (edges[k].i, edges[k].j);
            edges[k] = crate::cpu::in_pool(opts.registration.threads, || {
                register_pair(&prepared, &[], i, j, Some(t_ij), &r.options)
            })??;
        }
        m = solve(scans.len(), edges.clone(), &r.options)?;
        graph += m.timings.graph;
    }
    m.timings.prepare = prepare;
    m.timings.graph = graph;
    m.timings.pairs = t.elapsed().as_secs_f64() * 1e3 - graph;
    Ok(m)
}

/// The initial `T_i_j` of pair `(i, j)` from `opts.initial_poses`, if any.
pub fn initial_of(opts: &MultiwayOptions, i: usize, j: usize) -> Option<Isometry3<f64>> {
    opts.initial_poses.as_ref().map(|p| p[i].inverse() * p[j])
}

/// A refinement round ([`MultiwayOptions::refine`]): the options to register and solve with,
/// and the edges to register again with their initial `T_i_j` from the graph.
#[derive(Clone, Debug)]
pub struct Refinement {
    /// The options of the round: the graph's poses as initial poses (identity for scans left
    /// out), a first stage of 3 τ, and τ kept at the first solve's.
    pub options: MultiwayOptions,
    /// (edge index, initial `T_i_j`) of every kept edge.
    pub pairs: Vec<(usize, Isometry3<f64>)>,
}

/// The refinement round after the solve `m` under `opts`.
pub fn refinement(m: &Multiway, opts: &MultiwayOptions) -> Refinement {
    let mut options = opts.clone();
    options.initial_poses = Some(
        m.poses
            .iter()
            .map(|p| p.unwrap_or_else(Isometry3::identity))
            .collect(),
    );
    // The graph's relative poses are within a few correspondence distances of the answer: a
    // short schedule keeps the registration in that basin.
    options.registration.initial_max_distance = Some(3.0 * m.tau);
    options.tau = Some(m.tau);
    let pairs = m
        .edges
        .iter()
        .enumerate()
        .filter(|(_, e)| e.fate == EdgeFate::Kept)
        .filter_map(|(k, e)| {
            let (pi, pj) = (m.poses[e.edge.i]?, m.poses[e.edge.j]?);
            Some((k, pi.inverse() * pj))
        })
        .collect();
    Refinement { options, pairs }
}

/// The graph half of [`register_scans`]: from registered pairs (from here, a cluster, or
/// `d2reg batch` files) to poses.
pub fn solve(n: usize, edges: Vec<PairEdge>, opts: &MultiwayOptions) -> Result<Multiway, Error> {
    let t = std::time::Instant::now();
    if let Some(p) = &opts.initial_poses {
        if p.len() != n {
            return Err(Error::InvalidInput(format!(
                "{} initial poses for {n} scans",
                p.len()
            )));
        }
    }
    let mut fate: Vec<EdgeFate> = Vec::with_capacity(edges.len());
    let mut graph: Vec<Edge> = Vec::new();
    let mut graph_edge: Vec<usize> = Vec::new();
    for (k, e) in edges.iter().enumerate() {
        if e.i >= n || e.j >= n || e.i == e.j {
            return Err(Error::InvalidInput(format!(
                "edge {k} joins scans {} and {} of {n}",
                e.i, e.j
            )));
        }
        let measurement = se3::from_matrix(&e.transform, 1e-4)
            .map_err(|m| m.context(format!("edge {k} ({}, {})", e.i, e.j)))?;
        if !(e.converged && e.fitness >= opts.min_fitness) {
            fate.push(EdgeFate::LowFitness);
            continue;
        }
        fate.push(EdgeFate::Kept);
        graph.push(Edge {
            i: e.i,
            j: e.j,
            measurement,
            information: nalgebra::Matrix6::from_fn(|a, b| e.information[a][b]),
            points: e.inliers.max(1.0),
            kind: if e.odometry {
                EdgeKind::Odometry
            } else {
                EdgeKind::Loop
            },
        });
        graph_edge.push(k);
    }
    let tau = match opts.tau {
        Some(t) if t > 0.0 && t.is_finite() => t,
        Some(t) => {
            return Err(Error::InvalidInput(format!(
                "tau must be positive and finite, got {t}"
            )))
        }
        None => {
            let d: Vec<f64> = graph_edge.iter().map(|&k| edges[k].max_distance).collect();
            crate::stats::median(d).filter(|m| *m > 0.0).unwrap_or(1.0)
        }
    };
    // Cycles of three that do not close. The radius turns a rotation into a displacement: the
    // median scan's bounding radius is unknown here (edges only), so the correspondence
    // distance's 30-fold (about the schedule's first stage) stands in for it.
    let cycles = posegraph::cycle_test(&graph, tau, 30.0 * tau);
    let (mut vouched, mut closings) = (cycles.vouched, cycles.closings);
    for &g in cycles.rejected.iter().rev() {
        fate[graph_edge[g]] = EdgeFate::Cycle;
        graph.remove(g);
        graph_edge.remove(g);
        vouched.remove(g);
        closings.remove(g);
    }
    let comps = components(n, graph.iter().map(|e| (e.i, e.j)));
    let mut poses: Vec<Option<Isometry3<f64>>> = vec![None; n];
    let mut residual: Vec<Option<f64>> = vec![None; edges.len()];
    let mut left_out = Vec::new();
    let mut kept_components = Vec::new();
    for comp in comps {
        if comp.len() == 1 {
            left_out.push(comp[0]);
            continue;
        }
        // The component's nodes renumbered 0.., its edges, and initial poses.
        let index = |k: usize| comp.binary_search(&k).ok();
        let sub: Vec<(usize, Edge)> = graph
            .iter()
            .enumerate()
            .filter_map(|(g, e)| {
                let (i, j) = (index(e.i)?, index(e.j)?);
                Some((g, Edge { i, j, ..e.clone() }))
            })
            .collect();
        let sub_edges: Vec<Edge> = sub.iter().map(|(_, e)| e.clone()).collect();
        let mut p = match &opts.initial_poses {
            Some(init) => {
                let base = init[comp[0]].inverse();
                comp.iter().map(|&k| base * init[k]).collect()
            }
            None => {
                let credit: Vec<Credit> = sub
                    .iter()
                    .map(|(g, e)| Credit {
                        vouched: vouched[*g],
                        confirmed: e.kind == EdgeKind::Odometry || closings[*g] >= 2,
                    })
                    .collect();
                spanning_tree_poses(comp.len(), &sub_edges, &credit)
            }
        };
        let report = posegraph::optimize(
            &mut p,
            &sub_edges,
            &GraphOptions {
                tau,
                ..Default::default()
            },
        )?;
        for &s in &report.switched_off {
            fate[graph_edge[sub[s].0]] = EdgeFate::LineProcess;
        }
        for (s, (g, _)) in sub.iter().enumerate() {
            residual[graph_edge[*g]] = Some(report.residuals[s]);
        }
        // The edges left on, less the loop edges no cycle checks (see the module docs). The
        // poses need no new solve: at the optimum a bridge's error is zero, so it constrains
        // nothing but the relative frame of its two sides.
        let on: Vec<usize> = (0..sub.len())
            .filter(|s| fate[graph_edge[sub[*s].0]] == EdgeFate::Kept)
            .collect();
        let bridge = bridges(comp.len(), on.iter().map(|&s| (sub[s].1.i, sub[s].1.j)));
        for (&s, &b) in on.iter().zip(&bridge) {
            if b && sub[s].1.kind == EdgeKind::Loop {
                fate[graph_edge[sub[s].0]] = EdgeFate::Unverified;
            }
        }
        let trusted = on
            .iter()
            .filter(|&&s| fate[graph_edge[sub[s].0]] == EdgeFate::Kept)
            .map(|&s| (sub[s].1.i, sub[s].1.j));
        for part in components(comp.len(), trusted) {
            if part.len() == 1 {
                left_out.push(comp[part[0]]);
                continue;
            }
            // Each part in the frame of its first scan.
            let base = p[part[0]].inverse();
            for &local in &part {
                poses[comp[local]] = Some(base * p[local]);
            }
            kept_components.push(part.iter().map(|&local| comp[local]).collect::<Vec<_>>());
        }
    }
    kept_components.sort_by(|a, b| b.len().cmp(&a.len()).then(a[0].cmp(&b[0])));
    left_out.sort_unstable();
    let reports = edges
        .into_iter()
        .zip(fate)
        .zip(residual)
        .map(|((edge, fate), residual)| EdgeReport {
            edge,
            fate,
            residual,
        })
        .collect();
    Ok(Multiway {
        poses,
        components: kept_components,
        left_out,
        edges: reports,
        tau,
        timings: MultiwayTimings {
            graph: t.elapsed().as_secs_f64() * 1e3,
            ..Default::default()
        },
    })
}

/// What the cycle test says of an edge, for [`spanning_tree_poses`].
#[derive(Clone, Copy, Debug)]
struct Credit {
    /// Vouched for ([`posegraph::CycleTest::vouched`]).
    vouched: bool,
    /// An odometry edge, or a loop that two closing triangles vouch for
    /// ([`posegraph::CycleTest::closings`]).
    confirmed: bool,
}

/// Initial poses of a connected graph from a spanning tree grown from node 0 along the edges
/// the cycle test vouched for first (`credit`), confirmed ones before the others, then the
/// unvouched ones, each by the most inlier points (odometry before loops at equal counts).
///
/// The tree's edges start with zero error, so the line process then judges every other edge
/// against them and cannot undo a wrong one: a tree edge must be as credible as can be. The
/// inlier count alone is not: a wrong registration of a large scan can have more inliers than
/// a right one of a small scan, and where the right edges of a region are weaker than one
/// wrong edge into it, the tree placed the whole region by the wrong edge (14 fragments of
/// home_at 85 degrees off, through loop edges no closing triangle vouched for). Unvouched
/// loop edges are what the cycle test could not confirm, and mostly wrong
/// ([`posegraph::CycleTest::vouched`]): they place only the scans nothing vouched reaches.
/// One closing triangle is weaker evidence than two: a scan that matches repeated structure
/// the same wrong way in two scans that overlap each other closes one triangle with them
/// (home_at's scan 11, 96 degrees off, with scans 26 and 28, whose loops then outranked the
/// right odometry edge 21-22 by their inlier points and placed scans 22-32 by the wrong pose).
fn spanning_tree_poses(n: usize, edges: &[Edge], credit: &[Credit]) -> Vec<Isometry3<f64>> {
    let mut order: Vec<usize> = (0..edges.len()).collect();
    order.sort_by(|&a, &b| {
        let key = |k: usize| {
            (
                credit[k].vouched,
                credit[k].confirmed,
                edges[k].kind == EdgeKind::Odometry,
                edges[k].points,
            )
        };
        let (ka, kb) = (key(a), key(b));
        kb.0.cmp(&ka.0)
            .then(kb.1.cmp(&ka.1))
            .then(kb.3.total_cmp(&ka.3))
            .then(kb.2.cmp(&ka.2))
            .then(a.cmp(&b))
    });
    let mut pose: Vec<Option<Isometry3<f64>>> = vec![None; n];
    pose[0] = Some(Isometry3::identity());
    // Prim-like: repeatedly take the best edge with one end placed.
    loop {
        let next = order.iter().copied().find(|&k| {
            let e = &edges[k];
            pose[e.i].is_some() != pose[e.j].is_some()
        });
        let Some(k) = next else { break };
        let e = &edges[k];
        match (pose[e.i], pose[e.j]) {
            (Some(ti), None) => pose[e.j] = Some(ti * e.measurement),
            (None, Some(tj)) => pose[e.i] = Some(tj * e.measurement.inverse()),
            _ => {}
        }
    }
    pose.into_iter()
        .map(|p| p.unwrap_or_else(Isometry3::identity))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Region {3, 4, 5} joins {0, 1, 2} by a right odometry edge (2, 3) of few points and by
    /// two wrong loops (1, 3), (1, 5) of many: scan 1 matched repeated structure that scans 3
    /// and 5 share, the same wrong way in both, so the triangle (1, 3, 5) closes and vouches
    /// for them. Each closes that one triangle only; the tree must take the odometry edge and
    /// place the region right, where ranking the vouched edges by points alone placed it by
    /// the wrong loops.
    #[test]
    fn the_spanning_tree_takes_twice_confirmed_edges_before_loops_one_triangle_vouches_for() {
        use nalgebra::Vector6;
        let truth: Vec<Isometry3<f64>> = (0..6)
            .map(|k| {
                se3::exp(&Vector6::new(
                    0.1 * k as f64,
                    -0.05,
                    0.02,
                    0.5 * k as f64,
                    0.1,
                    0.0,
                ))
            })
            .collect();
        let misplaced = truth[1] * se3::exp(&Vector6::new(0.9, -0.4, 0.3, 0.5, 0.2, -0.3));
        let rel = |i: usize, j: usize| truth[i].inverse() * truth[j];
        let edge = |i: usize, j: usize, measurement, points: f64, kind| Edge {
            i,
            j,
            measurement,
            information: nalgebra::Matrix6::identity(),
            points,
            kind,
        };
        let mut edges: Vec<Edge> = (0..5)
            .map(|k| {
                let points = if k == 2 { 1000.0 } else { 5000.0 };
                edge(k, k + 1, rel(k, k + 1), points, EdgeKind::Odometry)
            })
            .collect();
        edges.push(edge(3, 5, rel(3, 5), 9000.0, EdgeKind::Loop));
        edges.push(edge(
            1,
            3,
            misplaced.inverse() * truth[3],
            7000.0,
            EdgeKind::Loop,
        ));
        edges.push(edge(
            1,
            5,
            misplaced.inverse() * truth[5],
            7000.0,
            EdgeKind::Loop,
        ));
        let t = posegraph::cycle_test(&edges, 0.01, 1.0);
        // Nothing is rejected: the one triangle that fails, (1, 2, 3), holds only vouched
        // edges, so the cycle test leaves the wrong loops to the tree and the graph.
        assert!(t.rejected.is_empty(), "{:?}", t.rejected);
        assert!(t.vouched[6] && t.vouched[7]);
        assert_eq!((t.closings[5], t.closings[6], t.closings[7]), (2, 1, 1));
        let credit = |confirm: bool| -> Vec<Credit> {
            (0..edges.len())
                .map(|k| Credit {
                    vouched: t.vouched[k],
                    confirmed: confirm
                        && (edges[k].kind == EdgeKind::Odometry || t.closings[k] >= 2),
                })
                .collect()
        };
        let off = |poses: &[Isometry3<f64>], k: usize| {
            se3::distance(&poses[k], &(truth[0].inverse() * truth[k])).1
        };
        let poses = spanning_tree_poses(6, &edges, &credit(true));
        for k in 0..6 {
            assert!(off(&poses, k) < 1e-9, "scan {k}: {} m", off(&poses, k));
        }
        // Without the second triangle's word the wrong loops' points win.
        let by_points = spanning_tree_poses(6, &edges, &credit(false));
        assert!(off(&by_points, 3) > 0.1);
    }

    #[test]
    fn bridges_are_the_edges_in_no_cycle() {
        // A triangle 0-1-2, a tail 2-3-4, a doubled edge 4-5 (a cycle of two), a self-loop
        // and an edge out of range (ignored), and a separate pair 6-7.
        let edges = [
            (0, 1),
            (1, 2),
            (2, 0),
            (2, 3),
            (3, 4),
            (4, 5),
            (5, 4),
            (3, 3),
            (6, 7),
            (7, 9),
        ];
        let b = bridges(9, edges);
        assert_eq!(
            b,
            vec![false, false, false, true, true, false, false, false, true, false]
        );
        assert!(bridges(3, []).is_empty());
    }
}
