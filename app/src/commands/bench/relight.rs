//! Relighting speed: frames per second of the CPU path (and the GPU's,
//! where there is one) with the benchmarks' four lights.

use std::time::Instant;

use super::{cpu_model, median, BenchArgs};
use crate::CliError;

/// The benchmarks' light setup: four tinted lights, one per quadrant, 38°
/// up, and a little ambient.
pub(super) fn four_lights() -> wedgelight_processing::relight::LightSetup {
    use wedgelight_processing::relight::{Light, LightSetup};
    let light = |d: [f32; 3], c: [f32; 3]| Light {
        direction: d,
        colour: c,
        intensity: 0.6,
    };
    LightSetup {
        lights: vec![
            light([-0.6, 0.5, 0.62], [1.0, 0.95, 0.85]),
            light([0.6, 0.5, 0.62], [0.8, 0.9, 1.0]),
            light([0.6, -0.5, 0.62], [1.0, 0.8, 0.7]),
            light([-0.6, -0.5, 0.62], [0.9, 1.0, 0.9]),
        ],
        ambient: [0.05; 3],
    }
}

/// Frames per second of the CPU relighting path at the benchmark size:
/// four lights, `wet` (the heaviest photorealistic style), 8-bit sRGB out.
pub fn relight_fps(args: &BenchArgs, frames: usize) -> Result<(), CliError> {
    use wedgelight_processing::relight::{self, Style, StyleOptions};
    let frames = frames.max(1);
    let tablet = wedgelight_processing::sim::VirtualTablet::generate(
        &wedgelight_processing::sim::TabletSpec {
            width: args.width,
            height: args.height,
            seed: 3,
            lines: 8,
        },
    );
    let normals: Vec<[f32; 3]> = tablet.normals.iter().map(|n| n.to_array()).collect();
    let albedo = tablet.albedo.clone();
    let setup = four_lights();
    let style = Style::parse("wet").map_err(|e| CliError::new(e.to_string()))?;
    let options = StyleOptions::default();
    let mut rgba = vec![0u8; 4 * args.width * args.height];
    // One warm-up frame, then the timed ones; each frame moves the first light.
    let mut times = Vec::new();
    for f in 0..=frames {
        let mut s = setup.clone();
        let a = f as f32 * 0.05;
        s.lights[0].direction = [-0.6 * a.cos(), 0.5 + 0.1 * a.sin(), 0.62];
        let t = Instant::now();
        relight::render_rgba8_into(
            wedgelight_processing::maps::MapsRef::new(&normals, &albedo, args.width, args.height),
            &s,
            &style,
            &options,
            &mut rgba,
        )
        .map_err(|e| CliError::new(e.to_string()))?;
        if f > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    std::hint::black_box(&rgba);
    // The GPU path, where an adapter exists (a software one counts, and says so).
    let gpu_line = match wedgelight_gpu::GpuRelighter::new() {
        Ok(gpu) => {
            let mut gt = Vec::new();
            for f in 0..=frames.min(10) {
                let t = Instant::now();
                let r = gpu
                    .render(
                        wedgelight_processing::maps::MapsRef::new(
                            &normals,
                            &albedo,
                            args.width,
                            args.height,
                        ),
                        &setup,
                        &style,
                        &options,
                    )
                    .map_err(CliError::new)?;
                std::hint::black_box(&r);
                if f > 0 {
                    gt.push(t.elapsed().as_secs_f64());
                }
            }
            let g = median(&mut gt);
            format!(
                "  GPU ({}): median frame {:.1} ms = {:.1} fps, upload and readback included",
                gpu.adapter,
                g * 1000.0,
                1.0 / g
            )
        }
        Err(e) => format!("  GPU: not measured ({e})"),
    };
    let med = median(&mut times);
    println!(
        "CPU relighting, {}x{}, four lights, wet, to 8-bit sRGB ({} cores, {}):",
        args.width,
        args.height,
        std::thread::available_parallelism().map_or(1, usize::from),
        cpu_model()
    );
    println!(
        "  CPU: median frame {:.1} ms = {:.1} fps over {frames} frames   (bar: 30 fps)",
        med * 1000.0,
        1.0 / med
    );
    println!("{gpu_line}");
    Ok(())
}
