//! The tethered-DSLR backend against libgphoto2's virtual USB camera
//! (`scripts/gphoto2-vcamera.sh` builds it; `.ci/run` does so before the
//! tests). The virtual camera is a Nikon PTP emulation that offers shutter
//! speeds, apertures and a RAM capture target, but no ISO, and whose every
//! capture is a copy of a JPEG we put in its folder. Without it built, the
//! test says so and passes, unless `WEDGELIGHT_REQUIRE_VCAMERA=1`.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use wedgelight_processing::capture::Manifest;
use wedgelight_tests::{binary, ok};

fn vcamera() -> Option<PathBuf> {
    let dir = std::env::var_os("WEDGELIGHT_VCAMERA").map_or_else(
        || Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/gphoto2-vcamera"),
        PathBuf::from,
    );
    if dir.join("iolibs/vusb.so").is_file() {
        return Some(dir);
    }
    assert!(
        std::env::var("WEDGELIGHT_REQUIRE_VCAMERA").map_or(true, |v| v != "1"),
        "the virtual camera is not built in {}: run scripts/gphoto2-vcamera.sh",
        dir.display()
    );
    println!(
        "skipped: no virtual camera in {} (scripts/gphoto2-vcamera.sh builds it)",
        dir.display()
    );
    None
}

/// The binary with libgphoto2 seeing only the virtual USB port, run in an
/// empty folder (the emulation reads a file named `001,001` there, if any).
fn run(vcam: &Path, cwd: &Path, args: &[&str]) -> Output {
    let os: Vec<&OsStr> = args.iter().map(OsStr::new).collect();
    Command::new(binary())
        .args(os)
        .current_dir(cwd)
        .env("IOLIBS", vcam.join("iolibs"))
        .output()
        .expect("wedgelight runs")
}

fn srgb_to_linear(c: u8) -> f64 {
    let v = f64::from(c) / 255.0;
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

#[test]
fn a_16_led_capture_through_the_virtual_dslr() {
    let Some(vcam) = vcamera() else { return };
    // What the camera will "take": a JPEG of ours, so the frames can be checked.
    let folder = vcam.join("vcamera/DCIM/100WEDGE");
    let _ = std::fs::remove_dir_all(&folder);
    std::fs::create_dir_all(&folder).expect("camera folder");
    let shot = image::RgbImage::from_fn(96, 64, |x, y| {
        image::Rgb([(x * 2) as u8, (y * 3) as u8, 128])
    });
    shot.save(folder.join("IMG_0001.JPG")).expect("jpeg");
    let codes = image::open(folder.join("IMG_0001.JPG"))
        .expect("reads")
        .to_rgb8();

    let dir = tempfile::tempdir().expect("tmp");
    let cwd = dir.path().join("cwd");
    std::fs::create_dir(&cwd).expect("cwd");
    let devices = ok(&run(&vcam, &cwd, &["devices"]));
    assert!(devices.contains("gphoto2:Nikon DSC D750"), "{devices}");

    let out = dir.path().join("cap");
    let o = out.to_str().expect("utf-8");
    ok(&run(
        &vcam,
        &cwd,
        &[
            "capture",
            "--dome",
            "mock,leds=16",
            "--camera",
            "gphoto2:first",
            "--exposure-ms",
            "9",
            "--f-number",
            "7.5",
            "--out",
            o,
            "-q",
        ],
    ));
    let m = Manifest::read(&out).expect("manifest");
    let c = &m.camera;
    assert_eq!(
        (c.name.as_str(), c.width, c.height),
        ("Nikon DSC D750", 96, 64)
    );
    // The nearest choices the camera lists: 0.0100s and f/7.1.
    assert_eq!((c.exposure_ms_applied, c.f_number), (Some(10.0), Some(7.1)));
    assert_eq!(
        (c.pixel_format.as_str(), c.bits, c.gain),
        ("rgb16", 16, 1.0)
    );
    for f in &m.frames {
        m.verify_frame(&out, f.led).expect("checksum");
        let frame = image::open(out.join(&f.file)).expect("decodes").to_rgb16();
        assert_eq!(frame.dimensions(), (96, 64));
        // Linear light: the JPEG's sRGB codes through the sRGB curve.
        for (p, q) in frame.pixels().zip(codes.pixels()).step_by(97) {
            for k in 0..3 {
                let want = srgb_to_linear(q[k]) * 65535.0;
                assert!(
                    (f64::from(p[k]) - want).abs() <= 1.0 + want * 0.01,
                    "{p:?} vs {q:?}"
                );
            }
        }
    }

    // The camera has no ISO, and lists shutter speeds of 0.1 ms to 1 s.
    for (flags, needle) in [
        (vec!["--gain", "2"], "no ISO setting"),
        (vec!["--exposure-ms", "5000"], "outside the camera's"),
    ] {
        let refused = dir.path().join("refused");
        let mut args = vec![
            "capture",
            "--dome",
            "mock,leds=16",
            "--camera",
            "gphoto2:first",
        ];
        args.extend(flags);
        args.extend(["--out", refused.to_str().expect("utf-8")]);
        let out = run(&vcam, &cwd, &args);
        // libgphoto2's virtual port prints a harmless perror line first.
        let stderr = String::from_utf8_lossy(&out.stderr);
        let ours: Vec<&str> = stderr
            .lines()
            .filter(|l| l.starts_with("wedgelight: "))
            .collect();
        assert!(!out.status.success() && ours.len() == 1, "{stderr}");
        assert!(
            ours[0].contains(needle) && ours[0].ends_with('.'),
            "{stderr}"
        );
        assert!(!refused.exists());
    }
}
