//! `d2reg info FILE [--json] [--drop-zeros]`: what a point cloud file holds.

use std::path::PathBuf;

use glam::DVec3;

/// Arguments of `d2reg info`.
#[derive(clap::Args)]
pub struct InfoArgs {
    /// The point cloud file.
    pub file: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// Also drop points at exactly (0, 0, 0) (invalid LiDAR returns); they are counted in
    /// `dropped`.
    #[arg(long)]
    pub drop_zeros: bool,
}

/// Reads the file and prints its format, point count, fields, world bounding box, point
/// spacing (median nearest-neighbour distance), the number of points dropped, and the normals
/// it carries (with how many are NaN or zero).
pub fn run(args: &InfoArgs) -> Result<(), d2reg::Error> {
    let loaded = d2reg::io::read(&args.file)?;
    let mut cloud = loaded.cloud;
    let mut dropped = loaded.dropped;
    if args.drop_zeros {
        let (kept, zeros) = d2reg::preprocess::remove_zeros(&cloud);
        cloud = kept;
        dropped += zeros;
    }
    // World-coordinate bounds; None when --drop-zeros removed every point.
    let bbox: Option<(DVec3, DVec3)> = cloud.bounds().map(|(lo, hi)| {
        (
            cloud.origin() + lo.as_dvec3(),
            cloud.origin() + hi.as_dvec3(),
        )
    });
    let spacing = d2reg::preprocess::point_spacing(cloud.positions());
    // Normals from the file, and how many of them the registration cannot use (NaN or zero,
    // as PCL writes for points with too few neighbours; the same rule as
    // `registration::prepare_target`, which leaves those points out).
    let normals = cloud.normals().map(|n| {
        let unusable = n
            .iter()
            .filter(|v| !d2reg::registration::usable_direction(**v))
            .count();
        (n.len(), unusable)
    });
    if args.json {
        let v = serde_json::json!({
            "format": loaded.format.to_string(),
            "points": cloud.len(),
            "fields": loaded.fields,
            "bbox_min": bbox.map(|b| b.0.to_array()),
            "bbox_max": bbox.map(|b| b.1.to_array()),
            "spacing": spacing,
            "dropped": dropped,
            "normals": normals.map(|(count, unusable)| serde_json::json!({
                "count": count,
                "unusable": unusable,
            })),
        });
        println!("{v}");
    } else {
        println!("file:     {}", args.file.display());
        println!("format:   {}", loaded.format);
        println!("points:   {}", cloud.len());
        println!("fields:   {}", loaded.fields.join(" "));
        match bbox {
            Some((lo, hi)) => {
                println!("bbox min: {} {} {}", lo.x, lo.y, lo.z);
                println!("bbox max: {} {} {}", hi.x, hi.y, hi.z);
            }
            None => println!("bbox:     - (no points)"),
        }
        match spacing {
            Some(s) => println!("spacing:  {s} (median nearest-neighbour distance)"),
            None => println!("spacing:  - (fewer than two points)"),
        }
        println!(
            "dropped:  {dropped} (non-finite{})",
            if args.drop_zeros { " or zero" } else { "" }
        );
        match normals {
            Some((count, 0)) => println!("normals:  {count}"),
            Some((count, bad)) => println!(
                "normals:  {count}, {bad} of them NaN or zero (registration leaves those points \
                 out, or estimates all normals anew past a tenth)"
            ),
            None => println!("normals:  none"),
        }
    }
    Ok(())
}
