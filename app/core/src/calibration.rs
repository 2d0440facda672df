//! The light calibration of a white-sheet capture folder, shared by
//! `wedgelight calibrate`, the demo and the kiosk.

use std::path::Path;

use wedgelight_processing::calibration::{LightCalibration, WhiteSheetOptions};
use wedgelight_processing::capture::{self, Manifest};
use wedgelight_processing::Progress;

use crate::pipeline::ProgressSink;
use crate::Error;

/// The calibration of a complete white-sheet capture folder: under the
/// near-light model when its manifest records where the LEDs are, with a
/// fall-off field when `falloff`, its progress sent to `progress` when
/// given, and a warning for every LED that gave no frame.
pub fn from_folder(
    dir: &Path,
    falloff: bool,
    progress: Option<&dyn ProgressSink>,
) -> Result<LightCalibration, Error> {
    let manifest = Manifest::read(dir)?;
    let lights = manifest.light_file(dir);
    let callback = |stage: &str, done: usize, total: usize| {
        if let Some(sink) = progress {
            sink.update(stage, done, total);
        }
    };
    let progress = Progress::new(&callback);
    let dome = wedgelight_processing::calibration::DomeIdentity {
        model: manifest.dome.model.clone(),
        firmware: manifest.dome.firmware.clone(),
        led_count: manifest.dome.led_count,
    };
    // Under the near-light model when the dome and camera recorded where
    // the LEDs are (the usable ones, in the light file's order).
    let near = crate::pipeline::near::manifest_geometry(&manifest, dir)?;
    let options = WhiteSheetOptions {
        falloff,
        near: near.as_ref(),
        ..WhiteSheetOptions::default()
    };
    // Image by image: a white sheet of any size fits.
    let mut cal = LightCalibration::from_white_sheet_files(
        &lights.images(),
        &lights.directions(),
        dome,
        &dir.display().to_string(),
        &options,
        // Our own dome's white sheet: linear frames, as the capture wrote them.
        &wedgelight_processing::transfer::Decoding::as_stored(),
        &progress,
    )
    .map_err(|e| match e {
        wedgelight_processing::calibration::WhiteSheetError::Image(e) => Error::from(e),
        other => Error::new(format!("white-sheet capture {}: {other}", dir.display())),
    })?;
    let (_, dark, faulty, _) = manifest.counts();
    if dark + faulty > 0 {
        cal.warnings.push(format!(
            "{} LEDs gave no frame during calibration and have no entry: LEDs {:?}",
            dark + faulty,
            manifest
                .frames
                .iter()
                .filter(|f| f.state != capture::FrameState::Ok)
                .map(|f| f.led)
                .collect::<Vec<_>>()
        ));
    }
    Ok(cal)
}
