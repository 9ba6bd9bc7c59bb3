//! The coarse-to-fine schedule: the stages' distances, their fields and tolerances.

use super::*;

/// The schedule of maximum distances, coarse to fine.
pub(crate) fn schedule(first: f64, last: f64, ratio: f64) -> Vec<f64> {
    let mut out = vec![];
    let mut d = first.max(last);
    while d > last * ratio.sqrt() && out.len() < 12 {
        out.push(d);
        d /= ratio;
    }
    out.push(last);
    out
}

/// The fields a schedule of (maximum distance, cell) stages needs: one per distinct cell, with
/// the widest band any stage asks of it, and the index of each stage's field among them.
pub(crate) fn field_plan(stages: &[(f64, f64)], max_bytes: u64) -> (Vec<FieldOptions>, Vec<usize>) {
    let mut wanted: Vec<FieldOptions> = Vec::new();
    let mut stage_field = Vec::with_capacity(stages.len());
    for &(dmax, cell) in stages {
        let (cell, band) = (cell as f32, dmax as f32);
        let k = match wanted.iter().position(|o| o.cell == cell) {
            Some(k) => {
                wanted[k].band = wanted[k].band.max(band);
                k
            }
            None => {
                wanted.push(FieldOptions {
                    cell,
                    band,
                    max_bytes,
                });
                wanted.len() - 1
            }
        };
        stage_field.push(k);
    }
    (wanted, stage_field)
}

/// The stages of `su` as (maximum distance, cell) pairs.
pub(crate) fn stage_plan(su: &Setup) -> Vec<(f64, f64)> {
    (0..su.stages.len())
        .map(|si| (su.stages[si], su.stage_cell(si)))
        .collect()
}

/// Step sizes (rotation, translation) below which a stage has settled. Coarse stages only need
/// to hand the next stage a pose well inside its basin: 1% of their distance (and the rotation
/// that moves a point at the extent's radius that far). The last stage uses the options.
pub(crate) fn stage_tolerance(
    opts: &RegistrationOptions,
    extent: f64,
    dmax: f64,
    last: bool,
) -> (f64, f64) {
    let (r, t) = (opts.rotation_tolerance, opts.translation_tolerance * extent);
    if last {
        (r, t)
    } else {
        let t_stage = 0.01 * dmax;
        (r.max(t_stage / (0.5 * extent).max(1e-12)), t.max(t_stage))
    }
}
