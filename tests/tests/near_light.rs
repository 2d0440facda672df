//! The near-light dome: LEDs as point sources on a 50 cm dome over a 100 mm
//! field, the tablet's own relief changing each LED's direction and distance.

use std::ffi::OsStr;

use wedgelight::commands::demo::FrameFormat;
use wedgelight_processing::sim::{CaptureOptions, NearLights, TabletSpec, VirtualTablet};
use wedgelight_processing::stack::SampleDepth;
use wedgelight_tests::{assert_one_sentence_error, Fixture};

const FIELD_MM: f32 = 100.0;
const RADIUS_MM: f32 = 500.0;

/// Matte clay (see tests/transfer.rs for why no sheen), 16-bit, 6 mm of relief.
fn fixture(near: bool) -> Fixture {
    let (w, h, n) = (160, 120, 64);
    let mut o = CaptureOptions::realistic(SampleDepth::U16);
    o.specular = None;
    o.near_lights = near.then_some(NearLights {
        dome_radius_mm: RADIUS_MM,
        field_width_mm: FIELD_MM,
    });
    let relief_px = 6.0 / (FIELD_MM / w as f32);
    let tablet = VirtualTablet::generate(&TabletSpec {
        width: w,
        height: h,
        seed: 5,
        lines: 3,
    })
    .with_relief(relief_px);
    Fixture::of_tablet(tablet, n, &o, FrameFormat::Png { fast: true })
}

fn dome_file(fx: &Fixture) -> std::path::PathBuf {
    let dirs: Vec<_> = fx.lights.iter().map(|l| l.direction).collect();
    let g = NearLights {
        dome_radius_mm: RADIUS_MM,
        field_width_mm: FIELD_MM,
    }
    .geometry(&dirs);
    let path = fx.path("pld.dome");
    std::fs::write(&path, g.to_dome_json("simulated PLD")).expect("write .dome");
    path
}

fn process(
    fx: &Fixture,
    out: &str,
    extra: &[&OsStr],
) -> (std::process::Output, std::path::PathBuf) {
    fx.process_white(out, extra)
}

fn report(out: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("report"))
        .expect("JSON")
}

#[test]
fn a_dome_file_makes_near_lights_as_accurate_as_distant_ones() {
    let fx = fixture(true);
    let dome = dome_file(&fx);
    let (run, out) = process(
        &fx,
        "near",
        &[OsStr::new("--dome-geometry"), dome.as_os_str()],
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let near = fx.error_deg(&out);
    let r = report(&out);
    assert_eq!(r["lights_model"]["model"], "near");
    let passes = r["lights_model"]["passes"].as_u64().unwrap_or(0);
    let (run, out) = process(&fx, "directional", &[]);
    assert!(run.status.success());
    let directional = fx.error_deg(&out);
    assert_eq!(report(&out)["lights_model"]["model"], "directional");
    eprintln!(
        "50 cm dome, 100 mm field, 6 mm relief: near model {near:.3} deg in {passes} passes ({:?}); directional model with the fall-off field {directional:.3} deg",
        r["lights_model"]["normal_change_deg"]
    );
    assert!(near <= 0.15, "near-light error {near:.3} deg");
    assert!(directional > 2.0 * near, "{directional} vs {near}");
}

#[test]
fn distant_lights_are_unchanged_by_a_directional_dome_file() {
    let fx = fixture(false);
    let (run, plain) = process(&fx, "plain", &[]);
    assert!(run.status.success());
    let dome = fx.path("flat.dome");
    let dirs: Vec<serde_json::Value> = fx
        .lights
        .iter()
        .map(|l| serde_json::json!({"x": l.direction.x, "y": l.direction.y, "z": l.direction.z}))
        .collect();
    std::fs::write(
        &dome,
        serde_json::json!({"lightConfiguration": "directional", "directions": dirs}).to_string(),
    )
    .expect("write");
    let (run, flagged) = process(
        &fx,
        "flagged",
        &[OsStr::new("--dome-geometry"), dome.as_os_str()],
    );
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let a = std::fs::read(plain.join("normals.exr")).expect("normals");
    let b = std::fs::read(flagged.join("normals.exr")).expect("normals");
    assert!(a == b, "a directional dome file changed the normals");
}

#[test]
fn bad_dome_files_are_one_sentence_and_write_nothing() {
    let fx = fixture(true);
    let n = fx.lights.len();
    let sphere = |w: f64, d: f64, count: usize| {
        let dirs: Vec<serde_json::Value> = (0..count)
            .map(|_| serde_json::json!({"x": 0, "y": 0, "z": 1}))
            .collect();
        serde_json::json!({"lightConfiguration": "spherical", "imageWidth": w, "domeDiameter": d, "directions": dirs})
            .to_string()
    };
    for (name, text, needle) in [
        (
            "broken.dome",
            "{\"imageWidth\": 100,".to_owned(),
            "not valid JSON",
        ),
        ("count.dome", sphere(100.0, 1000.0, n - 1), "lights"),
        ("diameter.dome", sphere(100.0, 0.0, n), "domeDiameter 0"),
        ("width.dome", sphere(0.0, 1000.0, n), "imageWidth 0"),
    ] {
        let dome = fx.path(name);
        std::fs::write(&dome, text).expect("write");
        let (run, out) = process(
            &fx,
            &format!("out-{name}"),
            &[OsStr::new("--dome-geometry"), dome.as_os_str()],
        );
        assert_one_sentence_error(&run, needle);
        assert_one_sentence_error(&run, name);
        assert!(!out.exists(), "{name}: output written");
    }
}
