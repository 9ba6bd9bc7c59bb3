//! Observations of one moving object by several cameras, step by step, and their file format.
//!
//! **The file** (CSV, UTF-8): the header `step,camera,x,y,depth`, then one row per camera and
//! step that saw the object: `step` a non-negative integer that never decreases from one row to
//! the next, `camera` the camera's number from 0, `x = m_x/m_z` and `y = m_y/m_z` the
//! normalised image coordinates (pixel coordinates minus the principal point, divided by the
//! focal length), `depth` the range `|m|` in metres along the ray (not the z coordinate). A step
//! missing for a camera means that camera did not see the object then. Blank lines and lines
//! starting with `#` are skipped.
//!
//! ```text
//! step,camera,x,y,depth
//! 0,0,0.1201,-0.0533,2.871
//! 0,2,-0.0312,0.2210,3.402
//! 1,0,0.1415,-0.0612,2.790
//! ```

use std::path::Path;

use super::error::CamerasError;
use super::sensor::Measurement;

/// The most cameras a file may name (ids 0 to 255): a guard against a column mix-up that would
/// otherwise allocate a camera per row.
pub const MAX_CAMERAS: usize = 256;

/// One row of the file.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// The step.
    pub step: u64,
    /// The camera, from 0.
    pub camera: usize,
    /// What it measured.
    pub measurement: Measurement,
}

/// Observations by step: `at[s][c]` is camera `c`'s measurement at `steps[s]`, if it saw the
/// object then. Validated: every camera has observations, steps increase.
#[derive(Clone, Debug, PartialEq)]
pub struct Observations {
    /// The number of cameras.
    pub n_cameras: usize,
    /// The steps at which some camera saw the object, increasing.
    pub steps: Vec<u64>,
    /// Per step, per camera.
    pub at: Vec<Vec<Option<Measurement>>>,
}

const HEADER: &str = "step,camera,x,y,depth";

impl Observations {
    /// Validates rows given in memory (as read from a file: steps must not decrease). With
    /// `n_cameras`, camera ids at or above it are [`CamerasError::UnknownCamera`]; without,
    /// the cameras are 0 to the largest id. `file` names the source in errors.
    ///
    /// # Errors
    /// Those of [`CamerasError`] for bad depths, coordinates, order, duplicates, unknown or
    /// unobserved cameras.
    pub fn from_rows(
        rows: &[(usize, Observation)],
        n_cameras: Option<usize>,
        file: &str,
    ) -> Result<Self, CamerasError> {
        let mut steps = Vec::new();
        let mut at: Vec<Vec<Option<Measurement>>> = Vec::new();
        let mut largest = 0usize;
        let limit = n_cameras.unwrap_or(MAX_CAMERAS);
        let mut previous: Option<u64> = None;
        for &(line, o) in rows {
            let m = o.measurement;
            if !(m.depth.is_finite() && m.depth > 0.0) {
                return Err(CamerasError::BadDepth {
                    file: file.into(),
                    line,
                    value: m.depth.to_string(),
                });
            }
            for (field, v) in [("x", m.x), ("y", m.y)] {
                if !v.is_finite() {
                    return Err(CamerasError::BadCoordinate {
                        file: file.into(),
                        line,
                        field,
                        value: v.to_string(),
                    });
                }
            }
            if o.camera >= limit {
                return Err(CamerasError::UnknownCamera {
                    file: file.into(),
                    line,
                    camera: o.camera,
                    why: match n_cameras {
                        Some(n) => format!("the truth has {n} cameras, numbered 0 to {}", n - 1),
                        None => format!("ids run from 0 to {}", MAX_CAMERAS - 1),
                    },
                });
            }
            if let Some(p) = previous {
                if o.step < p {
                    return Err(CamerasError::StepsOutOfOrder {
                        file: file.into(),
                        line,
                        step: o.step,
                        previous: p,
                    });
                }
            }
            if previous != Some(o.step) {
                steps.push(o.step);
                at.push(Vec::new());
            }
            previous = Some(o.step);
            let row = at.last_mut().expect("a step was pushed");
            if row.len() <= o.camera {
                row.resize(o.camera + 1, None);
            }
            if row[o.camera].is_some() {
                return Err(CamerasError::DuplicateObservation {
                    file: file.into(),
                    line,
                    camera: o.camera,
                    step: o.step,
                });
            }
            row[o.camera] = Some(m);
            largest = largest.max(o.camera);
        }
        if steps.is_empty() {
            return Err(CamerasError::TooFewCameras(format!(
                "{file}: no observations"
            )));
        }
        let n = n_cameras.unwrap_or(largest + 1);
        for row in &mut at {
            row.resize(n, None);
        }
        let obs = Self {
            n_cameras: n,
            steps,
            at,
        };
        for c in 0..n {
            if obs.count(c) == 0 {
                return Err(CamerasError::NoObservations {
                    camera: c,
                    last: n - 1,
                });
            }
        }
        if n < 2 {
            return Err(CamerasError::TooFewCameras(format!(
                "{file}: only camera 0 has observations; relative poses need at least two cameras"
            )));
        }
        Ok(obs)
    }

    /// Parses the CSV text of an observation file (see the module docs).
    ///
    /// # Errors
    /// [`CamerasError::Parse`] naming the line and field, and those of [`Self::from_rows`].
    pub fn parse(text: &str, n_cameras: Option<usize>, file: &str) -> Result<Self, CamerasError> {
        let parse_err = |line: usize, problem: String| CamerasError::Parse {
            file: file.into(),
            line,
            problem,
        };
        let mut rows = Vec::new();
        let mut header_seen = false;
        for (k, raw) in text.lines().enumerate() {
            let line = k + 1;
            let l = raw.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            if !header_seen {
                let h: Vec<&str> = l.split(',').map(str::trim).collect();
                if h.join(",") != HEADER {
                    return Err(parse_err(
                        line,
                        format!("the header must be `{HEADER}`, found `{l}`"),
                    ));
                }
                header_seen = true;
                continue;
            }
            let f: Vec<&str> = l.split(',').map(str::trim).collect();
            if f.len() != 5 {
                return Err(parse_err(
                    line,
                    format!("{} fields, expected 5 ({HEADER})", f.len()),
                ));
            }
            let int = |name: &str, v: &str| -> Result<u64, CamerasError> {
                v.parse::<u64>().map_err(|_| {
                    parse_err(
                        line,
                        format!("field {name} = {v:?}: not a non-negative integer"),
                    )
                })
            };
            let real = |name: &str, v: &str| -> Result<f64, CamerasError> {
                v.parse::<f64>()
                    .map_err(|_| parse_err(line, format!("field {name} = {v:?}: not a number")))
            };
            let step = int("step", f[0])?;
            let camera = int("camera", f[1])?;
            let camera = usize::try_from(camera).unwrap_or(usize::MAX);
            rows.push((
                line,
                Observation {
                    step,
                    camera,
                    measurement: Measurement {
                        x: real("x", f[2])?,
                        y: real("y", f[3])?,
                        depth: real("depth", f[4])?,
                    },
                },
            ));
        }
        if !header_seen {
            return Err(parse_err(
                1,
                format!("empty file: expected the header `{HEADER}`"),
            ));
        }
        Self::from_rows(&rows, n_cameras, file)
    }

    /// Reads an observation file.
    ///
    /// # Errors
    /// [`CamerasError::Io`] when it cannot be read, and those of [`Self::parse`].
    pub fn read(path: impl AsRef<Path>, n_cameras: Option<usize>) -> Result<Self, CamerasError> {
        let path = path.as_ref();
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| CamerasError::Io {
            file: file.clone(),
            message: e.to_string(),
        })?;
        Self::parse(&text, n_cameras, &file)
    }

    /// The file's text (header, then a row per camera and step that saw the object).
    pub fn to_csv(&self) -> String {
        let mut out = String::with_capacity(32 * self.steps.len() * self.n_cameras + 32);
        out.push_str(HEADER);
        out.push('\n');
        for (s, row) in self.steps.iter().zip(&self.at) {
            for (c, m) in row.iter().enumerate() {
                if let Some(m) = m {
                    // Rust prints the shortest form that reads back as the same f64: the file is exact.
                    out.push_str(&format!("{s},{c},{:e},{:e},{:e}\n", m.x, m.y, m.depth));
                }
            }
        }
        out
    }

    /// Observations of camera `c`.
    pub fn count(&self, c: usize) -> usize {
        self.at.iter().filter(|r| r[c].is_some()).count()
    }

    /// Steps at which cameras `i` and `j` both saw the object.
    pub fn common(&self, i: usize, j: usize) -> usize {
        self.at
            .iter()
            .filter(|r| r[i].is_some() && r[j].is_some())
            .count()
    }

    /// The first `m` steps (by position, not by step number), for checkpoints.
    pub fn first(&self, m: usize) -> Self {
        let m = m.min(self.steps.len());
        Self {
            n_cameras: self.n_cameras,
            steps: self.steps[..m].to_vec(),
            at: self.at[..m].to_vec(),
        }
    }

    /// Checks that every camera is linked to camera 0 through pairs with at least 3 common
    /// observations, so that every relative pose is determined.
    ///
    /// # Errors
    /// [`CamerasError::TooFewCommon`] when a camera's only links have 1 or 2 common
    /// observations, [`CamerasError::NotConnected`] when it has none at all.
    pub fn check_connected(&self) -> Result<(), CamerasError> {
        let n = self.n_cameras;
        let mut reached = vec![false; n];
        reached[0] = true;
        let mut stack = vec![0usize];
        while let Some(a) = stack.pop() {
            for b in 0..n {
                if !reached[b] && self.common(a, b) >= 3 {
                    reached[b] = true;
                    stack.push(b);
                }
            }
        }
        let Some(b) = (0..n).find(|&b| !reached[b]) else {
            return Ok(());
        };
        // The strongest link across the cut, if any.
        let mut best: Option<(usize, usize, usize)> = None;
        for a in (0..n).filter(|&a| reached[a]) {
            for c in (0..n).filter(|&c| !reached[c]) {
                let k = self.common(a, c);
                if k > 0 && best.is_none_or(|(_, _, kb)| k > kb) {
                    best = Some((a, c, k));
                }
            }
        }
        Err(match best {
            Some((i, j, count)) => CamerasError::TooFewCommon { i, j, count },
            None => CamerasError::NotConnected { a: 0, b },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Observations, CamerasError> {
        Observations::parse(text, None, "obs.csv")
    }

    const GOOD: &str = "step,camera,x,y,depth\n0,0,0.1,0.2,3\n0,1,0.0,0.1,2.5\n1,1,0.2,0.1,2\n";

    #[test]
    fn a_file_round_trips_and_missing_rows_mean_not_seen() {
        let o = parse(GOOD).unwrap();
        assert_eq!(o.n_cameras, 2);
        assert_eq!(o.steps, [0, 1]);
        assert!(o.at[1][0].is_none());
        assert_eq!(o.at[1][1].unwrap().depth, 2.0);
        assert_eq!(parse(&o.to_csv()).unwrap(), o);
        assert_eq!(o.common(0, 1), 1);
    }

    #[test]
    fn each_bad_input_is_an_error_that_names_it() {
        let cases: &[(&str, &str)] = &[
            ("step,cam,x,y,depth\n", "header"),
            ("step,camera,x,y,depth\n0,0,0.1,0.2\n", "4 fields"),
            (
                "step,camera,x,y,depth\n0,0,abc,0.2,1\n",
                "field x = \"abc\"",
            ),
            (
                "step,camera,x,y,depth\n0,-1,0.1,0.2,1\n",
                "field camera = \"-1\"",
            ),
            ("step,camera,x,y,depth\n0,0,0.1,0.2,NaN\n", "depth = NaN"),
            ("step,camera,x,y,depth\n0,0,0.1,0.2,-2\n", "depth = -2"),
            ("step,camera,x,y,depth\n0,0,inf,0.2,2\n", "field x = inf"),
            (
                "step,camera,x,y,depth\n3,0,0.1,0.2,2\n2,1,0.1,0.2,2\n",
                "step 2 comes after step 3",
            ),
            (
                "step,camera,x,y,depth\n3,0,0.1,0.2,2\n3,0,0.1,0.2,2\n",
                "already has",
            ),
            (
                "step,camera,x,y,depth\n0,0,0.1,0.2,2\n0,2,0.1,0.2,2\n",
                "camera 1 has no observations",
            ),
            (
                "step,camera,x,y,depth\n0,999,0.1,0.2,2\n",
                "camera 999 is unknown",
            ),
            (
                "step,camera,x,y,depth\n0,0,0.1,0.2,2\n",
                "at least two cameras",
            ),
            ("", "empty file"),
        ];
        for (text, want) in cases {
            let e = parse(text).expect_err(text).to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
        // The line is named.
        let e = parse("step,camera,x,y,depth\n0,0,0.1,0.2,1\n\n0,1,0.1,0.2,-1\n").unwrap_err();
        assert!(e.to_string().starts_with("obs.csv:4:"), "{e}");
        // With the truth's camera count, ids beyond it are unknown.
        let e = Observations::parse(GOOD, Some(1), "obs.csv").unwrap_err();
        assert!(
            matches!(e, CamerasError::UnknownCamera { camera: 1, .. }),
            "{e}"
        );
    }

    #[test]
    fn connectivity_names_the_weak_or_missing_link() {
        // Cameras 0-1 share 3 steps; camera 2 shares 2 with camera 1: too few.
        let mut text = String::from("step,camera,x,y,depth\n");
        for s in 0..3 {
            text += &format!("{s},0,0,0,2\n{s},1,0,0,2\n");
        }
        for s in 3..5 {
            text += &format!("{s},1,0,0,2\n{s},2,0,0,2\n");
        }
        let o = parse(&text).unwrap();
        let e = o.check_connected().unwrap_err();
        assert!(
            matches!(
                e,
                CamerasError::TooFewCommon {
                    i: 1,
                    j: 2,
                    count: 2
                }
            ),
            "{e}"
        );
        // Camera 2 seen only alone: not connected at all.
        let mut text = String::from("step,camera,x,y,depth\n");
        for s in 0..3 {
            text += &format!("{s},0,0,0,2\n{s},1,0,0,2\n");
        }
        text += "5,2,0,0,2\n";
        let e = parse(&text).unwrap().check_connected().unwrap_err();
        assert!(
            matches!(e, CamerasError::NotConnected { a: 0, b: 2 }),
            "{e}"
        );
        assert!(e
            .to_string()
            .contains("never see the object at the same step"));
    }
}
