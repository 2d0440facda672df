//! The USB dome backend (`usb:VID:PID`): the same line protocol, carried by
//! vendor control transfers (see `hal/PROTOCOL.md`):
//!
//! - OUT, bmRequestType 0x40, bRequest [`REQUEST_COMMAND`]: one command
//!   line, `\n` included;
//! - IN, bmRequestType 0xC0, bRequest [`REQUEST_REPLY`], wLength 64: the
//!   next bytes of the reply stream, or none yet.
//!
//! libusb is opened at run time ([`ffi`]), so the build needs no libusb or
//! libudev; a machine without libusb gets one sentence saying what to
//! install.

use std::collections::VecDeque;
use std::io;
use std::time::{Duration, Instant};

mod ffi;

use ffi::{Context, Handle, UsbError};

use crate::error::{DeviceError, ErrorKind};
use crate::protocol::{Link, ProtocolDome, ProtocolOptions};

pub const REQUEST_COMMAND: u8 = 0x01;
pub const REQUEST_REPLY: u8 = 0x02;
/// Bytes asked for per reply transfer.
pub const REPLY_CHUNK: usize = 64;

/// USB IDs of domes this build knows, for `wedgelight devices`.
pub const KNOWN_DOMES: &[(u16, u16, &str)] = &[(0x1209, 0xd07e, "Wedgelight dome controller")];

/// The two vendor transfers, so the link logic is testable without a device.
pub trait ControlPipe {
    fn send(&mut self, line: &[u8], timeout: Duration) -> io::Result<()>;
    /// Reads up to `buf.len()` reply bytes; 0 when none are ready.
    fn receive(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize>;
}

/// A [`Link`] over vendor control transfers: whole lines out, reply bytes
/// polled in.
#[derive(Debug)]
pub struct UsbLink<P: ControlPipe> {
    pipe: P,
    out: Vec<u8>,
    inbox: VecDeque<u8>,
}

impl<P: ControlPipe> UsbLink<P> {
    pub fn new(pipe: P) -> Self {
        Self {
            pipe,
            out: Vec::new(),
            inbox: VecDeque::new(),
        }
    }
}

/// How often to poll for reply bytes.
const POLL: Duration = Duration::from_millis(2);

impl<P: ControlPipe> Link for UsbLink<P> {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        for &b in bytes {
            self.out.push(b);
            if b == b'\n' {
                let line = std::mem::take(&mut self.out);
                self.pipe.send(&line, Duration::from_millis(500))?;
            }
        }
        Ok(())
    }

    fn read_some(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        let deadline = Instant::now() + timeout;
        while self.inbox.is_empty() {
            let mut chunk = [0u8; REPLY_CHUNK];
            let left = deadline.saturating_duration_since(Instant::now());
            let n = self
                .pipe
                .receive(&mut chunk, left.max(Duration::from_millis(1)))?;
            self.inbox.extend(&chunk[..n]);
            if n == 0 {
                if Instant::now() >= deadline {
                    return Err(io::Error::from(io::ErrorKind::TimedOut));
                }
                std::thread::sleep(POLL.min(left));
            }
        }
        let n = buf.len().min(self.inbox.len());
        for (slot, b) in buf.iter_mut().zip(self.inbox.drain(..n)) {
            *slot = b;
        }
        Ok(n)
    }

    fn clear_input(&mut self) -> io::Result<()> {
        self.inbox.clear();
        // Drain what the device still holds, boundedly.
        for _ in 0..16 {
            let mut chunk = [0u8; REPLY_CHUNK];
            if self.pipe.receive(&mut chunk, Duration::from_millis(50))? == 0 {
                break;
            }
        }
        Ok(())
    }
}

/// The Debian package that holds the library.
const RUNTIME_PACKAGE: &str = "libusb-1.0-0";

/// Whether libusb can be used here: `Err` says what to install.
pub fn library_status() -> Result<(), String> {
    ffi::library().map(|_| ()).map_err(missing_library)
}

fn missing_library(e: &crate::dynlib::LoadError) -> String {
    format!("libusb is not installed on this machine (install the package {RUNTIME_PACKAGE}; {e})")
}

/// A real device's control endpoint.
pub struct LibusbPipe {
    handle: Handle,
}

impl std::fmt::Debug for LibusbPipe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LibusbPipe")
    }
}

impl ControlPipe for LibusbPipe {
    fn send(&mut self, line: &[u8], timeout: Duration) -> io::Result<()> {
        // An OUT transfer only reads the buffer; libusb's one signature
        // takes it mutable.
        let mut out = line.to_vec();
        let n = self
            .handle
            .control(0x40, REQUEST_COMMAND, &mut out, timeout)
            .map_err(UsbError::to_io)?;
        if n == line.len() {
            Ok(())
        } else {
            Err(io::Error::new(
                io::ErrorKind::WriteZero,
                "short control transfer",
            ))
        }
    }

    fn receive(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        match self.handle.control(0xC0, REQUEST_REPLY, buf, timeout) {
            Err(UsbError(ffi::ERROR_TIMEOUT)) => Ok(0),
            other => other.map_err(UsbError::to_io),
        }
    }
}

pub use crate::spec::parse_ids;

fn context(device: &str) -> Result<Context, DeviceError> {
    let lib = ffi::library()
        .map_err(|e| DeviceError::new(ErrorKind::Unsupported, device, missing_library(e)))?;
    Context::new(lib).map_err(|e| {
        DeviceError::new(
            ErrorKind::Io,
            device,
            format!("USB is not available on this machine ({})", e.to_io()),
        )
    })
}

/// Opens the first attached device with these IDs and reads its identity and geometry.
pub fn open_dome(
    vid: u16,
    pid: u16,
    options: ProtocolOptions,
) -> Result<ProtocolDome<UsbLink<LibusbPipe>>, DeviceError> {
    let device = format!("usb:{vid:04x}:{pid:04x}");
    let ctx = context(&device)?;
    let usb_err = |what: &str, e: UsbError| DeviceError::from_io(&device, what, &e.to_io());
    let opened = ctx.open(vid, pid).map_err(|e| match e {
        UsbError(ffi::ERROR_ACCESS) => DeviceError::new(
            ErrorKind::Io,
            &device,
            "permission denied opening the device (install the udev rule from hal/PROTOCOL.md)",
        ),
        e => usb_err("opening the device", e),
    })?;
    let Some(mut handle) = opened else {
        return Err(DeviceError::new(
            ErrorKind::Disconnected,
            &device,
            "no USB device with these IDs is attached; is the dome plugged in?",
        ));
    };
    // Vendor-class interface: no kernel driver should hold it, but detach if one does.
    let _ = handle.set_auto_detach_kernel_driver(true);
    handle
        .claim_interface(0)
        .map_err(|e| usb_err("claiming interface 0", e))?;
    ProtocolDome::open(UsbLink::new(LibusbPipe { handle }), &device, options)
}

pub use crate::spec::UsbDomeInfo;

/// Known domes on the USB buses; empty when there is no USB at all.
#[must_use]
pub fn list_domes() -> Vec<UsbDomeInfo> {
    let Ok(lib) = ffi::library() else {
        return Vec::new();
    };
    let Ok(list) = Context::new(lib).and_then(|ctx| ctx.devices()) else {
        return Vec::new();
    };
    list.iter()
        .filter_map(|d| {
            let (vid, pid) = (d.vendor_id, d.product_id);
            let (_, _, name) = KNOWN_DOMES.iter().find(|k| k.0 == vid && k.1 == pid)?;
            Some(UsbDomeInfo {
                spec: format!("usb:{vid:04x}:{pid:04x}"),
                name: (*name).to_owned(),
                bus: d.bus,
                address: d.address,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::Firmware;
    use crate::Dome;

    /// The firmware behind a control endpoint, recording every transfer.
    struct FirmwarePipe {
        fw: Firmware,
        pending: Vec<u8>,
        reply: VecDeque<u8>,
        sent: Vec<Vec<u8>>,
        receives: usize,
    }

    impl ControlPipe for FirmwarePipe {
        fn send(&mut self, line: &[u8], _t: Duration) -> io::Result<()> {
            self.sent.push(line.to_vec());
            let out = self.fw.feed(&mut self.pending, line);
            self.reply.extend(out);
            Ok(())
        }
        fn receive(&mut self, buf: &mut [u8], _t: Duration) -> io::Result<usize> {
            self.receives += 1;
            // Hand the reply out in 5-byte pieces, as a slow device might.
            let n = buf.len().min(self.reply.len()).min(5);
            for (s, b) in buf.iter_mut().zip(self.reply.drain(..n)) {
                *s = b;
            }
            Ok(n)
        }
    }

    #[test]
    fn protocol_over_control_transfers() {
        let dirs = vec![[0.0, 0.0, 1.0], [0.0, 0.6, 0.8]];
        let pipe = FirmwarePipe {
            fw: Firmware::new("PLD-USB", "3.1", dirs),
            pending: Vec::new(),
            reply: VecDeque::new(),
            sent: Vec::new(),
            receives: 0,
        };
        let mut dome = ProtocolDome::open(
            UsbLink::new(pipe),
            "usb:1209:d07e",
            ProtocolOptions::default(),
        )
        .expect("open");
        dome.light(1, 255).expect("on");
        dome.all_off().expect("off");
        let sent = &dome.link_mut().pipe.sent;
        let expected: Vec<&[u8]> = vec![b"ID\n", b"GEOM 0\n", b"GEOM 1\n", b"ON 1 255\n", b"OFF\n"];
        assert_eq!(sent.iter().map(Vec::as_slice).collect::<Vec<_>>(), expected);
        assert_eq!(dome.identity().expect("id").model, "PLD-USB");
    }

    #[test]
    fn ids_parse() {
        assert_eq!(parse_ids("1209:d07e"), Some((0x1209, 0xd07e)));
        assert_eq!(parse_ids("0x1209:0xD07E"), Some((0x1209, 0xd07e)));
        assert_eq!(parse_ids("1209"), None);
        assert_eq!(parse_ids("xyz:1"), None);
    }

    #[test]
    fn no_usb_dome_here_is_a_clean_error() {
        // There is no such device on any machine of ours: a clean error, no panic.
        let e = open_dome(0x1209, 0xd07f, ProtocolOptions::default()).expect_err("absent");
        assert!(
            // Unsupported where libusb is not installed.
            matches!(
                e.kind,
                ErrorKind::Disconnected | ErrorKind::Io | ErrorKind::Unsupported
            ),
            "{e}"
        );
        assert!(e.to_string().starts_with("usb:1209:d07f: "), "{e}");
        let _ = list_domes();
    }
}
