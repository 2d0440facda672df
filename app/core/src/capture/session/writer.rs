//! The frame writer: a thread that encodes, saves and records each frame in
//! the manifest, and the counting of its answers on the capture's side.

use std::path::Path;
use std::sync::mpsc;
use std::time::Instant;

use image::{DynamicImage, ImageBuffer, Luma, Rgb};
use wedgelight_hal::{Frame, FrameData, PixelFormat};
use wedgelight_processing::capture::{self, FrameState, Manifest};

use super::options::{folder_err, Event, SessionError};

/// What the writer thread is asked to do.
pub(super) enum Job {
    Frame {
        led: usize,
        frame: Frame,
        /// Mean sample as a fraction of full scale, measured once by the capture loop.
        mean_level: f64,
        state: FrameState,
        note: Option<String>,
    },
    Faulty {
        led: usize,
        note: String,
    },
}

/// The writer's answer: LED saved, or the failure that stops the session.
pub(super) type Ack = Result<(usize, FrameState), String>;

fn encode_png(frame: &Frame, srgb: bool) -> Result<Vec<u8>, String> {
    let (w, h) = (frame.width, frame.height);
    let img = match (&frame.data, frame.format) {
        (FrameData::U8(v), PixelFormat::Rgb8) => {
            ImageBuffer::<Rgb<u8>, _>::from_raw(w, h, v.clone()).map(DynamicImage::ImageRgb8)
        }
        (FrameData::U8(v), PixelFormat::Grey8) => {
            ImageBuffer::<Luma<u8>, _>::from_raw(w, h, v.clone()).map(DynamicImage::ImageLuma8)
        }
        (FrameData::U16(v), PixelFormat::Rgb16) => {
            ImageBuffer::<Rgb<u16>, _>::from_raw(w, h, v.clone()).map(DynamicImage::ImageRgb16)
        }
        (FrameData::U16(v), PixelFormat::Grey16) => {
            ImageBuffer::<Luma<u16>, _>::from_raw(w, h, v.clone()).map(DynamicImage::ImageLuma16)
        }
        _ => None,
    }
    .ok_or("the frame's samples do not match its size and format")?;
    // Fast compression: the writer must keep up with the camera. A gAMA of
    // 1.0 (or the sRGB chunk, for a webcam) tells every reader what the
    // samples are.
    use wedgelight_processing::transfer::{png_bytes, FrameTransfer};
    let transfer = if srgb {
        FrameTransfer::Srgb
    } else {
        FrameTransfer::Linear
    };
    png_bytes(&img, true, transfer).map_err(|e| format!("PNG encoding failed: {e}"))
}

/// Saves frames and keeps the manifest; runs on its own thread so that
/// encoding and syncing do not slow the capture.
fn writer(
    dir: &Path,
    mut manifest: Manifest,
    jobs: mpsc::Receiver<Job>,
    acks: mpsc::Sender<Ack>,
) -> Manifest {
    for job in jobs {
        let result = (|| -> Result<(usize, FrameState), String> {
            match job {
                Job::Frame {
                    led,
                    frame,
                    mean_level,
                    state,
                    note,
                } => {
                    let srgb = manifest.camera.transfer.as_deref() == Some("srgb");
                    let bytes = encode_png(&frame, srgb)?;
                    let rec = &mut manifest.frames[led];
                    let path = dir.join(&rec.file);
                    capture::write_atomic(&path, &bytes)
                        .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
                    rec.state = state;
                    rec.sha256 = Some(capture::sha256_hex(&bytes));
                    rec.bytes = Some(bytes.len() as u64);
                    rec.captured = Some(rfc3339(frame.meta.timestamp));
                    rec.exposure_ms = frame.meta.exposure_ms;
                    rec.sequence = Some(frame.meta.sequence);
                    rec.mean_level = Some(mean_level);
                    rec.note = note;
                    rec.camera_frame_id = frame.meta.camera_frame_id;
                    rec.camera_timestamp_ns = frame.meta.camera_timestamp_ns;
                    manifest
                        .write(dir)
                        .map_err(|e| format!("cannot save the manifest: {e}"))?;
                    Ok((led, state))
                }
                Job::Faulty { led, note } => {
                    let rec = &mut manifest.frames[led];
                    rec.state = FrameState::Faulty;
                    rec.note = Some(note);
                    manifest
                        .write(dir)
                        .map_err(|e| format!("cannot save the manifest: {e}"))?;
                    Ok((led, FrameState::Faulty))
                }
            }
        })();
        let failed = result.is_err();
        if acks.send(result).is_err() || failed {
            break;
        }
    }
    manifest
}

fn rfc3339(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64);
    wedgelight_processing::time::rfc3339_from_unix(secs)
}

/// Frames counted as the writer acknowledges them.
pub(super) struct Tally {
    pub(super) total: usize,
    /// Frames kept from before (verified).
    pub(super) kept: usize,
    /// Complete, of `total`.
    pub(super) done: usize,
    /// Saved in this run.
    pub(super) taken: usize,
    /// Handed to the writer in this run.
    pub(super) sent: usize,
    /// When the LED loop began, for the ETA.
    pub(super) t_loop: Instant,
}

impl Tally {
    /// Counts one acknowledgement of the writer and reports the frame saved.
    pub(super) fn ack(
        &mut self,
        ack: Ack,
        events: &mut dyn FnMut(Event),
    ) -> Result<(), SessionError> {
        let (led, state) = ack.map_err(folder_err)?;
        self.done += 1;
        self.taken += 1;
        let per_frame = self.t_loop.elapsed().as_secs_f64() / self.taken as f64;
        let eta_s = Some(per_frame * (self.total - self.done) as f64);
        events(Event::Saved {
            led,
            state,
            done: self.done,
            total: self.total,
            eta_s,
        });
        Ok(())
    }
}

/// The writer thread and its two queues: frames in (bounded, so that a
/// slow disk holds the capture back rather than filling memory), answers out.
pub(super) struct FrameWriter {
    pub(super) jobs: mpsc::SyncSender<Job>,
    pub(super) acks: mpsc::Receiver<Ack>,
    pub(super) thread: std::thread::JoinHandle<Manifest>,
}

impl FrameWriter {
    pub(super) fn start(out: &Path, manifest: Manifest) -> Result<Self, SessionError> {
        let (job_tx, job_rx) = mpsc::sync_channel::<Job>(4);
        let (ack_tx, ack_rx) = mpsc::channel::<Ack>();
        let dir = out.to_path_buf();
        let thread = std::thread::Builder::new()
            .name("capture-writer".into())
            .spawn(move || writer(&dir, manifest, job_rx, ack_tx))
            .map_err(|e| folder_err(format!("cannot start the frame writer: {e}")))?;
        Ok(Self {
            jobs: job_tx,
            acks: ack_rx,
            thread,
        })
    }
}
