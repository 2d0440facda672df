//! Linear light from camera files: frames saved as cameras save them (sRGB,
//! 8-bit JPEG) are linearised before calibration and solving.

use std::ffi::OsStr;

use wedgelight::commands::demo::FrameFormat;
use wedgelight_processing::sim::CaptureOptions;
use wedgelight_processing::stack::SampleDepth;
use wedgelight_tests::{assert_one_sentence_error, wedgelight, Fixture};

/// Realistic frames (cast shadows, noise, vignetting) of matte clay from
/// distant lights. The sheen is left out: it costs the solver about 0.13
/// deg whatever the encoding, and the bars here are about the encoding.
fn options(depth: SampleDepth) -> CaptureOptions {
    let mut o = CaptureOptions::realistic(depth);
    o.near_lights = None;
    o.specular = None;
    o
}

fn process(fx: &Fixture, out: &str, extra: &[&str]) -> serde_json::Value {
    let out = fx.process_white_ok(out, extra);
    let text = std::fs::read_to_string(out.join("report.json")).expect("report.json");
    serde_json::from_str(&text).expect("report JSON")
}

#[test]
fn camera_jpegs_are_linearised_and_as_accurate_as_linear_frames() {
    let (w, h, n) = (160, 120, 64);
    let jpeg = Fixture::build(
        w,
        h,
        n,
        &options(SampleDepth::U16),
        FrameFormat::CameraJpeg { quality: 95 },
    );
    let report = process(&jpeg, "auto", &[]);
    let err_auto = jpeg.error_deg(&jpeg.path("auto"));
    let t = &report["input_transfer"];
    assert_eq!(t["frames"]["request"], "auto");
    assert_eq!(t["frames"]["used"]["srgb"], n);
    assert_eq!(t["white_sheet"]["used"]["srgb"], n);
    assert_eq!(t["frames"]["linearised"], true);
    assert_eq!(report["bit_depth"], 8);
    // The same files taken as linear: what every tool that ignores the
    // transfer computes.
    process(&jpeg, "linear", &["--input-transfer", "linear"]);
    let err_linear = jpeg.error_deg(&jpeg.path("linear"));
    eprintln!("sRGB JPEG q95: {err_auto:.3} deg linearised, {err_linear:.3} deg taken as linear");
    assert!(err_auto <= 0.4, "mean error {err_auto:.3} deg");
    assert!(err_linear > 4.0 * err_auto, "{err_linear} vs {err_auto}");

    // The control: linear 16-bit PNG frames carry gAMA 1.0 and stay linear.
    let png = Fixture::build(
        w,
        h,
        n,
        &options(SampleDepth::U16),
        FrameFormat::Png { fast: true },
    );
    let report = process(&png, "png", &[]);
    let err_png = png.error_deg(&png.path("png"));
    eprintln!("linear 16-bit PNG: {err_png:.3} deg");
    assert_eq!(report["input_transfer"]["frames"]["used"]["linear"], n);
    assert_eq!(report["input_transfer"]["frames"]["linearised"], false);
    assert!(err_png <= 0.1, "mean error {err_png:.3} deg");
}

#[test]
fn the_ptm_of_camera_jpegs_is_fitted_on_their_own_codes() {
    let jpeg = Fixture::build(
        48,
        40,
        16,
        &options(SampleDepth::U16),
        FrameFormat::CameraJpeg { quality: 95 },
    );
    process(&jpeg, "a", &["--ptm"]);
    process(&jpeg, "b", &["--ptm", "--input-transfer", "linear"]);
    // Display-referred fits: the same PTM whether or not the solver's
    // samples were linearised.
    let a = std::fs::read(jpeg.path("a").join("tablet.ptm")).expect("ptm");
    let b = std::fs::read(jpeg.path("b").join("tablet.ptm")).expect("ptm");
    assert_eq!(a.len(), b.len());
    assert!(a == b, "the PTMs differ");
}

#[test]
fn an_unknown_input_transfer_is_one_sentence_and_writes_nothing() {
    let fx = Fixture::new(24, 20, 6, SampleDepth::U8);
    let out = fx.path("out");
    let run = wedgelight(&[
        OsStr::new("process"),
        fx.capture_lp.as_os_str(),
        OsStr::new("--out"),
        out.as_os_str(),
        OsStr::new("--input-transfer"),
        OsStr::new("rec709"),
    ]);
    assert_one_sentence_error(&run, "--input-transfer");
    assert!(!out.exists());
}
