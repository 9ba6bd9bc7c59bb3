//! `d2reg fit curve POINTS ...` and `d2reg fit surface POINTS ...`: B-spline fits in the
//! squared distance (see `d2reg::fit`).

use std::path::{Path, PathBuf};

use d2reg::fit::{
    self, init, AaBox, BSplineCurve, BSplineSurface, Ball, Enclose, FieldObstacle, FitOptions,
    IterationReport, KnotVector, Method, Obstacle, PointObstacle, Polygon, StopReason,
};
use d2reg::Error;
use glam::DVec3;
use nalgebra::{SVector, Vector2, Vector3};
use serde_json::json;

/// Arguments of `d2reg fit`.
#[derive(clap::Args)]
pub struct FitArgs {
    #[command(subcommand)]
    pub what: FitWhat,
}

/// What to fit.
#[derive(clap::Subcommand)]
pub enum FitWhat {
    /// Fit a B-spline curve (2D: XY data or a --slice of a 3D cloud; otherwise 3D).
    #[command(allow_negative_numbers = true)]
    Curve(CurveArgs),
    /// Fit a tensor-product B-spline surface patch (started over the principal plane).
    #[command(allow_negative_numbers = true)]
    Surface(SurfaceArgs),
}

/// Options shared by curves and surfaces.
#[derive(clap::Args)]
pub struct Common {
    /// The point cloud (XYZ/CSV text, PLY, PCD, LAS).
    pub points: PathBuf,
    /// Degree of the B-spline (cubic by default).
    #[arg(long, default_value_t = 3)]
    pub degree: usize,
    /// Error term: sdm (squared distance), tdm (tangent distance) or pdm (point distance).
    #[arg(long, default_value = "sdm")]
    pub method: Method,
    /// Smoothing weight of the bending (thin-plate) energy, relative to the mean squared
    /// distance; the parameter runs over [0, 1].
    #[arg(long, default_value_t = 0.0)]
    pub smoothing: f64,
    /// Factor applied to the smoothing weight after each step.
    #[arg(long, default_value_t = 1.0)]
    pub smoothing_decay: f64,
    /// Keep the data on one side: outer (inside a closed curve / below a surface) or inner.
    #[arg(long)]
    pub enclose: Option<Enclose>,
    /// A forbidden region: a JSON file of shapes ({"discs": [{"centre": [x, y], "radius":
    /// r}], "boxes": [{"lo": [..], "hi": [..]}], "polygons": [[[x, y], ...]]}) or a point cloud
    /// file: in 2D each point a ball of --obstacle-radius; in 3D the cloud's surface through its
    /// squared distance field, thickened by --obstacle-radius. Repeatable.
    #[arg(long)]
    pub obstacle: Vec<PathBuf>,
    /// Radius of each point (2D) or thickness of the surface (3D) of a point-cloud obstacle.
    #[arg(long, default_value_t = 0.0)]
    pub obstacle_radius: f64,
    /// Samples closer than this to an obstacle get a constraint (default: 2% of the data's
    /// RMS radius).
    #[arg(long)]
    pub obstacle_margin: Option<f64>,
    /// Step limit.
    #[arg(long, default_value_t = 20)]
    pub max_iterations: usize,
    /// Keep only the points inside this box (world coordinates).
    #[arg(long, num_args = 6, value_names = ["XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"], allow_hyphen_values = true)]
    pub crop: Option<Vec<f64>>,
    /// Write the result as JSON to this file, or `-` for standard output.
    #[arg(long)]
    pub json: Option<String>,
    /// Start from this control net instead of the default start: the JSON that --json writes
    /// (to refine or continue a fit), or `{"degree": 3, "closed": true, "control_points":
    /// [[x, y, z], ...]}` (curves; `"knots"` optional) / `{"degree": [3, 3],
    /// "control_points_shape": [nu, nv], "control_points": [...]}` (surfaces), in world
    /// coordinates. Its degree, size and closedness replace --degree, --control-points and
    /// --closed.
    #[arg(long)]
    pub initial: Option<PathBuf>,
    /// Where curve foot points are computed: cpu, gpu (the GPU stage, a software adapter
    /// included) or auto (a hardware GPU if there is one). Surfaces run on the CPU. The CPU is
    /// the default: the GPU stage has not been measured faster anywhere yet (BENCHMARKS.md).
    #[arg(long, default_value = "cpu")]
    pub backend: d2reg::BackendChoice,
}

/// Arguments of `d2reg fit curve`.
#[derive(clap::Args)]
pub struct CurveArgs {
    #[command(flatten)]
    pub common: Common,
    /// A closed (periodic) curve, started from the data's principal-axes ellipse; otherwise an
    /// open curve started from the segment along the principal axis.
    #[arg(long)]
    pub closed: bool,
    /// Number of control points.
    #[arg(long, default_value_t = 16)]
    pub control_points: usize,
    /// Fit the points of a slice of a 3D cloud, `x=V`, `y=V` or `z=V` (with --thickness), in
    /// the plane of the other two axes.
    #[arg(long)]
    pub slice: Option<String>,
    /// Thickness of the slice.
    #[arg(long, requires = "slice")]
    pub thickness: Option<f64>,
    /// Draw the points, the fit, its control polygon and the obstacles (PNG).
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Write the sampled curve as a PLY polyline.
    #[arg(long)]
    pub output: Option<PathBuf>,
}

/// Arguments of `d2reg fit surface`.
#[derive(clap::Args)]
pub struct SurfaceArgs {
    #[command(flatten)]
    pub common: Common,
    /// Control points in u and v.
    #[arg(long, num_args = 2, value_names = ["NU", "NV"], default_values_t = [8, 8])]
    pub control_points: Vec<usize>,
    /// Write the sampled surface as a PLY triangle mesh.
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Draw the data, coloured by signed distance, and the surface's iso-parameter lines,
    /// seen along the patch's normal (PNG).
    #[arg(long)]
    pub png: Option<PathBuf>,
}

/// Runs `d2reg fit`.
pub fn run(args: &FitArgs) -> Result<(), Error> {
    match &args.what {
        FitWhat::Curve(a) => run_curve(a),
        FitWhat::Surface(a) => run_surface(a),
    }
}

fn bad(msg: String) -> Error {
    Error::InvalidInput(msg)
}

fn check_common_outputs<'a>(
    c: &'a Common,
    extra: &[(&'static str, &'a Path)],
) -> Result<(), Error> {
    let mut outputs: Vec<(&str, &Path)> = extra.to_vec();
    if let Some(j) = c.json.as_deref().filter(|j| *j != "-") {
        outputs.push(("--json", Path::new(j)));
    }
    let mut inputs: Vec<&Path> = vec![c.points.as_path()];
    inputs.extend(c.obstacle.iter().map(|p| p.as_path()));
    inputs.extend(c.initial.as_deref());
    crate::check_outputs(&outputs, &inputs)
}

/// The cloud's points in world coordinates. Text of two columns (x y, whitespace or comma
/// separated, `#` comments) is read as points with z = 0; everything else through
/// `d2reg::io::read`.
fn read_points(path: &Path) -> Result<Vec<DVec3>, Error> {
    let loaded = match d2reg::io::read(path) {
        Ok(l) => l,
        Err(e) => return read_xy_text(path).ok_or(e)?,
    };
    let c = loaded.cloud;
    if c.is_empty() {
        return Err(bad(format!("{}: no points", path.display())));
    }
    Ok((0..c.len()).map(|i| c.world(i)).collect())
}

/// Two-column text, or `None` when the file is not that (the reader's error is reported).
fn read_xy_text(path: &Path) -> Option<Result<Vec<DVec3>, Error>> {
    let bytes = d2reg::io::read_small_text(path, 1 << 30).ok()?;
    let text = std::str::from_utf8(&bytes).ok()?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let f: Vec<&str> = line
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|t| !t.is_empty())
            .collect();
        if f.len() != 2 {
            return None;
        }
        let (Ok(x), Ok(y)) = (f[0].parse::<f64>(), f[1].parse::<f64>()) else {
            // A header line is allowed only first.
            if out.is_empty() {
                continue;
            }
            return None;
        };
        if !x.is_finite() || !y.is_finite() {
            return Some(Err(bad(format!(
                "{}: line {}: point ({x}, {y}) is not finite",
                path.display(),
                i + 1
            ))));
        }
        out.push(DVec3::new(x, y, 0.0));
    }
    if out.is_empty() {
        return None;
    }
    Some(Ok(out))
}

/// The points of `path` inside `--crop`, if given.
fn read_cropped(c: &Common) -> Result<(Vec<DVec3>, usize), Error> {
    let mut pts = read_points(&c.points)?;
    let total = pts.len();
    if let Some(b) = &c.crop {
        let (lo, hi) = (DVec3::new(b[0], b[1], b[2]), DVec3::new(b[3], b[4], b[5]));
        if !(lo.cmplt(hi).all()) {
            return Err(bad(format!(
                "--crop: the minimum {lo} must lie below the maximum {hi}"
            )));
        }
        pts.retain(|p| p.cmpge(lo).all() && p.cmple(hi).all());
        if pts.is_empty() {
            return Err(bad(format!(
                "--crop: none of the {total} points lies in the box"
            )));
        }
    }
    Ok((pts, total))
}

fn centroid(p: &[DVec3]) -> DVec3 {
    p.iter().copied().sum::<DVec3>() / p.len().max(1) as f64
}

fn rms_radius(p: &[DVec3], c: DVec3) -> f64 {
    (p.iter().map(|q| (*q - c).length_squared()).sum::<f64>() / p.len().max(1) as f64).sqrt()
}

/// The fit's options from the command line.
fn options(c: &Common, scale: f64) -> FitOptions {
    FitOptions::default()
        .method(c.method)
        .smoothing(c.smoothing)
        .smoothing_decay(c.smoothing_decay)
        .max_iterations(c.max_iterations)
        .enclose(c.enclose)
        .obstacle_margin(c.obstacle_margin.unwrap_or(0.02 * scale))
        .backend(c.backend)
}

/// One line naming what computed the foot points, and why the GPU did not where it could.
fn print_backend(b: &d2reg::BackendReport) {
    match (&b.adapter, &b.fallback) {
        (Some(a), None) => println!("backend: {} on {a}", b.kind),
        (_, Some(why)) => println!("backend: {} ({why})", b.kind),
        (None, None) => println!("backend: {}", b.kind),
    }
}

/// Obstacles from the files, in the fit's frame (world minus `origin`, the kept axes).
fn obstacles<const D: usize>(
    c: &Common,
    to_local: &dyn Fn(DVec3) -> SVector<f64, D>,
    origin: DVec3,
    axes: [usize; D],
    polygon: &dyn Fn(Vec<Vector2<f64>>) -> Result<Box<dyn Obstacle<D>>, Error>,
    cloud: &dyn Fn(Vec<SVector<f64, D>>) -> Result<Box<dyn Obstacle<D>>, Error>,
) -> Result<Vec<Box<dyn Obstacle<D>>>, Error> {
    let mut out: Vec<Box<dyn Obstacle<D>>> = Vec::new();
    for path in &c.obstacle {
        if crate::extension(path).as_deref() == Some("json") {
            let text = d2reg::io::read_small_text(path, 16 << 20)
                .map_err(|e| bad(format!("--obstacle {}: {e}", path.display())))?;
            let v: serde_json::Value = serde_json::from_slice(&text)
                .map_err(|e| bad(format!("--obstacle {}: {e}", path.display())))?;
            let vec_of = |x: &serde_json::Value, what: &str| -> Result<SVector<f64, D>, Error> {
                let arr = x.as_array().filter(|a| a.len() == D).ok_or_else(|| {
                    bad(format!(
                        "--obstacle {}: {what} must be an array of {D} numbers",
                        path.display()
                    ))
                })?;
                let mut w = DVec3::ZERO;
                for (k, &ax) in axes.iter().enumerate() {
                    w[ax] = arr[k].as_f64().ok_or_else(|| {
                        bad(format!(
                            "--obstacle {}: {what} holds a non-number",
                            path.display()
                        ))
                    })?;
                }
                // Shapes are given in world coordinates of the kept axes.
                let mut full = origin;
                for &ax in &axes {
                    full[ax] = w[ax];
                }
                Ok(to_local(full))
            };
            for d in v["discs"].as_array().into_iter().flatten() {
                let r = d["radius"].as_f64().unwrap_or(f64::NAN);
                out.push(Box::new(Ball::new(
                    vec_of(&d["centre"], "a disc's centre")?,
                    r,
                )?));
            }
            for b in v["boxes"].as_array().into_iter().flatten() {
                out.push(Box::new(AaBox::new(
                    vec_of(&b["lo"], "a box's lo")?,
                    vec_of(&b["hi"], "a box's hi")?,
                )?));
            }
            for p in v["polygons"].as_array().into_iter().flatten() {
                let mut verts = Vec::new();
                for q in p.as_array().into_iter().flatten() {
                    let v = vec_of(q, "a polygon vertex")?;
                    verts.push(Vector2::new(v[0], if D > 1 { v[1] } else { 0.0 }));
                }
                out.push(
                    polygon(verts)
                        .map_err(|e| bad(format!("--obstacle {}: {e}", path.display())))?,
                );
            }
        } else {
            let pts = read_points(path)?;
            let local: Vec<SVector<f64, D>> = pts.iter().map(|&p| to_local(p)).collect();
            out.push(cloud(local).map_err(|e| bad(format!("--obstacle {}: {e}", path.display())))?);
        }
    }
    Ok(out)
}

/// A cloud obstacle of a 2D fit: each point a ball of `--obstacle-radius`.
fn ball_cloud(c: &Common) -> impl Fn(Vec<Vector2<f64>>) -> Result<Box<dyn Obstacle<2>>, Error> {
    let radius = c.obstacle_radius;
    move |v| Ok(Box::new(PointObstacle::new(v, radius)?))
}

/// A cloud obstacle of a 3D fit: the cloud's surface through its squared distance field,
/// thickened by `--obstacle-radius`, exact within the obstacle margin.
fn field_cloud(
    c: &Common,
    opts: &FitOptions,
) -> impl Fn(Vec<Vector3<f64>>) -> Result<Box<dyn Obstacle<3>>, Error> {
    let radius = c.obstacle_radius;
    let band = 1.5 * (opts.obstacle_margin + radius);
    move |v| Ok(Box::new(FieldObstacle::new(&v, radius, band)?))
}

/// The obstacles of a 3D fit (no polygons; clouds through their fields).
fn obstacles_3d(
    c: &Common,
    to_local: &dyn Fn(DVec3) -> Vector3<f64>,
    origin: DVec3,
    opts: &FitOptions,
) -> Result<Vec<Box<dyn Obstacle<3>>>, Error> {
    obstacles::<3>(
        c,
        to_local,
        origin,
        [0, 1, 2],
        &no_polygons,
        &field_cloud(c, opts),
    )
}

/// Polygons are planar: refused for 3D fits.
fn no_polygons(_: Vec<Vector2<f64>>) -> Result<Box<dyn Obstacle<3>>, Error> {
    Err(bad("polygons need a 2D fit (XY data or --slice)".into()))
}

fn history_json(h: &[IterationReport]) -> serde_json::Value {
    serde_json::to_value(h).unwrap_or(serde_json::Value::Null)
}

fn write_json(c: &Common, doc: &serde_json::Value) -> Result<(), Error> {
    let Some(target) = c.json.as_deref() else {
        return Ok(());
    };
    let text = serde_json::to_string_pretty(doc).map_err(|e| bad(e.to_string()))?;
    if target == "-" {
        println!("{text}");
        Ok(())
    } else {
        d2reg::io::write_file_atomic(Path::new(target), (text + "\n").as_bytes())
            .map_err(Error::from)
    }
}

fn print_history(h: &[IterationReport], stop: StopReason) {
    for r in h {
        println!(
            "step {:>3}: rms {:.6e}  max {:.4e}  outside {:.2e}  in obstacle {:.2e}  active {}/{}{}",
            r.iteration,
            r.rms_distance,
            r.max_distance,
            r.enclose_violation,
            r.obstacle_violation.max(0.0),
            r.active,
            r.constraints,
            if r.projection { "  (projection)" } else { "" }
        );
    }
    println!("stop: {}", crate::label(&stop));
}

/// Parses `--slice AXIS=VALUE`.
fn parse_slice(s: &str) -> Result<(usize, f64), Error> {
    let (axis, value) = s
        .split_once('=')
        .ok_or_else(|| bad(format!("--slice {s}: expected AXIS=VALUE, e.g. z=0.1")))?;
    let axis = match axis.trim() {
        "x" | "X" => 0,
        "y" | "Y" => 1,
        "z" | "Z" => 2,
        other => {
            return Err(bad(format!(
                "--slice {s}: unknown axis '{other}' (x, y or z)"
            )))
        }
    };
    let value: f64 = value
        .trim()
        .parse()
        .map_err(|_| bad(format!("--slice {s}: '{value}' is not a number")))?;
    if !value.is_finite() {
        return Err(bad(format!("--slice {s}: the value must be finite")));
    }
    Ok((axis, value))
}

fn run_curve(a: &CurveArgs) -> Result<(), Error> {
    let c = &a.common;
    let mut extra: Vec<(&str, &Path)> = Vec::new();
    if let Some(p) = &a.png {
        extra.push(("--png", p));
    }
    if let Some(p) = &a.output {
        extra.push(("--output", p));
    }
    check_common_outputs(c, &extra)?;
    let (mut world, total) = read_cropped(c)?;
    // Which axes the fit uses: a slice keeps the other two; flat XY data (all z equal) the
    // first two; anything else is a 3D curve.
    let mut axes2: Option<[usize; 2]> = None;
    if let Some(s) = &a.slice {
        let (axis, value) = parse_slice(s)?;
        let t = a
            .thickness
            .ok_or_else(|| bad("--slice needs --thickness".into()))?;
        if !(t > 0.0 && t.is_finite()) {
            return Err(bad(format!("--thickness must be positive, got {t}")));
        }
        world.retain(|p| (p[axis] - value).abs() <= 0.5 * t);
        if world.is_empty() {
            return Err(bad(format!(
                "--slice {s} --thickness {t}: no point of the {total} lies in the slice"
            )));
        }
        axes2 = Some(match axis {
            0 => [1, 2],
            1 => [0, 2],
            _ => [0, 1],
        });
    } else if world.iter().all(|p| p.z == world[0].z) {
        axes2 = Some([0, 1]);
    }
    let origin = centroid(&world);
    let scale = rms_radius(&world, origin);
    let opts = options(c, scale);
    match axes2 {
        Some(ax) => {
            let to_local =
                move |p: DVec3| Vector2::new(p[ax[0]] - origin[ax[0]], p[ax[1]] - origin[ax[1]]);
            let pts: Vec<Vector2<f64>> = world.iter().map(|&p| to_local(p)).collect();
            let poly = |v: Vec<Vector2<f64>>| -> Result<Box<dyn Obstacle<2>>, Error> {
                Ok(Box::new(Polygon::new(v)?))
            };
            let obs = obstacles::<2>(c, &to_local, origin, ax, &poly, &ball_cloud(c))?;
            let start = if let Some(path) = &c.initial {
                crate::fit_initial::curve::<2>(path, &to_local)?
            } else if a.closed {
                init::closed_curve_from_data(
                    &pts,
                    init::InitShape::Ellipse,
                    1.0,
                    a.control_points,
                    c.degree,
                )?
            } else {
                open_start(&pts, a.control_points, c.degree)?
            };
            let from_local = move |v: &Vector2<f64>| {
                let mut w = origin;
                w[ax[0]] += v.x;
                w[ax[1]] += v.y;
                w
            };
            finish_curve(a, &pts, &start, &obs, &opts, &from_local, total, Some(ax))
        }
        None => {
            let to_local =
                move |p: DVec3| Vector3::new(p.x - origin.x, p.y - origin.y, p.z - origin.z);
            let pts: Vec<Vector3<f64>> = world.iter().map(|&p| to_local(p)).collect();
            let obs = obstacles_3d(c, &to_local, origin, &opts)?;
            let start = if let Some(path) = &c.initial {
                crate::fit_initial::curve::<3>(path, &to_local)?
            } else if a.closed {
                closed_start_3d(&pts, a.control_points, c.degree)?
            } else {
                open_start(&pts, a.control_points, c.degree)?
            };
            let from_local = move |v: &Vector3<f64>| origin + DVec3::new(v.x, v.y, v.z);
            finish_curve(a, &pts, &start, &obs, &opts, &from_local, total, None)
        }
    }
}

/// An open curve along the data's principal axis, from its least to its largest projection.
fn open_start<const D: usize>(
    pts: &[SVector<f64, D>],
    n: usize,
    degree: usize,
) -> Result<BSplineCurve<D>, Error> {
    let k = pts.len().max(1) as f64;
    let c = pts.iter().fold(SVector::<f64, D>::zeros(), |a, p| a + p) / k;
    let mut cov = nalgebra::DMatrix::<f64>::zeros(D, D);
    for p in pts {
        let v = p - c;
        for i in 0..D {
            for j in 0..D {
                cov[(i, j)] += v[i] * v[j];
            }
        }
    }
    let eig = nalgebra::SymmetricEigen::new(cov);
    let imax = eig.eigenvalues.imax();
    let e = SVector::<f64, D>::from_fn(|i, _| eig.eigenvectors[(i, imax)]);
    let (lo, hi) = pts
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            let t = (p - c).dot(&e);
            (lo.min(t), hi.max(t))
        });
    let knots = KnotVector::clamped_uniform(n, degree)?;
    let control = knots
        .greville()
        .iter()
        .map(|&g| c + e * (lo + g * (hi - lo)))
        .collect();
    Ok(BSplineCurve::new(knots, control)?)
}

/// A closed 3D start: the principal-axes ellipse in the data's principal plane.
fn closed_start_3d(
    pts: &[Vector3<f64>],
    n: usize,
    degree: usize,
) -> Result<BSplineCurve<3>, Error> {
    let k = pts.len().max(1) as f64;
    let c = pts.iter().fold(Vector3::zeros(), |a, p| a + p) / k;
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in pts {
        let v = p - c;
        cov += v * v.transpose();
    }
    let eig = nalgebra::SymmetricEigen::new(cov / k);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let e1: Vector3<f64> = eig.eigenvectors.column(idx[0]).into();
    let e2: Vector3<f64> = eig.eigenvectors.column(idx[1]).into();
    let (a, b) = (
        (2.0 * eig.eigenvalues[idx[0]].max(0.0)).sqrt(),
        (2.0 * eig.eigenvalues[idx[1]].max(0.0)).sqrt(),
    );
    if b.is_nan() || b <= 1e-6 * a {
        return Err(fit::FitError::Collinear {
            points: pts.len(),
            spread: b,
            length: a,
            shape: "closed curve",
        }
        .into());
    }
    let planar = init::ellipse(Vector2::zeros(), Vector2::new(1.0, 0.0), a, b, n, degree)?;
    let control = planar
        .control
        .iter()
        .map(|q| c + e1 * q.x + e2 * q.y)
        .collect();
    Ok(BSplineCurve::new(planar.knots, control)?)
}

#[allow(clippy::too_many_arguments)]
fn finish_curve<const D: usize>(
    a: &CurveArgs,
    pts: &[SVector<f64, D>],
    start: &BSplineCurve<D>,
    obs: &[Box<dyn Obstacle<D>>],
    opts: &FitOptions,
    from_local: &dyn Fn(&SVector<f64, D>) -> DVec3,
    total: usize,
    axes2: Option<[usize; 2]>,
) -> Result<(), Error> {
    let refs: Vec<&dyn Obstacle<D>> = obs.iter().map(|b| b.as_ref()).collect();
    let result = fit::fit_curve(pts, start, &refs, opts)?;
    let curve = &result.curve;
    let last = result.history.last().cloned();
    if a.common.json.as_deref() != Some("-") {
        println!(
            "fit curve: {} of {total} points, {} control points, degree {}, {}, {}",
            pts.len(),
            curve.control.len(),
            curve.knots.degree(),
            if curve.is_closed() { "closed" } else { "open" },
            a.common.method
        );
        print_history(&result.history, result.stop);
        print_backend(&result.backend);
    }
    let control_world: Vec<[f64; 3]> = curve
        .control
        .iter()
        .map(|c| from_local(c).to_array())
        .collect();
    let doc = json!({
        "kind": "curve",
        "points": pts.len(),
        "points_in_file": total,
        "dimension": D,
        "plane_axes": axes2,
        "closed": curve.is_closed(),
        "degree": curve.knots.degree(),
        "knots": curve.knots.knots(),
        "domain": curve.knots.domain(),
        "control_points": control_world,
        "method": a.common.method,
        "options": opts,
        "stop": result.stop,
        "rms_distance": last.as_ref().map(|l| l.rms_distance),
        "max_distance": last.as_ref().map(|l| l.max_distance),
        "enclose_violation": last.as_ref().map(|l| l.enclose_violation),
        "obstacle_violation": last.as_ref().map(|l| l.obstacle_violation),
        "obstacles": refs.iter().map(|o| o.describe()).collect::<Vec<_>>(),
        "iterations": history_json(&result.history),
        "backend": result.backend,
    });
    write_json(&a.common, &doc)?;
    if let Some(png) = &a.png {
        let title = format!(
            "{} {} curve, {} control points: rms {:.3e}",
            a.common.method,
            if curve.is_closed() { "closed" } else { "open" },
            curve.control.len(),
            last.as_ref().map_or(f64::NAN, |l| l.rms_distance)
        );
        let o = from_local(&SVector::<f64, D>::zeros());
        let offset = match axes2 {
            Some(ax) => [o[ax[0]], o[ax[1]]],
            None => [o.x, o.y],
        };
        fit::render_curve_png(pts, curve, &refs, &title, offset, png)?;
    }
    if let Some(out) = &a.output {
        let samples: Vec<DVec3> = curve
            .sample(20 * curve.control.len())
            .iter()
            .map(|(_, x)| from_local(x))
            .collect();
        let n = samples.len();
        let edges: Vec<[usize; 2]> = (0..if curve.is_closed() { n } else { n - 1 })
            .map(|i| [i, (i + 1) % n])
            .collect();
        write_ply(out, &samples, &edges, &[])?;
    }
    Ok(())
}

/// An ASCII PLY with vertices and optional edges and triangles.
fn write_ply(
    path: &Path,
    v: &[DVec3],
    edges: &[[usize; 2]],
    faces: &[[usize; 3]],
) -> Result<(), Error> {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "ply\nformat ascii 1.0\ncomment written by d2reg fit");
    let _ = writeln!(
        s,
        "element vertex {}\nproperty double x\nproperty double y\nproperty double z",
        v.len()
    );
    if !edges.is_empty() {
        let _ = writeln!(
            s,
            "element edge {}\nproperty int vertex1\nproperty int vertex2",
            edges.len()
        );
    }
    if !faces.is_empty() {
        let _ = writeln!(
            s,
            "element face {}\nproperty list uchar int vertex_indices",
            faces.len()
        );
    }
    let _ = writeln!(s, "end_header");
    for p in v {
        let _ = writeln!(s, "{} {} {}", p.x, p.y, p.z);
    }
    for e in edges {
        let _ = writeln!(s, "{} {}", e[0], e[1]);
    }
    for f in faces {
        let _ = writeln!(s, "3 {} {} {}", f[0], f[1], f[2]);
    }
    d2reg::io::write_file_atomic(path, s.as_bytes()).map_err(Error::from)
}

fn run_surface(a: &SurfaceArgs) -> Result<(), Error> {
    let c = &a.common;
    let mut extra: Vec<(&str, &Path)> = Vec::new();
    if let Some(p) = &a.output {
        extra.push(("--output", p));
    }
    if let Some(p) = &a.png {
        extra.push(("--png", p));
    }
    check_common_outputs(c, &extra)?;
    let (nu, nv) = (a.control_points[0], a.control_points[1]);
    let (world, total) = read_cropped(c)?;
    let origin = centroid(&world);
    let scale = rms_radius(&world, origin);
    let to_local = move |p: DVec3| Vector3::new(p.x - origin.x, p.y - origin.y, p.z - origin.z);
    let pts: Vec<Vector3<f64>> = world.iter().map(|&p| to_local(p)).collect();
    let opts = options(c, scale);
    let obs = obstacles_3d(c, &to_local, origin, &opts)?;
    let refs: Vec<&dyn Obstacle<3>> = obs.iter().map(|b| b.as_ref()).collect();
    let start = match &c.initial {
        Some(path) => crate::fit_initial::surface(path, &to_local)?,
        None => init::plane_patch(&pts, nu, nv, c.degree)?,
    };
    let (nu, nv) = start.size();
    let result = fit::fit_surface(&pts, &start, &refs, &opts)?;
    let s: &BSplineSurface = &result.surface;
    let last = result.history.last().cloned();
    if c.json.as_deref() != Some("-") {
        println!(
            "fit surface: {} of {total} points, {nu} x {nv} control points, degree {}, {}",
            pts.len(),
            c.degree,
            c.method
        );
        print_history(&result.history, result.stop);
        print_backend(&result.backend);
    }
    let from_local = |v: &Vector3<f64>| origin + DVec3::new(v.x, v.y, v.z);
    let doc = json!({
        "kind": "surface",
        "points": pts.len(),
        "points_in_file": total,
        "degree": [s.knots_u.degree(), s.knots_v.degree()],
        "control_points_shape": [nu, nv],
        "knots_u": s.knots_u.knots(),
        "knots_v": s.knots_v.knots(),
        "control_points": s.control.iter().map(|p| from_local(p).to_array()).collect::<Vec<_>>(),
        "method": c.method,
        "options": opts,
        "stop": result.stop,
        "rms_distance": last.as_ref().map(|l| l.rms_distance),
        "max_distance": last.as_ref().map(|l| l.max_distance),
        "enclose_violation": last.as_ref().map(|l| l.enclose_violation),
        "obstacle_violation": last.as_ref().map(|l| l.obstacle_violation),
        "obstacles": refs.iter().map(|o| o.describe()).collect::<Vec<_>>(),
        "iterations": history_json(&result.history),
        "backend": result.backend,
    });
    write_json(c, &doc)?;
    if let Some(png) = &a.png {
        let title = format!(
            "{} surface, {nu} x {nv} control points: rms {:.3e}",
            c.method,
            last.as_ref().map_or(f64::NAN, |l| l.rms_distance)
        );
        fit::render_surface_png(&pts, s, &title, png)?;
    }
    if let Some(out) = &a.output {
        let m = 4 * nu.max(nv);
        let mut v = Vec::with_capacity((m + 1) * (m + 1));
        for i in 0..=m {
            for j in 0..=m {
                let x = s.eval(i as f64 / m as f64, j as f64 / m as f64).x;
                v.push(from_local(&x));
            }
        }
        let mut faces = Vec::new();
        for i in 0..m {
            for j in 0..m {
                let (a0, a1, b0, b1) = (
                    i * (m + 1) + j,
                    i * (m + 1) + j + 1,
                    (i + 1) * (m + 1) + j,
                    (i + 1) * (m + 1) + j + 1,
                );
                faces.push([a0, b0, b1]);
                faces.push([a0, b1, a1]);
            }
        }
        write_ply(out, &v, &[], &faces)?;
    }
    Ok(())
}
