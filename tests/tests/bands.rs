//! `process` in bands: a tiny `--memory-limit` forces many bands on a small
//! stack, and the outputs must equal the in-memory ones.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::ffi::OsStr;
use std::path::Path;

use wedgelight_processing::stack::SampleDepth;
use wedgelight_tests::{assert_one_sentence_error, wedgelight, Fixture};

fn os(s: &str) -> &OsStr {
    OsStr::new(s)
}

fn report(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

fn process(fx: &Fixture, out: &Path, extra: &[&OsStr]) -> std::process::Output {
    let mut args = vec![
        os("process"),
        fx.capture_lp.as_os_str(),
        os("--out"),
        out.as_os_str(),
        os("--quiet"),
    ];
    args.extend_from_slice(extra);
    wedgelight(&args)
}

fn ok(r: &std::process::Output) {
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
}

fn scratch_files(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".wedgelight-scratch-"))
        .collect()
}

#[test]
fn many_bands_give_the_in_memory_outputs_bit_for_bit() {
    // 16-bit, so the saturation level comes from the whole stack.
    let fx = Fixture::new(96, 70, 30, SampleDepth::U16);
    let whole = fx.path("whole");
    let banded = fx.path("banded");
    let fits = [os("--ptm"), os("--rti"), os("--depth")];
    ok(&process(&fx, &whole, &fits));
    let mut extra = fits.to_vec();
    extra.extend([os("--memory-limit"), os("2M")]);
    ok(&process(&fx, &banded, &extra));
    let (a, b) = (report(&whole), report(&banded));
    assert_eq!(a["memory"]["layout"], "in-memory");
    assert_eq!(b["memory"]["layout"], "banded");
    let bands = b["memory"]["bands"].as_u64().unwrap();
    assert!(bands >= 8, "{}", b["memory"]);
    assert_eq!(
        b["memory"]["scratch_bytes"].as_u64().unwrap(),
        96 * 70 * 3 * 2 * 30
    );
    // Without a fall-off field every output is the same file, byte for byte
    // (the EXR and PNG writers are deterministic).
    for f in [
        "normals.exr",
        "normals.png",
        "albedo.exr",
        "albedo.png",
        "mask.png",
        "tablet.ptm",
        "tablet.rti",
        "normals_ptm.exr",
        "depth.exr",
    ] {
        let x = std::fs::read(whole.join(f)).unwrap();
        let y = std::fs::read(banded.join(f)).unwrap();
        assert!(x == y, "{f} differs between in-memory and {bands} bands");
    }
    assert_eq!(
        a["pixels"], b["pixels"],
        "the statistics are of the whole image"
    );
    assert!(
        scratch_files(&banded).is_empty(),
        "the band store is removed"
    );
}

#[test]
fn bands_with_a_falloff_field_match_to_float_rounding() {
    let fx = Fixture::new(80, 64, 24, SampleDepth::U8);
    let whole = fx.path("whole");
    let banded = fx.path("banded");
    let white_dir = fx.path("white");
    let white = [os("--white"), white_dir.as_os_str()];
    ok(&process(&fx, &whole, &white));
    let mut extra = white.to_vec();
    extra.extend([os("--memory-limit"), os("550K")]);
    ok(&process(&fx, &banded, &extra));
    assert!(report(&banded)["memory"]["bands"].as_u64().unwrap() >= 4);
    assert!(report(&whole)["calibration"]["falloff"].as_bool().unwrap());
    let (_, _, a) = wedgelight_processing::maps::read_exr_rgb(&whole.join("normals.exr")).unwrap();
    let (_, _, b) = wedgelight_processing::maps::read_exr_rgb(&banded.join("normals.exr")).unwrap();
    let mut worst = 0.0f64;
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x[0].is_nan(), y[0].is_nan());
        if x[0].is_finite() {
            let d: f64 = (0..3)
                .map(|c| f64::from(x[c] * y[c]))
                .sum::<f64>()
                .clamp(-1.0, 1.0);
            worst = worst.max(d.acos().to_degrees());
        }
    }
    // The band's fall-off polynomial is the whole image's re-expanded: the
    // same field to float rounding, so the robust solver may only move a
    // pixel by rounding (or, rarely, keep one light more or less).
    assert!(worst < 0.05, "worst difference {worst} deg");
    let e = fx.error_deg(&banded);
    assert!((e - fx.error_deg(&whole)).abs() < 1e-3, "{e}");
}

#[test]
fn a_budget_too_small_for_one_band_says_what_to_change_and_keeps_the_old_result() {
    let fx = Fixture::new(64, 48, 20, SampleDepth::U8);
    let out = fx.path("out");
    ok(&process(&fx, &out, &[]));
    let before = std::fs::read(out.join("report.json")).unwrap();
    let r = process(&fx, &out, &[os("--memory-limit"), os("10K")]);
    assert_one_sentence_error(&r, "raise --memory-limit to at least");
    assert_eq!(std::fs::read(out.join("report.json")).unwrap(), before);
}

#[test]
fn an_unwritable_scratch_folder_says_what_to_change_and_keeps_the_old_result() {
    let fx = Fixture::new(64, 48, 20, SampleDepth::U8);
    let out = fx.path("out");
    ok(&process(&fx, &out, &[]));
    let before = std::fs::read(out.join("normals.exr")).unwrap();
    // A file where the folder should be: fails for root too.
    let not_a_dir = fx.path("not-a-folder");
    std::fs::write(&not_a_dir, b"x").unwrap();
    let r = process(
        &fx,
        &out,
        &[
            os("--memory-limit"),
            os("400K"),
            os("--scratch-dir"),
            not_a_dir.as_os_str(),
        ],
    );
    assert_one_sentence_error(&r, "--scratch-dir");
    assert_eq!(std::fs::read(out.join("normals.exr")).unwrap(), before);
    assert!(scratch_files(&out).is_empty());
}

#[test]
fn the_scratch_of_a_killed_run_is_removed_by_the_next_run() {
    let fx = Fixture::new(64, 48, 20, SampleDepth::U8);
    let out = fx.path("out");
    std::fs::create_dir_all(&out).unwrap();
    // As a SIGKILLed run leaves it: a PID that no longer runs.
    let stale = out.join(".wedgelight-scratch-4000000000-0.bands");
    std::fs::write(&stale, vec![0u8; 4096]).unwrap();
    ok(&process(&fx, &out, &[]));
    assert!(!stale.exists());
    assert!(scratch_files(&out).is_empty());
}
