//! The benchmarks' data set: a simulated capture (frames, true normals and
//! mask, light intensities), generated once and reused while it matches.

use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use wedgelight_processing::geometry::fibonacci_hemisphere;
use wedgelight_processing::sim::{CaptureOptions, NearLights, SimLight, TabletSpec, VirtualTablet};
use wedgelight_processing::stack::SampleDepth;

use super::BenchArgs;
use crate::commands::demo::{write_capture_folder, FrameFormat};
use crate::CliError;

/// What the generated data set is, to decide whether it can be reused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct DataSet {
    images: usize,
    width: usize,
    height: usize,
    #[serde(default = "eight")]
    bits: u32,
    /// JPEG quality of camera-style frames; `None`: linear PNG.
    #[serde(default)]
    jpeg: Option<u8>,
    /// Lit by near point sources (the bench dome), not distant lights.
    #[serde(default)]
    near: bool,
    generator: u32,
}

fn eight() -> u32 {
    8
}

/// The dome of `bench --near`: the tests' near-light dome (50 cm over a 100 mm field).
const BENCH_DOME: NearLights = NearLights {
    dome_radius_mm: 500.0,
    field_width_mm: 100.0,
    vertical_offset_mm: 0.0,
};
pub(super) const BENCH_DOME_FILE: &str = "bench.dome";

fn generate(dir: &Path, set: &DataSet) -> Result<(), CliError> {
    let kind = match set.jpeg {
        Some(q) => format!("sRGB JPEGs (quality {q})"),
        None => format!("{}-bit PNGs", set.bits),
    };
    eprintln!(
        "Generating {} simulated {}x{} RGB {kind} in {} (once; later runs reuse them)...",
        set.images,
        set.width,
        set.height,
        dir.display()
    );
    let t = Instant::now();
    let tablet = VirtualTablet::generate(&TabletSpec {
        width: set.width,
        height: set.height,
        seed: 3,
        lines: 8,
    });
    // The near-light tablet of the tests: matte clay, 6 mm of relief.
    let tablet = if set.near {
        tablet.with_relief(6.0 / (BENCH_DOME.field_width_mm / set.width as f32))
    } else {
        tablet
    };
    let directions = fibonacci_hemisphere(set.images, 10.0);
    let lights = SimLight::uneven(&directions, 3, 0.25, 0.1);
    let mut options = CaptureOptions::realistic(if set.bits > 8 {
        SampleDepth::U16
    } else {
        SampleDepth::U8
    });
    // The cast-shadow sweep walks the height field column by column, which
    // at 24 MP would make generating the set take hours on two cores:
    // larger sets have no cast shadows (sheen, noise and the rest stay).
    let large = set.width * set.height > 4_000_000;
    options.shadows &= !large;
    // Distant lights, unless the near-light model is what is measured: then
    // the bench dome's LEDs as point sources, and its `.dome` beside the set.
    options.near_lights = set.near.then_some(BENCH_DOME);
    if set.near {
        options.specular = None;
    }
    if set.near {
        let dome = dir.join(BENCH_DOME_FILE);
        let text = BENCH_DOME.geometry(&directions).to_dome_json("bench dome");
        std::fs::write(&dome, text)
            .map_err(|e| CliError::new(format!("{} cannot be written: {e}", dome.display())))?;
    }
    // Default PNG compression, as cameras and RTIBuilder write them; fast
    // compression above 4 MP, where the default would take most of an hour.
    let format = match set.jpeg {
        Some(quality) => FrameFormat::CameraJpeg { quality },
        None => FrameFormat::Png { fast: large },
    };
    write_capture_folder(
        &dir.join("capture"),
        "capture",
        &tablet,
        &lights,
        &options,
        false,
        format,
    )?;
    let normals: Vec<[f32; 3]> = tablet.normals.iter().map(|n| n.to_array()).collect();
    wedgelight_processing::maps::write_exr_rgb(
        &dir.join("truth_normals.exr"),
        set.width,
        set.height,
        &normals,
    )?;
    wedgelight_processing::maps::save_image(
        &dir.join("truth_mask.png"),
        &wedgelight_processing::maps::mask_png(set.width, set.height, &tablet.tablet_mask),
    )?;
    let rgb: Vec<[f32; 3]> = lights.iter().map(|l| l.rgb).collect();
    let text = wedgelight_processing::calibration::intensities_text(&rgb);
    let li = dir.join("light_intensities.txt");
    std::fs::write(&li, text)
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", li.display())))?;
    let meta = dir.join("dataset.json");
    std::fs::write(&meta, serde_json::to_string(set).unwrap_or_default())
        .map_err(|e| CliError::new(format!("{} cannot be written: {e}", meta.display())))?;
    eprintln!("  generated in {:.1} s", t.elapsed().as_secs_f64());
    Ok(())
}

/// Generates the data set unless a matching one is there.
pub(super) fn ensure_dataset(args: &BenchArgs) -> Result<(), CliError> {
    let set = DataSet {
        images: args.images,
        width: args.width,
        height: args.height,
        bits: args.bits,
        jpeg: args.jpeg,
        near: args.near,
        // 3: PNG frames carry a gAMA chunk of 1.0; 4: distant lights; 5:
        // near lights on the matte tablet with relief.
        generator: if args.near { 5 } else { 4 },
    };
    std::fs::create_dir_all(&args.dir).map_err(|e| {
        CliError::new(format!(
            "bench folder {} cannot be created: {e}",
            args.dir.display()
        ))
    })?;
    let existing: Option<DataSet> = std::fs::read_to_string(args.dir.join("dataset.json"))
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok());
    if args.regenerate || existing.as_ref() != Some(&set) {
        generate(&args.dir, &set)?;
    }
    Ok(())
}
