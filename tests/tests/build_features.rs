//! The hardware backends are cargo features: a build without them needs
//! none of their system libraries (libclang, libudev, libusb, Aravis,
//! libgphoto2), and the hal and the app compile that way. (That the lean
//! binary runs the simulated bench was checked by hand: `cargo build
//! --release -p wedgelight --no-default-features`, then `wedgelight demo`.)

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_path_buf()
}

fn cargo(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO"))
        .args(args)
        .current_dir(workspace())
        .output()
        .expect("cargo runs");
    assert!(
        out.status.success(),
        "cargo {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The crates that bind a system library or need one to build.
const SYSTEM_BOUND: [&str; 7] = [
    "clang-sys",
    "nokhwa",
    "libudev-sys",
    "libusb1-sys",
    "aravis-sys",
    "libgphoto2_sys",
    "serialport",
];

fn tree(features: &[&str]) -> String {
    let mut args = vec![
        "tree",
        "-p",
        "wedgelight",
        "-e",
        "normal,build",
        "--locked",
        "--prefix",
        "none",
    ];
    args.extend_from_slice(features);
    cargo(&args)
}

#[test]
fn without_default_features_no_system_library_is_needed() {
    let lean = tree(&["--no-default-features"]);
    for c in SYSTEM_BOUND {
        assert!(
            !lean.lines().any(|l| l.starts_with(&format!("{c} "))),
            "{c} is in the build without default features"
        );
    }
    // And each feature brings its own, so that the test above means something.
    for (feature, brings) in [
        ("uvc", "clang-sys"),
        ("genicam", "aravis-sys"),
        ("gphoto2", "libgphoto2_sys"),
        ("usb", "libusb1-sys"),
        ("serial", "libudev-sys"),
    ] {
        let one = tree(&["--no-default-features", "--features", feature]);
        assert!(
            one.lines().any(|l| l.starts_with(&format!("{brings} "))),
            "feature {feature} does not bring {brings}"
        );
    }
}

/// A folder removed when dropped.
struct Removed(PathBuf);

impl Drop for Removed {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn the_hal_without_backends_builds_and_says_which_were_left_out() {
    // Its own target folder: the feature set differs from the workspace
    // build's. Removed afterwards, pass or fail: it holds a second build of
    // every dependency, and CI's disk is small.
    let target = Removed(workspace().join("target").join("hal-no-default-features"));
    let target = target.0.to_str().expect("utf-8 path");
    // Its unit tests include the specs of every backend, each of which
    // must then open to "made without the ... backend".
    let shown = cargo(&[
        "test",
        "-p",
        "wedgelight-hal",
        "--no-default-features",
        "--lib",
        "--locked",
        "--target-dir",
        target,
        "--",
        "spec::",
    ]);
    assert!(
        shown.contains("backends_left_out_say_so_in_one_sentence ... ok"),
        "{shown}"
    );
    // The conformance tests compile without the emulator and the fake
    // camera, and the app, its kiosk and its tests without any backend.
    cargo(&[
        "check",
        "-p",
        "wedgelight-hal",
        "-p",
        "wedgelight",
        "--no-default-features",
        "--all-targets",
        "--locked",
        "--target-dir",
        target,
    ]);
}
