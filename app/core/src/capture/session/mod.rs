//! The capture session: one LED at a time, light, settle, capture, switch
//! off, hand the frame to a writer thread, and record it in the manifest.
//! The CLI's `capture` and `calibrate` and the kiosk all run this.
//!
//! Nothing is lost: each frame file is written to a temporary name, synced
//! and renamed before the manifest (rewritten atomically after every frame)
//! calls it done, so after a crash, a pulled cable or an abort, `resume`
//! re-verifies what is on disk and retakes only what is missing.

mod leds;
mod options;
mod resume;
mod writer;

pub use leds::take_frame;
pub use options::{Control, Event, SessionError, SessionOptions, Summary};

use std::time::Instant;

use wedgelight_hal::{Camera, CameraSettings, DeviceError, Dome};
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::capture::{
    self, CalibrationRecord, CameraRecord, DomeRecord, FrameState, Manifest,
};
use wedgelight_processing::Vec3;

use leds::{complete, LedLoop};
use options::{device_error, folder_err};
use resume::{check_calibration, prepare};
use writer::{FrameWriter, Tally};

/// The devices as the manifest records them, read once at the start.
struct Devices {
    directions: Vec<[f64; 3]>,
    dome: DomeRecord,
    camera: CameraRecord,
}

impl Devices {
    /// Asks the dome and the camera who they are, and configures the camera.
    fn open<C, D>(camera: &mut C, dome: &mut D, opts: &SessionOptions) -> Result<Self, SessionError>
    where
        C: Camera<Error = DeviceError> + ?Sized,
        D: Dome<Error = DeviceError> + ?Sized,
    {
        let setup = |e: DeviceError| device_error(&e, &opts.out, 0, 0);
        let identity = dome.identity().map_err(setup)?;
        let directions = dome.directions().map_err(setup)?;
        let caps = camera.capabilities().map_err(setup)?;
        let applied = camera
            .configure(&CameraSettings {
                exposure_ms: opts.exposure_ms,
                gain: opts.gain,
                pixel_format: opts.pixel_format,
                f_number: opts.f_number,
            })
            .map_err(|e| SessionError {
                kind: Some(e.kind),
                aborted: false,
                message: format!("{e}").into(),
            })?;
        // Near-light geometry, when the dome knows where its LEDs are and the
        // camera the width of its field.
        let geometry = match (
            dome.positions_mm().map_err(setup)?,
            camera.field_width_mm().map_err(setup)?,
        ) {
            (Some(p), Some(w)) if p.len() == identity.led_count && w > 0.0 => {
                Some(wedgelight_processing::dome::NearGeometry {
                    leds_mm: p
                        .iter()
                        .map(|q| Vec3::new(q[0] as f32, q[1] as f32, q[2] as f32))
                        .collect(),
                    image_width_mm: w,
                })
            }
            _ => None,
        };
        let dome = DomeRecord {
            spec: opts.dome_spec.clone(),
            model: identity.model.clone(),
            firmware: identity.firmware.clone(),
            led_count: identity.led_count,
            geometry,
        };
        let camera = CameraRecord {
            spec: opts.camera_spec.clone(),
            name: caps.name.clone(),
            width: applied.width,
            height: applied.height,
            pixel_format: applied.pixel_format.name().to_owned(),
            bits: applied.bits,
            exposure_ms_requested: opts.exposure_ms,
            exposure_ms_applied: applied.exposure_ms,
            auto_exposure: applied.auto_exposure,
            gain: applied.gain,
            gain_requested: Some(opts.gain),
            f_number: applied.f_number,
            f_number_requested: opts.f_number,
            // Sensor-linear for most cameras; sRGB for webcams. Recorded, so
            // that processing guesses nothing.
            transfer: Some(caps.transfer.name().to_owned()),
        };
        Ok(Self {
            directions,
            dome,
            camera,
        })
    }
}

/// Copies the calibration into the capture (it travels with it), adds the
/// metadata, and saves the manifest before the first frame.
fn record_start(
    manifest: &mut Manifest,
    opts: &SessionOptions,
    calibration: Option<&LightCalibration>,
) -> Result<(), SessionError> {
    let out = &opts.out;
    if let (Some(path), Some(cal)) = (&opts.calibration, calibration) {
        let text = cal.to_json();
        let copy = out.join(capture::CALIBRATION_NAME);
        capture::write_atomic(&copy, text.as_bytes())
            .map_err(|e| folder_err(format!("cannot write {}: {e}", copy.display())))?;
        manifest.calibration = Some(CalibrationRecord {
            source: path.display().to_string(),
            file: capture::CALIBRATION_NAME.into(),
            sha256: capture::sha256_hex(text.as_bytes()),
        });
    }
    manifest.metadata.extend(opts.metadata.clone());
    manifest
        .write(out)
        .map_err(|e| folder_err(format!("cannot save the manifest: {e}")))
}

/// Runs a capture session against any dome and camera.
pub fn run<C, D>(
    camera: &mut C,
    dome: &mut D,
    opts: &SessionOptions,
    control: &Control,
    events: &mut dyn FnMut(Event),
) -> Result<Summary, SessionError>
where
    C: Camera<Error = DeviceError> + ?Sized,
    D: Dome<Error = DeviceError> + ?Sized,
{
    let t0 = Instant::now();
    let devices = Devices::open(camera, dome, opts)?;
    let calibration = check_calibration(opts, &devices.directions, events)?;
    let (mut manifest, kept) = prepare(opts, &devices, events)?;
    record_start(&mut manifest, opts, calibration.as_ref())?;
    let total = manifest.frames.len();
    let pending: Vec<usize> = manifest
        .frames
        .iter()
        .filter(|f| f.state == FrameState::Pending)
        .map(|f| f.led)
        .collect();
    events(Event::Started { total, done: kept });
    let mut leds = LedLoop {
        opts,
        control,
        tally: Tally {
            total,
            kept,
            done: kept,
            taken: 0,
            sent: 0,
            t_loop: Instant::now(),
        },
        dark_mean: 0.0,
        lit_signals: Vec::new(),
        warnings: Vec::new(),
    };
    // A dark frame first: the reference for spotting LEDs that give no light.
    if !pending.is_empty() {
        leds.dark_mean = leds
            .dark_frame(camera, dome, events)
            .map_err(|e| device_error(&e, &opts.out, kept, total))?;
    }
    leds.lit_signals = manifest
        .frames
        .iter()
        .filter(|f| f.state == FrameState::Ok)
        .filter_map(|f| f.mean_level.map(|m| m - leds.dark_mean))
        .collect();
    let writer = FrameWriter::start(&opts.out, manifest)?;
    leds.tally.t_loop = Instant::now();
    let outcome = leds.run(camera, dome, &writer, &pending, events);
    let manifest = leds.finish(writer, outcome, events)?;
    complete(manifest, leds, t0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc::channel;
    use std::sync::Arc;
    use std::time::Duration;
    use wedgelight_hal::sim::{DomeFaults, GreyCard, SimBench, SimCameraConfig};

    fn bench_devices(
        leds: usize,
    ) -> (wedgelight_hal::sim::SimCamera, wedgelight_hal::sim::SimDome) {
        let bench = SimBench::new();
        let dirs = wedgelight_hal::geodesic::hemisphere(leds);
        let dome = bench.dome(dirs.clone(), DomeFaults::default());
        let scene = Arc::new(GreyCard {
            width: 16,
            height: 12,
            directions: dirs,
            albedo: 0.5,
        });
        // `realtime` with 2 ms exposures: slow enough to pause mid-way.
        let camera = bench.camera(
            scene,
            SimCameraConfig {
                realtime: true,
                ..SimCameraConfig::default()
            },
        );
        (camera, dome)
    }

    #[test]
    fn pause_holds_the_capture_and_abort_keeps_what_was_saved() {
        let dir = tempfile::tempdir().expect("tmp");
        let out = dir.path().join("cap");
        let opts = SessionOptions {
            out: out.clone(),
            exposure_ms: Some(2.0),
            ..SessionOptions::default()
        };
        let control = Control::new();
        let (tx, rx) = channel();
        let worker = {
            let control = Arc::clone(&control);
            let opts = opts.clone();
            std::thread::spawn(move || {
                let (mut cam, mut dome) = bench_devices(64);
                run(&mut cam, &mut dome, &opts, &control, &mut |e| {
                    let _ = tx.send(e);
                })
            })
        };
        // Pause after 10 frames are saved.
        let mut saved = 0;
        while saved < 10 {
            if let Ok(Event::Saved { done, .. }) = rx.recv() {
                saved = done;
            }
        }
        control.pause();
        let mut paused = false;
        for e in rx.iter() {
            if e == Event::Paused {
                paused = true;
                break;
            }
        }
        assert!(paused);
        let held = Manifest::read(&out).expect("manifest").counts().0;
        std::thread::sleep(Duration::from_millis(200));
        let still = Manifest::read(&out).expect("manifest").counts().0;
        assert_eq!(held, still, "no frame is taken while paused");
        assert!(held < 64);
        control.abort();
        let err = worker.join().expect("thread").expect_err("aborted");
        assert!(err.aborted);
        assert!(
            err.message.settings().any(|s| s == crate::Setting::Resume),
            "{}",
            err.message
        );
        let m = Manifest::read(&out).expect("manifest");
        let (ok, _, _, pending) = m.counts();
        assert!(ok >= 10 && pending > 0);
        for led in m.usable_leds() {
            m.verify_frame(&out, led).expect("verified");
        }
        // Resume finishes it, retaking nothing already saved.
        let (mut cam, mut dome) = bench_devices(64);
        let resumed = SessionOptions {
            resume: true,
            ..opts
        };
        let s = run(
            &mut cam,
            &mut dome,
            &resumed,
            &Control::default(),
            &mut |_| {},
        )
        .expect("resume");
        assert_eq!((s.kept, s.taken), (ok, 64 - ok));
    }

    #[test]
    fn eta_is_reported_and_shrinks() {
        let dir = tempfile::tempdir().expect("tmp");
        let opts = SessionOptions {
            out: dir.path().join("cap"),
            exposure_ms: Some(2.0),
            ..SessionOptions::default()
        };
        let (mut cam, mut dome) = bench_devices(32);
        let mut etas = Vec::new();
        run(&mut cam, &mut dome, &opts, &Control::default(), &mut |e| {
            if let Event::Saved { eta_s: Some(t), .. } = e {
                etas.push(t);
            }
        })
        .expect("capture");
        assert_eq!(etas.len(), 32);
        assert!(etas[0] > etas[31] && etas[31] == 0.0, "{etas:?}");
    }

    #[test]
    fn resume_refuses_other_devices() {
        let dir = tempfile::tempdir().expect("tmp");
        let out = dir.path().join("cap");
        let opts = SessionOptions {
            out: out.clone(),
            ..SessionOptions::default()
        };
        let (mut cam, mut dome) = bench_devices(16);
        run(&mut cam, &mut dome, &opts, &Control::default(), &mut |_| {}).expect("capture");
        let (mut cam, mut dome) = bench_devices(20);
        let resumed = SessionOptions {
            resume: true,
            ..opts
        };
        let e = run(
            &mut cam,
            &mut dome,
            &resumed,
            &Control::default(),
            &mut |_| {},
        )
        .expect_err("other dome");
        assert!(
            e.message.to_string().contains("cannot resume"),
            "{}",
            e.message
        );
    }
}
