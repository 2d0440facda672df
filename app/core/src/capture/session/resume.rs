//! The capture folder at the start: a new one, or the capture to resume,
//! checked against the devices and settings of now and re-verified.

use std::path::Path;

use rayon::prelude::*;
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::capture::{
    self, CameraRecord, CaptureState, DomeRecord, FrameState, Manifest,
};
use wedgelight_processing::Vec3;

use super::options::{folder_err, Event, SessionError, SessionOptions};
use super::Devices;
use crate::error::{Part, Sentence};
use crate::Setting;

/// Removes temporary files a crash may have left: only those of the files
/// a capture writes (`.NAME.tmp`), never another's (a `process` writing
/// into the capture folder, a file of the user's).
fn clean_temporaries(dir: &Path, m: &Manifest) {
    let ours = |name: &str| {
        [
            capture::MANIFEST_NAME,
            capture::LP_NAME,
            capture::CALIBRATION_NAME,
        ]
        .contains(&name)
            || m.frames.iter().any(|f| f.file == name)
    };
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let written = name
                .strip_prefix('.')
                .and_then(|n| n.strip_suffix(".tmp"))
                .is_some_and(ours);
            if written {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// Opens or creates the capture folder's manifest. On a resume, checks that
/// the devices are the ones the capture began with and re-verifies every
/// saved frame, marking for retake any that does not verify.
pub(super) fn prepare(
    opts: &SessionOptions,
    devices: &Devices,
    events: &mut dyn FnMut(Event),
) -> Result<(Manifest, usize), SessionError> {
    let out = &opts.out;
    let has_manifest = Manifest::exists_in(out);
    if has_manifest && !opts.resume {
        return Err(folder_err(crate::sentence!(
            format!(
                "{} already holds a capture; continue it with ",
                out.display()
            ),
            Setting::Resume,
            ", or choose another ",
            Setting::Out,
        )));
    }
    if !has_manifest {
        return new_capture(opts, devices).map(|m| (m, 0));
    }
    let mut m = Manifest::read(out).map_err(|e| folder_err(e.to_string()))?;
    clean_temporaries(out, &m);
    let resume = Resume {
        out,
        manifest: &m,
        opts,
    };
    resume.check_dome(&devices.dome, &devices.directions)?;
    resume.check_camera(&devices.camera)?;
    if m.level != opts.level {
        return Err(resume.refuse(
            format!(
                "its LEDs were driven at level {}, not {}",
                m.level, opts.level
            ),
            same_settings(Setting::Level, &m.level.to_string()),
        ));
    }
    // The same devices: they may have been found at another port this time.
    m.dome.spec.clone_from(&devices.dome.spec);
    m.camera.spec.clone_from(&devices.camera.spec);
    let kept = reverify(&mut m, out, events);
    Ok((m, kept))
}

/// A fresh manifest in a new or empty folder, every frame pending.
fn new_capture(opts: &SessionOptions, devices: &Devices) -> Result<Manifest, SessionError> {
    let out = &opts.out;
    if out.exists() && std::fs::read_dir(out).map_or(true, |mut d| d.next().is_some()) {
        return Err(folder_err(crate::sentence!(
            format!(
                "{} exists and is not a capture folder; choose an empty or new ",
                out.display()
            ),
            Setting::Out,
        )));
    }
    std::fs::create_dir_all(out)
        .map_err(|e| folder_err(format!("cannot create {}: {e}", out.display())))?;
    Ok(Manifest::new(
        opts.subject,
        devices.dome.clone(),
        devices.camera.clone(),
        &devices.directions,
        opts.level,
        opts.settle_ms,
    ))
}

/// How to resume with the capture's own settings, named in refusals.
/// "give SETTING VALUE, or resume without it, to take the capture's own".
fn same_settings(setting: Setting, value: &str) -> Sentence {
    crate::sentence!(
        "give ",
        setting,
        format!(" {value}, or resume without setting it, to take the capture's own"),
    )
}

/// A capture to resume, checked against the devices and settings of now.
/// Each difference is named with how to match it: the devices, or the
/// settings (which `--resume` alone takes from the manifest).
struct Resume<'a> {
    out: &'a Path,
    manifest: &'a Manifest,
    opts: &'a SessionOptions,
}

impl Resume<'_> {
    fn refuse(&self, what: String, fix: impl Into<Sentence>) -> SessionError {
        let mut parts = vec![Part::from(format!(
            "cannot resume the capture in {}: {what}; ",
            self.out.display()
        ))];
        parts.extend(fix.into().into_parts());
        folder_err(Sentence::from_parts(parts))
    }

    /// The subject, the dome and its LEDs' directions.
    fn check_dome(&self, dome: &DomeRecord, directions: &[[f64; 3]]) -> Result<(), SessionError> {
        let m = self.manifest;
        if m.subject != self.opts.subject {
            return Err(self.refuse(
                format!(
                    "it is a {:?} capture, not a {:?} one",
                    m.subject, self.opts.subject
                ),
                "resume it with the command that began it (capture or calibrate)",
            ));
        }
        if m.dome.led_count != dome.led_count || m.dome.model != dome.model {
            return Err(self.refuse(
                format!(
                    "it was taken with the dome {} ({} LEDs), and the dome now is {} ({} LEDs)",
                    m.dome.model, m.dome.led_count, dome.model, dome.led_count
                ),
                format!("connect the dome it was taken with ({})", m.dome.spec),
            ));
        }
        for (f, d) in m.frames.iter().zip(directions) {
            let a = Vec3::new(
                f.direction[0] as f32,
                f.direction[1] as f32,
                f.direction[2] as f32,
            );
            let b = Vec3::new(d[0] as f32, d[1] as f32, d[2] as f32);
            if wedgelight_processing::geometry::angle_deg(a, b) > 0.5 {
                return Err(self.refuse(
                    format!("the dome reports another direction for LED {}", f.led),
                    format!(
                        "connect the dome it was taken with ({}), or recalibrate its geometry",
                        m.dome.spec
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The camera, its frames' size and format, exposure, gain and aperture.
    fn check_camera(&self, camera: &CameraRecord) -> Result<(), SessionError> {
        let c = &self.manifest.camera;
        if c.name != camera.name {
            return Err(self.refuse(
                format!(
                    "it was taken with the camera {} ({}), and the camera now is {}",
                    c.name, c.spec, camera.name
                ),
                format!("connect the camera it was taken with ({})", c.spec),
            ));
        }
        if (c.width, c.height) != (camera.width, camera.height) {
            return Err(self.refuse(
                format!(
                    "its frames are {}x{}, and the camera now gives {}x{}",
                    c.width, c.height, camera.width, camera.height
                ),
                "set the camera back to the resolution the capture began with",
            ));
        }
        if (c.pixel_format.as_str(), c.bits) != (camera.pixel_format.as_str(), camera.bits) {
            return Err(self.refuse(
                format!(
                    "its frames are {} ({} bits), and the camera now gives {} ({} bits)",
                    c.pixel_format, c.bits, camera.pixel_format, camera.bits
                ),
                same_settings(Setting::PixelFormat, &c.pixel_format.to_string()),
            ));
        }
        self.check_exposure(camera)
    }

    /// Exposure, gain and aperture. When the same request now gives another
    /// value, no flag helps: the camera itself was changed (its shutter
    /// dial, its own gain setting).
    fn check_exposure(&self, camera: &CameraRecord) -> Result<(), SessionError> {
        let c = &self.manifest.camera;
        let ms = |v: Option<f64>| v.map_or_else(|| "automatic".to_owned(), |v| format!("{v} ms"));
        if c.exposure_ms_applied != camera.exposure_ms_applied {
            let fix = if c.exposure_ms_requested == camera.exposure_ms_requested {
                Sentence::from(format!(
                    "set the camera back so that it applies {} (its exposure mode or shutter)",
                    ms(c.exposure_ms_applied)
                ))
            } else {
                let flag = c
                    .exposure_ms_requested
                    .map_or_else(|| "0".to_owned(), |v| v.to_string());
                same_settings(Setting::ExposureMs, &flag)
            };
            return Err(self.refuse(
                format!(
                    "it was exposed {}, and the camera now applies {}",
                    ms(c.exposure_ms_applied),
                    ms(camera.exposure_ms_applied)
                ),
                fix,
            ));
        }
        if (c.gain - camera.gain).abs() > 1e-9 {
            let asked = c.gain_requested.unwrap_or(c.gain);
            let fix = if camera.gain_requested == Some(asked) {
                Sentence::from(format!(
                    "set the camera's own gain back so that it applies {}",
                    c.gain
                ))
            } else {
                same_settings(Setting::Gain, &asked.to_string())
            };
            return Err(self.refuse(
                format!(
                    "it was taken at gain {}, and the camera now applies gain {}",
                    c.gain, camera.gain
                ),
                fix,
            ));
        }
        if c.f_number != camera.f_number {
            let f = |v: Option<f64>| v.map_or_else(|| "unknown".to_owned(), |v| format!("f/{v}"));
            let fix = match c.f_number_requested {
                Some(v) if camera.f_number_requested != Some(v) => {
                    same_settings(Setting::FNumber, &v.to_string())
                }
                _ => Sentence::from(format!("set the lens back to {}", f(c.f_number))),
            };
            return Err(self.refuse(
                format!(
                    "it was taken at aperture {}, and the lens is now at {}",
                    f(c.f_number),
                    f(camera.f_number)
                ),
                fix,
            ));
        }
        Ok(())
    }
}

/// Re-verifies every saved frame, in parallel, and marks those that fail
/// for retaking; returns how many frames are kept.
fn reverify(m: &mut Manifest, out: &Path, events: &mut dyn FnMut(Event)) -> usize {
    let saved: Vec<usize> = m
        .frames
        .iter()
        .filter(|f| matches!(f.state, FrameState::Ok | FrameState::Dark))
        .map(|f| f.led)
        .collect();
    let failures: Vec<(usize, String)> = saved
        .par_iter()
        .filter_map(|&led| m.verify_frame(out, led).err().map(|e| (led, e)))
        .collect();
    for (led, why) in failures {
        events(Event::Warning(format!("LED {led} will be retaken: {why}")));
        let f = &mut m.frames[led];
        f.state = FrameState::Pending;
        f.sha256 = None;
        f.bytes = None;
    }
    let kept = m
        .frames
        .iter()
        .filter(|f| f.state != FrameState::Pending)
        .count();
    if kept < m.frames.len() {
        m.state = CaptureState::InProgress;
    }
    kept
}

/// The calibration to record with the capture, checked against the dome's
/// LEDs before anything is written: a wrong one must leave no folder behind.
pub(super) fn check_calibration(
    opts: &SessionOptions,
    directions: &[[f64; 3]],
    events: &mut dyn FnMut(Event),
) -> Result<Option<LightCalibration>, SessionError> {
    let Some(path) = &opts.calibration else {
        return Ok(None);
    };
    let cal = LightCalibration::load(path).map_err(|e| folder_err(e.to_string()))?;
    let dirs: Vec<Vec3> = directions
        .iter()
        .map(|d| Vec3::new(d[0] as f32, d[1] as f32, d[2] as f32))
        .collect();
    let matched = cal.match_lights(&dirs);
    let used = matched.iter().flatten().count();
    if used < cal.lights.len() {
        return Err(folder_err(format!(
            "calibration {} has {} lights and only {used} match this dome's LEDs (within 1 degree); it belongs to another dome",
            path.display(),
            cal.lights.len()
        )));
    }
    let missing: Vec<usize> = matched
        .iter()
        .enumerate()
        .filter(|(_, m)| m.is_none())
        .map(|(i, _)| i)
        .collect();
    if !missing.is_empty() {
        events(Event::Warning(format!(
            "calibration {} has no entry for LEDs {missing:?} (they failed during calibration); processing will leave them out",
            path.display()
        )));
    }
    Ok(Some(cal))
}
