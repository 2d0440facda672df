//! The input resolved (light file, capture record, light model) and the
//! lights once calibrated.

use super::*;

/// The input resolved: the light file, a capture folder's record, and the
/// light model (near point sources where the geometry is known).
pub(super) struct Inputs {
    /// Names the input in messages and the report.
    pub(super) lp_path: PathBuf,
    pub(super) lights: LightFile,
    pub(super) capture: Option<input::CaptureInput>,
    pub(super) near: Option<(NearGeometry, String)>,
    /// What the dome file says that is not used, for the warnings.
    pub(super) near_notes: Vec<String>,
}

impl Inputs {
    pub(super) fn read(opts: &Options, check: input::FrameCheck) -> Result<Self, Error> {
        let input::Input {
            path: lp_path,
            lights,
            capture,
        } = input::resolve_input(&opts.input, check)?;
        // Directions that cannot give a normal are refused before anything is solved.
        lights.check_spread().map_err(|mut e| {
            e.path = Some(lp_path.clone());
            Error::from(e)
        })?;
        let model = near::light_model(
            opts.process.dome_geometry.as_deref(),
            &lights.directions(),
            &lp_path,
            capture.as_ref(),
        )?;
        Ok(Self {
            lp_path,
            lights,
            capture,
            near: model.near,
            near_notes: model.notes,
        })
    }

    /// One warning for each LED the capture left out, and for what the
    /// dome file gives that is not used.
    pub(super) fn excluded_warnings(&self) -> Vec<String> {
        let mut warnings = self.capture.as_ref().map_or_else(Vec::new, |c| {
            c.excluded
                .iter()
                .map(|e| format!("LED {} is left out: {}", e.led, e.reason))
                .collect()
        });
        warnings.extend(self.near_notes.iter().cloned());
        warnings
    }
}

/// The lights once calibrated, and the light model the calibration allows.
pub(super) struct Lit {
    pub(super) calibration: Option<LightCalibration>,
    pub(super) white_transfer: Option<TransferSummary>,
    /// LEDs left out because the calibration lacks them.
    pub(super) excluded: Vec<report::ExcludedLed>,
    pub(super) directions: Vec<Vec3>,
    pub(super) near: Option<(NearGeometry, String)>,
}

/// Calibrates the lights under the same light model; lights the
/// calibration drops leave `input`'s lights and geometry too.
pub(super) fn calibrate_lights(
    opts: &Options,
    input: &mut Inputs,
    warnings: &mut Vec<String>,
    progress: &Progress<'_>,
) -> Result<Lit, Error> {
    let calibrated = calibrate::run(
        opts,
        &mut input.lights,
        input.capture.as_ref(),
        input.near.as_ref().map(|(g, _)| g),
        warnings,
        progress,
    )?;
    let near = match (&calibrated.kept, input.near.take()) {
        (Some(kept), Some((g, from))) => g.subset(kept).map(|g| (g, from)),
        (_, near) => near,
    };
    let near = near::reconcile(
        near,
        calibrated.calibration.as_ref(),
        opts.process.dome_geometry.is_some(),
        warnings,
    );
    Ok(Lit {
        calibration: calibrated.calibration,
        white_transfer: calibrated.white_transfer,
        excluded: calibrated.excluded,
        directions: input.lights.directions(),
        near,
    })
}
