//! The LED loop: one LED at a time, light, settle, capture, switch off,
//! judge the frame and hand it to the writer; then complete the capture.

use std::time::{Duration, Instant};

use wedgelight_hal::{Camera, CaptureRequest, DeviceError, Dome, ErrorKind, Frame};
use wedgelight_processing::capture::{CaptureState, FrameState, Manifest};
use wedgelight_processing::stats::median_in_place;

use super::options::{
    device_error, folder_err, Control, Event, SessionError, SessionOptions, Summary,
};
use super::writer::{FrameWriter, Job, Tally};
use crate::Setting;

/// A frame is "dark" (the LED gave no light) when its signal above the
/// dark frame is below this share of the typical lit frame's.
const DARK_SHARE: f64 = 0.05;
/// Before there is a typical frame: an absolute signal floor, of full scale.
const DARK_FLOOR: f64 = 0.002;

/// Why the LED loop stopped early.
pub(super) enum Stop {
    Device(DeviceError),
    Session(SessionError),
    Aborted,
}

/// The LED loop's state between its steps.
pub(super) struct LedLoop<'a> {
    pub(super) opts: &'a SessionOptions,
    pub(super) control: &'a Control,
    pub(super) tally: Tally,
    /// Mean of the dark frame, fraction of full scale.
    pub(super) dark_mean: f64,
    /// Signals above the dark frame of the lit frames so far.
    pub(super) lit_signals: Vec<f64>,
    pub(super) warnings: Vec<String>,
}

/// What one LED's turn came to.
enum Turn {
    /// Handed to the writer.
    Sent,
    /// The writer has stopped (it failed; its answer says why).
    WriterGone,
}

impl LedLoop<'_> {
    /// The dark frame's mean level, with every LED off.
    pub(super) fn dark_frame<C, D>(
        &self,
        camera: &mut C,
        dome: &mut D,
        events: &mut dyn FnMut(Event),
    ) -> Result<f64, DeviceError>
    where
        C: Camera<Error = DeviceError> + ?Sized,
        D: Dome<Error = DeviceError> + ?Sized,
    {
        dome.all_off()?;
        let dark = CaptureRequest {
            led: None,
            level: 0,
        };
        let frame = take_frame(
            camera,
            &dark,
            self.opts.frame_attempts,
            &self.opts.camera_spec,
            self.control,
            &mut |w| {
                events(Event::Warning(w));
            },
        )?;
        Ok(frame.mean_fraction())
    }

    /// Every pending LED in turn, until one fails, the writer stops or the
    /// session is aborted.
    pub(super) fn run<C, D>(
        &mut self,
        camera: &mut C,
        dome: &mut D,
        writer: &FrameWriter,
        pending: &[usize],
        events: &mut dyn FnMut(Event),
    ) -> Result<(), Stop>
    where
        C: Camera<Error = DeviceError> + ?Sized,
        D: Dome<Error = DeviceError> + ?Sized,
    {
        for &led in pending {
            // Acknowledge what the writer has finished.
            while let Ok(ack) = writer.acks.try_recv() {
                self.tally.ack(ack, events).map_err(Stop::Session)?;
            }
            if self.control.is_paused() {
                self.pause(writer, events).map_err(Stop::Session)?;
            }
            if self.control.is_aborted() {
                return Err(Stop::Aborted);
            }
            match self.one_led(camera, dome, writer, led, events)? {
                Turn::Sent => self.tally.sent += 1,
                Turn::WriterGone => break,
            }
        }
        Ok(())
    }

    /// Paused means everything taken so far is saved: waits for the writer,
    /// then for the resume (or an abort).
    fn pause(
        &mut self,
        writer: &FrameWriter,
        events: &mut dyn FnMut(Event),
    ) -> Result<(), SessionError> {
        while self.tally.taken < self.tally.sent {
            let Ok(ack) = writer.acks.recv() else { break };
            self.tally.ack(ack, events)?;
        }
        events(Event::Paused);
        while self.control.is_paused() && !self.control.is_aborted() {
            std::thread::sleep(Duration::from_millis(20));
        }
        events(Event::Resumed);
        Ok(())
    }

    /// Light, settle, capture, switch off, and hand the frame to the writer.
    fn one_led<C, D>(
        &mut self,
        camera: &mut C,
        dome: &mut D,
        writer: &FrameWriter,
        led: usize,
        events: &mut dyn FnMut(Event),
    ) -> Result<Turn, Stop>
    where
        C: Camera<Error = DeviceError> + ?Sized,
        D: Dome<Error = DeviceError> + ?Sized,
    {
        match dome.light(led, self.opts.level) {
            Ok(()) => {}
            Err(e) if e.led_fault.is_some() => {
                let note = e.message.clone();
                self.warnings
                    .push(format!("LED {led} is faulty and was skipped ({note})"));
                events(Event::Warning(format!(
                    "LED {led} is faulty and was skipped"
                )));
                return Ok(match writer.jobs.send(Job::Faulty { led, note }) {
                    Ok(()) => Turn::Sent,
                    Err(_) => Turn::WriterGone,
                });
            }
            Err(e) => return Err(Stop::Device(e)),
        }
        events(Event::Lit { led });
        if self.opts.settle_ms > 0 {
            std::thread::sleep(Duration::from_millis(self.opts.settle_ms));
        }
        let request = CaptureRequest {
            led: Some(led),
            level: self.opts.level,
        };
        let frame = take_frame(
            camera,
            &request,
            self.opts.frame_attempts,
            &self.opts.camera_spec,
            self.control,
            &mut |w| {
                events(Event::Warning(w));
            },
        );
        let off = dome.all_off();
        let frame = match frame {
            Ok(f) => f,
            Err(_) if self.control.is_aborted() => return Err(Stop::Aborted),
            Err(e) => return Err(Stop::Device(e)),
        };
        off.map_err(Stop::Device)?;
        let job = self.judge(led, frame, events);
        Ok(match writer.jobs.send(job) {
            Ok(()) => Turn::Sent,
            Err(_) => Turn::WriterGone,
        })
    }

    /// Ok, or dark when the LED gave no light: its signal above the dark
    /// frame against the typical lit frame's.
    fn judge(&mut self, led: usize, frame: Frame, events: &mut dyn FnMut(Event)) -> Job {
        let mean_level = frame.mean_fraction();
        let signal = mean_level - self.dark_mean;
        let typical = median_in_place(&mut self.lit_signals);
        let is_dark = match typical {
            Some(t) if self.lit_signals.len() >= 3 => signal < DARK_SHARE * t,
            _ => signal < DARK_FLOOR,
        };
        let (state, note) = if is_dark {
            self.warnings.push(format!("LED {led} gave no light (its frame is as dark as the dark frame); it is left out of processing"));
            events(Event::Warning(format!("LED {led} gave no light")));
            (
                FrameState::Dark,
                Some(format!(
                    "signal {signal:.5} of full scale above the dark frame"
                )),
            )
        } else {
            self.lit_signals.push(signal);
            (FrameState::Ok, None)
        };
        Job::Frame {
            led,
            frame,
            mean_level,
            state,
            note,
        }
    }

    /// Lets the writer finish what it was given (even after a failure),
    /// counts its last answers, and turns how the loop stopped into the
    /// session's error.
    pub(super) fn finish(
        &mut self,
        writer: FrameWriter,
        mut outcome: Result<(), Stop>,
        events: &mut dyn FnMut(Event),
    ) -> Result<Manifest, SessionError> {
        let FrameWriter { jobs, acks, thread } = writer;
        drop(jobs);
        let joined = thread.join();
        for ack in acks.try_iter() {
            if let Err(e) = self.tally.ack(ack, events) {
                if outcome.is_ok() {
                    outcome = Err(Stop::Session(e));
                }
            }
        }
        let out = &self.opts.out;
        let Ok(manifest) = joined else {
            return Err(folder_err(crate::sentence!(
                format!(
                    "the frame writer failed; the frames saved so far in {} are intact; run the same command with ",
                    out.display()
                ),
                Setting::Resume,
            )));
        };
        // Counted now that the writer has saved everything it was handed.
        let (done, total) = (self.tally.done, self.tally.total);
        match outcome {
            Ok(()) => Ok(manifest),
            Err(Stop::Device(e)) => Err(device_error(&e, out, done, total)),
            Err(Stop::Session(e)) => Err(e),
            Err(Stop::Aborted) => Err(SessionError {
                kind: None,
                aborted: true,
                message: crate::sentence!(
                    format!(
                        "the capture was aborted; {done} of {total} frames are saved in {}; run the same command with ",
                        out.display()
                    ),
                    Setting::Resume,
                    " to finish it",
                ),
            }),
        }
    }
}

/// Marks a capture with every frame taken complete and writes its light
/// file; refuses one with frames still missing.
pub(super) fn complete(
    mut manifest: Manifest,
    leds: LedLoop<'_>,
    t0: Instant,
) -> Result<Summary, SessionError> {
    let out = &leds.opts.out;
    let mut warnings = leds.warnings;
    let (ok, _, _, left) = manifest.counts();
    if left > 0 {
        return Err(folder_err(crate::sentence!(
            format!(
                "{left} frames are still missing in {}; run the same command with ",
                out.display()
            ),
            Setting::Resume,
        )));
    }
    manifest.state = CaptureState::Complete;
    manifest
        .write_lp(out)
        .map_err(|e| folder_err(e.to_string()))?;
    manifest
        .write(out)
        .map_err(|e| folder_err(format!("cannot save the manifest: {e}")))?;
    if ok < 3 {
        warnings.push(format!(
            "only {ok} LEDs gave usable frames; photometric stereo needs at least 3"
        ));
    }
    let leds_in = |state: FrameState| -> Vec<usize> {
        manifest
            .frames
            .iter()
            .filter(|f| f.state == state)
            .map(|f| f.led)
            .collect()
    };
    Ok(Summary {
        folder: out.clone(),
        total: leds.tally.total,
        taken: leds.tally.taken,
        kept: leds.tally.kept,
        dark_leds: leds_in(FrameState::Dark),
        faulty_leds: leds_in(FrameState::Faulty),
        warnings,
        elapsed_s: t0.elapsed().as_secs_f64(),
    })
}

/// Takes one frame, again when the camera gives a short one or fails in a
/// way that a retry may mend (lost packets, a late frame), up to `attempts`
/// tries; no further try once the session is aborted. A failure keeps the
/// kind of the last error; `warn` hears of each retake.
pub fn take_frame<C>(
    camera: &mut C,
    request: &CaptureRequest,
    attempts: u32,
    device: &str,
    control: &Control,
    warn: &mut dyn FnMut(String),
) -> Result<Frame, DeviceError>
where
    C: Camera<Error = DeviceError> + ?Sized,
{
    let what = request
        .led
        .map_or_else(|| "the dark frame".to_owned(), |l| format!("LED {l}"));
    let attempts = attempts.max(1);
    let mut last = None;
    for _ in 0..attempts {
        if control.is_aborted() {
            break;
        }
        let e = match camera.capture(request) {
            Ok(f) if f.is_consistent() => return Ok(f),
            Ok(f) => DeviceError::new(
                ErrorKind::Corrupt,
                device,
                format!(
                    "the camera sent a short frame ({} samples for {}x{} {})",
                    f.data.len(),
                    f.width,
                    f.height,
                    f.format.name()
                ),
            ),
            Err(e) if e.kind.is_transient() => e,
            Err(e) => return Err(e),
        };
        warn(format!("{e}; taking the frame of {what} again"));
        last = Some(e);
    }
    Err(match last {
        Some(e) => DeviceError::new(
            e.kind,
            device,
            format!(
                "no good frame of {what} in {attempts} tries (the last: {})",
                e.message
            ),
        ),
        None => DeviceError::new(ErrorKind::Other, device, "the capture was aborted"),
    })
}
