//! The serial dome backend (`serial:PATH`): the line protocol at 115200
//! baud, 8N1, no flow control.

use std::io::{self, Read, Write};
use std::time::Duration;

use serialport::{ClearBuffer, DataBits, FlowControl, Parity, SerialPort, StopBits};

use crate::error::{DeviceError, ErrorKind};
use crate::protocol::{Link, ProtocolDome, ProtocolOptions};

pub const BAUD_RATE: u32 = 115_200;

/// A serial port as a protocol [`Link`].
pub struct SerialLink {
    port: Box<dyn SerialPort>,
}

impl std::fmt::Debug for SerialLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialLink")
            .field("port", &self.port.name())
            .finish()
    }
}

impl SerialLink {
    /// Opens `path` at 115200 8N1.
    pub fn open(path: &str) -> Result<Self, DeviceError> {
        let device = format!("serial:{path}");
        let port = serialport::new(path, BAUD_RATE)
            .data_bits(DataBits::Eight)
            .parity(Parity::None)
            .stop_bits(StopBits::One)
            .flow_control(FlowControl::None)
            .timeout(Duration::from_millis(100))
            .open()
            .map_err(|e| map_open_error(&device, &e))?;
        Ok(Self { port })
    }
}

fn map_open_error(device: &str, e: &serialport::Error) -> DeviceError {
    use serialport::ErrorKind as K;
    match e.kind() {
        K::NoDevice | K::Io(io::ErrorKind::NotFound) => DeviceError::new(
            ErrorKind::Disconnected,
            device,
            "no such serial device; is the dome plugged in?",
        ),
        K::Io(io::ErrorKind::PermissionDenied) => DeviceError::new(
            ErrorKind::Io,
            device,
            "permission denied opening the port (add the user to the dialout group)",
        ),
        K::Io(io::ErrorKind::ResourceBusy) => DeviceError::new(
            ErrorKind::Busy,
            device,
            "the port is in use by another program",
        ),
        K::InvalidInput => DeviceError::new(
            ErrorKind::InvalidConfiguration,
            device,
            format!("the port refused 115200 8N1: {e}"),
        ),
        _ => DeviceError::new(ErrorKind::Io, device, format!("cannot open the port: {e}")),
    }
}

impl Link for SerialLink {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.port.set_timeout(Duration::from_millis(500))?;
        self.port.write_all(bytes)?;
        self.port.flush()
    }

    fn read_some(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        self.port
            .set_timeout(timeout.max(Duration::from_millis(1)))?;
        self.port.read(buf)
    }

    fn clear_input(&mut self) -> io::Result<()> {
        self.port.clear(ClearBuffer::Input).map_err(io::Error::from)
    }
}

/// Opens the dome on serial port `path` and reads its identity and geometry.
pub fn open_dome(
    path: &str,
    options: ProtocolOptions,
) -> Result<ProtocolDome<SerialLink>, DeviceError> {
    let link = SerialLink::open(path)?;
    ProtocolDome::open(link, &format!("serial:{path}"), options)
}

pub use crate::spec::PortInfo;

/// USB serial ports present: where a dome controller appears. Built-in
/// ports (`/dev/ttyS*`, which every PC lists whether or not anything is
/// attached) and pseudo-terminals are not listed; give those by path.
#[must_use]
pub fn list_ports() -> Vec<PortInfo> {
    serialport::available_ports()
        .unwrap_or_default()
        .into_iter()
        .filter_map(|p| match p.port_type {
            serialport::SerialPortType::UsbPort(u) => Some(PortInfo {
                path: p.port_name,
                usb: Some(format!(
                    "{:04x}:{:04x} {}",
                    u.vid,
                    u.pid,
                    u.product.unwrap_or_default()
                )),
            }),
            _ => None,
        })
        .collect()
}
