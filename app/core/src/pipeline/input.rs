//! The lights stage: what INPUT is (a capture folder or a `.lp`), its lights and images.

use std::path::{Path, PathBuf};

use wedgelight_processing::calibration;
use wedgelight_processing::capture::{CaptureState, FrameState, Manifest};
use wedgelight_processing::dome::NearGeometry;
use wedgelight_processing::geometry::angle_deg;
use wedgelight_processing::lp::LightFile;
use wedgelight_processing::transfer::TransferRequest;
use wedgelight_processing::Vec3;

use super::report::ExcludedLed;
use super::Options;
use crate::outputs::InputFile;
use crate::Error;
use crate::{Sentence, Setting};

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

/// Whether the frame files are hashed against the manifest before use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum FrameCheck {
    /// Every usable frame's SHA-256 against the manifest's.
    Hash,
    /// Sizes only: the caller hands over the samples, decoded as the
    /// capture saved each frame, so the files are not read at all.
    SizesOnly,
}

/// A capture folder through its manifest: complete, each usable frame
/// present at its recorded size (the PNG decoder checks the rest), and
/// with `check`, each frame hashed.
fn read_capture_folder(dir: &Path, check: FrameCheck) -> Result<Input, Error> {
    let manifest = Manifest::read(dir)?;
    let (ok, dark, faulty, pending) = manifest.counts();
    if manifest.state != CaptureState::Complete || pending > 0 {
        return Err(Error::new(crate::sentence!(
            format!(
                "capture folder {} is incomplete ({} of {} frames); finish the capture into {} with ",
                dir.display(),
                ok + dark + faulty,
                manifest.frames.len(),
                dir.display(),
            ),
            Setting::Resume,
        )));
    }
    for f in manifest.frames.iter().filter(|f| f.state == FrameState::Ok) {
        let path = dir.join(&f.file);
        let len = std::fs::metadata(&path).map(|m| m.len()).map_err(|e| {
            Error::new(format!(
                "capture folder {}: frame {} is missing ({e})",
                dir.display(),
                path.display()
            ))
        })?;
        if Some(len) != f.bytes {
            return Err(Error::new(format!(
                "capture folder {}: frame {} has {len} bytes but the manifest recorded {:?}; it was changed or damaged after capture",
                dir.display(),
                path.display(),
                f.bytes.unwrap_or(0)
            )));
        }
    }
    if check == FrameCheck::Hash {
        verify_frames(dir, &manifest)?;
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
    let calibration = manifest
        .calibration
        .as_ref()
        .map(|c| calibration_inside(dir, &c.file))
        .transpose()?;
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
            geometry: super::near::manifest_geometry(&manifest, dir)?,
        }),
    })
}

/// The frames of capture folder `dir` hashed against its manifest (see
/// [`verify_frames`]), for a run that skipped it at first ([`FrameCheck::SizesOnly`]).
pub(crate) fn verify_capture_frames(dir: &Path) -> Result<(), Error> {
    verify_frames(dir, &Manifest::read(dir)?)
}

/// Each usable frame's SHA-256 against the manifest's, on all cores, so
/// that a frame changed since the capture is named before any is used.
/// Reading ahead of the decoder costs little: it fills the page cache
/// the decoder then reads from.
fn verify_frames(dir: &Path, manifest: &Manifest) -> Result<(), Error> {
    use rayon::prelude::*;
    manifest
        .frames
        .par_iter()
        .filter(|f| f.state == FrameState::Ok)
        .try_for_each(|f| {
            let path = dir.join(&f.file);
            let (_, sum) = wedgelight_processing::capture::sha256_file(&path).map_err(|e| {
                Error::new(format!(
                    "capture folder {}: frame {} cannot be read ({e})",
                    dir.display(),
                    path.display()
                ))
            })?;
            if f.sha256.as_deref().is_some_and(|s| s.eq_ignore_ascii_case(&sum)) {
                Ok(())
            } else {
                Err(Error::new(format!(
                    "capture folder {}: frame {} does not match the SHA-256 its manifest recorded; it was changed or damaged after capture",
                    dir.display(),
                    path.display()
                )))
            }
        })
}

/// The manifest's calibration file, which must lie in the capture folder
/// (the manifest gives a plain name; a link must not lead elsewhere).
fn calibration_inside(dir: &Path, file: &str) -> Result<PathBuf, Error> {
    let path = dir.join(file);
    let (Ok(resolved), Ok(folder)) = (std::fs::canonicalize(&path), std::fs::canonicalize(dir))
    else {
        // Missing: the calibration stage says so, naming it.
        return Ok(path);
    };
    if resolved.parent() == Some(folder.as_path()) {
        Ok(path)
    } else {
        Err(Error::new(format!(
            "capture folder {}: its calibration file {} leads outside the folder (to {}); a capture folder carries its own calibration",
            dir.display(),
            path.display(),
            resolved.display()
        )))
    }
}

/// Every file the run reads that could lie in its output folder: the
/// light file or manifest, the frames, the capture's calibration, and
/// what the flags name (a white sheet's light file and images too).
pub(crate) fn files_read(
    opts: &Options,
    lp_path: &Path,
    lights: &LightFile,
    capture: Option<&CaptureInput>,
) -> Vec<InputFile> {
    let file = |path: &Path, what: Sentence| InputFile {
        path: path.to_path_buf(),
        what,
    };
    let mut files = vec![file(
        lp_path,
        Sentence::from(if capture.is_some() {
            "its capture manifest"
        } else {
            "its light file"
        }),
    )];
    files.extend(
        lights
            .images()
            .iter()
            .map(|p| file(p, "a frame of its input".into())),
    );
    if let Some(c) = capture.and_then(|c| c.calibration.as_deref()) {
        files.push(file(c, "the capture's calibration".into()));
    }
    let named = [
        (opts.process.mask.as_deref(), Setting::Mask),
        (opts.process.calibration_file(), Setting::Calibration),
        (opts.process.light_intensities(), Setting::LightIntensities),
        (opts.process.dome_geometry.as_deref(), Setting::DomeGeometry),
    ];
    files.extend(
        named
            .iter()
            .filter_map(|(p, what)| p.map(|p| file(p, Sentence::from(*what)))),
    );
    if let Some(white) = opts.process.white() {
        // Unreadable ones are named by the calibration stage.
        if let Ok(lp) = resolve_lp(white, "white-sheet folder") {
            if let Ok(w) = LightFile::read(&lp) {
                files.extend(
                    w.images()
                        .iter()
                        .map(|p| file(p, crate::sentence!("a frame of ", Setting::White))),
                );
            }
            files.push(file(
                &lp,
                crate::sentence!("the light file of ", Setting::White),
            ));
        }
    }
    files
}

/// The transfer request for the frames, and why when it is not `auto`:
/// `--input-transfer` first, then a capture folder's own record (its
/// frames are linear, so nothing is guessed).
pub(crate) fn frames_transfer(
    given: TransferRequest,
    capture: Option<&CaptureInput>,
    manifest: &Path,
) -> Result<(TransferRequest, String), Error> {
    if given != TransferRequest::Auto {
        return Ok((given, format!("the input transfer asked for ({given})")));
    }
    let Some(c) = capture else {
        return Ok((TransferRequest::Auto, String::new()));
    };
    match &c.transfer {
        Some(t) => {
            let request = t.parse::<TransferRequest>().map_err(|_| {
                Error::new(format!(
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

pub(crate) fn resolve_input(input: &Path, check: FrameCheck) -> Result<Input, Error> {
    if input.is_dir() && Manifest::exists_in(input) {
        return read_capture_folder(input, check);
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
pub fn resolve_lp(input: &Path, what: &str) -> Result<PathBuf, Error> {
    if input.is_file() {
        return Ok(input.to_path_buf());
    }
    if !input.exists() {
        return Err(Error::new(format!(
            "{what} {} does not exist",
            input.display()
        )));
    }
    if let Ok(meta) = std::fs::metadata(input) {
        if !meta.is_dir() {
            // A device or FIFO: say what it is, not the OS's "Not a directory".
            return Err(Error::new(format!(
                "{what} {} is {}, not a folder or a .lp light file",
                input.display(),
                wedgelight_processing::small_file::kind_of(meta.file_type())
            )));
        }
    }
    let entries = std::fs::read_dir(input)
        .map_err(|e| Error::new(format!("{what} {} cannot be read: {e}", input.display())))?;
    let mut lps: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x.eq_ignore_ascii_case("lp")))
        .collect();
    lps.sort();
    match lps.len() {
        1 => Ok(lps.remove(0)),
        0 => Err(Error::new(format!(
            "{what} {} holds no .lp light file",
            input.display()
        ))),
        n => Err(Error::new(format!(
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
) -> Result<(), Error> {
    if white.len() != capture.len() {
        return Err(Error::new(format!(
            "white-sheet light file {} has {} lights but the capture has {}",
            white_lp.display(),
            white.len(),
            capture.len()
        )));
    }
    for (j, (a, b)) in white.iter().zip(capture).enumerate() {
        let angle = angle_deg(*a, *b);
        if angle > calibration::DIRECTION_TOLERANCE_DEG {
            return Err(Error::new(format!(
                "white-sheet light file {} differs from the capture's at light {j} by {angle:.1} degrees; use a white sheet taken with the same dome",
                white_lp.display()
            )));
        }
    }
    Ok(())
}
