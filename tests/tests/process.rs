//! `wedgelight process` and `wedgelight demo` as a user runs them.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::ffi::OsStr;

use wedgelight_processing::stack::SampleDepth;
use wedgelight_tests::{wedgelight, Fixture};

fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

fn report(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

#[test]
fn process_with_white_sheet_writes_every_output() {
    let fx = Fixture::new(96, 72, 40, SampleDepth::U8);
    let out = fx.path("out");
    let r = wedgelight(&[
        os("process"),
        fx.path("capture").as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--white"),
        fx.path("white").as_os_str(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    for f in [
        "normals.exr",
        "normals.png",
        "albedo.exr",
        "albedo.png",
        "mask.png",
        "report.json",
        "calibration.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // No temporaries left behind.
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    let rep = report(&out);
    assert_eq!(rep["lights"], 40);
    assert_eq!(rep["solver"], "ps-robust");
    assert!(rep["timings"]["solve_s"].as_f64().unwrap() >= 0.0);
    assert!(rep["solve_s"].as_f64().is_some());
    assert!(rep["pixels"]["inliers_mean"].as_f64().unwrap() > 3.0);
    assert_eq!(rep["calibration"]["method"], "white-sheet");

    let png = image::open(out.join("normals.png")).unwrap();
    assert!(
        matches!(png, image::DynamicImage::ImageRgb16(_)),
        "normals.png must be 16-bit RGB"
    );
    let e = fx.error_deg(&out);
    assert!(e < 1.0, "mean error {e} deg");

    // The saved calibration can be reused and gives the same normals.
    let again = fx.path("again");
    let r = wedgelight(&[
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        again.as_os_str(),
        os("--calibration"),
        out.join("calibration.json").as_os_str(),
        os("--quiet"),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let (_, _, a) = wedgelight_processing::maps::read_exr_rgb(&out.join("normals.exr")).unwrap();
    let (_, _, b) = wedgelight_processing::maps::read_exr_rgb(&again.join("normals.exr")).unwrap();
    for (x, y) in a.iter().zip(&b) {
        for c in 0..3 {
            assert!((x[c] - y[c]).abs() < 1e-6 || (x[c].is_nan() && y[c].is_nan()));
        }
    }
}

#[test]
fn light_intensities_and_l2_solver() {
    let fx = Fixture::new(80, 60, 32, SampleDepth::U16);
    let li = fx.path("li.txt");
    let rgb: Vec<[f32; 3]> = fx.lights.iter().map(|l| l.rgb).collect();
    let text = wedgelight_processing::calibration::intensities_text(&rgb);
    std::fs::write(&li, text).unwrap();
    for solver in ["ps-l2", "ps-robust"] {
        let out = fx.path(solver);
        let r = wedgelight(&[
            os("process"),
            fx.capture_lp.as_os_str(),
            os("--out"),
            out.as_os_str(),
            os("--light-intensities"),
            li.as_os_str(),
            os("--solver"),
            os(solver),
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        assert_eq!(report(&out)["solver"], solver);
        assert_eq!(report(&out)["bit_depth"], 16);
    }
    // The robust solver beats least squares on the shadowed, glossy tablet.
    assert!(fx.error_deg(&fx.path("ps-robust")) < fx.error_deg(&fx.path("ps-l2")));
    // --precise runs and is no worse.
    let precise = fx.path("precise");
    let r = wedgelight(&[
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        precise.as_os_str(),
        os("--light-intensities"),
        li.as_os_str(),
        os("--precise"),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(fx.error_deg(&precise) <= fx.error_deg(&fx.path("ps-robust")) + 0.01);
}

#[test]
fn mask_limits_the_work() {
    let fx = Fixture::new(64, 48, 24, SampleDepth::U8);
    let mask = fx.path("mask.png");
    image::GrayImage::from_fn(64, 48, |x, _| image::Luma([if x < 32 { 255 } else { 0 }]))
        .save(&mask)
        .unwrap();
    let out = fx.path("out");
    let r = wedgelight(&[
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--mask"),
        mask.as_os_str(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let rep = report(&out);
    assert_eq!(rep["pixels"]["masked_out"], 32 * 48);
    let written = image::open(out.join("mask.png")).unwrap().to_luma8();
    assert_eq!(written.get_pixel(40, 10).0[0], 0);
    assert_eq!(written.get_pixel(10, 10).0[0], 255);
    let (_, _, n) = wedgelight_processing::maps::read_exr_rgb(&out.join("normals.exr")).unwrap();
    assert!(
        n[10 * 64 + 40][0].is_nan(),
        "outside the mask is undefined (NaN)"
    );
}

#[test]
fn demo_runs_headless_and_reports_accuracy() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let r = wedgelight(&[
        os("demo"),
        os("--out"),
        out.as_os_str(),
        os("--size"),
        os("96x72"),
        os("--lights"),
        os("48"),
    ]);
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(
        stdout.contains("normals.exr") && stdout.contains("accuracy"),
        "{stdout}"
    );
    let acc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("accuracy.json")).unwrap()).unwrap();
    let robust = acc["robust"]["mean_deg"].as_f64().unwrap();
    let l2 = acc["least_squares"]["mean_deg"].as_f64().unwrap();
    assert!(robust < 1.0 && robust < l2, "robust {robust}, l2 {l2}");
    // The demo went through the HAL: a white-sheet capture, its calibration, a capture folder.
    assert!(out.join("calibration.json").is_file());
    assert!(out.join("capture/manifest.json").is_file());
    assert!(out.join("white/manifest.json").is_file());
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results/report.json")).unwrap())
            .unwrap();
    assert_eq!(report["lights"], 48);
    assert_eq!(report["calibration"]["method"], "white-sheet");
}
