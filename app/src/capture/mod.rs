//! Capture: the devices a spec names, the simulated bench's scene, and the
//! capture session that the CLI and the kiosk share.

pub mod bench;
pub mod session;

use std::time::Duration;

use wedgelight_hal::protocol::ProtocolOptions;
use wedgelight_hal::sim::{SimBench, Subject};
use wedgelight_hal::{CameraSpec, Dome, DomeSpec, DynCamera, DynDome};

use crate::CliError;

/// A dome and a camera, opened from their specs.
pub struct Devices {
    pub dome: DynDome,
    pub camera: DynCamera,
    /// The simulated bench, for whichever of the two is simulated.
    pub bench: SimBench,
    pub dome_spec: String,
    pub camera_spec: String,
}

impl std::fmt::Debug for Devices {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Devices")
            .field("dome", &self.dome_spec)
            .field("camera", &self.camera_spec)
            .finish_non_exhaustive()
    }
}

/// Parses the specs and opens the dome, then the camera; a simulated
/// camera photographs the virtual tablet under the dome's LEDs.
pub fn open_devices(
    dome_spec: &str,
    camera_spec: &str,
    subject: Subject,
) -> Result<Devices, CliError> {
    let dome_parsed: DomeSpec = dome_spec
        .parse()
        .map_err(|e: wedgelight_hal::spec::SpecError| CliError::usage(e.0))?;
    let camera_parsed: CameraSpec = camera_spec
        .parse()
        .map_err(|e: wedgelight_hal::spec::SpecError| CliError::usage(e.0))?;
    let bench = SimBench::new();
    bench.set_subject(subject);
    let options = ProtocolOptions {
        reply_timeout: Duration::from_millis(500),
        attempts: 3,
    };
    let dome = dome_parsed
        .open(&bench, options)
        .map_err(|e| CliError::new(format!("{e}; {}", e.kind.advice())))?;
    let directions = dome
        .directions()
        .map_err(|e| CliError::new(e.to_string()))?;
    let camera = camera_parsed
        .open(&bench, |w, h| bench::TabletScene::shared(w, h, &directions))
        .map_err(|e| CliError::new(format!("{e}; {}", e.kind.advice())))?;
    Ok(Devices {
        dome,
        camera,
        bench,
        dome_spec: dome_spec.to_owned(),
        camera_spec: camera_spec.to_owned(),
    })
}

/// The hal's subject for the capture folder's.
#[must_use]
pub fn hal_subject(s: wedgelight_processing::capture::Subject) -> Subject {
    match s {
        wedgelight_processing::capture::Subject::Tablet => Subject::Tablet,
        wedgelight_processing::capture::Subject::WhiteSheet => Subject::WhiteSheet,
    }
}
