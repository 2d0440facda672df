//! Hardware abstraction of Wedgelight: one trait per device role, shaped
//! like embedded-hal (every method fallible, errors with a `kind()`), and
//! the backends behind them.
//!
//! - [`Camera`]: nokhwa (V4L2/UVC, `uvc:INDEX`) and a simulated camera (`mock`).
//! - [`Dome`]: serial (`serial:PATH`), USB (`usb:VID:PID`) and a simulated dome
//!   (`mock`). Serial and USB speak one line protocol ([`protocol`],
//!   documented in `hal/PROTOCOL.md`), implemented once over a byte stream.
//!
//! The crate depends on no other crate of Wedgelight. The simulated camera
//! renders whatever [`sim::Scene`] it is given; the app supplies the virtual
//! tablet, which lives in `processing`.

pub mod camera;
pub mod dome;
pub mod error;
pub mod geodesic;
pub mod protocol;
pub mod serial;
pub mod sim;
pub mod spec;
pub mod usb;
pub mod uvc;

pub use camera::{
    AppliedSettings, Camera, CameraCapabilities, CameraSettings, CaptureRequest, Frame, FrameData,
    FrameMeta, PixelFormat,
};
pub use dome::{Dome, DomeIdentity, DomeStatus};
pub use error::{DeviceError, Error, ErrorKind, ErrorType};
pub use spec::{discover, CameraSpec, DomeSpec, DynCamera, DynDome};
