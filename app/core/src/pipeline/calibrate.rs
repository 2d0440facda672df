//! The calibration stage: a white sheet, a saved calibration, an intensities file, or none.

use std::path::Path;

use wedgelight_processing::calibration::{
    self, DomeIdentity, LightCalibration, WhiteSheetError, WhiteSheetOptions,
};
use wedgelight_processing::dome::NearGeometry;
use wedgelight_processing::lp::LightFile;
use wedgelight_processing::transfer::{self, TransferSummary};
use wedgelight_processing::{Progress, Vec3};

use super::input::{check_same_lights, resolve_lp, CaptureInput};
use super::report::ExcludedLed;
use super::{CalibrationSource, Options};
use crate::Error;

/// What calibration gave the rest of the pipeline.
pub(crate) struct Calibrated {
    pub(crate) calibration: Option<LightCalibration>,
    /// Extra LEDs left out because the calibration lacks them.
    pub(crate) excluded: Vec<ExcludedLed>,
    /// How the white sheet's samples were made linear, when one was given.
    pub(crate) white_transfer: Option<TransferSummary>,
    /// When lights were dropped: the indices (into the lights as given) of those kept.
    pub(crate) kept: Option<Vec<usize>>,
}

/// Calibrates the lights; may drop lights (and their images) from `lights`
/// when a capture's calibration lacks some of its LEDs.
pub(crate) fn run(
    opts: &Options,
    lights: &mut LightFile,
    capture: Option<&CaptureInput>,
    near: Option<&NearGeometry>,
    warnings: &mut Vec<String>,
    progress: &Progress<'_>,
) -> Result<Calibrated, Error> {
    let directions = lights.directions();
    let mut excluded = Vec::new();
    let mut kept = None;
    let dome = DomeIdentity {
        model: match &opts.process.calibration {
            Some(CalibrationSource::WhiteSheet {
                dome_model: Some(m),
                ..
            }) => m.clone(),
            _ => "unknown".to_owned(),
        },
        firmware: String::new(),
        led_count: directions.len(),
    };
    let mut white_transfer = None;
    let calibration: Option<LightCalibration> = if let Some(white) = opts.process.white() {
        let (cal, summary) = white_sheet(opts, white, &directions, dome, near, warnings, progress)?;
        white_transfer = Some(summary);
        Some(cal)
    } else if let Some(path) = opts
        .process
        .calibration_file()
        .or(capture.and_then(|c| c.calibration.as_deref()))
    {
        let cal = LightCalibration::load(path)?;
        match capture {
            None => {
                cal.check_lights(&directions, path)?;
                Some(cal)
            }
            // A capture and its calibration may each lack LEDs that failed:
            // pair them by direction and use the LEDs both have.
            Some(c) => {
                let matched = cal.match_lights(&directions);
                let keep: Vec<usize> = (0..directions.len())
                    .filter(|&i| matched[i].is_some())
                    .collect();
                if keep.len() < directions.len() {
                    let missing: Vec<usize> = (0..directions.len())
                        .filter(|&i| matched[i].is_none())
                        .map(|i| c.leds[i])
                        .collect();
                    if keep.is_empty() {
                        return Err(Error::new(format!(
                            "calibration {} matches none of the capture's LEDs; it belongs to another dome",
                            path.display()
                        )));
                    }
                    warnings.push(format!(
                        "calibration {} has no entry for LEDs {missing:?}; they are left out",
                        path.display()
                    ));
                    lights.entries = keep.iter().map(|&i| lights.entries[i].clone()).collect();
                    kept = Some(keep.clone());
                    excluded.extend(missing.into_iter().map(|led| ExcludedLed {
                        led,
                        reason: "no entry in the light calibration".to_owned(),
                    }));
                }
                let picked: Vec<usize> = keep.iter().filter_map(|&i| matched[i]).collect();
                cal.subset(&picked)
            }
        }
    } else if let Some(path) = opts.process.light_intensities() {
        let rgb = calibration::read_intensities(path, directions.len())?;
        Some(LightCalibration::from_intensities(
            &rgb,
            &directions,
            dome,
            &path.display().to_string(),
        ))
    } else {
        warnings.push("no light calibration was given (a white sheet, a calibration file or light intensities): all lights are assumed equally bright".to_owned());
        None
    };
    if let Some(cal) = &calibration {
        warnings.extend(cal.warnings.iter().cloned());
    }
    Ok(Calibrated {
        calibration,
        excluded,
        white_transfer,
        kept,
    })
}

fn white_sheet(
    opts: &Options,
    white: &Path,
    directions: &[Vec3],
    dome: DomeIdentity,
    near: Option<&NearGeometry>,
    warnings: &mut Vec<String>,
    progress: &Progress<'_>,
) -> Result<(LightCalibration, TransferSummary), Error> {
    let white_lp = resolve_lp(white, "white-sheet folder")?;
    let white_lights = LightFile::read(&white_lp)?;
    check_same_lights(&white_lights.directions(), directions, &white_lp)?;
    // The sheet is linearised as the frames are: by its own tags, or as forced.
    let forced_by = format!(
        "the input transfer asked for ({})",
        opts.process.input_transfer
    );
    // The sheet's images are decoded one at a time, each within the budget,
    // their headers checked first as the frames' are.
    let limits = wedgelight_processing::stack::DecodeLimits::new(
        opts.process
            .memory_limit_bytes
            .unwrap_or_else(super::default_memory_limit),
    );
    wedgelight_processing::stack::check_headers(&white_lights.images(), &limits)?;
    let mut survey = transfer::survey(
        &white_lights.images(),
        opts.process.input_transfer,
        &forced_by,
        "the white sheet's images",
    )?;
    warnings.extend(survey.warnings.iter().cloned());
    survey.decoding = survey
        .decoding
        .with_raw_half(opts.process.raw_half)
        .with_limits(limits);
    let options = WhiteSheetOptions {
        falloff: !matches!(
            opts.process.calibration,
            Some(CalibrationSource::WhiteSheet { falloff: false, .. })
        ),
        near,
        ..WhiteSheetOptions::default()
    };
    // Image by image, never as a stack: a 24 MP sheet fits in any budget.
    LightCalibration::from_white_sheet_files(
        &white_lights.images(),
        &white_lights.directions(),
        dome,
        &white.display().to_string(),
        &options,
        &survey.decoding,
        progress,
    )
    .map_err(|e| match e {
        WhiteSheetError::Image(e) => Error::from(e),
        WhiteSheetError::Sheet(
            e @ (calibration::CalibrationError::DarkLight(j)
            | calibration::CalibrationError::OverExposed(j)),
        ) => {
            let image = white_lights
                .entries
                .get(j)
                .map_or_else(String::new, |e| e.image.display().to_string());
            Error::new(format!("{image}: {e}"))
        }
        WhiteSheetError::Sheet(other) => {
            Error::new(format!("white-sheet folder {}: {other}", white.display()))
        }
    })
    .map(|cal| (cal, survey.summary))
}
