//! The default build needs only Rust and a C compiler: Aravis, libgphoto2
//! and libusb are opened at run time, serial ports are listed from sysfs,
//! and only the field build's `uvc` feature (nokhwa's V4L2 bindings, made by
//! bindgen) needs a system package, libclang. `.ci/run` runs the whole test
//! suite with pkg-config pointed at an empty folder, so that a default
//! build which needed a `-dev` package would fail there; these tests check
//! the dependency graph that makes it so, and that the backends left out by
//! `--no-default-features` say so.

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
const SYSTEM_BOUND: [&str; 8] = [
    "clang-sys",
    "bindgen",
    "nokhwa",
    "libudev-sys",
    "libusb1-sys",
    "aravis-sys",
    "libgphoto2_sys",
    "gphoto2",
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
fn the_default_build_links_no_system_library_and_uvc_is_the_one_that_does() {
    for features in [&[][..], &["--no-default-features"][..]] {
        let lean = tree(features);
        for c in SYSTEM_BOUND {
            assert!(
                !lean.lines().any(|l| l.starts_with(&format!("{c} "))),
                "{c} is in the build with {features:?}"
            );
        }
    }
    // The runtime-loaded backends use libloading, and the field feature
    // brings bindgen's libclang, so that the test above means something.
    assert!(tree(&[]).lines().any(|l| l.starts_with("libloading ")));
    let field = tree(&["--features", "uvc"]);
    assert!(
        field.lines().any(|l| l.starts_with("clang-sys ")),
        "feature uvc does not bring clang-sys"
    );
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
