//! A dome firmware emulator: speaks `hal/PROTOCOL.md` on a pseudo-terminal,
//! so the serial backend can be tested through a real tty without a dome.
//!
//! It prints `PTY <path>` on its first line of stdout, then serves until it
//! is killed. Options:
//!   --leds N            LED count (default 256, the default dome)
//!   --model NAME        model reported by ID (default PLD-256-EMU)
//!   --faulty-led I      answer `ON I` with `ERR 3` (repeatable)
//!   --silent-after N    stop answering after N commands
//!   --garble-after N    answer garbage after N commands
//!   --log FILE          append every command received, one per line

use std::io::{Read, Write};
use std::process::ExitCode;
use std::time::Duration;

use serialport::{SerialPort, TTYPort};
use wedgelight_hal::geodesic::default_dome;
use wedgelight_hal::protocol::Firmware;

fn parse_args() -> Result<(Firmware, Option<String>), String> {
    let mut fw = Firmware::new("PLD-256-EMU", "1.0.0", default_dome());
    let mut log = None;
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        let mut value = || args.next().ok_or(format!("{flag} needs a value"));
        let number = |v: String| {
            v.parse::<usize>()
                .map_err(|_| format!("{flag} takes a number, not `{v}`"))
        };
        match flag.as_str() {
            "--leds" => {
                let n = number(value()?)?;
                if n == 0 || n > 4096 {
                    return Err("--leds must be 1 to 4096".into());
                }
                fw.directions = wedgelight_hal::geodesic::hemisphere(n);
            }
            "--model" => fw.model = value()?,
            "--faulty-led" => fw.faults.faulty_leds.push(number(value()?)?),
            "--silent-after" => fw.faults.silent_after = Some(number(value()?)?),
            "--garble-after" => fw.faults.garble_after = Some(number(value()?)?),
            "--log" => log = Some(value()?),
            "-h" | "--help" => return Err("usage: wedgelight-dome-emulator [--leds N] [--model NAME] [--faulty-led I]... [--silent-after N] [--garble-after N] [--log FILE]".into()),
            other => return Err(format!("unknown option `{other}`")),
        }
    }
    Ok((fw, log))
}

fn run() -> Result<(), String> {
    let (mut fw, log_path) = parse_args()?;
    let (mut master, slave) =
        TTYPort::pair().map_err(|e| format!("cannot open a pseudo-terminal: {e}"))?;
    let path = slave.name().ok_or("the pseudo-terminal has no name")?;
    let mut log = match &log_path {
        Some(p) => Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .map_err(|e| format!("cannot open log {p}: {e}"))?,
        ),
        None => None,
    };
    println!("PTY {path}");
    std::io::stdout().flush().map_err(|e| e.to_string())?;
    // Our own handle on the slave stays open, so the master never sees a hang-up.
    let _slave = slave;
    master
        .set_timeout(Duration::from_secs(3600))
        .map_err(|e| e.to_string())?;
    let mut pending = Vec::new();
    let mut buf = [0u8; 256];
    loop {
        let n = match master.read(&mut buf) {
            Ok(0) => continue,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
            Err(e) => return Err(format!("reading the pseudo-terminal: {e}")),
        };
        let before = fw.received.len();
        let reply = fw.feed(&mut pending, &buf[..n]);
        if let Some(log) = log.as_mut() {
            for line in &fw.received[before..] {
                let _ = writeln!(log, "{line}");
            }
            let _ = log.flush();
        }
        if !reply.is_empty() {
            master
                .write_all(&reply)
                .map_err(|e| format!("writing the pseudo-terminal: {e}"))?;
        }
    }
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("wedgelight-dome-emulator: {e}");
            ExitCode::FAILURE
        }
    }
}
