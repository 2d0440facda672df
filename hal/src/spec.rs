//! Device specs as the command line and the kiosk give them, and opening
//! the backend a spec names.
//!
//! - Domes: `mock[,OPTION...]`, `serial:PATH`, `usb:VID:PID`.
//! - Cameras: `mock[:WIDTHxHEIGHT][,OPTION...]`, `uvc:INDEX`, `genicam:ID`
//!   (or `genicam:first`), `gphoto2:MODEL` (or `gphoto2:first`).
//!
//! Every spec parses in every build. Opening one whose backend this build
//! left out (see [`BACKENDS`]) is one sentence that says so.
//!
//! Options of the simulated dome: `leds=N`, `dead=I+J...` (LEDs that stay
//! dark), `faulty=I+J...` (LEDs the dome reports faulty), `silent-after=N`
//! (commands). Of the simulated camera: `bits=N`, `seed=N`, `realtime`,
//! `disconnect-after=N` (frames), `corrupt=I+J...` (frame sequence numbers
//! that come back truncated), `lose=I+J...` (frames lost in transfer).

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use crate::camera::{Camera, FileDecoder};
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
    /// An Aravis device id or address; `None` for the first camera found.
    Genicam(Option<String>),
    /// A libgphoto2 model name; `None` for the first camera found.
    Gphoto2(Option<String>),
}

/// A hardware backend, and whether this build has it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Backend {
    /// The cargo feature and the spec prefix (`genicam`).
    pub name: &'static str,
    /// What it drives.
    pub drives: &'static str,
    pub compiled: bool,
    /// The Debian packages a build with it needs.
    pub packages: &'static str,
}

/// Every backend that needs a system library; the simulated dome and
/// camera are always built.
pub const BACKENDS: [Backend; 5] = [
    Backend {
        name: "uvc",
        drives: "UVC (V4L2) cameras",
        compiled: cfg!(feature = "uvc"),
        packages: "libclang-dev",
    },
    Backend {
        name: "genicam",
        drives: "GigE Vision and USB3 Vision cameras (Aravis)",
        compiled: cfg!(feature = "genicam"),
        packages: "libaravis-dev libusb-1.0-0-dev",
    },
    Backend {
        name: "gphoto2",
        drives: "tethered DSLR and mirrorless cameras (libgphoto2)",
        compiled: cfg!(feature = "gphoto2"),
        packages: "libgphoto2-dev",
    },
    Backend {
        name: "serial",
        drives: "domes on a serial port",
        compiled: cfg!(feature = "serial"),
        packages: "libudev-dev",
    },
    Backend {
        name: "usb",
        drives: "domes on USB",
        compiled: cfg!(feature = "usb"),
        packages: "libudev-dev",
    },
];

/// The error of opening a spec whose backend this build left out.
#[cfg_attr(
    all(
        feature = "uvc",
        feature = "genicam",
        feature = "gphoto2",
        feature = "serial",
        feature = "usb"
    ),
    allow(dead_code)
)]
fn left_out(device: &str, backend: &str) -> DeviceError {
    let packages = BACKENDS
        .iter()
        .find(|b| b.name == backend)
        .map_or("", |b| b.packages);
    DeviceError::new(
        crate::error::ErrorKind::Unsupported,
        device,
        format!(
            "this build of Wedgelight was made without the {backend} backend (it needs {packages} and `--features {backend}`)"
        ),
    )
}

/// A camera a backend found.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct CameraInfo {
    /// The spec that opens it.
    pub spec: String,
    pub backend: String,
    pub name: String,
    pub description: String,
}

/// A serial port the system lists.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct PortInfo {
    pub path: String,
    /// `VID:PID` and product for USB adapters.
    pub usb: Option<String>,
}

/// An attached USB dome.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct UsbDomeInfo {
    pub spec: String,
    pub name: String,
    pub bus: u8,
    pub address: u8,
}

/// Parses `VID:PID` in hexadecimal.
#[must_use]
pub fn parse_ids(s: &str) -> Option<(u16, u16)> {
    let (v, p) = s.split_once(':')?;
    let hex = |t: &str| u16::from_str_radix(t.trim_start_matches("0x"), 16).ok();
    Some((hex(v)?, hex(p)?))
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
            let (vid, pid) = parse_ids(ids).ok_or_else(|| {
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
        for (prefix, what) in [
            ("genicam:", "Aravis device id"),
            ("gphoto2:", "camera model"),
        ] {
            if let Some(name) = spec.strip_prefix(prefix) {
                let name = name.trim();
                if name.is_empty() {
                    return Err(SpecError(format!(
                        "camera spec `{spec}` needs a {what} as `wedgelight devices` lists it, or {prefix}first"
                    )));
                }
                let name = (!name.eq_ignore_ascii_case("first")).then(|| name.to_owned());
                return Ok(if prefix == "genicam:" {
                    Self::Genicam(name)
                } else {
                    Self::Gphoto2(name)
                });
            }
        }
        if let Some(i) = spec.strip_prefix("uvc:") {
            return i.parse().map(Self::Uvc).map_err(|_| {
                SpecError(format!(
                    "camera spec `{spec}` needs a camera index, such as uvc:0"
                ))
            });
        }
        let Some((arg, opts)) = mock_parts(spec) else {
            return Err(SpecError(format!(
                "camera spec `{spec}` is not one of mock[:WIDTHxHEIGHT], uvc:INDEX, genicam:ID, gphoto2:MODEL"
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
                "lose" => {
                    config.lost_frames = list(spec, k, v)?.into_iter().map(|i| i as u64).collect();
                }
                _ => {
                    return Err(SpecError(format!(
                        "camera spec `{spec}`: unknown option `{k}` (known: bits, seed, realtime, disconnect-after, corrupt, lose)"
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
    #[cfg_attr(not(any(feature = "serial", feature = "usb")), allow(unused_variables))]
    pub fn open(&self, bench: &SimBench, options: ProtocolOptions) -> Result<DynDome, DeviceError> {
        Ok(match self {
            Self::Mock { leds, faults } => {
                let mut dirs = crate::geodesic::default_dome();
                if let Some(n) = leds {
                    dirs = crate::geodesic::hemisphere(*n);
                }
                Box::new(bench.dome(dirs, faults.clone()))
            }
            #[cfg(feature = "serial")]
            Self::Serial(path) => Box::new(crate::serial::open_dome(path, options)?),
            #[cfg(not(feature = "serial"))]
            Self::Serial(path) => return Err(left_out(&format!("serial:{path}"), "serial")),
            #[cfg(feature = "usb")]
            Self::Usb { vid, pid } => Box::new(crate::usb::open_dome(*vid, *pid, options)?),
            #[cfg(not(feature = "usb"))]
            Self::Usb { vid, pid } => {
                return Err(left_out(&format!("usb:{vid:04x}:{pid:04x}"), "usb"))
            }
        })
    }
}

impl CameraSpec {
    #[must_use]
    pub fn is_mock(&self) -> bool {
        matches!(self, Self::Mock { .. })
    }

    /// The name of the backend that opens it (`mock` for the simulated camera).
    #[must_use]
    pub fn backend(&self) -> &'static str {
        match self {
            Self::Mock { .. } => "mock",
            Self::Uvc(_) => "uvc",
            Self::Genicam(_) => "genicam",
            Self::Gphoto2(_) => "gphoto2",
        }
    }

    /// Opens the camera. A simulated one joins `bench` and photographs the
    /// scene `scene` builds for its size.
    pub fn open(
        &self,
        bench: &SimBench,
        scene: impl FnOnce(u32, u32) -> Arc<dyn Scene>,
    ) -> Result<DynCamera, DeviceError> {
        self.open_with(bench, scene, None)
    }

    /// As [`open`](Self::open); a tethered camera decodes the files it
    /// downloads (RAW) with `files`, JPEG only without it.
    #[cfg_attr(not(feature = "gphoto2"), allow(unused_variables))]
    pub fn open_with(
        &self,
        bench: &SimBench,
        scene: impl FnOnce(u32, u32) -> Arc<dyn Scene>,
        files: Option<FileDecoder>,
    ) -> Result<DynCamera, DeviceError> {
        Ok(match self {
            Self::Mock {
                width,
                height,
                config,
            } => Box::new(bench.camera(scene(*width, *height), config.clone())),
            #[cfg(feature = "uvc")]
            Self::Uvc(i) => Box::new(crate::uvc::UvcCamera::open(*i)?),
            #[cfg(not(feature = "uvc"))]
            Self::Uvc(i) => return Err(left_out(&format!("uvc:{i}"), "uvc")),
            #[cfg(feature = "genicam")]
            Self::Genicam(id) => Box::new(crate::genicam::GenicamCamera::open(id.as_deref())?),
            #[cfg(not(feature = "genicam"))]
            Self::Genicam(id) => {
                return Err(left_out(
                    &format!("genicam:{}", id.as_deref().unwrap_or("first")),
                    "genicam",
                ))
            }
            #[cfg(feature = "gphoto2")]
            Self::Gphoto2(model) => Box::new(crate::gphoto2::TetheredCamera::open(
                model.as_deref(),
                files,
            )?),
            #[cfg(not(feature = "gphoto2"))]
            Self::Gphoto2(model) => {
                return Err(left_out(
                    &format!("gphoto2:{}", model.as_deref().unwrap_or("first")),
                    "gphoto2",
                ))
            }
        })
    }
}

/// Every device found on this machine, by the backends this build has.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Discovered {
    /// All backends, compiled in or not.
    pub backends: Vec<Backend>,
    pub cameras: Vec<CameraInfo>,
    pub serial_ports: Vec<PortInfo>,
    pub usb_domes: Vec<UsbDomeInfo>,
}

/// Looks for cameras and domes; never fails (a missing subsystem is an empty list).
#[must_use]
pub fn discover() -> Discovered {
    #[allow(unused_mut)]
    let mut cameras = Vec::new();
    #[cfg(feature = "uvc")]
    cameras.extend(crate::uvc::list_cameras());
    #[cfg(feature = "genicam")]
    cameras.extend(
        crate::genicam::list_cameras()
            .into_iter()
            .map(|c| CameraInfo {
                spec: c.spec,
                backend: "genicam".into(),
                name: format!("{} {}", c.vendor, c.model).trim().to_owned(),
                description: format!("{} at {}", c.protocol, c.address),
            }),
    );
    #[cfg(feature = "gphoto2")]
    cameras.extend(crate::gphoto2::list_cameras());
    Discovered {
        backends: BACKENDS.to_vec(),
        cameras,
        #[cfg(feature = "serial")]
        serial_ports: crate::serial::list_ports(),
        #[cfg(not(feature = "serial"))]
        serial_ports: Vec::new(),
        #[cfg(feature = "usb")]
        usb_domes: crate::usb::list_domes(),
        #[cfg(not(feature = "usb"))]
        usb_domes: Vec::new(),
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
        assert_eq!(
            "genicam:Aravis-Fake-GV01".parse(),
            Ok(CameraSpec::Genicam(Some("Aravis-Fake-GV01".into())))
        );
        assert_eq!("genicam:first".parse(), Ok(CameraSpec::Genicam(None)));
        assert_eq!(
            "gphoto2:Canon EOS 5D Mark III".parse(),
            Ok(CameraSpec::Gphoto2(Some("Canon EOS 5D Mark III".into())))
        );
        assert_eq!("gphoto2:first".parse(), Ok(CameraSpec::Gphoto2(None)));
        for bad in [
            "genicam:",
            "gphoto2: ",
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

    #[test]
    fn backends_left_out_say_so_in_one_sentence() {
        let bench = SimBench::new();
        let scene = |w, h| {
            Arc::new(crate::sim::GreyCard {
                width: w,
                height: h,
                directions: vec![[0.0, 0.0, 1.0]],
                albedo: 0.5,
            }) as Arc<dyn Scene>
        };
        for spec in ["uvc:7", "genicam:No-Such-Camera", "gphoto2:No Such Camera"] {
            let parsed: CameraSpec = spec.parse().expect("parses in every build");
            let backend = BACKENDS
                .iter()
                .find(|b| b.name == parsed.backend())
                .expect("listed");
            let Err(e) = parsed.open(&bench, scene) else {
                panic!("{spec}: there is no such camera here")
            };
            assert!(e.to_string().starts_with(&format!("{spec}: ")), "{e}");
            assert_eq!(
                e.message.contains("made without"),
                !backend.compiled,
                "{spec}: {e}"
            );
        }
    }
}
