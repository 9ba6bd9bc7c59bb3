//! The preparation `d2reg register` applies to a pair of clouds before registering them, as one
//! library call, so that the command line, the Python package and other crates get the same
//! result from the same files: LiDAR's invalid returns at (0, 0, 0) dropped, an optional voxel
//! downsampling of both clouds, and the target's normals and curvatures.

use std::time::Instant;

use crate::cloud::PointCloud;
use crate::error::Error;
use crate::metric::Metric;
use crate::preprocess::{remove_zeros, voxel_downsample};
use crate::registration::prepare_target;

/// What [`prepare_pair`] does; `Default` is what `d2reg register` does with no options.
#[derive(Clone, Debug, Default)]
#[non_exhaustive]
pub struct PairPreparation {
    /// Keep points at exactly (0, 0, 0), which LiDAR drivers write for invalid returns
    /// (dropped by default).
    pub keep_zeros: bool,
    /// Downsample both clouds to this voxel size first (`None`: no downsampling).
    pub voxel: Option<f64>,
}

impl PairPreparation {
    /// Sets [`Self::keep_zeros`].
    pub fn keep_zeros(mut self, keep: bool) -> Self {
        self.keep_zeros = keep;
        self
    }

    /// Sets [`Self::voxel`].
    pub fn voxel(mut self, voxel: Option<f64>) -> Self {
        self.voxel = voxel;
        self
    }
}

/// The two clouds as [`prepare_pair`] leaves them.
#[derive(Clone, Debug)]
#[non_exhaustive]
pub struct PreparedPair {
    /// The source, filtered and downsampled.
    pub source: PointCloud,
    /// The target, filtered, downsampled and carrying what the metric needs.
    pub target: PointCloud,
    /// Points at (0, 0, 0) removed from the source and from the target.
    pub zeros_removed: [usize; 2],
    /// Wall time of the preparation (ms).
    pub milliseconds: f64,
}

/// Prepares `source` and `target` for a registration with `metric` as `opts` says, the two
/// side by side (each has serial parts that leave a second thread idle). `names` name the
/// source and the target in messages (the CLI passes their paths).
///
/// # Errors
/// [`Error::InvalidInput`] when fewer than 3 points are left after the zeros are dropped or for
/// a voxel size that is not positive and finite; the errors of [`voxel_downsample`] and
/// [`prepare_target`].
pub fn prepare_pair(
    source: &PointCloud,
    target: &PointCloud,
    metric: Metric,
    opts: &PairPreparation,
    names: [&str; 2],
) -> Result<PreparedPair, Error> {
    check_voxel(opts)?;
    let t = Instant::now();
    let (s, t_) = rayon::join(
        || prepare_cloud(source, opts, names[0]),
        || {
            let (mut c, removed) = prepare_cloud(target, opts, names[1])?;
            prepare_target(&mut c, metric)?;
            Ok::<_, Error>((c, removed))
        },
    );
    let ((source, rs), (target, rt)) = (s?, t_?);
    Ok(PreparedPair {
        source,
        target,
        zeros_removed: [rs, rt],
        milliseconds: t.elapsed().as_secs_f64() * 1e3,
    })
}

/// The filtering half of [`prepare_pair`] for one cloud named `name`: the zeros dropped
/// (unless kept) and the voxel downsampling. Returns the cloud and how many zeros were dropped.
/// (The Python package's prepared target filters its target and each source by this, so that
/// it sees what [`prepare_pair`] gives.)
pub fn prepare_cloud(
    cloud: &PointCloud,
    opts: &PairPreparation,
    name: &str,
) -> Result<(PointCloud, usize), Error> {
    check_voxel(opts)?;
    let (mut c, removed) = if opts.keep_zeros {
        (cloud.clone(), 0)
    } else {
        let (kept, removed) = remove_zeros(cloud);
        if kept.len() < 3 && removed > 0 {
            return Err(Error::InvalidInput(format!(
                "{name}: {removed} of its {} points are at exactly (0, 0, 0), the mark of \
                 invalid LiDAR returns, and are dropped, leaving {}; the keep-zeros option \
                 (--keep-zeros, keep_zeros=True) keeps them",
                cloud.len(),
                kept.len()
            )));
        }
        (kept, removed)
    };
    if let Some(v) = opts.voxel {
        c = voxel_downsample(&c, v)?;
    }
    Ok((c, removed))
}

fn check_voxel(opts: &PairPreparation) -> Result<(), Error> {
    match opts.voxel {
        Some(v) if !(v > 0.0 && v.is_finite()) => Err(Error::InvalidInput(format!(
            "the voxel size must be positive and finite, got {v}"
        ))),
        _ => Ok(()),
    }
}
