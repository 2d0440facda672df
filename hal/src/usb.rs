//! The USB dome backend (`usb:VID:PID`): the same line protocol, carried by
//! vendor control transfers (see `hal/PROTOCOL.md`):
//!
//! - OUT, bmRequestType 0x40, bRequest [`REQUEST_COMMAND`]: one command
//!   line, `\n` included;
//! - IN, bmRequestType 0xC0, bRequest [`REQUEST_REPLY`], wLength 64: the
//!   next bytes of the reply stream, or none yet.

use std::collections::VecDeque;
use std::io;
use std::time::{Duration, Instant};

use rusb::{Context, UsbContext};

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

fn to_io(e: rusb::Error) -> io::Error {
    let kind = match e {
        rusb::Error::Timeout => io::ErrorKind::TimedOut,
        rusb::Error::NoDevice | rusb::Error::NotFound => io::ErrorKind::NotConnected,
        rusb::Error::Busy => io::ErrorKind::ResourceBusy,
        rusb::Error::Access => io::ErrorKind::PermissionDenied,
        rusb::Error::Interrupted => io::ErrorKind::Interrupted,
        _ => io::ErrorKind::Other,
    };
    io::Error::new(kind, e)
}

/// A real device's control endpoint.
pub struct RusbPipe {
    handle: rusb::DeviceHandle<Context>,
}

impl std::fmt::Debug for RusbPipe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RusbPipe")
    }
}

impl ControlPipe for RusbPipe {
    fn send(&mut self, line: &[u8], timeout: Duration) -> io::Result<()> {
        let n = self
            .handle
            .write_control(0x40, REQUEST_COMMAND, 0, 0, line, timeout)
            .map_err(to_io)?;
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
        match self
            .handle
            .read_control(0xC0, REQUEST_REPLY, 0, 0, buf, timeout)
        {
            Err(rusb::Error::Timeout) => Ok(0),
            other => other.map_err(to_io),
        }
    }
}

pub use crate::spec::parse_ids;

fn context(device: &str) -> Result<Context, DeviceError> {
    Context::new().map_err(|e| {
        DeviceError::new(
            ErrorKind::Io,
            device,
            format!("USB is not available on this machine ({e})"),
        )
    })
}

/// Opens the first attached device with these IDs and reads its identity and geometry.
pub fn open_dome(
    vid: u16,
    pid: u16,
    options: ProtocolOptions,
) -> Result<ProtocolDome<UsbLink<RusbPipe>>, DeviceError> {
    let device = format!("usb:{vid:04x}:{pid:04x}");
    let ctx = context(&device)?;
    let usb_err = |what: &str, e: rusb::Error| DeviceError::from_io(&device, what, &to_io(e));
    let list = ctx
        .devices()
        .map_err(|e| usb_err("listing USB devices", e))?;
    let found = list.iter().find(|d| {
        d.device_descriptor()
            .is_ok_and(|desc| desc.vendor_id() == vid && desc.product_id() == pid)
    });
    let Some(dev) = found else {
        return Err(DeviceError::new(
            ErrorKind::Disconnected,
            &device,
            "no USB device with these IDs is attached; is the dome plugged in?",
        ));
    };
    let handle = dev.open().map_err(|e| match e {
        rusb::Error::Access => DeviceError::new(
            ErrorKind::Io,
            &device,
            "permission denied opening the device (install the udev rule from hal/PROTOCOL.md)",
        ),
        e => usb_err("opening the device", e),
    })?;
    // Vendor-class interface: no kernel driver should hold it, but detach if one does.
    let _ = handle.set_auto_detach_kernel_driver(true);
    handle
        .claim_interface(0)
        .map_err(|e| usb_err("claiming interface 0", e))?;
    ProtocolDome::open(UsbLink::new(RusbPipe { handle }), &device, options)
}

pub use crate::spec::UsbDomeInfo;

/// Known domes on the USB buses; empty when there is no USB at all.
#[must_use]
pub fn list_domes() -> Vec<UsbDomeInfo> {
    let Ok(ctx) = Context::new() else {
        return Vec::new();
    };
    let Ok(list) = ctx.devices() else {
        return Vec::new();
    };
    list.iter()
        .filter_map(|d| {
            let desc = d.device_descriptor().ok()?;
            let (vid, pid) = (desc.vendor_id(), desc.product_id());
            let (_, _, name) = KNOWN_DOMES.iter().find(|k| k.0 == vid && k.1 == pid)?;
            Some(UsbDomeInfo {
                spec: format!("usb:{vid:04x}:{pid:04x}"),
                name: (*name).to_owned(),
                bus: d.bus_number(),
                address: d.address(),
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
            matches!(e.kind, ErrorKind::Disconnected | ErrorKind::Io),
            "{e}"
        );
        assert!(e.to_string().starts_with("usb:1209:d07f: "), "{e}");
        let _ = list_domes();
    }
}
