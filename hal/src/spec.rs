//! Device specs as the command line and the kiosk give them, and opening
//! the backend a spec names.
//!
//! - Domes: `mock[,OPTION...]`, `serial:PATH`, `usb:VID:PID`.
//! - Cameras: `mock[:WIDTHxHEIGHT][,OPTION...]`, `uvc:INDEX`.
//!
//! Options of the simulated dome: `leds=N`, `dead=I+J...` (LEDs that stay
//! dark), `faulty=I+J...` (LEDs the dome reports faulty), `silent-after=N`
//! (commands). Of the simulated camera: `bits=N`, `seed=N`, `realtime`,
//! `disconnect-after=N` (frames), `corrupt=I+J...` (frame sequence numbers).

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use crate::camera::Camera;
use crate::dome::Dome;
use crate::error::DeviceError;
use crate::protocol::ProtocolOptions;
use crate::sim::{DomeFaults, Scene, SimBench, SimCameraConfig};

/// A camera of any backend.
pub type DynCamera = Box<dyn Camera<Error = DeviceError> + Send>;
/// A dome of any backend.
pub type DynDome = Box<dyn Dome<Error = DeviceError> + Send>;

/// Default size of the simulated camera.
pub const MOCK_SIZE: (u32, u32) = (640, 480);

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DomeSpec {
    Mock {
        leds: Option<usize>,
        faults: DomeFaults,
    },
    Serial(String),
    Usb {
        vid: u16,
        pid: u16,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub enum CameraSpec {
    Mock {
        width: u32,
        height: u32,
        config: SimCameraConfig,
    },
    Uvc(u32),
}

/// A spec that does not parse; the message is one sentence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecError(pub String);

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SpecError {}

fn list(spec: &str, key: &str, v: &str) -> Result<Vec<usize>, SpecError> {
    v.split('+')
        .map(|t| {
            t.parse().map_err(|_| {
                SpecError(format!(
                    "`{spec}`: option {key} takes numbers joined by +, not `{v}`"
                ))
            })
        })
        .collect()
}

fn number<T: FromStr>(spec: &str, key: &str, v: &str) -> Result<T, SpecError> {
    v.parse()
        .map_err(|_| SpecError(format!("`{spec}`: option {key} takes a number, not `{v}`")))
}

/// `KEY=VALUE` options of a simulated device (`realtime` alone has an empty value).
type Options<'a> = Vec<(&'a str, &'a str)>;

/// Splits `mock[:ARG][,k=v...]` into its argument and options.
fn mock_parts(spec: &str) -> Option<(Option<&str>, Options<'_>)> {
    let mut parts = spec.split(',');
    let head = parts.next()?;
    let arg = match head.strip_prefix("mock") {
        Some("") => None,
        Some(rest) => Some(rest.strip_prefix(':')?),
        None => return None,
    };
    let opts = parts
        .map(|p| p.split_once('=').unwrap_or((p, "")))
        .collect();
    Some((arg, opts))
}

impl FromStr for DomeSpec {
    type Err = SpecError;

    fn from_str(spec: &str) -> Result<Self, SpecError> {
        if let Some(path) = spec.strip_prefix("serial:") {
            if path.is_empty() {
                return Err(SpecError(
                    "dome spec `serial:` needs a port path, such as serial:/dev/ttyACM0".into(),
                ));
            }
            return Ok(Self::Serial(path.to_owned()));
        }
        if let Some(ids) = spec.strip_prefix("usb:") {
            let (vid, pid) = crate::usb::parse_ids(ids).ok_or_else(|| {
                SpecError(format!(
                    "dome spec `{spec}` needs hexadecimal IDs, such as usb:1209:d07e"
                ))
            })?;
            return Ok(Self::Usb { vid, pid });
        }
        let Some((arg, opts)) = mock_parts(spec) else {
            return Err(SpecError(format!(
                "dome spec `{spec}` is not one of mock, serial:PATH, usb:VID:PID"
            )));
        };
        if let Some(a) = arg {
            return Err(SpecError(format!(
                "dome spec `{spec}`: the simulated dome takes no `:{a}`"
            )));
        }
        let mut faults = DomeFaults::default();
        let mut leds = None;
        for (k, v) in opts {
            match k {
                "leds" => leds = Some(number::<usize>(spec, k, v)?).filter(|&n| (1..=4096).contains(&n)),
                "dead" => faults.dead_leds = list(spec, k, v)?,
                "faulty" => faults.faulty_leds = list(spec, k, v)?,
                "silent-after" => faults.silent_after = Some(number(spec, k, v)?),
                _ => {
                    return Err(SpecError(format!(
                        "dome spec `{spec}`: unknown option `{k}` (known: leds, dead, faulty, silent-after)"
                    )))
                }
            }
        }
        Ok(Self::Mock { leds, faults })
    }
}

impl FromStr for CameraSpec {
    type Err = SpecError;

    fn from_str(spec: &str) -> Result<Self, SpecError> {
        if let Some(i) = spec.strip_prefix("uvc:") {
            return i.parse().map(Self::Uvc).map_err(|_| {
                SpecError(format!(
                    "camera spec `{spec}` needs a camera index, such as uvc:0"
                ))
            });
        }
        let Some((arg, opts)) = mock_parts(spec) else {
            return Err(SpecError(format!(
                "camera spec `{spec}` is not one of mock[:WIDTHxHEIGHT], uvc:INDEX"
            )));
        };
        let (width, height) = match arg {
            None => MOCK_SIZE,
            Some(a) => {
                let size = a
                    .split_once(['x', 'X'])
                    .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)));
                match size {
                    Some((w, h)) if (8..=16384).contains(&w) && (8..=16384).contains(&h) => (w, h),
                    _ => {
                        return Err(SpecError(format!(
                            "camera spec `{spec}`: the size must be WIDTHxHEIGHT, 8 to 16384 each, such as mock:640x480"
                        )))
                    }
                }
            }
        };
        let mut config = SimCameraConfig::default();
        for (k, v) in opts {
            match k {
                "bits" => {
                    config.sensor_bits = number(spec, k, v)?;
                    if !(8..=16).contains(&config.sensor_bits) {
                        return Err(SpecError(format!("camera spec `{spec}`: bits must be 8 to 16")));
                    }
                }
                "seed" => config.seed = number(spec, k, v)?,
                "realtime" => config.realtime = true,
                "disconnect-after" => config.disconnect_after = Some(number(spec, k, v)?),
                "corrupt" => {
                    config.corrupt_frames = list(spec, k, v)?.into_iter().map(|i| i as u64).collect();
                }
                _ => {
                    return Err(SpecError(format!(
                        "camera spec `{spec}`: unknown option `{k}` (known: bits, seed, realtime, disconnect-after, corrupt)"
                    )))
                }
            }
        }
        Ok(Self::Mock {
            width,
            height,
            config,
        })
    }
}

impl DomeSpec {
    #[must_use]
    pub fn is_mock(&self) -> bool {
        matches!(self, Self::Mock { .. })
    }

    /// Opens the dome; a simulated one joins `bench`.
    pub fn open(&self, bench: &SimBench, options: ProtocolOptions) -> Result<DynDome, DeviceError> {
        Ok(match self {
            Self::Mock { leds, faults } => {
                let mut dirs = crate::geodesic::default_dome();
                if let Some(n) = leds {
                    dirs = crate::geodesic::hemisphere(*n);
                }
                Box::new(bench.dome(dirs, faults.clone()))
            }
            Self::Serial(path) => Box::new(crate::serial::open_dome(path, options)?),
            Self::Usb { vid, pid } => Box::new(crate::usb::open_dome(*vid, *pid, options)?),
        })
    }
}

impl CameraSpec {
    #[must_use]
    pub fn is_mock(&self) -> bool {
        matches!(self, Self::Mock { .. })
    }

    /// Opens the camera. A simulated one joins `bench` and photographs the
    /// scene `scene` builds for its size.
    pub fn open(
        &self,
        bench: &SimBench,
        scene: impl FnOnce(u32, u32) -> Arc<dyn Scene>,
    ) -> Result<DynCamera, DeviceError> {
        Ok(match self {
            Self::Mock {
                width,
                height,
                config,
            } => Box::new(bench.camera(scene(*width, *height), config.clone())),
            Self::Uvc(i) => Box::new(crate::uvc::UvcCamera::open(*i)?),
        })
    }
}

/// Every device found on this machine.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Discovered {
    pub cameras: Vec<crate::uvc::UvcInfo>,
    pub serial_ports: Vec<crate::serial::PortInfo>,
    pub usb_domes: Vec<crate::usb::UsbDomeInfo>,
}

/// Looks for cameras and domes; never fails (a missing subsystem is an empty list).
#[must_use]
pub fn discover() -> Discovered {
    Discovered {
        cameras: crate::uvc::list_cameras(),
        serial_ports: crate::serial::list_ports(),
        usb_domes: crate::usb::list_domes(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dome_specs() {
        assert_eq!(
            "mock".parse(),
            Ok(DomeSpec::Mock {
                leds: None,
                faults: DomeFaults::default()
            })
        );
        assert_eq!(
            "serial:/dev/ttyACM0".parse(),
            Ok(DomeSpec::Serial("/dev/ttyACM0".into()))
        );
        assert_eq!(
            "usb:1209:d07e".parse(),
            Ok(DomeSpec::Usb {
                vid: 0x1209,
                pid: 0xd07e
            })
        );
        let DomeSpec::Mock { faults, leds } = "mock,dead=3+17,silent-after=50,leds=64"
            .parse()
            .expect("mock")
        else {
            panic!("mock")
        };
        assert_eq!(
            (faults.dead_leds, faults.silent_after, leds),
            (vec![3, 17], Some(50), Some(64))
        );
        for bad in [
            "",
            "serial:",
            "usb:12",
            "mockx",
            "mock:3",
            "mock,dead=a",
            "mock,wobble=1",
            "tcp:1",
        ] {
            let e = bad.parse::<DomeSpec>().expect_err(bad);
            assert!(e.0.contains(&format!("`{bad}`")) || bad == "serial:", "{e}");
        }
    }

    #[test]
    fn camera_specs() {
        let CameraSpec::Mock { width, height, .. } = "mock".parse().expect("mock") else {
            panic!()
        };
        assert_eq!((width, height), MOCK_SIZE);
        let CameraSpec::Mock {
            width,
            height,
            config,
        } = "mock:320x240,disconnect-after=100,corrupt=5+9,bits=10"
            .parse()
            .expect("mock")
        else {
            panic!()
        };
        assert_eq!(
            (width, height, config.disconnect_after, config.sensor_bits),
            (320, 240, Some(100), 10)
        );
        assert_eq!(config.corrupt_frames, vec![5, 9]);
        assert_eq!("uvc:2".parse(), Ok(CameraSpec::Uvc(2)));
        for bad in [
            "uvc:",
            "uvc:x",
            "mock:0x0",
            "mock:640",
            "mock,bits=40",
            "webcam",
        ] {
            assert!(bad.parse::<CameraSpec>().is_err(), "{bad}");
        }
    }
}
