//! The GPU renderer matches the CPU reference within 1/255 per channel, on
//! whatever adapter this machine has (CI: Mesa's lavapipe); without one the
//! test says why and passes, unless `WEDGELIGHT_REQUIRE_GPU=1` (CI sets it
//! where lavapipe is installed), which makes a missing adapter a failure.

use wedgelight_gpu::GpuRelighter;
use wedgelight_processing::relight::{self, Light, LightSetup, Style, StyleOptions};
use wedgelight_processing::sim::{TabletSpec, VirtualTablet};

#[test]
fn gpu_matches_cpu_within_one_level() {
    let gpu = match GpuRelighter::new() {
        Ok(g) => g,
        Err(why) => {
            assert!(
                std::env::var("WEDGELIGHT_REQUIRE_GPU").as_deref() != Ok("1"),
                "WEDGELIGHT_REQUIRE_GPU=1 but {why}"
            );
            eprintln!("SKIPPED: GPU renderer not tested: {why}");
            return;
        }
    };
    println!("GPU adapter: {}", gpu.adapter);
    let t = VirtualTablet::generate(&TabletSpec {
        width: 96,
        height: 72,
        seed: 4,
        lines: 3,
    });
    let normals: Vec<[f32; 3]> = t.normals.iter().map(|n| n.to_array()).collect();
    let mut albedo = t.albedo.clone();
    // An undefined pixel, as process leaves them.
    let mut normals = normals;
    normals[5] = [f32::NAN; 3];
    albedo[5] = [f32::NAN; 3];
    let setup = LightSetup {
        lights: vec![
            Light {
                direction: [-0.6, 0.5, 0.62],
                colour: [1.0, 0.9, 0.8],
                intensity: 0.8,
            },
            Light {
                direction: [0.7, -0.3, 0.64],
                colour: [0.5, 0.6, 1.0],
                intensity: 0.5,
            },
            Light {
                direction: [0.0, 0.9, 0.3],
                colour: [1.0; 3],
                intensity: 0.4,
            },
            Light {
                direction: [0.2, 0.1, 0.97],
                colour: [1.0; 3],
                intensity: 0.3,
            },
        ],
        ambient: [0.05, 0.05, 0.06],
    };
    let options = StyleOptions::default();
    for style in [
        "dry",
        "wet",
        "shaded",
        "exaggerated:4",
        "curvature",
        "normals",
        "specular-enhancement",
        "exaggerated:3+curvature",
        "wet+normals",
    ] {
        let s = Style::parse(style).expect("style");
        let cpu = relight::render(
            wedgelight_processing::maps::MapsRef::new(&normals, &albedo, 96, 72),
            &setup,
            &s,
            &options,
        )
        .expect("cpu");
        let got = gpu
            .render(
                wedgelight_processing::maps::MapsRef::new(&normals, &albedo, 96, 72),
                &setup,
                &s,
                &options,
            )
            .expect("gpu");
        let worst = cpu
            .iter()
            .zip(&got)
            .flat_map(|(a, b)| (0..3).map(move |c| (a[c] - b[c]).abs()))
            .fold(0.0f32, f32::max);
        println!("{style}: largest GPU-CPU difference {worst:.2e}");
        assert!(worst <= 1.0 / 255.0, "{style}: {worst}");
    }
}
