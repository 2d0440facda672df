//! Field cameras for real: the GenICam backend against the fake GigE
//! Vision camera of Debian's aravis-tools (`arv-fake-gv-camera-0.8`),
//! started here on the loopback interface, through the real binary.
//!
//! The fake camera draws a moving test pattern that no LED changes, so
//! every frame of its captures is rightly flagged as giving no light: the
//! tests check the camera path (settings, frames, faults, resume), not
//! photometric stereo, which the simulated bench checks.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use wedgelight_processing::capture::{FrameState, Manifest};
use wedgelight_tests::{assert_one_sentence_error, binary, ok, run_str as run, s};

const SPEC: &str = "genicam:Aravis-Fake-WL02";

/// One fake camera at a time: each listens on 127.0.0.1:3956.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

struct FakeGv(Child);

impl Drop for FakeGv {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts the fake camera with `extra` arguments; returns once Aravis lists it.
fn fake_camera(extra: &[&str]) -> FakeGv {
    let child = Command::new("arv-fake-gv-camera-0.8")
        .args(["-i", "127.0.0.1", "-s", "WL02"])
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("arv-fake-gv-camera-0.8 must be installed (Debian package aravis-tools)");
    let fake = FakeGv(child);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(10) {
        let out = run(&["devices"]);
        if String::from_utf8_lossy(&out.stdout).contains(SPEC) {
            return fake;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("the fake GigE Vision camera did not appear on 127.0.0.1");
}

/// Frames taken (in any state), from the manifest on disk.
fn taken(dir: &Path) -> usize {
    Manifest::read(dir).map_or(0, |m| {
        m.frames
            .iter()
            .filter(|f| f.state != FrameState::Pending)
            .count()
    })
}

#[test]
fn a_16_led_capture_through_the_fake_gige_vision_camera() {
    if !wedgelight_hal::genicam::fake_camera_can_run() {
        return;
    }
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let _fake = fake_camera(&[]);
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("cap");
    let devices = ok(&run(&["devices"]));
    assert!(
        devices.contains("genicam  GigE Vision")
            && devices.contains("ready (libaravis-0.8.so.0, loaded at run time)"),
        "{devices}"
    );
    let shown = ok(&run(&[
        "capture",
        "--dome",
        "mock,leds=16",
        "--camera",
        SPEC,
        "--exposure-ms",
        "8",
        "--out",
        s(&out),
        "-q",
    ]));
    assert!(shown.contains("16 frames"), "{shown}");
    let m = Manifest::read(&out).expect("manifest");
    let c = &m.camera;
    assert_eq!(
        (c.spec.as_str(), c.name.as_str(), c.width, c.height),
        (SPEC, "Aravis Fake", 512, 512)
    );
    // Its gain is in raw units only (GainRaw): left as it is, recorded as 1.
    assert_eq!(
        (c.exposure_ms_applied, c.gain, c.auto_exposure),
        (Some(8.0), 1.0, false)
    );
    assert_eq!((c.pixel_format.as_str(), c.bits), ("grey16", 16));
    let mut last_id = None;
    for f in &m.frames {
        m.verify_frame(&out, f.led).expect("checksum");
        let img = image::open(out.join(&f.file)).expect("the frame decodes");
        assert_eq!((img.width(), img.height()), (512, 512));
        assert!(matches!(img, image::DynamicImage::ImageLuma16(_)));
        // The fake's picture does not change with the LEDs.
        assert_eq!(f.state, FrameState::Dark, "LED {}", f.led);
        assert!(f.camera_frame_id > last_id, "each frame is a new exposure");
        last_id = f.camera_frame_id;
    }
}

#[test]
fn lost_packets_are_retaken_and_an_exposure_out_of_range_is_refused() {
    if !wedgelight_hal::genicam::fake_camera_can_run() {
        return;
    }
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // Two packets in a thousand lost; the fake camera does not resend, so
    // about a third of the frames arrive incomplete and are taken again.
    let _fake = fake_camera(&["-r", "2"]);
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("cap");
    let mut run_out = run(&[
        "capture",
        "--dome",
        "mock,leds=16",
        "--camera",
        SPEC,
        "--pixel-format",
        "grey8",
        "--out",
        s(&out),
    ]);
    let mut stderr = String::from_utf8_lossy(&run_out.stderr).into_owned();
    // Five losses in a row (a few percent of runs) stop the capture for a
    // resume, which is the recovery a person would use.
    for _ in 0..3 {
        if run_out.status.success() {
            break;
        }
        assert!(
            stderr.contains("no good frame") && stderr.contains("--resume"),
            "{stderr}"
        );
        run_out = run(&["capture", "--out", s(&out), "--resume"]);
        stderr.push_str(&String::from_utf8_lossy(&run_out.stderr));
    }
    ok(&run_out);
    let retakes = stderr.matches("arrived incomplete").count();
    println!("{retakes} frames retaken after lost packets");
    assert!(retakes > 0, "{stderr}");
    let m = Manifest::read(&out).expect("manifest");
    assert!(m.frames.iter().all(|f| f.state != FrameState::Pending));
    for f in &m.frames {
        let img = image::open(out.join(&f.file)).expect("decodes").to_luma8();
        assert_eq!(img.dimensions(), (512, 512));
    }
    let refused_dir = dir.path().join("refused");
    let refused = run(&[
        "capture",
        "--dome",
        "mock,leds=16",
        "--camera",
        SPEC,
        "--exposure-ms",
        "1e9",
        "--out",
        s(&refused_dir),
    ]);
    assert_one_sentence_error(&refused, "outside the camera's");
    assert!(
        !refused_dir.exists(),
        "nothing is written for a refused setting"
    );
}

#[test]
fn a_killed_fake_camera_is_disconnected_mid_capture_and_resume_alone_finishes() {
    if !wedgelight_hal::genicam::fake_camera_can_run() {
        return;
    }
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let fake = fake_camera(&[]);
    let dir = tempfile::tempdir().expect("tmp");
    let out = dir.path().join("cap");
    // 150 ms of settling per LED: the capture lasts long enough to cut.
    let child = Command::new(binary())
        .args([
            "capture",
            "--dome",
            "mock,leds=16",
            "--camera",
            SPEC,
            "--exposure-ms",
            "4",
            "--settle-ms",
            "150",
            "--out",
            s(&out),
            "-q",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let t0 = Instant::now();
    while taken(&out) < 4 && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(10));
    }
    drop(fake);
    let cut = child.wait_with_output().expect("capture ends");
    let stderr = String::from_utf8_lossy(&cut.stderr);
    assert!(
        !cut.status.success(),
        "the capture outlived its camera: {stderr}"
    );
    assert!(
        stderr.contains("stopped answering") && stderr.contains("--resume"),
        "{stderr}"
    );
    let before = taken(&out);
    println!("cut after {before} of 16 frames");
    assert!((4..16).contains(&before), "{before}");
    let _fake = fake_camera(&[]);
    let resumed = ok(&run(&["capture", "--out", s(&out), "--resume", "-q"]));
    assert!(resumed.contains(&format!("{before} kept")), "{resumed}");
    let m = Manifest::read(&out).expect("manifest");
    assert_eq!(taken(&out), 16);
    assert_eq!(
        (m.camera.exposure_ms_applied, m.camera.gain),
        (Some(4.0), 1.0)
    );
    assert_eq!(m.settle_ms, 150);
}
