//! One set of tests run against every backend present. The simulated and
//! emulated ones always run; real hardware when `WEDGELIGHT_HW=1`, with
//! `WEDGELIGHT_DOME` and `WEDGELIGHT_CAMERA` naming the devices (specs as
//! on the command line; without them, whatever `discover()` finds).

#[cfg(feature = "serial")]
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use wedgelight_hal::protocol::{Firmware, FirmwareLink, ProtocolDome, ProtocolOptions};
use wedgelight_hal::sim::{DomeFaults, GreyCard, Scene, SimBench, SimCameraConfig};
use wedgelight_hal::{
    Camera, CameraSettings, CameraSpec, CaptureRequest, DeviceError, Dome, DomeSpec, DynCamera,
    DynDome, ErrorKind,
};

fn dome_conformance(name: &str, dome: &mut DynDome) {
    let id = dome.identity().expect("identity");
    let dirs = dome.directions().expect("directions");
    assert!(id.led_count > 0, "{name}");
    assert_eq!(dirs.len(), id.led_count, "{name}: one direction per LED");
    for d in &dirs {
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        assert!((n - 1.0).abs() < 1e-3 && d[2] > 0.0, "{name}: {d:?}");
    }
    assert!(dome.status().expect("status").responsive, "{name}");
    let last = id.led_count - 1;
    for led in [0, last / 2, last] {
        dome.light(led, 255)
            .unwrap_or_else(|e| panic!("{name}: ON {led}: {e}"));
        assert_eq!(
            dome.status().expect("status").lit,
            Some((led, 255)),
            "{name}"
        );
    }
    dome.light(0, 10).expect("dim");
    let e = dome.light(id.led_count, 255).expect_err("no such LED");
    assert_eq!(e.kind, ErrorKind::InvalidConfiguration, "{name}: {e}");
    dome.all_off().expect("off");
    assert_eq!(dome.status().expect("status").lit, None, "{name}");
}

fn camera_conformance(name: &str, cam: &mut DynCamera) {
    let caps = cam.capabilities().expect("capabilities");
    assert!(
        caps.width > 0 && caps.height > 0 && !caps.formats.is_empty(),
        "{name}"
    );
    let applied = cam
        .configure(&CameraSettings::default())
        .expect("default settings");
    assert_eq!(
        applied.pixel_format, caps.formats[0],
        "{name}: preferred format first"
    );
    assert_eq!(
        (applied.width, applied.height),
        (caps.width, caps.height),
        "{name}"
    );
    if let Some((lo, hi)) = caps.exposure_ms_range {
        let ms = (lo * hi).sqrt().clamp(lo, hi);
        let a = cam
            .configure(&CameraSettings {
                exposure_ms: Some(ms),
                ..CameraSettings::default()
            })
            .expect("manual exposure");
        let got = a.exposure_ms.expect("applied exposure");
        assert!(
            (got - ms).abs() <= 0.1 * ms + 0.1,
            "{name}: asked {ms}, got {got}"
        );
        let e = cam
            .configure(&CameraSettings {
                exposure_ms: Some(hi * 10.0 + 1.0),
                ..CameraSettings::default()
            })
            .expect_err("too long");
        assert_eq!(e.kind, ErrorKind::InvalidConfiguration, "{name}: {e}");
        cam.configure(&CameraSettings::default())
            .expect("back to default");
    }
    let mut last_seq = None;
    for led in [Some(0), None, Some(1)] {
        let f = cam
            .capture(&CaptureRequest { led, level: 255 })
            .expect("frame");
        assert!(f.is_consistent(), "{name}");
        assert_eq!((f.width, f.height), (caps.width, caps.height), "{name}");
        assert_eq!(f.meta.led, led, "{name}: the request's LED comes back");
        if let Some(prev) = last_seq {
            assert_eq!(f.meta.sequence, prev + 1, "{name}");
        }
        last_seq = Some(f.meta.sequence);
    }
}

#[cfg(feature = "serial")]
struct Emulator(Child);
#[cfg(feature = "serial")]
impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[cfg(feature = "serial")]
fn emulator() -> (Emulator, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_wedgelight-dome-emulator"))
        .stdout(Stdio::piped())
        .spawn()
        .expect("emulator");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("PTY line");
    let path = line.trim().trim_start_matches("PTY ").to_owned();
    (Emulator(child), path)
}

fn card(directions: Vec<[f64; 3]>) -> impl FnOnce(u32, u32) -> Arc<dyn Scene> {
    move |width, height| {
        Arc::new(GreyCard {
            width,
            height,
            directions,
            albedo: 0.5,
        }) as Arc<dyn Scene>
    }
}

fn hardware() -> bool {
    std::env::var("WEDGELIGHT_HW").is_ok_and(|v| v == "1")
}

#[test]
fn every_dome_backend_conforms() {
    let bench = SimBench::new();
    let opts = ProtocolOptions {
        reply_timeout: Duration::from_millis(300),
        attempts: 3,
    };
    let mut domes: Vec<(String, DynDome)> = vec![(
        "mock".into(),
        "mock"
            .parse::<DomeSpec>()
            .expect("spec")
            .open(&bench, opts)
            .expect("mock"),
    )];
    let fw = Firmware::new("PLD-MEM", "1", wedgelight_hal::geodesic::default_dome());
    let mem: DynDome =
        Box::new(ProtocolDome::open(FirmwareLink::new(fw), "memory", opts).expect("memory"));
    domes.push(("protocol over memory".into(), mem));
    #[cfg(feature = "serial")]
    let (_emu, path) = emulator();
    #[cfg(feature = "serial")]
    {
        let serial = format!("serial:{path}");
        domes.push((
            serial.clone(),
            serial
                .parse::<DomeSpec>()
                .expect("spec")
                .open(&bench, opts)
                .expect("serial"),
        ));
    }
    if hardware() {
        let specs: Vec<String> = match std::env::var("WEDGELIGHT_DOME") {
            Ok(s) => vec![s],
            Err(_) => wedgelight_hal::discover()
                .usb_domes
                .into_iter()
                .map(|d| d.spec)
                .collect(),
        };
        for s in specs {
            let dome = s
                .parse::<DomeSpec>()
                .expect("spec")
                .open(&bench, opts)
                .expect("hardware dome");
            domes.push((s, dome));
        }
    }
    for (name, mut dome) in domes {
        println!("dome backend: {name}");
        dome_conformance(&name, &mut dome);
    }
}

#[test]
fn every_camera_backend_conforms() {
    let bench = SimBench::new();
    let dirs = wedgelight_hal::geodesic::default_dome();
    let mut cams: Vec<(String, DynCamera)> = Vec::new();
    for spec in ["mock:64x48", "mock:33x17,bits=16"] {
        let cam = spec
            .parse::<CameraSpec>()
            .expect("spec")
            .open(&bench, card(dirs.clone()))
            .expect("mock");
        cams.push((spec.into(), cam));
    }
    if hardware() {
        let specs: Vec<String> = match std::env::var("WEDGELIGHT_CAMERA") {
            Ok(s) => vec![s],
            Err(_) => wedgelight_hal::discover()
                .cameras
                .into_iter()
                .map(|c| c.spec)
                .collect(),
        };
        for s in specs {
            let cam = s
                .parse::<CameraSpec>()
                .expect("spec")
                .open(&bench, card(dirs.clone()))
                .expect("hardware camera");
            cams.push((s, cam));
        }
    }
    for (name, mut cam) in cams {
        println!("camera backend: {name}");
        camera_conformance(&name, &mut cam);
    }
}

/// The fake GigE Vision camera of Debian's aravis-tools, serving on the
/// loopback interface for as long as this lives.
mod fake_gv {
    use super::*;

    pub struct FakeGv(Child);
    impl Drop for FakeGv {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }

    /// One fake camera at a time: they all listen on 127.0.0.1:3956.
    pub static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

    /// Starts it with `extra` arguments, and waits until Aravis sees it.
    pub fn start(extra: &[&str]) -> FakeGv {
        let child = Command::new("arv-fake-gv-camera-0.8")
            .args(["-i", "127.0.0.1", "-s", "WL01"])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("arv-fake-gv-camera-0.8 must be installed (Debian package aravis-tools)");
        let fake = FakeGv(child);
        for _ in 0..100 {
            if wedgelight_hal::genicam::list_cameras()
                .iter()
                .any(|c| c.id == "Aravis-Fake-WL01")
            {
                return fake;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("the fake GigE Vision camera did not appear on 127.0.0.1");
    }
}

#[test]
fn the_fake_gige_vision_camera_conforms() {
    if !wedgelight_hal::genicam::fake_camera_can_run() {
        return;
    }
    let _one = fake_gv::ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    let _fake = fake_gv::start(&[]);
    let bench = SimBench::new();
    let dirs = wedgelight_hal::geodesic::default_dome();
    // By the id discovery gives, and by address.
    for spec in ["genicam:Aravis-Fake-WL01", "genicam:127.0.0.1"] {
        let mut cam = spec
            .parse::<CameraSpec>()
            .expect("spec")
            .open(&bench, card(dirs.clone()))
            .expect("the fake camera opens");
        println!("camera backend: {spec}");
        camera_conformance(spec, &mut cam);
    }
    let mut cam = "genicam:Aravis-Fake-WL01"
        .parse::<CameraSpec>()
        .expect("spec")
        .open(&bench, card(dirs))
        .expect("opens");
    let caps = cam.capabilities().expect("caps");
    assert_eq!(caps.name, "Aravis Fake");
    // Every format it offers, delivered at its depth.
    for format in caps.formats.clone() {
        let a = cam
            .configure(&CameraSettings {
                pixel_format: Some(format),
                exposure_ms: Some(5.0),
                ..CameraSettings::default()
            })
            .expect("format");
        assert_eq!(a.pixel_format, format);
        assert!((a.exposure_ms.expect("applied") - 5.0).abs() < 0.01);
        assert_eq!(a.gain, 1.0, "{a:?}");
        let f = cam.capture(&CaptureRequest::default()).expect("frame");
        assert!(f.is_consistent() && f.format == format, "{format:?}");
        assert!(f.meta.camera_frame_id.is_some() && f.meta.camera_timestamp_ns.is_some());
        assert!(
            f.mean_fraction() > 0.01,
            "{format:?}: the fake's pattern is not black"
        );
    }
    // Frame ids advance: each frame is a new exposure.
    let a = cam.capture(&CaptureRequest::default()).expect("a");
    let b = cam.capture(&CaptureRequest::default()).expect("b");
    assert!(b.meta.camera_frame_id > a.meta.camera_frame_id);
    let e = cam
        .configure(&CameraSettings {
            exposure_ms: Some(1e9),
            ..CameraSettings::default()
        })
        .expect_err("out of range");
    assert_eq!(e.kind, ErrorKind::InvalidConfiguration, "{e}");
    assert!(e.message.contains("outside"), "{e}");
    // Its gain is only in raw device units: left as it is, and other gains refused.
    let e = cam
        .configure(&CameraSettings {
            gain: 2.0,
            ..CameraSettings::default()
        })
        .expect_err("raw gain");
    assert_eq!(e.kind, ErrorKind::InvalidConfiguration, "{e}");
    assert!(e.message.contains("GainRaw"), "{e}");
}

#[test]
fn a_fake_camera_that_dies_is_disconnected_and_lost_packets_are_corrupt_or_resent() {
    if !wedgelight_hal::genicam::fake_camera_can_run() {
        return;
    }
    let _one = fake_gv::ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    let bench = SimBench::new();
    let dirs = wedgelight_hal::geodesic::default_dome();
    let open = || {
        "genicam:Aravis-Fake-WL01"
            .parse::<CameraSpec>()
            .expect("spec")
            .open(&bench, card(dirs.clone()))
            .expect("opens")
    };
    {
        // Two packets in a thousand lost. The fake camera does not resend
        // them, so a frame that misses one is Corrupt (which the session
        // retakes), never damaged samples.
        let _lossy = fake_gv::start(&["-r", "2"]);
        let mut cam = open();
        cam.configure(&CameraSettings {
            pixel_format: Some(wedgelight_hal::PixelFormat::Grey8),
            ..CameraSettings::default()
        })
        .expect("configure");
        let (mut good, mut corrupt) = (0, 0);
        for _ in 0..20 {
            match cam.capture(&CaptureRequest::default()) {
                Ok(f) => {
                    assert!(f.is_consistent());
                    good += 1;
                }
                Err(e) => {
                    assert_eq!(e.kind, ErrorKind::Corrupt, "{e}");
                    corrupt += 1;
                }
            }
        }
        println!("lossy fake camera: {good} frames complete, {corrupt} corrupt");
        assert!(good > 0 && corrupt > 0, "{good} good, {corrupt} corrupt");
    }
    let fake = fake_gv::start(&[]);
    let mut cam = open();
    cam.configure(&CameraSettings {
        exposure_ms: Some(2.0),
        ..CameraSettings::default()
    })
    .expect("configure");
    cam.capture(&CaptureRequest::default()).expect("alive");
    drop(fake);
    let e = cam
        .capture(&CaptureRequest::default())
        .expect_err("the camera is gone");
    assert_eq!(e.kind, ErrorKind::Disconnected, "{e}");
}

#[test]
fn simulated_faults_map_to_kinds() {
    let bench = SimBench::new();
    let faults = DomeFaults {
        silent_after: Some(2),
        ..DomeFaults::default()
    };
    let mut dome = bench.dome(wedgelight_hal::geodesic::default_dome(), faults);
    dome.light(0, 255).expect("1");
    dome.light(1, 255).expect("2");
    assert_eq!(
        dome.light(2, 255).expect_err("silent").kind,
        ErrorKind::Timeout
    );
    let mut cam = bench.camera(
        card(vec![[0.0, 0.0, 1.0]])(16, 16),
        SimCameraConfig {
            disconnect_after: Some(1),
            ..SimCameraConfig::default()
        },
    );
    cam.capture(&CaptureRequest::default()).expect("first");
    let e: DeviceError = cam.capture(&CaptureRequest::default()).expect_err("gone");
    assert_eq!(e.kind, ErrorKind::Disconnected);
}
