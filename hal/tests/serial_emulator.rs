//! The serial backend through a real tty: the firmware emulator on a
//! pseudo-terminal.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use wedgelight_hal::protocol::ProtocolOptions;
use wedgelight_hal::{serial, Dome, ErrorKind};

struct Emulator {
    child: Child,
    path: String,
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn emulator(args: &[&str]) -> Emulator {
    let mut child = Command::new(env!("CARGO_BIN_EXE_wedgelight-dome-emulator"))
        .args(args)
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the emulator");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("PTY line");
    let path = line
        .trim()
        .strip_prefix("PTY ")
        .expect("PTY prefix")
        .to_owned();
    Emulator { child, path }
}

fn quick() -> ProtocolOptions {
    ProtocolOptions {
        reply_timeout: Duration::from_millis(300),
        attempts: 3,
    }
}

#[test]
fn serial_dome_over_a_pty_lights_each_led_once_in_order() {
    let log = tempfile::NamedTempFile::new().expect("log");
    let log_path = log.path().to_str().expect("utf-8").to_owned();
    let emu = emulator(&["--log", &log_path]);
    let mut dome = serial::open_dome(&emu.path, quick()).expect("open the emulated dome");
    let id = dome.identity().expect("identity");
    assert_eq!(id.led_count, 256);
    assert_eq!(id.model, "PLD-256-EMU");
    let dirs = dome.directions().expect("directions");
    let truth = wedgelight_hal::geodesic::default_dome();
    assert!(dirs
        .iter()
        .zip(&truth)
        .all(|(a, b)| wedgelight_hal::geodesic::angle_deg(*a, *b) < 1e-3));
    assert!(dome.status().expect("ping").responsive);
    for i in 0..256 {
        dome.light(i, 255).expect("ON");
    }
    dome.all_off().expect("OFF");
    let sent = std::fs::read_to_string(&log_path).expect("log");
    let mut expected = vec!["ID".to_owned()];
    expected.extend((0..256).map(|i| format!("GEOM {i}")));
    expected.push("PING".into());
    expected.extend((0..256).map(|i| format!("ON {i} 255")));
    expected.push("OFF".into());
    assert_eq!(sent.lines().collect::<Vec<_>>(), expected);
}

#[test]
fn silent_dome_times_out_within_seconds() {
    let emu = emulator(&["--silent-after", "300"]);
    let mut dome = serial::open_dome(&emu.path, quick()).expect("open");
    let t0 = Instant::now();
    let mut err = None;
    for i in 0..256 {
        if let Err(e) = dome.light(i, 255) {
            err = Some((i, e));
            break;
        }
    }
    let (i, e) = err.expect("the dome falls silent");
    assert_eq!(
        i,
        300 - 257,
        "silent after 300 commands: ID + 256 GEOM + 43 ON"
    );
    assert_eq!(e.kind, ErrorKind::Timeout, "{e}");
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    assert!(
        e.to_string().starts_with(&format!("serial:{}: ", emu.path)),
        "{e}"
    );
}

#[test]
fn garbling_dome_times_out_and_says_so() {
    let emu = emulator(&["--garble-after", "257"]);
    let mut dome = serial::open_dome(&emu.path, quick()).expect("open");
    let t0 = Instant::now();
    let e = dome.light(0, 255).expect_err("garbage");
    assert_eq!(e.kind, ErrorKind::Timeout, "{e}");
    assert!(e.message.contains("garbage"), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(5));
}

#[test]
fn faulty_led_is_reported_and_the_rest_work() {
    let emu = emulator(&["--leds", "8", "--faulty-led", "3"]);
    let mut dome = serial::open_dome(&emu.path, quick()).expect("open");
    assert_eq!(dome.identity().expect("id").led_count, 8);
    assert_eq!(dome.light(3, 255).expect_err("fault").led_fault, Some(3));
    dome.light(4, 255).expect("LED 4 works");
}

#[test]
fn missing_port_is_a_disconnected_error_naming_it() {
    let e = serial::open_dome("/dev/ttyWEDGELIGHT-none", quick()).expect_err("missing");
    assert_eq!(e.kind, ErrorKind::Disconnected);
    assert!(
        e.to_string()
            .starts_with("serial:/dev/ttyWEDGELIGHT-none: "),
        "{e}"
    );
}

#[test]
fn emulator_vanishing_mid_capture_is_an_error_not_a_hang() {
    let mut emu = emulator(&[]);
    let mut dome = serial::open_dome(&emu.path, quick()).expect("open");
    dome.light(0, 255).expect("on");
    let _ = emu.child.kill();
    let _ = emu.child.wait();
    let t0 = Instant::now();
    let e = dome.light(1, 255).expect_err("gone");
    assert!(
        matches!(
            e.kind,
            ErrorKind::Timeout | ErrorKind::Disconnected | ErrorKind::Io
        ),
        "{e}"
    );
    assert!(t0.elapsed() < Duration::from_secs(5));
}
