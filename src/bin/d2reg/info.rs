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
/// spacing (median nearest-neighbour distance) and the number of points dropped.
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
    if args.json {
        let v = serde_json::json!({
            "format": loaded.format.to_string(),
            "points": cloud.len(),
            "fields": loaded.fields,
            "bbox_min": bbox.map(|b| b.0.to_array()),
            "bbox_max": bbox.map(|b| b.1.to_array()),
            "spacing": spacing,
            "dropped": dropped,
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
    }
    Ok(())
}
