//! The lights stage: what INPUT is (a capture folder or a `.lp`), its lights and images.

use std::path::{Path, PathBuf};

use wedgelight_processing::calibration;
use wedgelight_processing::capture::{CaptureState, FrameState, Manifest};
use wedgelight_processing::dome::{DomeGeometry, NearGeometry};
use wedgelight_processing::geometry::angle_deg;
use wedgelight_processing::lp::LightFile;
use wedgelight_processing::transfer::TransferRequest;
use wedgelight_processing::Vec3;

use super::report::ExcludedLed;
use crate::CliError;

/// What INPUT resolved to.
pub(crate) struct Input {
    /// Names the input in messages and the report.
    pub(crate) path: PathBuf,
    pub(crate) lights: LightFile,
    /// For a capture folder: the LEDs used, in order, and the folder's own calibration.
    pub(crate) capture: Option<CaptureInput>,
}

pub(crate) struct CaptureInput {
    pub(crate) leds: Vec<usize>,
    /// From the manifest's `mm-per-pixel` detail.
    pub(crate) mm_per_pixel: Option<f64>,
    pub(crate) calibration: Option<PathBuf>,
    pub(crate) excluded: Vec<ExcludedLed>,
    /// The frames' transfer as the manifest records it (`None`: written before it was).
    pub(crate) transfer: Option<String>,
    /// The LED count of the dome, and the near-light geometry the capture
    /// recorded, for the LEDs used (in `leds` order).
    pub(crate) dome_leds: usize,
    pub(crate) geometry: Option<NearGeometry>,
}

/// A capture folder through its manifest: complete, each usable frame
/// present at its recorded size (the PNG decoder checks the rest).
fn read_capture_folder(dir: &Path) -> Result<Input, CliError> {
    let manifest = Manifest::read(dir)?;
    let (ok, dark, faulty, pending) = manifest.counts();
    if manifest.state != CaptureState::Complete || pending > 0 {
        return Err(CliError::new(format!(
            "capture folder {} is incomplete ({} of {} frames); finish it with `wedgelight capture ... --out {} --resume`",
            dir.display(),
            ok + dark + faulty,
            manifest.frames.len(),
            dir.display()
        )));
    }
    for f in manifest.frames.iter().filter(|f| f.state == FrameState::Ok) {
        let path = dir.join(&f.file);
        let len = std::fs::metadata(&path).map(|m| m.len()).map_err(|e| {
            CliError::new(format!(
                "capture folder {}: frame {} is missing ({e})",
                dir.display(),
                path.display()
            ))
        })?;
        if Some(len) != f.bytes {
            return Err(CliError::new(format!(
                "capture folder {}: frame {} has {len} bytes but the manifest recorded {:?}; it was changed or damaged after capture",
                dir.display(),
                path.display(),
                f.bytes.unwrap_or(0)
            )));
        }
    }
    let excluded = manifest
        .frames
        .iter()
        .filter(|f| f.state != FrameState::Ok)
        .map(|f| ExcludedLed {
            led: f.led,
            reason: match f.state {
                FrameState::Dark => "the LED gave no light during capture".to_owned(),
                FrameState::Faulty => "the dome reported the LED faulty".to_owned(),
                _ => "not captured".to_owned(),
            },
        })
        .collect();
    let calibration = manifest.calibration.as_ref().map(|c| dir.join(&c.file));
    Ok(Input {
        path: dir.join(wedgelight_processing::capture::MANIFEST_NAME),
        lights: manifest.light_file(dir),
        capture: Some(CaptureInput {
            leds: manifest.usable_leds(),
            mm_per_pixel: manifest
                .metadata
                .get("mm-per-pixel")
                .and_then(|v| v.trim().parse::<f64>().ok())
                .filter(|v| *v > 0.0 && v.is_finite()),
            calibration,
            excluded,
            transfer: manifest.camera.transfer.clone(),
            dome_leds: manifest.dome.led_count,
            geometry: manifest
                .dome
                .geometry
                .as_ref()
                .and_then(|g| g.subset(&manifest.usable_leds())),
        }),
    })
}

/// The light model: near point sources from `--dome-geometry` or the
/// capture's record, else distant lights. Returns the geometry (for the
/// lights in order) and where it came from.
pub(crate) fn near_geometry(
    dome_file: Option<&Path>,
    lights: usize,
    capture: Option<&CaptureInput>,
) -> Result<Option<(NearGeometry, String)>, CliError> {
    if let Some(path) = dome_file {
        // A capture's dome file lists every LED of the dome; use those captured.
        let expected = capture.map_or(lights, |c| c.dome_leds);
        return Ok(match DomeGeometry::read(path, expected)? {
            DomeGeometry::Directional => None,
            DomeGeometry::Near(g) => {
                let g = match capture {
                    Some(c) => g.subset(&c.leds).ok_or_else(|| {
                        CliError::new(format!(
                            "dome file {} has fewer LEDs than the capture uses",
                            path.display()
                        ))
                    })?,
                    None => g,
                };
                Some((g, format!("--dome-geometry {}", path.display())))
            }
        });
    }
    Ok(capture.and_then(|c| {
        c.geometry
            .clone()
            .map(|g| (g, "the capture manifest's dome geometry".to_owned()))
    }))
}

/// The transfer request for the frames, and why when it is not `auto`:
/// `--input-transfer` first, then a capture folder's own record (its
/// frames are linear, so nothing is guessed).
pub(crate) fn frames_transfer(
    given: TransferRequest,
    capture: Option<&CaptureInput>,
    manifest: &Path,
) -> Result<(TransferRequest, String), CliError> {
    if given != TransferRequest::Auto {
        return Ok((given, format!("--input-transfer {given}")));
    }
    let Some(c) = capture else {
        return Ok((TransferRequest::Auto, String::new()));
    };
    match &c.transfer {
        Some(t) => {
            let request = t.parse::<TransferRequest>().map_err(|_| {
                CliError::new(format!(
                    "capture manifest {} records the frames' transfer as {t:?}, which is not auto, linear, srgb or gamma:G",
                    manifest.display()
                ))
            })?;
            Ok((request, format!("the capture manifest records {t} frames")))
        }
        None => Ok((
            TransferRequest::Linear,
            "a capture folder written before transfers were recorded: its frames are linear"
                .to_owned(),
        )),
    }
}

pub(crate) fn resolve_input(input: &Path) -> Result<Input, CliError> {
    if input.is_dir() && Manifest::exists_in(input) {
        return read_capture_folder(input);
    }
    let lp_path = resolve_lp(input, "input")?;
    let lights = LightFile::read(&lp_path)?;
    Ok(Input {
        path: lp_path,
        lights,
        capture: None,
    })
}

/// Finds the `.lp` file for INPUT: the file itself or the only one in a folder.
pub fn resolve_lp(input: &Path, what: &str) -> Result<PathBuf, CliError> {
    if input.is_file() {
        return Ok(input.to_path_buf());
    }
    if !input.exists() {
        return Err(CliError::new(format!(
            "{what} {} does not exist",
            input.display()
        )));
    }
    let entries = std::fs::read_dir(input)
        .map_err(|e| CliError::new(format!("{what} {} cannot be read: {e}", input.display())))?;
    let mut lps: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x.eq_ignore_ascii_case("lp")))
        .collect();
    lps.sort();
    match lps.len() {
        1 => Ok(lps.remove(0)),
        0 => Err(CliError::new(format!(
            "{what} {} holds no .lp light file",
            input.display()
        ))),
        n => Err(CliError::new(format!(
            "{what} {} holds {n} .lp light files ({}); name the one to use",
            input.display(),
            lps.iter()
                .filter_map(|p| p.file_name().map(|f| f.to_string_lossy().into_owned()))
                .collect::<Vec<_>>()
                .join(", ")
        ))),
    }
}

pub(crate) fn check_same_lights(
    white: &[Vec3],
    capture: &[Vec3],
    white_lp: &Path,
) -> Result<(), CliError> {
    if white.len() != capture.len() {
        return Err(CliError::new(format!(
            "white-sheet light file {} has {} lights but the capture has {}",
            white_lp.display(),
            white.len(),
            capture.len()
        )));
    }
    for (j, (a, b)) in white.iter().zip(capture).enumerate() {
        let angle = angle_deg(*a, *b);
        if angle > calibration::DIRECTION_TOLERANCE_DEG {
            return Err(CliError::new(format!(
                "white-sheet light file {} differs from the capture's at light {j} by {angle:.1} degrees; use a white sheet taken with the same dome",
                white_lp.display()
            )));
        }
    }
    Ok(())
}
