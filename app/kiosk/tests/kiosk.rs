//! The kiosk driven like a person drives it: egui_kittest clicks labelled
//! widgets, types and drags, on simulated hardware (few LEDs, a small
//! camera) so that the whole flow runs in seconds. Workers run on threads,
//! so every wait steps the UI until a condition on the app holds.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use egui::accesskit::{Action, Role};
use egui_kittest::kittest::{NodeT, Queryable};
use egui_kittest::Harness;
use wedgelight_kiosk::live::MapsKind;
use wedgelight_kiosk::{KioskApp, KioskOptions, Saved, Screen};
use wedgelight_processing::capture::{CaptureState, FrameState, Manifest};

/// Generous: CI machines are slow and shared.
const WAIT: Duration = Duration::from_secs(120);
const DOME: &str = "mock,leds=24";
const CAMERA: &str = "mock:160x120";

type Kiosk = Harness<'static, KioskApp>;

fn options(dir: &Path, camera: &str) -> KioskOptions {
    KioskOptions {
        dir: dir.to_path_buf(),
        dome: Some(DOME.into()),
        camera: Some(camera.into()),
        windowed: true,
        tour: None,
    }
}

fn kiosk(app: KioskApp) -> Kiosk {
    // No `allow_missing_glyphs`: kittest fails on a glyph the fonts lack,
    // so the museum numbers and notes typed below (ᵈ, ₂, š, ḫ) prove the
    // kiosk's fallback font covers transliterations.
    Harness::builder()
        .with_size([1400.0, 900.0])
        .build_ui_state(|ui, app: &mut KioskApp| app.show(ui), app)
}

/// What the kiosk shows, for failure messages.
fn describe(app: &KioskApp) -> String {
    format!(
        "screen {:?}, error {:?}, notice {:?}, warnings {:?}, progress {:?}, background {:?}, jobs: {:?} {:?} {:?}",
        app.screen(),
        app.error(),
        app.notice(),
        app.warnings(),
        app.progress(),
        app.background_progress(),
        app.job_name(),
        app.background_job_name(),
        app.side_job_name(),
    )
}

/// Steps the UI until `done` holds; fails naming `what` after `timeout`.
fn wait_until(h: &mut Kiosk, what: &str, timeout: Duration, done: impl Fn(&KioskApp) -> bool) {
    let t0 = Instant::now();
    loop {
        h.step();
        if done(h.state()) {
            return;
        }
        assert!(
            t0.elapsed() < timeout,
            "waited {timeout:?} for {what}; {}",
            describe(h.state())
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Clicks the widget labelled `label` as a finger would (at its centre),
/// after scrolling it into view; fails if it is missing or disabled.
fn click(h: &mut Kiosk, label: &str) {
    h.get_by_label(label).scroll_to_me();
    h.run_steps(10);
    let node = h.get_by_label(label);
    assert!(
        !node.accesskit_node().is_disabled(),
        "`{label}` is disabled; {}",
        describe(h.state())
    );
    let r = node.rect();
    assert!(
        r.min.y >= 0.0 && r.max.y <= 900.0,
        "`{label}` is off screen at {r:?}"
    );
    node.click();
    h.step();
    h.step();
}

/// Whether some label on screen contains `text`.
fn shows(h: &Kiosk, text: &str) -> bool {
    h.query_all_by_label_contains(text).next().is_some()
}

/// Every control on screen is at least 48 px each way (the kiosk's touch rule).
fn check_touch_sizes(h: &Kiosk, screen: &str) {
    let mut checked = 0;
    let mut small = Vec::new();
    for node in h.root().children_recursive() {
        let n = node.accesskit_node();
        // Text is selectable (and so clickable) without being a control.
        let control = (n.data().supports_action(Action::Click) && n.role() != Role::Label)
            || n.is_text_input()
            || matches!(
                n.role(),
                Role::Button | Role::CheckBox | Role::Slider | Role::SpinButton | Role::ComboBox
            );
        // Scroll bars are thin; a finger scrolls by dragging the content.
        if !control || n.role() == Role::ScrollBar || n.is_hidden() || n.bounding_box().is_none() {
            continue;
        }
        checked += 1;
        let r = node.rect();
        if r.height() < 47.5 || r.width() < 47.5 {
            small.push(format!(
                "{:?} {:?} is {:.0}x{:.0}",
                n.role(),
                n.label().or_else(|| n.value()).unwrap_or_default(),
                r.width(),
                r.height()
            ));
        }
    }
    assert!(checked > 0, "no controls found on the {screen} screen");
    assert!(
        small.is_empty(),
        "controls under 48 px on the {screen} screen: {small:#?}"
    );
}

fn files_with_extension(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == ext))
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

/// The frame files saved so far, with their content hash and modification time.
fn saved_frames(folder: &Path) -> Vec<(String, String, SystemTime)> {
    let m = Manifest::read(folder).expect("manifest");
    m.frames
        .iter()
        .filter(|f| f.state == FrameState::Ok)
        .map(|f| {
            let path = folder.join(&f.file);
            let bytes = std::fs::read(&path).expect("frame file");
            let mtime = std::fs::metadata(&path)
                .and_then(|m| m.modified())
                .expect("mtime");
            (
                f.file.clone(),
                wedgelight_processing::capture::sha256_hex(&bytes),
                mtime,
            )
        })
        .collect()
}

fn assert_capture_complete(folder: &Path, leds: usize) {
    let m = Manifest::read(folder).expect("manifest");
    assert_eq!(m.state, CaptureState::Complete, "{}", folder.display());
    assert_eq!(m.frames.len(), leds);
    let bad: Vec<_> = m
        .frames
        .iter()
        .filter(|f| f.state != FrameState::Ok)
        .map(|f| (f.led, f.state))
        .collect();
    assert!(bad.is_empty(), "frames not ok: {bad:?}");
    for f in &m.frames {
        assert!(folder.join(&f.file).is_file(), "{} missing", f.file);
    }
}

/// From the Tablet screen: a museum number and a side, typed and chosen.
fn fill_tablet(h: &mut Kiosk, number: &str, side: &str) {
    click(h, "Museum number");
    h.get_by_label("Museum number").type_text(number);
    h.step();
    h.step();
    assert_eq!(h.state().saved().museum_number, number);
    click(h, side);
    assert_eq!(h.state().saved().side, side.to_lowercase());
}

#[test]
fn whole_flow_from_hardware_to_export_and_all_sides() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut h = kiosk(KioskApp::new(&options(dir.path(), CAMERA)));
    h.step();
    assert_eq!(h.state().screen(), Screen::Hardware);
    check_touch_sizes(&h, "Hardware");

    // The simulated choice a person takes; then back to the small devices
    // the test was started with, for speed.
    click(&mut h, "Simulated dome and camera (quick, 640x480)");
    assert_eq!(
        (
            h.state().saved().hardware.dome.as_str(),
            h.state().saved().hardware.camera.as_str()
        ),
        ("mock", "mock")
    );
    h.state_mut().hardware_mut().dome = DOME.into();
    h.state_mut().hardware_mut().camera = CAMERA.into();

    click(&mut h, "Next: calibration");
    assert_eq!(h.state().screen(), Screen::Calibration);
    check_touch_sizes(&h, "Calibration");
    click(&mut h, "Check exposure");
    wait_until(&mut h, "the exposure verdict", WAIT, |a| {
        a.exposure().is_some() && a.job_name().is_none()
    });
    h.step();
    assert!(
        shows(&h, "Good:") || shows(&h, "Too dark:") || shows(&h, "Too bright:"),
        "no exposure verdict on screen"
    );
    assert!(shows(&h, "Mean level"));

    click(&mut h, "Calibrate");
    wait_until(&mut h, "calibration, then the Tablet screen", WAIT, |a| {
        a.screen() == Screen::Tablet
    });
    let calibration = h
        .state()
        .saved()
        .calibration
        .clone()
        .expect("calibration set");
    assert!(calibration.is_file(), "{}", calibration.display());
    assert!(calibration.starts_with(dir.path().join("calibrations")));
    assert!(h.state().error().is_none(), "{}", describe(h.state()));
    h.step();
    check_touch_sizes(&h, "Tablet");

    let number = "BM 92670 ᵈUTU";
    fill_tablet(&mut h, number, "Reverse");
    click(&mut h, "Start capture");
    assert_eq!(h.state().screen(), Screen::Capture);
    // The dome diagram follows the frames as they are saved.
    wait_until(&mut h, "the dome diagram of 24 LEDs", WAIT, |a| {
        a.capture_view().directions.len() == 24
    });
    wait_until(&mut h, "the quick preview", WAIT, |a| a.maps().is_some());
    {
        let a = h.state();
        assert_eq!(a.screen(), Screen::Preview, "{}", describe(a));
        assert!(
            a.capture_view()
                .states
                .iter()
                .all(|s| *s == Some(FrameState::Ok)),
            "dome diagram: {:?}",
            a.capture_view().states
        );
        assert!(a.saved().capture_complete);
        // The first maps are at full resolution, from the solve done during
        // the capture (the quick preview, solved after them, does not replace them).
        let maps = a.maps().expect("maps");
        assert_eq!(maps.kind, MapsKind::FirstFullResolution, "{}", describe(a));
        assert!(maps.full_resolution);
        assert_eq!((maps.width, maps.height), (160, 120));
    }
    // The screen says which maps it shows.
    assert!(
        shows(&h, "first maps"),
        "the first maps are not named on screen"
    );
    wait_until(&mut h, "a relit picture", WAIT, |a| {
        a.preview().has_picture() && !a.preview().waiting()
    });
    wait_until(&mut h, "the quick preview's timing", WAIT, |a| {
        a.preview_after_last_frame_s().is_some()
    });
    let after = h
        .state()
        .preview_after_last_frame_s()
        .expect("time to preview");
    assert!((0.0..120.0).contains(&after), "{after}");
    wait_until(&mut h, "the final maps", WAIT, |a| {
        a.saved().results.is_some() && a.maps().is_some_and(|m| m.kind == MapsKind::Final)
    });
    h.step();
    assert!(
        shows(&h, "final maps"),
        "the final maps are not named on screen"
    );
    assert!(!shows(&h, "first maps"));
    let results = h.state().saved().results.clone().expect("results");
    assert!(results.join("normals.exr").is_file());
    // The full resolution came from the frames decoded during the capture,
    // not from reading them back, and left no band store behind.
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(results.join("report.json")).unwrap())
            .unwrap();
    assert_eq!(
        report["memory"]["frames_preloaded"], true,
        "{}",
        report["memory"]
    );
    assert_eq!(report["memory"]["layout"], "banded");
    let scratch: Vec<_> = std::fs::read_dir(&results)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with(".wedgelight-scratch-")
        })
        .collect();
    assert!(scratch.is_empty(), "{scratch:?}");
    let capture = h.state().saved().capture.clone().expect("capture folder");
    assert_capture_complete(&capture, 24);
    assert_eq!(
        Manifest::read(&capture)
            .expect("manifest")
            .metadata
            .get("museum-number")
            .map(String::as_str),
        Some(number)
    );
    assert!(capture.starts_with(
        dir.path()
            .join("tablets")
            .join("BM_92670_ᵈUTU")
            .join("reverse")
    ));
    h.step();
    assert!(shows(&h, "full resolution, final maps, 160x120"));
    check_touch_sizes(&h, "Preview");

    // A second light, warm, dragged to the left of the tablet.
    click(&mut h, "Add light");
    assert_eq!(h.state().saved().setup.lights.len(), 2);
    assert_eq!(h.state().preview().selected, 1);
    click(&mut h, "Warm");
    assert_eq!(h.state().saved().setup.lights[1].colour, [1.0, 0.8, 0.55]);
    wait_until(&mut h, "the picture with two lights", WAIT, |a| {
        !a.preview().waiting()
    });
    let before = h.state().saved().setup.lights[1].direction;
    let first_light = h.state().saved().setup.lights[0].direction;
    // The picture fills the screen left of the controls.
    let controls_left = h.get_by_label("Add light").rect().left();
    let y = h.get_by_label("Add light").rect().center().y + 150.0;
    let start = egui::pos2(controls_left * 0.5, y);
    let end = egui::pos2(controls_left * 0.08, y);
    h.hover_at(start);
    h.step();
    h.drag_at(start);
    h.step();
    let mut requested = false;
    for i in 1..=10 {
        h.hover_at(start.lerp(end, i as f32 / 10.0));
        h.step();
        requested |= h.state().preview().waiting();
    }
    h.drop_at(end);
    h.step();
    h.step();
    requested |= h.state().preview().waiting();
    let after = h.state().saved().setup.lights[1].direction;
    assert_ne!(after, before, "the drag did not move light 2");
    assert!(after[0] < -0.3, "light 2 should be to the left: {after:?}");
    assert_eq!(
        h.state().saved().setup.lights[0].direction,
        first_light,
        "light 1 moved"
    );
    assert!(requested, "the drag asked for no new picture");
    wait_until(&mut h, "the picture with the moved light", WAIT, |a| {
        !a.preview().waiting()
    });
    assert!(h.state().error().is_none(), "{}", describe(h.state()));
    // Saved when the drag ends, so a restart keeps the lights.
    let (stored, _) = Saved::load(dir.path());
    assert_eq!(stored.setup.lights, h.state().saved().setup.lights);

    click(&mut h, "Style");
    check_touch_sizes(&h, "Preview, style");
    click(&mut h, "Wet");
    assert_eq!(h.state().saved().style, "wet");
    assert_eq!(Saved::load(dir.path()).0.style, "wet");
    wait_until(&mut h, "the wet picture", WAIT, |a| !a.preview().waiting());

    click(&mut h, "Presets");
    check_touch_sizes(&h, "Preview, presets");
    click(&mut h, "Name");
    h.get_by_label("Name").type_text("Raking ᵈUTU");
    h.step();
    h.step();
    click(&mut h, "Save preset");
    let preset = dir.path().join("presets").join("Raking_ᵈUTU.json");
    assert!(
        preset.is_file(),
        "{} missing; {}",
        preset.display(),
        describe(h.state())
    );
    let text = std::fs::read_to_string(&preset).expect("preset");
    assert!(text.contains("Raking ᵈUTU"), "{text}");
    h.step();
    assert!(
        h.query_by_label("Raking ᵈUTU").is_some(),
        "the saved preset is not offered"
    );

    click(&mut h, "Save & next");
    check_touch_sizes(&h, "Preview, save and next");
    click(&mut h, "Export full resolution");
    wait_until(&mut h, "the export", WAIT, |a| {
        a.preview().exported.is_some() && a.side_job_name().is_none()
    });
    let exports = results.join("exports");
    let pngs = files_with_extension(&exports, "png");
    assert_eq!(pngs.len(), 1, "{pngs:?}");
    assert_eq!(h.state().preview().exported.as_ref(), Some(&pngs[0]));
    let img = image::open(&pngs[0]).expect("exported PNG");
    assert_eq!((img.width(), img.height()), (160, 120));
    let sidecar = wedgelight_publish::view::sidecar_path(&pngs[0]);
    let side: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&sidecar).expect("sidecar")).expect("json");
    assert_eq!(side["style"], "wet");
    assert_eq!(side["setup"]["lights"].as_array().map(Vec::len), Some(2));

    // Annotation: a box dragged over the relit view, a transliteration typed.
    click(&mut h, "Annotate");
    assert_eq!(h.state().screen(), Screen::Annotate);
    wait_until(&mut h, "the side in the annotation database", WAIT, |a| {
        a.annotate().side_id.is_some()
    });
    check_touch_sizes(&h, "Annotate");
    click(&mut h, "Transliteration");
    let controls_left = h.get_by_label("Box").rect().left();
    let y0 = h.get_by_label("Box").rect().center().y + 120.0;
    let (from, to) = (
        egui::pos2(controls_left * 0.3, y0),
        egui::pos2(controls_left * 0.6, y0 + 80.0),
    );
    h.hover_at(from);
    h.step();
    h.drag_at(from);
    h.step();
    for i in 1..=8 {
        h.hover_at(from.lerp(to, i as f32 / 8.0));
        h.step();
    }
    h.drop_at(to);
    h.step();
    let region = h.state().annotate().region().expect("a box was drawn");
    let b = region["box"].as_array().expect("box").clone();
    assert!(
        b[2].as_f64().unwrap_or(0.0) > 5.0 && b[3].as_f64().unwrap_or(0.0) > 5.0,
        "{region}"
    );
    let text = "ᵈUTU ša₂ ṭup-pí ḫa-am-mu-ra-pí₃";
    click(&mut h, "Note");
    h.get_by_label("Note").type_text(text);
    h.step();
    h.step();
    click(&mut h, "Save annotation");
    wait_until(&mut h, "the stored annotation", WAIT, |a| {
        a.annotate().annotations.len() == 1
    });
    let stored = h.state().annotate().annotations[0].clone();
    assert_eq!(stored["body"]["text"], text);
    assert_eq!(stored["body"]["kind"], "transliteration");
    assert_eq!(stored["region"], region);
    // What the annotator saw: the two lights and the wet style.
    assert_eq!(
        stored["light_setup"]["lights"].as_array().map(Vec::len),
        Some(2)
    );
    assert_eq!(stored["style"], "wet");
    assert!(dir.path().join("annotations.sqlite").is_file());
    // The list jumps to it: the view zooms in.
    h.step();
    let zoom_before = h.state().preview().zoom;
    click(&mut h, &format!("transliteration: {text}"));
    assert!(
        h.state().preview().zoom > zoom_before,
        "the list did not jump to the annotation"
    );
    assert_eq!(h.state().annotate().selected, stored["id"].as_i64());
    click(&mut h, "Back to relighting");
    assert_eq!(h.state().screen(), Screen::Preview);

    click(&mut h, "All sides");
    assert_eq!(h.state().screen(), Screen::Sides);
    wait_until(&mut h, "the side's picture", WAIT, |a| {
        a.sides().shown() == 1
    });
    assert!(h.query_by_label("reverse").is_some());
    wait_until(&mut h, "the side's annotations", WAIT, |a| {
        a.annotate()
            .all_sides
            .iter()
            .any(|(side, notes)| side == "reverse" && notes.len() == 1)
    });
    h.step();
    assert!(shows(&h, "1 annotation"), "{}", describe(h.state()));
    check_touch_sizes(&h, "Sides");
}

#[test]
fn a_camera_unplugged_mid_capture_is_reconnected_and_resumed() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut h = kiosk(KioskApp::new(&options(
        dir.path(),
        "mock:160x120,disconnect-after=10",
    )));
    h.step();
    // No calibration (with this camera it would fail the same way).
    click(&mut h, "Next: calibration");
    click(&mut h, "Continue without calibration");
    fill_tablet(&mut h, "K 3375", "Obverse");
    click(&mut h, "Start capture");
    wait_until(&mut h, "the camera error", WAIT, |a| {
        a.error().is_some() && a.job_name().is_none()
    });
    h.step();
    let err = h.state().error().cloned().expect("error");
    assert!(err.needs_reconnect(), "{err:?}");
    assert!(
        shows(&h, "unplugged"),
        "the device's own words are not shown"
    );
    assert!(shows(&h, "What to do: Reconnect"), "{err:?}");
    assert!(h.query_by_label("Resume capture").is_some());
    check_touch_sizes(&h, "Capture (interrupted)");
    let folder = h.state().saved().capture.clone().expect("capture folder");
    let before = saved_frames(&folder);
    // Frame 0 is the dark frame, so nine LEDs were saved.
    assert_eq!(before.len(), 9, "{before:?}");
    assert_eq!(
        Manifest::read(&folder).expect("manifest").state,
        CaptureState::InProgress
    );
    // So that a rewritten file would show a later time.
    std::thread::sleep(Duration::from_millis(50));

    // The person plugs the camera back in.
    h.state_mut().hardware_mut().camera = CAMERA.into();
    click(&mut h, "Resume capture");
    assert!(h.state().error().is_none());
    wait_until(&mut h, "the resumed capture's preview", WAIT, |a| {
        a.maps().is_some()
    });
    assert_eq!(h.state().screen(), Screen::Preview);
    assert_eq!(h.state().saved().capture.as_ref(), Some(&folder));
    assert_capture_complete(&folder, 24);
    let after = saved_frames(&folder);
    for frame in &before {
        let now = after.iter().find(|f| f.0 == frame.0).expect("frame kept");
        assert_eq!(now, frame, "{} was taken again", frame.0);
    }
    wait_until(&mut h, "full resolution", WAIT, |a| {
        a.saved().results.is_some()
    });
}

#[test]
fn a_restart_mid_capture_offers_to_resume_and_resuming_completes() {
    let dir = tempfile::tempdir().expect("tmp");
    // A camera that takes its exposure's time, so the capture can be
    // paused midway.
    let mut h = kiosk(KioskApp::new(&options(dir.path(), "mock:160x120,realtime")));
    h.step();
    h.state_mut().hardware_mut().exposure_ms = 100.0;
    click(&mut h, "Next: calibration");
    click(&mut h, "Continue without calibration");
    fill_tablet(&mut h, "VAT 10000", "Obverse");
    click(&mut h, "Start capture");
    wait_until(&mut h, "a few frames", WAIT, |a| {
        a.capture_view()
            .states
            .iter()
            .filter(|s| **s == Some(FrameState::Ok))
            .count()
            >= 3
    });
    check_touch_sizes(&h, "Capture (running)");
    click(&mut h, "Pause");
    assert!(h.state().capture_view().paused);
    assert!(shows(&h, "Paused"));
    click(&mut h, "Abort");
    wait_until(&mut h, "the capture to stop", WAIT, |a| {
        a.job_name().is_none()
    });
    h.step();
    assert!(h.query_by_label("Resume capture").is_some());
    let folder = h.state().saved().capture.clone().expect("capture folder");
    let saved = saved_frames(&folder);
    assert!(
        (3..24).contains(&saved.len()),
        "{} frames saved",
        saved.len()
    );
    drop(h);

    // The kiosk is started again on the same folder.
    let mut h = kiosk(KioskApp::new(&options(dir.path(), CAMERA)));
    h.step();
    assert_eq!(h.state().screen(), Screen::Capture);
    assert!(
        shows(&h, &format!("with {} of 24 frames saved", saved.len())),
        "{}",
        describe(h.state())
    );
    assert_eq!(
        h.state()
            .capture_view()
            .states
            .iter()
            .filter(|s| s.is_some())
            .count(),
        saved.len(),
        "the dome diagram shows what was saved"
    );
    click(&mut h, "Resume capture");
    wait_until(&mut h, "the resumed capture's preview", WAIT, |a| {
        a.maps().is_some()
    });
    assert_capture_complete(&folder, 24);
    let after = saved_frames(&folder);
    for frame in &saved {
        assert!(after.contains(frame), "{} was taken again", frame.0);
    }
    wait_until(&mut h, "full resolution", WAIT, |a| {
        a.saved().results.is_some()
    });
    // And a third start reopens the results.
    drop(h);
    let mut h = kiosk(KioskApp::new(&options(dir.path(), CAMERA)));
    h.step();
    assert_eq!(h.state().screen(), Screen::Preview);
    assert!(h.state().maps().is_some_and(|m| m.full_resolution));
}

#[test]
fn each_side_may_be_taken_with_another_camera_and_records_it() {
    let dir = tempfile::tempdir().expect("tmp");
    let mut h = kiosk(KioskApp::new(&options(dir.path(), CAMERA)));
    h.step();
    let mut folders = Vec::new();
    // The first side on the small camera the kiosk was started with; the
    // second on the one chosen on the hardware screen after "Change camera".
    for (side, camera) in [("Obverse", CAMERA), ("Reverse", "mock")] {
        // The hardware screen, then a calibration for this dome and camera.
        assert_eq!(h.state().screen(), Screen::Hardware);
        if camera == "mock" {
            click(&mut h, "Simulated dome and camera (quick, 640x480)");
        }
        assert_eq!(h.state().saved().hardware.camera, camera);
        click(&mut h, "Next: calibration");
        click(&mut h, "Calibrate");
        wait_until(&mut h, "calibration, then the Tablet screen", WAIT, |a| {
            a.screen() == Screen::Tablet
        });
        h.step();
        assert!(shows(&h, &format!("Camera for this side: {camera}")));
        if folders.is_empty() {
            fill_tablet(&mut h, "BM 12345", side);
        } else {
            // The next side of the same tablet keeps its number.
            assert_eq!(h.state().saved().museum_number, "BM 12345");
            click(&mut h, side);
        }
        click(&mut h, "Start capture");
        wait_until(&mut h, "the full-resolution result", WAIT, |a| {
            a.saved().results.is_some() && !a.busy()
        });
        folders.push(h.state().saved().capture.clone().expect("capture folder"));
        wait_until(&mut h, "the relighting screen", WAIT, |a| {
            a.screen() == Screen::Preview && a.preview().has_picture()
        });
        h.step();
        click(&mut h, "Save & next");
        click(&mut h, "Next side");
        assert_eq!(h.state().screen(), Screen::Tablet);
        click(&mut h, "Change camera");
    }
    let specs: Vec<(String, u32)> = folders
        .iter()
        .map(|f| {
            let m = Manifest::read(f).expect("manifest");
            (m.camera.spec, m.camera.width)
        })
        .collect();
    assert_eq!(
        specs,
        vec![(CAMERA.to_owned(), 160), ("mock".to_owned(), 640)]
    );
}

/// The fake GigE Vision camera of Debian's aravis-tools on loopback.
struct FakeGv(std::process::Child);

impl Drop for FakeGv {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn the_hardware_screen_lists_a_gige_vision_camera_and_takes_it() {
    if !wedgelight_hal::genicam::fake_camera_can_run() {
        return;
    }
    const SPEC: &str = "genicam:Aravis-Fake-WL03";
    let _fake = FakeGv(
        std::process::Command::new("arv-fake-gv-camera-0.8")
            .args(["-i", "127.0.0.1", "-s", "WL03"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("arv-fake-gv-camera-0.8 (Debian package aravis-tools)"),
    );
    let t0 = Instant::now();
    while !wedgelight_hal::genicam::list_cameras()
        .iter()
        .any(|c| format!("genicam:{}", c.id) == SPEC)
    {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the fake camera did not appear"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let dir = tempfile::tempdir().expect("tmp");
    let mut h = kiosk(KioskApp::new(&options(dir.path(), CAMERA)));
    wait_until(&mut h, "discovery", WAIT, |a| a.discovered().is_some());
    h.step();
    click(
        &mut h,
        "Camera: Aravis Fake (machine-vision camera, GigEVision at 127.0.0.1)",
    );
    assert_eq!(h.state().saved().hardware.camera, SPEC);
    assert!(shows(&h, &format!("Camera: {SPEC}")));
}

#[test]
fn the_sides_screen_saves_a_fatcross_of_the_tablet() {
    use wedgelight_kiosk::state::SideRecord;
    use wedgelight_processing::sim::{TabletSpec, VirtualTablet};
    let dir = tempfile::tempdir().expect("tmp");
    let number = "BM 12345";
    let tablet = dir.path().join("tablets").join("BM_12345");
    // Three sides with results, as the kiosk leaves them; it reopens on the
    // sides screen where it was.
    let mut sides = Vec::new();
    for (side, w, h) in [("obverse", 80, 60), ("reverse", 76, 58), ("top", 72, 16)] {
        let results = tablet.join(side).join("results-1");
        std::fs::create_dir_all(&results).expect("results");
        let t = VirtualTablet::generate(&TabletSpec {
            width: w,
            height: h,
            seed: 3,
            lines: 1,
        });
        let normals: Vec<[f32; 3]> = t.normals.iter().map(|n| [n.x, n.y, n.z]).collect();
        wedgelight_processing::maps::write_exr_rgb(&results.join("normals.exr"), w, h, &normals)
            .expect("normals");
        wedgelight_processing::maps::write_exr_rgb(&results.join("albedo.exr"), w, h, &t.albedo)
            .expect("albedo");
        let report = serde_json::json!({ "width": w, "height": h, "mm_per_pixel": 0.5 });
        std::fs::write(results.join("report.json"), report.to_string()).expect("report");
        sides.push(SideRecord {
            museum_number: number.into(),
            side: side.into(),
            capture: tablet.join(side).join("capture-1"),
            results,
        });
    }
    let saved = Saved {
        screen: Screen::Sides,
        museum_number: number.into(),
        side: "top".into(),
        results: sides.last().map(|s| s.results.clone()),
        capture_complete: true,
        sides,
        style: "wet".into(),
        ..Saved::default()
    };
    saved.store(dir.path()).expect("state");
    let mut h = kiosk(KioskApp::new(&options(dir.path(), CAMERA)));
    wait_until(&mut h, "the three sides' pictures", WAIT, |a| {
        a.sides().shown() == 3
    });
    check_touch_sizes(&h, "Sides");
    click(&mut h, "Save fatcross");
    wait_until(&mut h, "the saved fatcross", WAIT, |a| {
        a.sides().fatcross_saved.is_some()
    });
    let path = h.state().sides().fatcross_saved.clone().expect("saved");
    assert_eq!(files_with_extension(&tablet, "png"), vec![path.clone()]);
    assert!(h.state().error().is_none(), "{}", describe(h.state()));
    let img = image::open(&path).expect("fatcross PNG");
    assert!(
        img.width() >= 80 && img.height() >= 60 + 16 + 58,
        "{}x{}",
        img.width(),
        img.height()
    );
    let sidecar: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(wedgelight_publish::view::sidecar_path(&path)).expect("sidecar"),
    )
    .expect("json");
    assert_eq!(sidecar["style"], "wet");
    assert_eq!(sidecar["museum_number"], number);
    assert_eq!(
        sidecar["layout"]["placements"].as_array().map(Vec::len),
        Some(3)
    );
    h.step();
    assert!(
        shows(&h, "Saved the fatcross of BM 12345"),
        "{}",
        describe(h.state())
    );
}

/// A library of this build (`target/debug`), by its crate's lib name.
fn built_library(lib: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test binary");
    let name = format!(
        "{}{lib}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    );
    exe.ancestors()
        .skip(1)
        .take(2)
        .map(|d| d.join(&name))
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("{name} is missing: run `cargo build --workspace` first"))
}

/// One plugin host per process: a kiosk session of several jobs (capture,
/// quick preview, full-resolution process, relighting, export, the
/// annotation database's thread) and a "Reload plugins" that finds a new
/// library run the count-init plugin's `init` once. The session runs in a
/// fresh process of this test binary, so that no other test shares its
/// host, its environment or its log.
#[test]
fn a_kiosk_session_of_several_jobs_loads_each_plugin_once() {
    const CHILD: &str = "WEDGELIGHT_TEST_KIOSK_SESSION_CHILD";
    const NAME: &str = "a_kiosk_session_of_several_jobs_loads_each_plugin_once";
    if std::env::var_os(CHILD).is_some() {
        kiosk_session_in_this_process();
        return;
    }
    let plugins = tempfile::tempdir().expect("tmp");
    std::fs::copy(
        built_library("wedgelight_testplugin_count_init"),
        plugins.path().join(format!(
            "{}wedgelight_plugin_count_init{}",
            std::env::consts::DLL_PREFIX,
            std::env::consts::DLL_SUFFIX
        )),
    )
    .expect("install the count-init plugin");
    let log = plugins.path().join("init.log");
    let child = std::process::Command::new(std::env::current_exe().expect("test binary"))
        .args(["--exact", NAME, "--nocapture", "--test-threads", "1"])
        .env(CHILD, "1")
        .env("WEDGELIGHT_PLUGINS", plugins.path())
        .env("WEDGELIGHT_TEST_INIT_LOG", &log)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start the session's process");
    let pid = child.id();
    let out = child.wait_with_output().expect("the session's process");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the session failed: {text}");
    assert!(text.contains("1 passed"), "the session did not run: {text}");
    let lines: Vec<String> = std::fs::read_to_string(&log)
        .unwrap_or_default()
        .lines()
        .map(str::to_owned)
        .collect();
    assert_eq!(
        lines,
        vec![pid.to_string()],
        "one init for the whole session"
    );
}

/// The session itself, run by the child process of the test above.
fn kiosk_session_in_this_process() {
    use wedgelight_plugin_api::Kind;
    let plugin_dir = PathBuf::from(std::env::var_os("WEDGELIGHT_PLUGINS").expect("folder"));
    let dir = tempfile::tempdir().expect("tmp");
    let mut h = kiosk(KioskApp::new(&options(dir.path(), CAMERA)));
    h.step();
    click(&mut h, "Next: calibration");
    click(&mut h, "Continue without calibration");
    fill_tablet(&mut h, "K 3376", "Obverse");
    click(&mut h, "Start capture");
    wait_until(&mut h, "the full-resolution result", WAIT, |a| {
        a.saved().results.is_some() && !a.busy()
    });
    wait_until(&mut h, "the relit picture", WAIT, |a| {
        a.screen() == Screen::Preview && a.preview().has_picture() && !a.preview().waiting()
    });
    h.step();
    click(&mut h, "Save & next");
    click(&mut h, "Export full resolution");
    wait_until(&mut h, "the export", WAIT, |a| {
        a.preview().exported.is_some() && a.side_job_name().is_none()
    });
    click(&mut h, "Annotate");
    wait_until(&mut h, "the side in the annotation database", WAIT, |a| {
        a.annotate().side_id.is_some()
    });
    assert!(h.state().error().is_none(), "{}", describe(h.state()));
    let shared = wedgelight_core::plugins::PluginDirs::default().host();
    assert!(
        shared.find(Kind::Filter, "test-count-init").is_some(),
        "the count-init plugin is in the shared host: {:?}",
        shared.refused
    );

    // Back on the hardware screen, a technician installs a plugin and reloads.
    click(&mut h, "Back to relighting");
    click(&mut h, "Save & next");
    click(&mut h, "Next side");
    click(&mut h, "Change camera");
    assert_eq!(h.state().screen(), Screen::Hardware);
    std::fs::copy(
        built_library("wedgelight_testplugin_misbehaving"),
        plugin_dir.join(format!(
            "{}wedgelight_plugin_misbehaving{}",
            std::env::consts::DLL_PREFIX,
            std::env::consts::DLL_SUFFIX
        )),
    )
    .expect("install a plugin");
    click(&mut h, "Reload plugins");
    let t0 = Instant::now();
    while !shows(&h, "Plugins reloaded") {
        assert!(
            t0.elapsed() < WAIT,
            "no reload result; {}",
            describe(h.state())
        );
        h.step();
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(
        shows(&h, "new: test-panics, test-fails"),
        "the reload did not show the new plugins"
    );
    check_touch_sizes(&h, "Hardware, after a reload");
    let reloaded = wedgelight_core::plugins::PluginDirs::default().host();
    assert!(reloaded.find(Kind::Solver, "test-fails").is_some());
    assert!(reloaded.find(Kind::Filter, "test-count-init").is_some());
}
