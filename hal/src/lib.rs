//! Hardware abstraction of Wedgelight: one trait per device role, shaped
//! like embedded-hal (every method fallible, errors with a `kind()`), and
//! the backends behind them.
//!
//! - [`Camera`]: nokhwa (V4L2/UVC, `uvc:INDEX`), Aravis (GenICam: GigE Vision
//!   and USB3 Vision, `genicam:ID`), libgphoto2 (tethered DSLRs,
//!   `gphoto2:MODEL`) and a simulated camera (`mock`).
//! - Each backend that needs a system library is a cargo feature of the
//!   same name (`uvc`, `genicam`, `gphoto2`, `serial`, `usb`), all on by
//!   default; the simulated ones are always built.
//! - [`Dome`]: serial (`serial:PATH`), USB (`usb:VID:PID`) and a simulated dome
//!   (`mock`). Serial and USB speak one line protocol ([`protocol`],
//!   documented in `hal/PROTOCOL.md`), implemented once over a byte stream.
//!
//! The crate depends on no other crate of Wedgelight. The simulated camera
//! renders whatever [`sim::Scene`] it is given; the app supplies the virtual
//! tablet, which lives in `processing`.

pub mod bayer;
pub mod camera;
pub mod dome;
mod dynlib;
pub mod error;
pub mod genicam;
pub mod geodesic;
pub mod gphoto2;
pub mod protocol;
#[cfg(feature = "serial")]
pub mod serial;
pub mod sim;
pub mod spec;
pub mod usb;
#[cfg(feature = "uvc")]
pub mod uvc;

pub use camera::{
    AppliedSettings, Camera, CameraCapabilities, CameraSettings, CaptureRequest, DecodedFile,
    FileDecoder, Frame, FrameData, FrameMeta, PixelFormat, SampleTransfer,
};
pub use dome::{Dome, DomeIdentity, DomeStatus};
pub use error::{DeviceError, Error, ErrorKind, ErrorType};
pub use spec::{discover, CameraSpec, DomeSpec, DynCamera, DynDome};
