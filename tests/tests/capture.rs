//! End to end on simulated hardware: calibration, a 256-LED capture,
//! processing of the capture folder against the virtual tablet's ground
//! truth, and every fault the HAL issue names.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use wedgelight_core::capture::bench::TabletScene;
use wedgelight_processing::capture::{FrameState, Manifest};
use wedgelight_processing::ps::angular_error_deg;
use wedgelight_tests::{assert_one_sentence_error, binary, ok, run_str as run, s, Emulator};

/// Every ok frame verifies against its checksum; returns the LED → sha256 map.
fn verified_frames(dir: &Path) -> Vec<(usize, FrameState, Option<String>)> {
    let m = Manifest::read(dir).expect("manifest");
    for f in &m.frames {
        if f.state == FrameState::Ok {
            m.verify_frame(dir, f.led).expect("frame verifies");
        }
    }
    m.frames
        .iter()
        .map(|f| (f.led, f.state, f.sha256.clone()))
        .collect()
}

fn mean_error(out: &Path, width: u32, height: u32) -> f64 {
    let scene = TabletScene::new(width, height, &wedgelight_hal::geodesic::default_dome());
    let (_, _, n) =
        wedgelight_processing::maps::read_exr_rgb(&out.join("normals.exr")).expect("normals");
    angular_error_deg(&n, &scene.tablet.normals, Some(&scene.tablet.tablet_mask)).0
}

#[test]
fn calibrate_capture_process_meets_the_accuracy_bars() {
    let dir = tempfile::tempdir().expect("tmp");
    let cal = dir.path().join("cal.json");
    let cap = dir.path().join("cap");
    ok(&run(&[
        "calibrate",
        "--dome",
        "mock",
        "--camera",
        "mock:320x240",
        "--out",
        s(&cal),
        "-q",
    ]));
    let text = std::fs::read_to_string(&cal).expect("calibration");
    assert!(text.contains("\"method\": \"white-sheet\""), "{text}");
    ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:320x240",
        "--calibration",
        s(&cal),
        "--exposure-ms",
        "0",
        "--out",
        s(&cap),
        "-q",
        "--set",
        "museum-number=BM 92668",
    ]));
    let m = Manifest::read(&cap).expect("manifest");
    assert_eq!(m.frames.len(), 256);
    assert!(m.frames.iter().all(|f| f.state == FrameState::Ok));
    assert_eq!(
        m.metadata.get("museum-number").map(String::as_str),
        Some("BM 92668")
    );
    assert!(m.calibration.is_some());
    // Peer tools read the folder through its .lp.
    let lp = wedgelight_processing::lp::LightFile::read(&cap.join("capture.lp")).expect("lp");
    assert_eq!(lp.entries.len(), 256);

    let robust = dir.path().join("robust");
    let l2 = dir.path().join("l2");
    ok(&run(&["process", s(&cap), "--out", s(&robust), "-q"]));
    ok(&run(&[
        "process",
        s(&cap),
        "--out",
        s(&l2),
        "--solver",
        "ps-l2",
        "-q",
    ]));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(robust.join("report.json")).expect("report"))
            .expect("json");
    assert_eq!(report["lights"], 256);
    assert_eq!(
        report["calibration"]["method"], "white-sheet",
        "the folder's calibration is used"
    );
    // The simulated dome and camera record where the LEDs are: near lights, no flag.
    assert_eq!(report["lights_model"]["model"], "near");
    assert_eq!(
        report["lights_model"]["source"],
        "the capture manifest's dome geometry"
    );
    let (e_robust, e_l2) = (mean_error(&robust, 320, 240), mean_error(&l2, 320, 240));
    println!("256-LED simulated capture, 320x240, 12-bit: ps-robust {e_robust:.3} deg, ps-l2 {e_l2:.3} deg");
    assert!(e_robust < 0.5, "{e_robust}");
    assert!(e_robust <= e_l2 / 3.0, "robust {e_robust} vs l2 {e_l2}");
}

#[test]
fn camera_lost_at_frame_100_resumes_to_the_uninterrupted_result() {
    let dir = tempfile::tempdir().expect("tmp");
    let whole = dir.path().join("whole");
    let cut = dir.path().join("cut");
    ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:96x72",
        "--out",
        s(&whole),
        "-q",
    ]));
    // Camera frame 0 is the dark reference; LED frames follow, so 101 frames = 100 LEDs.
    let out = run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:96x72,disconnect-after=101",
        "--out",
        s(&cut),
        "-q",
    ]);
    assert_one_sentence_error(&out, "unplugged");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("100 of 256 frames are saved"), "{stderr}");
    assert!(stderr.contains("--resume"), "{stderr}");
    let partial = verified_frames(&cut);
    assert_eq!(
        partial.iter().filter(|f| f.1 == FrameState::Ok).count(),
        100
    );
    let out = run(&["process", s(&cut), "--out", s(&dir.path().join("r")), "-q"]);
    assert_one_sentence_error(&out, "incomplete");
    // Without --resume the folder is refused, not overwritten.
    let out = run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:96x72",
        "--out",
        s(&cut),
        "-q",
    ]);
    assert_one_sentence_error(&out, "--resume");
    let stdout = ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:96x72",
        "--out",
        s(&cut),
        "--resume",
        "-q",
    ]));
    assert!(stdout.contains("156 taken now, 100 kept"), "{stdout}");
    assert_eq!(
        verified_frames(&cut),
        verified_frames(&whole),
        "resumed = uninterrupted, frame for frame"
    );
}

#[test]
fn sigkill_at_a_random_frame_resumes_to_the_uninterrupted_result() {
    let dir = tempfile::tempdir().expect("tmp");
    let whole = dir.path().join("whole");
    let cut = dir.path().join("cut");
    ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:96x72",
        "--out",
        s(&whole),
        "-q",
    ]));
    // A pseudo-random frame, different on every run.
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    let target = 10 + (nanos as usize % 230);
    // `realtime` makes each frame take its 5 ms exposure, so the kill lands
    // mid-capture. Exposure and gain are not the defaults: `--resume` alone
    // must take them from the manifest.
    let mut child = Command::new(binary())
        .args([
            "capture",
            "--dome",
            "mock",
            "--camera",
            "mock:96x72,realtime",
            "--exposure-ms",
            "5",
            "--gain",
            "2",
            "--out",
            s(&cut),
            "-q",
        ])
        .spawn()
        .expect("spawn");
    let t0 = Instant::now();
    loop {
        let done = Manifest::read(&cut).map_or(0, |m| m.counts().0);
        if done >= target || t0.elapsed() > Duration::from_secs(60) {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().expect("SIGKILL");
    let _ = child.wait();
    let partial = verified_frames(&cut);
    let done = partial.iter().filter(|f| f.1 == FrameState::Ok).count();
    println!("killed after {done} frames (aimed at {target})");
    assert!(done < 256, "the kill came too late to test anything");
    // A setting that disagrees with the manifest is named, with both values
    // and the fix, and nothing is lost.
    let refused = run(&[
        "capture",
        "--out",
        s(&cut),
        "--resume",
        "--exposure-ms",
        "7",
    ]);
    assert_one_sentence_error(&refused, "--exposure-ms 7 differs from the 5");
    let why = String::from_utf8_lossy(&refused.stderr).into_owned();
    assert!(why.contains("leave --exposure-ms out"), "{why}");
    assert_eq!(verified_frames(&cut), partial);
    let stdout = ok(&run(&["capture", "--out", s(&cut), "--resume", "-q"]));
    assert!(stdout.contains(&format!("{done} kept")), "{stdout}");
    // Compare with an uninterrupted capture at the same 5 ms and gain 2.
    let whole5 = dir.path().join("whole5");
    ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:96x72",
        "--exposure-ms",
        "5",
        "--gain",
        "2",
        "--out",
        s(&whole5),
        "-q",
    ]));
    assert_eq!(verified_frames(&cut), verified_frames(&whole5));
    let camera = Manifest::read(&cut).expect("manifest").camera;
    assert_eq!(
        (
            camera.spec.as_str(),
            camera.exposure_ms_applied,
            camera.gain
        ),
        ("mock:96x72,realtime", Some(5.0), 2.0)
    );
    let leftovers: Vec<String> = std::fs::read_dir(&cut)
        .expect("ls")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    let _ = whole;
}

#[test]
fn a_dead_led_is_flagged_and_processing_goes_on_without_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let cap = dir.path().join("cap");
    let stdout = ok(&run(&[
        "capture",
        "--dome",
        "mock,dead=17",
        "--camera",
        "mock:96x72",
        "--out",
        s(&cap),
        "-q",
    ]));
    assert!(
        stdout.contains("gave no light (left out): [17]"),
        "{stdout}"
    );
    let m = Manifest::read(&cap).expect("manifest");
    assert_eq!(m.frames[17].state, FrameState::Dark);
    assert!(m
        .frames
        .iter()
        .filter(|f| f.led != 17)
        .all(|f| f.state == FrameState::Ok));
    let res = dir.path().join("res");
    ok(&run(&["process", s(&cap), "--out", s(&res), "-q"]));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(res.join("report.json")).expect("report"))
            .expect("json");
    assert_eq!(report["lights"], 255);
    assert_eq!(report["excluded_leds"][0]["led"], 17);
    let lp = wedgelight_processing::lp::LightFile::read(&cap.join("capture.lp")).expect("lp");
    assert_eq!(lp.entries.len(), 255);
}

#[test]
fn a_faulty_led_reported_by_the_dome_is_skipped() {
    let dir = tempfile::tempdir().expect("tmp");
    let cap = dir.path().join("cap");
    let stdout = ok(&run(&[
        "capture",
        "--dome",
        "mock,faulty=3+200",
        "--camera",
        "mock:48x36",
        "--out",
        s(&cap),
        "-q",
    ]));
    assert!(stdout.contains("faulty (left out): [3, 200]"), "{stdout}");
}

#[test]
fn a_corrupt_frame_is_taken_again() {
    let dir = tempfile::tempdir().expect("tmp");
    let cap = dir.path().join("cap");
    let whole = dir.path().join("whole");
    ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:48x36,corrupt=5+6",
        "--out",
        s(&cap),
        "-q",
    ]));
    ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:48x36",
        "--out",
        s(&whole),
        "-q",
    ]));
    assert_eq!(verified_frames(&cap), verified_frames(&whole));
}

#[test]
fn frames_lost_in_transfer_are_taken_again_and_too_many_stop_for_resume() {
    let dir = tempfile::tempdir().expect("tmp");
    let whole = dir.path().join("whole");
    ok(&run(&[
        "capture",
        "--dome",
        "mock,leds=16",
        "--camera",
        "mock:48x36",
        "--out",
        s(&whole),
        "-q",
    ]));
    // Frame 0 is the dark frame; 5, 9 and 10 fall on LEDs (10 on a retake).
    let cap = dir.path().join("cap");
    let out = run(&[
        "capture",
        "--dome",
        "mock,leds=16",
        "--camera",
        "mock:48x36,lose=0+5+9+10",
        "--out",
        s(&cap),
    ]);
    ok(&out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.matches("arrived incomplete").count(), 4, "{stderr}");
    assert!(
        stderr.contains("taking the frame of the dark frame again"),
        "{stderr}"
    );
    assert_eq!(verified_frames(&cap), verified_frames(&whole));
    // Five losses in a row exhaust the tries: the capture stops, saying what
    // to do, and a resume with nothing else finishes it.
    let cut = dir.path().join("cut");
    let out = run(&[
        "capture",
        "--dome",
        "mock,leds=16",
        "--camera",
        "mock:48x36,lose=4+5+6+7+8",
        "--out",
        s(&cut),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("no good frame of LED 3 in 5 tries") && stderr.contains("--resume"),
        "{stderr}"
    );
    assert!(stderr.contains("3 of 16 frames are saved"), "{stderr}");
    // The spec's faults would strike again: the same camera, without them.
    ok(&run(&[
        "capture",
        "--out",
        s(&cut),
        "--resume",
        "--camera",
        "mock:48x36",
        "-q",
    ]));
    let resumed = Manifest::read(&cut).expect("manifest");
    assert_eq!(
        resumed.camera.spec, "mock:48x36",
        "the manifest names the camera in use now"
    );
    let frames = |d: &Path| {
        verified_frames(d)
            .into_iter()
            .map(|f| (f.0, f.1))
            .collect::<Vec<_>>()
    };
    assert_eq!(frames(&cut), frames(&whole));
}

#[test]
fn a_silent_mock_dome_fails_with_a_timeout_and_keeps_its_frames() {
    let dir = tempfile::tempdir().expect("tmp");
    let cap = dir.path().join("cap");
    let t0 = Instant::now();
    let out = run(&[
        "capture",
        "--dome",
        "mock,silent-after=40",
        "--camera",
        "mock:48x36",
        "--out",
        s(&cap),
        "-q",
    ]);
    assert_one_sentence_error(&out, "did not answer");
    assert!(t0.elapsed() < Duration::from_secs(10));
    assert!(
        verified_frames(&cap)
            .iter()
            .filter(|f| f.1 == FrameState::Ok)
            .count()
            > 10
    );
}

#[test]
fn full_capture_through_the_emulator_on_a_pty() {
    let dir = tempfile::tempdir().expect("tmp");
    let log = dir.path().join("dome.log");
    let emu = Emulator::start(&["--log", s(&log)]);
    let cap = dir.path().join("cap");
    ok(&run(&[
        "capture",
        "--dome",
        &emu.spec(),
        "--camera",
        "mock:48x36",
        "--settle-ms",
        "0",
        "--out",
        s(&cap),
        "-q",
    ]));
    let sent = std::fs::read_to_string(&log).expect("log");
    let lines: Vec<&str> = sent.lines().collect();
    assert_eq!(lines[0], "ID");
    assert!((0..256).all(|i| lines[1 + i] == format!("GEOM {i}")));
    let ons: Vec<&str> = lines
        .iter()
        .copied()
        .filter(|l| l.starts_with("ON "))
        .collect();
    let expected: Vec<String> = (0..256).map(|i| format!("ON {i} 255")).collect();
    assert_eq!(ons, expected, "each LED lit once, in order");
    assert_eq!(lines.last(), Some(&"OFF"), "the capture ends with OFF");
    let m = Manifest::read(&cap).expect("manifest");
    assert_eq!(m.dome.model, "PLD-256-EMU");
    assert!(m.frames.iter().all(|f| f.state == FrameState::Ok));
}

#[test]
fn silent_and_garbling_serial_domes_time_out_within_seconds() {
    for flag in ["--silent-after", "--garble-after"] {
        let dir = tempfile::tempdir().expect("tmp");
        let emu = Emulator::start(&[flag, "300"]);
        let t0 = Instant::now();
        let out = run(&[
            "capture",
            "--dome",
            &emu.spec(),
            "--camera",
            "mock:48x36",
            "--settle-ms",
            "0",
            "--out",
            s(&dir.path().join("c")),
            "-q",
        ]);
        let took = t0.elapsed();
        assert_one_sentence_error(&out, &emu.spec());
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains("tries of 500 ms"), "{flag}: {stderr}");
        assert!(took < Duration::from_secs(10), "{flag}: {took:?}");
    }
}

#[test]
fn devices_on_a_machine_without_hardware_lists_nothing_and_exits_0() {
    let stdout = ok(&run(&["devices"]));
    if wedgelight_hal::discover().cameras.is_empty() {
        assert!(stdout.contains("Cameras:\n  (none)"), "{stdout}");
    }
    let json = ok(&run(&["devices", "--json"]));
    let v: serde_json::Value = serde_json::from_str(&json).expect("json");
    assert!(v["cameras"].is_array() && v["usb_domes"].is_array());
}

#[test]
fn bad_specs_and_settings_are_one_sentence_errors() {
    let dir = tempfile::tempdir().expect("tmp");
    let out_dir = dir.path().join("c");
    let o = s(&out_dir);
    for (args, needle) in [
        (
            vec!["capture", "--dome", "tcp:1", "--camera", "mock", "--out", o],
            "tcp:1",
        ),
        (
            vec![
                "capture", "--dome", "mock", "--camera", "mock:0x0", "--out", o,
            ],
            "mock:0x0",
        ),
        (
            vec![
                "capture",
                "--dome",
                "serial:/dev/ttyNOPE",
                "--camera",
                "mock",
                "--out",
                o,
            ],
            "serial:/dev/ttyNOPE",
        ),
        (
            vec![
                "capture",
                "--dome",
                "usb:1209:d07f",
                "--camera",
                "mock",
                "--out",
                o,
            ],
            "usb:1209:d07f",
        ),
        (
            vec!["capture", "--dome", "mock", "--camera", "uvc:7", "--out", o],
            "uvc:7",
        ),
        (
            vec![
                "capture",
                "--dome",
                "mock",
                "--camera",
                "mock",
                "--exposure-ms",
                "1e9",
                "--out",
                o,
            ],
            "exposure",
        ),
        (
            vec![
                "capture",
                "--dome",
                "mock",
                "--camera",
                "mock",
                "--calibration",
                "/nope.json",
                "--out",
                o,
            ],
            "/nope.json",
        ),
        (
            vec![
                "capture", "--dome", "mock", "--camera", "mock", "--gain", "0", "--out", o,
            ],
            "--gain 0",
        ),
        (
            vec!["capture", "--out", o, "--resume"],
            "holds no capture to resume",
        ),
        (vec!["capture", "--dome", "mock", "--out", o], "--camera"),
        (
            vec![
                "capture", "--dome", "mock", "--camera", "genicam:", "--out", o,
            ],
            "genicam:first",
        ),
    ] {
        let out = run(&args);
        assert_one_sentence_error(&out, needle);
    }
    assert!(!out_dir.exists(), "a refused capture writes nothing");
}

#[test]
fn calibrate_warns_about_a_badly_exposed_sheet() {
    let dir = tempfile::tempdir().expect("tmp");
    let dim = dir.path().join("dim.json");
    let out = run(&[
        "calibrate",
        "--dome",
        "mock",
        "--camera",
        "mock:48x36",
        "--exposure-ms",
        "4",
        "--out",
        s(&dim),
        "-q",
    ]);
    ok(&out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("under-exposed") && stderr.contains("lengthen the exposure"),
        "{stderr}"
    );
    assert!(!stderr.contains("uneven"), "{stderr}");
    let text = std::fs::read_to_string(&dim).expect("written");
    assert!(
        text.contains("under-exposed"),
        "the warning is kept in the calibration"
    );
    let bright = dir.path().join("bright.json");
    let out = run(&[
        "calibrate",
        "--dome",
        "mock",
        "--camera",
        "mock:48x36",
        "--exposure-ms",
        "1000",
        "--out",
        s(&bright),
        "-q",
    ]);
    assert_one_sentence_error(&out, "shorten the exposure");
    assert!(!bright.exists(), "no calibration from a saturated sheet");
}

#[test]
fn a_damaged_frame_is_refused_by_process_and_retaken_by_resume() {
    let dir = tempfile::tempdir().expect("tmp");
    let cap = dir.path().join("cap");
    ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:48x36",
        "--out",
        s(&cap),
        "-q",
    ]));
    let before = verified_frames(&cap);
    let frame = cap.join("led_010.png");
    let bytes = std::fs::read(&frame).expect("frame");
    std::fs::write(&frame, &bytes[..bytes.len() / 2]).expect("truncate");
    let out = run(&["process", s(&cap), "--out", s(&dir.path().join("r")), "-q"]);
    assert_one_sentence_error(&out, "led_010.png");
    // Same size, other bytes: only the checksum can tell.
    let mut flipped = bytes.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x55;
    std::fs::write(&frame, &flipped).expect("flip");
    let out = run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:48x36",
        "--out",
        s(&cap),
        "--resume",
    ]);
    let stdout = ok(&out);
    assert!(stdout.contains("1 taken now, 255 kept"), "{stdout}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("LED 10 will be retaken"));
    assert_eq!(verified_frames(&cap), before);
}

#[test]
fn a_malformed_manifest_is_one_sentence_naming_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let cap = dir.path().join("cap");
    ok(&run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:16x12",
        "--out",
        s(&cap),
        "-q",
    ]));
    let manifest = cap.join("manifest.json");
    let text = std::fs::read_to_string(&manifest).expect("manifest");
    std::fs::write(&manifest, &text[..text.len() / 3]).expect("truncate");
    let out = run(&["process", s(&cap), "--out", s(&dir.path().join("r")), "-q"]);
    assert_one_sentence_error(&out, "manifest.json");
    let out = run(&[
        "capture",
        "--dome",
        "mock",
        "--camera",
        "mock:16x12",
        "--out",
        s(&cap),
        "--resume",
        "-q",
    ]);
    assert_one_sentence_error(&out, "manifest.json");
}
