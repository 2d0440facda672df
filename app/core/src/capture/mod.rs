//! Capture: the devices a spec names, the simulated bench's scene, and the
//! capture session that the CLI and the kiosk share.

pub mod bench;
pub mod session;

use std::time::Duration;

use wedgelight_hal::protocol::ProtocolOptions;
use wedgelight_hal::sim::{SimBench, Subject};
use wedgelight_hal::{CameraSpec, Dome, DomeSpec, DynCamera, DynDome};

use crate::Error;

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
) -> Result<Devices, Error> {
    let dome_parsed: DomeSpec = dome_spec
        .parse()
        .map_err(|e: wedgelight_hal::spec::SpecError| Error::options(e.0))?;
    let camera_parsed: CameraSpec = camera_spec
        .parse()
        .map_err(|e: wedgelight_hal::spec::SpecError| Error::options(e.0))?;
    let bench = SimBench::new();
    bench.set_subject(subject);
    let options = ProtocolOptions {
        reply_timeout: Duration::from_millis(500),
        attempts: 3,
    };
    let dome = dome_parsed
        .open(&bench, options)
        .map_err(|e| Error::new(format!("{e}; {}", e.kind.advice())))?;
    let directions = dome.directions().map_err(|e| Error::new(e.to_string()))?;
    let camera = camera_parsed
        .open_with(
            &bench,
            |w, h| bench::TabletScene::shared(w, h, &directions),
            Some(camera_file_decoder()),
        )
        .map_err(|e| Error::new(format!("{e}; {}", e.kind.advice())))?;
    Ok(Devices {
        dome,
        camera,
        bench,
        dome_spec: dome_spec.to_owned(),
        camera_spec: camera_spec.to_owned(),
    })
}

/// Decodes the files a tethered camera downloads (RAW through
/// `processing`'s RAW path, JPEG by its colour tags) into linear 16-bit RGB.
#[must_use]
pub fn camera_file_decoder() -> wedgelight_hal::FileDecoder {
    std::sync::Arc::new(|bytes: &[u8], name: &str| {
        // The RAW decoder reads files: a private temporary one (created
        // anew, never through a link), removed when dropped. Its extension
        // names the format.
        let ext: String = std::path::Path::new(name)
            .extension()
            .map(|e| {
                e.to_string_lossy()
                    .chars()
                    .filter(char::is_ascii_alphanumeric)
                    .collect()
            })
            .unwrap_or_default();
        let held = (|| {
            let mut f = tempfile::Builder::new()
                .prefix("wedgelight-download-")
                .suffix(&format!(".{ext}"))
                .tempfile()?;
            std::io::Write::write_all(&mut f, bytes)?;
            std::io::Write::flush(&mut f)?;
            Ok::<_, std::io::Error>(f)
        })()
        .map_err(|e| format!("cannot hold the downloaded {name} in a temporary file: {e}"))?;
        let decoded = wedgelight_processing::stack::decode_linear_u16(held.path());
        drop(held);
        let img = decoded.map_err(|e| format!("the downloaded {name} does not decode ({e})"))?;
        let format = match img.channels {
            1 => wedgelight_hal::PixelFormat::Grey16,
            3 => wedgelight_hal::PixelFormat::Rgb16,
            n => {
                return Err(format!(
                    "the downloaded {name} has {n} channels, not 1 or 3"
                ))
            }
        };
        Ok(wedgelight_hal::DecodedFile {
            width: img.width as u32,
            height: img.height as u32,
            format,
            bits: 16,
            data: wedgelight_hal::FrameData::U16(img.samples),
        })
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
