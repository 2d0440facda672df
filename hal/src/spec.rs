//! Device specs as the command line and the kiosk give them, and opening
//! the backend a spec names.
//!
//! - Domes: `mock[,OPTION...]`, `serial:PATH`, `usb:VID:PID`.
//! - Cameras: `mock[:WIDTHxHEIGHT][,OPTION...]`, `uvc:INDEX`, `genicam:ID`
//!   (or `genicam:first`), `gphoto2:MODEL` (or `gphoto2:first`).
//!
//! Every spec parses in every build. Opening one whose backend this build
//! left out, or whose system library is not installed (see [`backends`]),
//! is one sentence that says how to get it.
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

/// How a binary reaches a backend's system library.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BackendLink {
    /// Pure Rust (or a vendored C source): always in the binary.
    BuiltIn,
    /// Opened at run time where `library` is installed (Debian `package`).
    Runtime {
        library: &'static str,
        package: &'static str,
    },
    /// A cargo feature of the field build, which needs `build_packages`.
    Feature {
        feature: &'static str,
        build_packages: &'static str,
    },
}

/// A hardware backend, and whether this binary can use it here.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Backend {
    /// The spec prefix (`genicam`).
    pub name: &'static str,
    /// What it drives.
    pub drives: &'static str,
    pub link: BackendLink,
    /// Whether this binary, on this machine, can use it.
    pub available: bool,
    /// When it cannot: what to install or rebuild with, in one sentence.
    pub missing: Option<String>,
}

/// What building each feature backend needs.
const FEATURE_BUILD_PACKAGES: [(&str, &str); 2] =
    [("uvc", "libclang-dev"), ("serial", "no system package")];

/// Every backend that needs something beyond Rust; the simulated dome and
/// camera are always available.
#[must_use]
pub fn backends() -> Vec<Backend> {
    let runtime = |name, drives, library, package, status: Result<(), String>| Backend {
        name,
        drives,
        link: BackendLink::Runtime { library, package },
        available: status.is_ok(),
        missing: status.err(),
    };
    let feature = |name, drives, compiled: bool, build_packages| Backend {
        name,
        drives,
        link: BackendLink::Feature {
            feature: name,
            build_packages,
        },
        available: compiled,
        missing: (!compiled).then(|| left_out_reason(name, build_packages)),
    };
    vec![
        feature(
            "uvc",
            "UVC (V4L2) cameras",
            cfg!(feature = "uvc"),
            FEATURE_BUILD_PACKAGES[0].1,
        ),
        runtime(
            "genicam",
            "GigE Vision and USB3 Vision cameras (Aravis)",
            "libaravis-0.8.so.0",
            "libaravis-0.8-0",
            crate::genicam::library_status(),
        ),
        runtime(
            "gphoto2",
            "tethered DSLR and mirrorless cameras (libgphoto2)",
            "libgphoto2.so.6",
            "libgphoto2-6",
            crate::gphoto2::library_status(),
        ),
        feature(
            "serial",
            "domes on a serial port",
            cfg!(feature = "serial"),
            FEATURE_BUILD_PACKAGES[1].1,
        ),
        runtime(
            "usb",
            "domes on USB (libusb)",
            "libusb-1.0.so.0",
            "libusb-1.0-0",
            crate::usb::library_status(),
        ),
    ]
}

fn left_out_reason(backend: &str, build_packages: &str) -> String {
    format!(
        "this build of Wedgelight was made without the {backend} backend (rebuild with `--features {backend}`, which needs {build_packages})"
    )
}

/// The error of opening a spec whose backend this build left out.
#[cfg_attr(all(feature = "uvc", feature = "serial"), allow(dead_code))]
fn left_out(device: &str, backend: &str) -> DeviceError {
    let packages = FEATURE_BUILD_PACKAGES
        .iter()
        .find(|(name, _)| *name == backend)
        .map_or("", |(_, p)| *p);
    DeviceError::new(
        crate::error::ErrorKind::Unsupported,
        device,
        left_out_reason(backend, packages),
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
            Self::Usb { vid, pid } => Box::new(crate::usb::open_dome(*vid, *pid, options)?),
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
            Self::Genicam(id) => Box::new(crate::genicam::GenicamCamera::open(id.as_deref())?),
            Self::Gphoto2(model) => Box::new(crate::gphoto2::TetheredCamera::open(
                model.as_deref(),
                files,
            )?),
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
    let mut cameras = Vec::new();
    #[cfg(feature = "uvc")]
    cameras.extend(crate::uvc::list_cameras());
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
    cameras.extend(crate::gphoto2::list_cameras());
    Discovered {
        backends: backends(),
        cameras,
        #[cfg(feature = "serial")]
        serial_ports: crate::serial::list_ports(),
        #[cfg(not(feature = "serial"))]
        serial_ports: Vec::new(),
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
            let backend = backends()
                .into_iter()
                .find(|b| b.name == parsed.backend())
                .expect("listed");
            let Err(e) = parsed.open(&bench, scene) else {
                panic!("{spec}: there is no such camera here")
            };
            assert!(e.to_string().starts_with(&format!("{spec}: ")), "{e}");
            // A feature left out says so; a library that is not installed
            // says which package holds it; one that is installed looks for
            // the camera and finds none.
            let compiled_out =
                matches!(backend.link, BackendLink::Feature { .. }) && !backend.available;
            assert_eq!(
                e.message.contains("made without"),
                compiled_out,
                "{spec}: {e}"
            );
            let not_installed =
                matches!(backend.link, BackendLink::Runtime { .. }) && !backend.available;
            assert_eq!(
                e.message
                    .contains("is not installed on this machine (install the package"),
                not_installed,
                "{spec}: {e}"
            );
            assert!(backend.available || backend.missing.is_some(), "{spec}");
        }
    }
}
