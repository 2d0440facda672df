//! The dome's line protocol (see `hal/PROTOCOL.md`), implemented once over
//! a byte stream: the host side ([`ProtocolDome`]) that the serial and USB
//! backends wrap, and the firmware side ([`Firmware`]) that the emulator
//! and the tests run.
//!
//! Every command gets exactly one reply line. The host waits a bounded time
//! for it, discards what does not parse as the expected reply, and retries a
//! bounded number of times before failing with kind `Timeout`; it never
//! hangs and never panics on what a device sends.

use std::io;
use std::time::{Duration, Instant};

use crate::dome::{Dome, DomeIdentity, DomeStatus};
use crate::error::{DeviceError, ErrorKind, ErrorType};

/// Longest line either side accepts, in bytes, `\n` included.
pub const MAX_LINE: usize = 128;

/// A byte stream to a dome.
pub trait Link {
    /// Sends all of `bytes`.
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()>;

    /// Reads what has arrived, waiting at most `timeout` for the first byte.
    /// Returns `Ok(0)` or an error of kind `TimedOut`/`WouldBlock` when
    /// nothing came.
    fn read_some(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize>;

    /// Discards whatever has been received and not read (a late reply to an
    /// earlier try, line noise).
    fn clear_input(&mut self) -> io::Result<()>;
}

impl<L: Link + ?Sized> Link for Box<L> {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        (**self).write_all(bytes)
    }
    fn read_some(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        (**self).read_some(buf, timeout)
    }
    fn clear_input(&mut self) -> io::Result<()> {
        (**self).clear_input()
    }
}

/// Timing of the host side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProtocolOptions {
    /// How long a reply may take.
    pub reply_timeout: Duration,
    /// Tries per command, the first included.
    pub attempts: u32,
}

impl Default for ProtocolOptions {
    fn default() -> Self {
        Self {
            reply_timeout: Duration::from_millis(500),
            attempts: 3,
        }
    }
}

/// A reply the host understood.
#[derive(Debug, Clone, PartialEq)]
enum Reply {
    Ok,
    Pong,
    Id(DomeIdentity),
    Geom(usize, [f64; 3]),
    Err(u32, String),
}

/// What went wrong with one try.
enum TryFailure {
    Silent,
    Garbage(String),
    Io(io::Error),
}

/// Shows bytes from a device safely in a message: printable ASCII as is,
/// the rest escaped, at most 40 characters.
fn show_bytes(bytes: &[u8]) -> String {
    let mut s: String = bytes
        .iter()
        .flat_map(|&b| std::ascii::escape_default(b))
        .map(char::from)
        .take(40)
        .collect();
    if bytes.len() > 40 {
        s.push('…');
    }
    s
}

fn parse_reply(line: &str) -> Option<Reply> {
    let mut t = line.split(' ');
    let head = t.next()?;
    let rest: Vec<&str> = t.collect();
    match (head, rest.as_slice()) {
        ("OK", []) => Some(Reply::Ok),
        ("PONG", []) => Some(Reply::Pong),
        ("ID", [model, firmware, count]) => Some(Reply::Id(DomeIdentity {
            model: (*model).to_owned(),
            firmware: (*firmware).to_owned(),
            led_count: count.parse().ok().filter(|&n| n > 0 && n <= 4096)?,
        })),
        ("GEOM", [i, x, y, z]) => {
            let v = [x.parse().ok()?, y.parse().ok()?, z.parse().ok()?];
            v.iter()
                .all(|c: &f64| c.is_finite())
                .then_some(Reply::Geom(i.parse().ok()?, v))
        }
        ("ERR", [code, text @ ..]) => {
            let code: u32 = code.parse().ok()?;
            (1..=4)
                .contains(&code)
                .then(|| Reply::Err(code, text.join(" ")))
        }
        _ => None,
    }
}

/// The host side of the protocol over any [`Link`]: a [`Dome`].
#[derive(Debug)]
pub struct ProtocolDome<L: Link> {
    link: L,
    device: String,
    options: ProtocolOptions,
    identity: DomeIdentity,
    directions: Vec<[f64; 3]>,
    lit: Option<(usize, u8)>,
}

impl<L: Link> ProtocolDome<L> {
    /// Asks the dome for its identity and then every LED's direction.
    /// `device` names it in errors (`serial:/dev/ttyACM0`).
    pub fn open(link: L, device: &str, options: ProtocolOptions) -> Result<Self, DeviceError> {
        let mut dome = Self {
            link,
            device: device.to_owned(),
            options,
            identity: DomeIdentity {
                model: String::new(),
                firmware: String::new(),
                led_count: 0,
            },
            directions: Vec::new(),
            lit: None,
        };
        dome.identity = match dome.transact("ID")? {
            Reply::Id(id) => id,
            other => return Err(dome.unexpected("ID", &other)),
        };
        for i in 0..dome.identity.led_count {
            let cmd = format!("GEOM {i}");
            match dome.transact(&cmd)? {
                Reply::Geom(j, v) if j == i => {
                    let norm = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                    if (norm - 1.0).abs() > 0.01 || v[2] <= 0.0 {
                        return Err(DeviceError::new(
                            ErrorKind::Other,
                            device,
                            format!(
                                "the dome gives LED {i} the direction {} {} {}, which is not a unit vector above the horizon",
                                v[0], v[1], v[2]
                            ),
                        ));
                    }
                    dome.directions
                        .push([v[0] / norm, v[1] / norm, v[2] / norm]);
                }
                other => return Err(dome.unexpected(&cmd, &other)),
            }
        }
        Ok(dome)
    }

    /// The link, for backends that need it back.
    pub fn link_mut(&mut self) -> &mut L {
        &mut self.link
    }

    fn unexpected(&self, cmd: &str, reply: &Reply) -> DeviceError {
        match reply {
            Reply::Err(code, text) => self.err_reply(cmd, *code, text),
            other => DeviceError::new(
                ErrorKind::Other,
                &self.device,
                format!("the dome answered `{cmd}` with an unexpected {other:?}"),
            ),
        }
    }

    fn err_reply(&self, cmd: &str, code: u32, text: &str) -> DeviceError {
        let kind = match code {
            2 | 4 => ErrorKind::InvalidConfiguration,
            _ => ErrorKind::Other,
        };
        DeviceError::new(
            kind,
            &self.device,
            format!("the dome refused `{cmd}` (ERR {code} {text})"),
        )
    }

    /// Reads one line within the reply timeout.
    fn read_line(&mut self) -> Result<String, TryFailure> {
        let deadline = Instant::now() + self.options.reply_timeout;
        let mut line: Vec<u8> = Vec::with_capacity(64);
        let mut buf = [0u8; 1];
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(if line.is_empty() {
                    TryFailure::Silent
                } else {
                    TryFailure::Garbage(show_bytes(&line))
                });
            }
            // A byte at a time, so that bytes after the newline stay unread
            // (they are cleared before the next command).
            match self.link.read_some(&mut buf[..1], left) {
                Ok(0) => continue,
                Ok(n) => {
                    for &b in &buf[..n] {
                        if b == b'\n' {
                            if line.last() == Some(&b'\r') {
                                line.pop();
                            }
                            return match String::from_utf8(line) {
                                Ok(s) if s.bytes().all(|c| (0x20..0x7f).contains(&c)) => Ok(s),
                                Ok(s) => Err(TryFailure::Garbage(show_bytes(s.as_bytes()))),
                                Err(e) => Err(TryFailure::Garbage(show_bytes(e.as_bytes()))),
                            };
                        }
                        line.push(b);
                        if line.len() >= MAX_LINE {
                            return Err(TryFailure::Garbage(show_bytes(&line)));
                        }
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                // The link waited the whole time we gave it.
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock
                    ) =>
                {
                    return Err(if line.is_empty() {
                        TryFailure::Silent
                    } else {
                        TryFailure::Garbage(show_bytes(&line))
                    });
                }
                Err(e) => return Err(TryFailure::Io(e)),
            }
        }
    }

    /// Sends `cmd` and returns the first reply line that parses; silence
    /// and garbage are retried, then reported as a timeout.
    fn transact(&mut self, cmd: &str) -> Result<Reply, DeviceError> {
        let mut last_garbage: Option<String> = None;
        let attempts = self.options.attempts.max(1);
        for _ in 0..attempts {
            let io_err =
                |e: &io::Error| DeviceError::from_io(&self.device, &format!("sending `{cmd}`"), e);
            self.link.clear_input().map_err(|e| io_err(&e))?;
            let mut bytes = cmd.as_bytes().to_vec();
            bytes.push(b'\n');
            self.link.write_all(&bytes).map_err(|e| io_err(&e))?;
            match self.read_line() {
                Ok(line) => match parse_reply(&line) {
                    Some(reply) => return Ok(reply),
                    None => last_garbage = Some(show_bytes(line.as_bytes())),
                },
                Err(TryFailure::Silent) => {}
                Err(TryFailure::Garbage(g)) => last_garbage = Some(g),
                Err(TryFailure::Io(e)) => {
                    return Err(DeviceError::from_io(
                        &self.device,
                        &format!("reading the reply to `{cmd}`"),
                        &e,
                    ))
                }
            }
        }
        let ms = self.options.reply_timeout.as_millis();
        Err(DeviceError::new(
            ErrorKind::Timeout,
            &self.device,
            match last_garbage {
                Some(g) => format!(
                    "the dome gave no valid reply to `{cmd}` in {attempts} tries of {ms} ms (it sent garbage: \"{g}\")"
                ),
                None => format!("the dome did not answer `{cmd}` in {attempts} tries of {ms} ms"),
            },
        ))
    }

    fn expect_ok(&mut self, cmd: &str) -> Result<(), DeviceError> {
        match self.transact(cmd)? {
            Reply::Ok => Ok(()),
            other => Err(self.unexpected(cmd, &other)),
        }
    }
}

impl<L: Link> ErrorType for ProtocolDome<L> {
    type Error = DeviceError;
}

impl<L: Link> Dome for ProtocolDome<L> {
    fn identity(&self) -> Result<DomeIdentity, DeviceError> {
        Ok(self.identity.clone())
    }

    fn directions(&self) -> Result<Vec<[f64; 3]>, DeviceError> {
        Ok(self.directions.clone())
    }

    fn light(&mut self, led: usize, level: u8) -> Result<(), DeviceError> {
        if led >= self.identity.led_count {
            return Err(DeviceError::new(
                ErrorKind::InvalidConfiguration,
                &self.device,
                format!(
                    "LED {led} does not exist; the dome has {}",
                    self.identity.led_count
                ),
            ));
        }
        let cmd = format!("ON {led} {level}");
        match self.transact(&cmd)? {
            Reply::Ok => {
                self.lit = Some((led, level));
                Ok(())
            }
            Reply::Err(3, text) => {
                self.lit = None;
                Err(DeviceError::led_fault(
                    &self.device,
                    led,
                    format!("the dome reports LED {led} faulty ({text})"),
                ))
            }
            other => Err(self.unexpected(&cmd, &other)),
        }
    }

    fn all_off(&mut self) -> Result<(), DeviceError> {
        self.expect_ok("OFF")?;
        self.lit = None;
        Ok(())
    }

    fn status(&mut self) -> Result<DomeStatus, DeviceError> {
        match self.transact("PING")? {
            Reply::Pong => Ok(DomeStatus {
                responsive: true,
                lit: self.lit,
            }),
            other => Err(self.unexpected("PING", &other)),
        }
    }
}

// ------------------------------------------------------------ firmware side

/// Faults the emulated firmware can be told to show.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FirmwareFaults {
    /// LEDs that answer `ON` with `ERR 3` (an open circuit the driver detects).
    pub faulty_leds: Vec<usize>,
    /// Stop answering after this many commands.
    pub silent_after: Option<usize>,
    /// Answer garbage after this many commands.
    pub garble_after: Option<usize>,
}

/// The dome firmware's behaviour, one line in, at most one line out.
#[derive(Debug, Clone)]
pub struct Firmware {
    pub model: String,
    pub version: String,
    pub directions: Vec<[f64; 3]>,
    pub faults: FirmwareFaults,
    /// LED lit now, with its level.
    pub lit: Option<(usize, u8)>,
    /// Every command line received, in order.
    pub received: Vec<String>,
}

impl Firmware {
    #[must_use]
    pub fn new(model: &str, version: &str, directions: Vec<[f64; 3]>) -> Self {
        Self {
            model: model.to_owned(),
            version: version.to_owned(),
            directions,
            faults: FirmwareFaults::default(),
            lit: None,
            received: Vec::new(),
        }
    }

    /// Answers one command line (without its `\n`; a trailing `\r` is
    /// ignored). `None` when the firmware stays silent.
    pub fn handle_line(&mut self, line: &str) -> Option<String> {
        let line = line.strip_suffix('\r').unwrap_or(line);
        self.received.push(line.to_owned());
        let n = self.received.len();
        if self.faults.silent_after.is_some_and(|k| n > k) {
            return None;
        }
        if self.faults.garble_after.is_some_and(|k| n > k) {
            return Some("\u{7f}K?\u{1}ZZ".to_owned());
        }
        Some(self.answer(line))
    }

    fn answer(&mut self, line: &str) -> String {
        let parts: Vec<&str> = line.split_ascii_whitespace().collect();
        let count = self.directions.len();
        let led = |s: &str| s.parse::<usize>().ok().filter(|&i| i < count);
        match parts.as_slice() {
            ["ID"] => format!("ID {} {} {count}", self.model, self.version),
            ["PING"] => "PONG".to_owned(),
            ["OFF"] => {
                self.lit = None;
                "OK".to_owned()
            }
            ["ON", i, rest @ ..] if rest.len() <= 1 => {
                let level = match rest.first() {
                    None => Some(255),
                    Some(l) => l.parse::<u8>().ok(),
                };
                match (led(i), level) {
                    (Some(i), Some(_)) if self.faults.faulty_leds.contains(&i) => {
                        self.lit = None;
                        format!("ERR 3 LED {i} open circuit")
                    }
                    (Some(i), Some(level)) => {
                        self.lit = Some((i, level));
                        "OK".to_owned()
                    }
                    _ => format!("ERR 2 bad argument: {line}"),
                }
            }
            ["GEOM", i] => match led(i) {
                Some(i) => {
                    let d = self.directions[i];
                    format!("GEOM {i} {:.6} {:.6} {:.6}", d[0], d[1], d[2])
                }
                None => format!("ERR 2 bad argument: {line}"),
            },
            [] => "ERR 1 empty command".to_owned(),
            [cmd, ..] if ["ID", "PING", "OFF", "ON", "GEOM"].contains(cmd) => {
                format!("ERR 2 bad argument: {line}")
            }
            _ => "ERR 1 unknown command".to_owned(),
        }
    }

    /// Feeds bytes in; returns the bytes to send back. Lines longer than
    /// [`MAX_LINE`] are answered with `ERR 2`.
    pub fn feed(&mut self, pending: &mut Vec<u8>, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        for &b in bytes {
            if b == b'\n' {
                let line = String::from_utf8_lossy(pending).into_owned();
                pending.clear();
                if let Some(reply) = self.handle_line(&line) {
                    out.extend_from_slice(reply.as_bytes());
                    out.push(b'\n');
                }
            } else if pending.len() < MAX_LINE {
                pending.push(b);
            } else {
                pending.clear();
                out.extend_from_slice(b"ERR 2 line too long\n");
            }
        }
        out
    }
}

/// An in-memory [`Link`] to a [`Firmware`]: the emulator without a tty.
#[derive(Debug)]
pub struct FirmwareLink {
    pub firmware: Firmware,
    pending: Vec<u8>,
    outbox: std::collections::VecDeque<u8>,
}

impl FirmwareLink {
    #[must_use]
    pub fn new(firmware: Firmware) -> Self {
        Self {
            firmware,
            pending: Vec::new(),
            outbox: std::collections::VecDeque::new(),
        }
    }
}

impl Link for FirmwareLink {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        let reply = self.firmware.feed(&mut self.pending, bytes);
        self.outbox.extend(reply);
        Ok(())
    }

    fn read_some(&mut self, buf: &mut [u8], _timeout: Duration) -> io::Result<usize> {
        if self.outbox.is_empty() {
            // A silent firmware: nothing will come, so do not wait for real.
            return Err(io::Error::from(io::ErrorKind::TimedOut));
        }
        let n = buf.len().min(self.outbox.len());
        for (slot, b) in buf.iter_mut().zip(self.outbox.drain(..n)) {
            *slot = b;
        }
        Ok(n)
    }

    fn clear_input(&mut self) -> io::Result<()> {
        self.outbox.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;

    /// A link that records what the host sends and answers from a script:
    /// one entry per command written, `None` for silence.
    struct Scripted {
        sent: Vec<u8>,
        script: VecDeque<Option<Vec<u8>>>,
        inbox: VecDeque<u8>,
    }

    impl Scripted {
        fn new(replies: &[Option<&[u8]>]) -> Self {
            Self {
                sent: Vec::new(),
                script: replies.iter().map(|r| r.map(<[u8]>::to_vec)).collect(),
                inbox: VecDeque::new(),
            }
        }
    }

    impl Link for Scripted {
        fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
            self.sent.extend_from_slice(bytes);
            if bytes.ends_with(b"\n") {
                if let Some(Some(r)) = self.script.pop_front() {
                    self.inbox.extend(r);
                }
            }
            Ok(())
        }
        fn read_some(&mut self, buf: &mut [u8], _t: Duration) -> io::Result<usize> {
            if self.inbox.is_empty() {
                return Err(io::Error::from(io::ErrorKind::TimedOut));
            }
            let n = buf.len().min(self.inbox.len());
            for (s, b) in buf.iter_mut().zip(self.inbox.drain(..n)) {
                *s = b;
            }
            Ok(n)
        }
        fn clear_input(&mut self) -> io::Result<()> {
            self.inbox.clear();
            Ok(())
        }
    }

    fn fast() -> ProtocolOptions {
        ProtocolOptions {
            reply_timeout: Duration::from_millis(20),
            attempts: 3,
        }
    }

    const OPEN_2: &[Option<&[u8]>] = &[
        Some(b"ID PLD-2 1.4.0 2\n"),
        Some(b"GEOM 0 0.000000 0.600000 0.800000\r\n"),
        Some(b"GEOM 1 -0.600000 0.000000 0.800000\n"),
    ];

    #[test]
    fn open_sends_id_then_geom_for_every_led_byte_for_byte() {
        let dome = ProtocolDome::open(Scripted::new(OPEN_2), "test", fast()).expect("open");
        assert_eq!(dome.link.sent, b"ID\nGEOM 0\nGEOM 1\n");
        let id = dome.identity().expect("id");
        assert_eq!(
            (id.model.as_str(), id.firmware.as_str(), id.led_count),
            ("PLD-2", "1.4.0", 2)
        );
        let d = dome.directions().expect("dirs");
        assert_eq!(d, vec![[0.0, 0.6, 0.8], [-0.6, 0.0, 0.8]]);
    }

    #[test]
    fn light_off_and_ping_byte_for_byte() {
        let mut script = OPEN_2.to_vec();
        script.extend([Some(&b"OK\n"[..]), Some(b"OK\n"), Some(b"PONG\n")]);
        let mut dome = ProtocolDome::open(Scripted::new(&script), "test", fast()).expect("open");
        dome.link.sent.clear();
        dome.light(1, 200).expect("on");
        dome.all_off().expect("off");
        let status = dome.status().expect("ping");
        assert!(status.responsive);
        assert_eq!(status.lit, None);
        assert_eq!(dome.link.sent, b"ON 1 200\nOFF\nPING\n");
    }

    #[test]
    fn silence_is_retried_then_a_timeout() {
        let mut script = OPEN_2.to_vec();
        script.extend([None, None, None]);
        let mut dome =
            ProtocolDome::open(Scripted::new(&script), "serial:/dev/x", fast()).expect("open");
        dome.link.sent.clear();
        let t0 = Instant::now();
        let e = dome.light(0, 255).expect_err("silent");
        assert_eq!(e.kind, ErrorKind::Timeout);
        assert_eq!(dome.link.sent, b"ON 0 255\nON 0 255\nON 0 255\n");
        assert!(t0.elapsed() < Duration::from_secs(1));
        assert_eq!(
            e.to_string(),
            "serial:/dev/x: the dome did not answer `ON 0 255` in 3 tries of 20 ms"
        );
    }

    #[test]
    fn a_late_good_reply_after_garbage_is_accepted() {
        let mut script = OPEN_2.to_vec();
        script.extend([Some(&b"\xff\xfeOK\n"[..]), Some(b"OK\n")]);
        let mut dome = ProtocolDome::open(Scripted::new(&script), "t", fast()).expect("open");
        dome.link.sent.clear();
        dome.light(0, 255).expect("second try");
        assert_eq!(dome.link.sent, b"ON 0 255\nON 0 255\n");
    }

    #[test]
    fn garbage_maps_to_a_timeout_that_shows_it() {
        let mut script = OPEN_2.to_vec();
        script.extend([
            Some(&b"\x01\x02zz\n"[..]),
            Some(b"OKAY\n"),
            Some(&[b'x'; 300][..]),
        ]);
        let mut dome = ProtocolDome::open(Scripted::new(&script), "t", fast()).expect("open");
        let e = dome.all_off().expect_err("garbage");
        assert_eq!(e.kind, ErrorKind::Timeout);
        assert!(e.message.contains("garbage"), "{e}");
    }

    #[test]
    fn err_replies_map_to_kinds() {
        let mut script = OPEN_2.to_vec();
        script.extend([
            Some(&b"ERR 3 LED 1 open circuit\n"[..]),
            Some(b"ERR 4 unsupported\n"),
        ]);
        let mut dome = ProtocolDome::open(Scripted::new(&script), "t", fast()).expect("open");
        let e = dome.light(1, 255).expect_err("fault");
        assert_eq!(e.led_fault, Some(1));
        let e = dome.all_off().expect_err("unsupported");
        assert_eq!(e.kind, ErrorKind::InvalidConfiguration);
        assert!(dome.light(2, 255).is_err(), "no LED 2");
    }

    #[test]
    fn bad_geometry_and_identity_are_refused() {
        let bad: &[&[Option<&[u8]>]] = &[
            &[Some(b"ID PLD 1 0\n")],
            &[Some(b"ID PLD 1\n")],
            &[Some(b"ID PLD 1 1\n"), Some(b"GEOM 0 0 0 -1\n")],
            &[Some(b"ID PLD 1 1\n"), Some(b"GEOM 0 0 0 5\n")],
            &[Some(b"ID PLD 1 1\n"), Some(b"GEOM 3 0 0 1\n")],
            &[Some(b"ID PLD 1 1\n"), Some(b"GEOM 0 nan 0 1\n")],
        ];
        for script in bad {
            assert!(
                ProtocolDome::open(Scripted::new(script), "t", fast()).is_err(),
                "{script:?}"
            );
        }
    }

    #[test]
    fn firmware_answers_byte_for_byte() {
        let dirs = vec![[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]];
        let mut fw = Firmware::new("PLD-256", "2.0.1", dirs);
        fw.faults.faulty_leds = vec![1];
        let mut pending = Vec::new();
        let input =
            b"ID\nPING\r\nGEOM 1\nON 0\nON 0 17\nON 1\nON 2\nON 0 256\nOFF\nBLINK\nGEOM\n\n";
        let out = fw.feed(&mut pending, input);
        let expected = "ID PLD-256 2.0.1 2\nPONG\nGEOM 1 0.600000 0.000000 0.800000\nOK\nOK\n\
ERR 3 LED 1 open circuit\nERR 2 bad argument: ON 2\nERR 2 bad argument: ON 0 256\nOK\n\
ERR 1 unknown command\nERR 2 bad argument: GEOM\nERR 1 empty command\n";
        assert_eq!(String::from_utf8_lossy(&out), expected);
        assert_eq!(fw.lit, None);
        // Split writes are reassembled.
        let mut out = fw.feed(&mut pending, b"ON 0 ");
        assert!(out.is_empty());
        out = fw.feed(&mut pending, b"9\n");
        assert_eq!(out, b"OK\n");
        assert_eq!(fw.lit, Some((0, 9)));
    }

    #[test]
    fn host_and_firmware_agree() {
        let dirs = crate::geodesic::default_dome();
        let fw = Firmware::new("PLD-256", "2.0.1", dirs.clone());
        let mut dome = ProtocolDome::open(FirmwareLink::new(fw), "emu", fast()).expect("open");
        assert_eq!(dome.identity().expect("id").led_count, 256);
        let got = dome.directions().expect("dirs");
        for (a, b) in got.iter().zip(&dirs) {
            assert!(crate::geodesic::angle_deg(*a, *b) < 1e-3);
        }
        dome.light(255, 255).expect("on");
        assert_eq!(dome.link.firmware.lit, Some((255, 255)));
        dome.all_off().expect("off");
        assert_eq!(dome.link.firmware.lit, None);
        dome.link.firmware.faults.silent_after = Some(0);
        assert_eq!(dome.status().expect_err("silent").kind, ErrorKind::Timeout);
    }

    proptest::proptest! {
        #[test]
        fn host_never_panics_on_any_reply(reply in proptest::collection::vec(proptest::num::u8::ANY, 0..300)) {
            let mut script = OPEN_2.to_vec();
            script.extend([Some(&reply[..]), Some(&reply[..]), Some(&reply[..])]);
            if let Ok(mut dome) = ProtocolDome::open(Scripted::new(&script), "t", fast()) {
                let _ = dome.light(0, 255);
            }
            // Also as the very first reply.
            let first = [Some(&reply[..]), Some(&reply[..]), Some(&reply[..])];
            let _ = ProtocolDome::open(Scripted::new(&first), "t", fast());
        }

        #[test]
        fn firmware_never_panics_and_answers_every_line(input in proptest::collection::vec(proptest::num::u8::ANY, 0..400)) {
            let mut fw = Firmware::new("M", "1", vec![[0.0, 0.0, 1.0]; 3]);
            let mut pending = Vec::new();
            let out = fw.feed(&mut pending, &input);
            let lines_in = input.iter().filter(|&&b| b == b'\n').count();
            let lines_out = out.iter().filter(|&&b| b == b'\n').count();
            proptest::prop_assert!(lines_out >= lines_in);
        }
    }
}
