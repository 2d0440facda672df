//! The kiosk's work off the UI thread: each job runs on a named thread and
//! reports over a channel that `ui` drains without waiting.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use wedgelight_hal::{CameraSettings, CaptureRequest, ErrorKind, FrameData};
use wedgelight_processing::bands;
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::capture::{self as folder, FrameState, Manifest, Subject};

use super::live::{LiveStack, Maps, OnlineFeed};
use wedgelight_core::capture::session::{self, Control, Event, SessionOptions, Summary};
use wedgelight_core::capture::{hal_subject, open_devices};

/// What a job tells the UI.
#[derive(Debug)]
pub enum JobEvent {
    /// `(stage, done, total)` of a long step, with an ETA where known.
    Progress {
        stage: String,
        done: usize,
        total: usize,
        eta_s: Option<f64>,
    },
    /// The dome's LED directions (the capture's dome diagram).
    Dome(Vec<[f64; 3]>),
    /// The LED lit now.
    Lit(usize),
    /// A frame is saved.
    Saved {
        led: usize,
        state: FrameState,
    },
    Warning(String),
    Exposure(ExposureReport),
    Calibrated(PathBuf),
    Captured(Summary),
    /// The quick preview, and the seconds from the last frame to it: the
    /// decoder catching up after the last frame, then the solve.
    Preview {
        maps: Arc<Maps>,
        after_last_frame_s: f64,
        decode_tail_s: f64,
        solve_s: f64,
    },
    /// The first full-resolution maps, from the solve done during the
    /// capture, and the seconds from the last frame to them. The final
    /// maps ([`JobEvent::Processed`]) replace them.
    FirstMaps {
        maps: Arc<Maps>,
        after_last_frame_s: f64,
    },
    /// Full-resolution maps from `process`, in this result folder.
    Processed {
        maps: Arc<Maps>,
        results: PathBuf,
    },
    Exported(PathBuf),
    /// The devices found on this machine.
    Devices(wedgelight_hal::spec::Discovered),
    /// Maps of another side, for the side-by-side view.
    SideMaps {
        index: usize,
        maps: Arc<Maps>,
    },
    /// The job failed; `kind` is the device error's, when a device failed.
    Failed {
        message: String,
        kind: Option<ErrorKind>,
        aborted: bool,
    },
}

/// Room for the events that matter (a frame saved, done, failed): more than
/// a 256-LED capture sends in all, so that a capture never waits on a busy ui.
pub const EVENT_QUEUE: usize = 1024;
/// Progress events held for the ui; while it is behind, more are dropped
/// (the next one says the same, newer).
pub const PROGRESS_QUEUE: usize = 16;
/// Saved frames queued for the capture's decoder; while it is behind, a
/// frame is read back from its file after the capture instead.
pub const FRAME_QUEUE: usize = 64;

/// Wakes the ui when a worker has news, through egui's context once the ui
/// has drawn its first frame (news sent before that is drained on it).
#[derive(Clone, Default)]
pub struct Waker(Arc<OnceLock<egui::Context>>);

impl std::fmt::Debug for Waker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("Waker")
            .field(&self.0.get().is_some())
            .finish()
    }
}

impl Waker {
    /// Wakes through `ctx` from now on (the first context given stays).
    pub fn set(&self, ctx: &egui::Context) {
        let _ = self.0.set(ctx.clone());
    }

    /// Asks the ui for a frame; nothing before the ui has drawn one.
    pub fn wake(&self) {
        if let Some(ctx) = self.0.get() {
            ctx.request_repaint();
        }
    }
}

/// A job's side of its channels, both bounded. Events that matter wait for
/// room and are never lost; progress is dropped while the ui is behind.
/// Every event is numbered, so that the ui handles them in the order sent,
/// and each wakes the ui.
#[derive(Debug, Clone)]
pub struct Events {
    next: Arc<AtomicU64>,
    events: SyncSender<(u64, JobEvent)>,
    progress: SyncSender<(u64, JobEvent)>,
    waker: Waker,
}

impl Events {
    /// Sends `e`: a [`JobEvent::Progress`] only when there is room, any other
    /// event waiting for room. False only once the ui has gone.
    pub fn send(&self, e: JobEvent) -> bool {
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        let sent = if matches!(e, JobEvent::Progress { .. }) {
            !matches!(
                self.progress.try_send((n, e)),
                Err(TrySendError::Disconnected(_))
            )
        } else {
            self.events.send((n, e)).is_ok()
        };
        self.waker.wake();
        sent
    }
}

/// Where a job's events go: the kiosk's [`Events`], or a plain channel
/// (the bench's preview timing, which reads them when the job is done).
pub trait EventSink: Send {
    /// Sends one event; false once nobody listens.
    fn send_event(&self, e: JobEvent) -> bool;
}

impl EventSink for Events {
    fn send_event(&self, e: JobEvent) -> bool {
        self.send(e)
    }
}

impl EventSink for Sender<JobEvent> {
    fn send_event(&self, e: JobEvent) -> bool {
        self.send(e).is_ok()
    }
}

/// A running job.
#[derive(Debug)]
pub struct Job {
    pub name: &'static str,
    pub control: Arc<Control>,
    events: Receiver<(u64, JobEvent)>,
    progress: Receiver<(u64, JobEvent)>,
    /// The number of the last event drained: progress older than it is stale.
    last: Option<u64>,
    finished: bool,
}

impl Job {
    /// Starts `work` on a thread named `wedgelight-NAME`; nothing wakes a
    /// ui (the caller polls).
    pub fn spawn(
        name: &'static str,
        work: impl FnOnce(&Events, &Control) + Send + 'static,
    ) -> Result<Self, String> {
        Self::spawn_waking(name, &Waker::default(), work)
    }

    /// [`spawn`](Self::spawn), waking the ui through `waker` after each event.
    pub fn spawn_waking(
        name: &'static str,
        waker: &Waker,
        work: impl FnOnce(&Events, &Control) + Send + 'static,
    ) -> Result<Self, String> {
        let (events_tx, events) = mpsc::sync_channel(EVENT_QUEUE);
        let (progress_tx, progress) = mpsc::sync_channel(PROGRESS_QUEUE);
        let tx = Events {
            next: Arc::new(AtomicU64::new(0)),
            events: events_tx,
            progress: progress_tx,
            waker: waker.clone(),
        };
        let control = Control::new();
        let c = Arc::clone(&control);
        let wake = waker.clone();
        std::thread::Builder::new()
            .name(format!("wedgelight-{name}"))
            .spawn(move || {
                work(&tx, &c);
                drop(tx);
                // The ui learns that the job has ended.
                wake.wake();
            })
            .map_err(|e| format!("the {name} thread cannot start: {e}"))?;
        Ok(Self {
            name,
            control,
            events,
            progress,
            last: None,
            finished: false,
        })
    }

    /// Everything the job has said since the last call, in the order sent;
    /// never waits.
    pub fn drain(&mut self) -> Vec<JobEvent> {
        let mut out = Vec::new();
        // The events first: progress sent before one of them is then
        // already in its own queue, and sorts before it.
        loop {
            match self.events.try_recv() {
                Ok(e) => out.push(e),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    self.finished = true;
                    break;
                }
            }
        }
        let last = self.last;
        out.extend(
            self.progress
                .try_iter()
                .filter(|(n, _)| last.is_none_or(|l| *n > l)),
        );
        out.sort_by_key(|(n, _)| *n);
        if let Some((n, _)) = out.last() {
            self.last = Some(*n);
        }
        out.into_iter().map(|(_, e)| e).collect()
    }

    /// The thread has ended and everything it sent has been drained.
    #[must_use]
    pub fn is_finished(&self) -> bool {
        self.finished
    }
}

/// The devices and camera settings the kiosk uses.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Hardware {
    pub dome: String,
    pub camera: String,
    /// 0 = the camera's automatic exposure.
    pub exposure_ms: f64,
}

impl Hardware {
    fn session(&self, out: &Path, subject: Subject) -> SessionOptions {
        SessionOptions {
            out: out.to_path_buf(),
            subject,
            exposure_ms: (self.exposure_ms > 0.0).then_some(self.exposure_ms),
            settle_ms: if self.dome.starts_with("mock") { 0 } else { 50 },
            dome_spec: self.dome.clone(),
            camera_spec: self.camera.clone(),
            ..SessionOptions::default()
        }
    }
}

/// One white-sheet frame under the LED nearest the zenith.
#[derive(Debug, Clone)]
pub struct ExposureReport {
    pub exposure_ms: Option<f64>,
    /// Mean sample, fraction of full scale.
    pub mean: f64,
    /// Fraction of samples at full scale.
    pub clipped: f64,
    pub verdict: Verdict,
    /// A small grey picture of the frame, RGBA.
    pub thumbnail: (usize, usize, Vec<u8>),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    TooDark,
    Good,
    TooBright,
}

impl Verdict {
    #[must_use]
    pub fn advice(self) -> &'static str {
        match self {
            Self::TooDark => "Too dark: lengthen the exposure, then check again.",
            Self::Good => "Good: the sheet is bright and nothing is clipped.",
            Self::TooBright => {
                "Too bright: parts are clipped; shorten the exposure, then check again."
            }
        }
    }
}

fn failed(tx: &impl EventSink, message: String, kind: Option<ErrorKind>) {
    tx.send_event(JobEvent::Failed {
        message,
        kind,
        aborted: false,
    });
}

/// The exposure check of the calibration screen.
pub fn check_exposure(hw: &Hardware, tx: &Events) {
    let run = || -> Result<ExposureReport, (String, Option<ErrorKind>)> {
        let mut d = open_devices(&hw.dome, &hw.camera, hal_subject(Subject::WhiteSheet))
            .map_err(|e| (e.to_string(), None))?;
        let dev =
            |e: wedgelight_hal::DeviceError| (format!("{e}; {}", e.kind.advice()), Some(e.kind));
        let dirs = d.dome.directions().map_err(dev)?;
        let top = (0..dirs.len())
            .max_by(|&a, &b| dirs[a][2].total_cmp(&dirs[b][2]))
            .unwrap_or(0);
        let applied = d
            .camera
            .configure(&CameraSettings {
                exposure_ms: (hw.exposure_ms > 0.0).then_some(hw.exposure_ms),
                gain: 1.0,
                pixel_format: None,
                f_number: None,
            })
            .map_err(dev)?;
        d.dome.light(top, 255).map_err(dev)?;
        let frame = wedgelight_core::capture::session::take_frame(
            &mut d.camera,
            &CaptureRequest {
                led: Some(top),
                level: 255,
            },
            3,
            &hw.camera,
            &wedgelight_core::capture::session::Control::default(),
            &mut |_| {},
        );
        let off = d.dome.all_off();
        let frame = frame.map_err(dev)?;
        off.map_err(dev)?;
        let full = f64::from((1u32 << frame.bits) - 1);
        let shift = match &frame.data {
            FrameData::U16(_) => 16 - u32::from(frame.bits),
            FrameData::U8(_) => 0,
        };
        let samples: Vec<f64> = match &frame.data {
            FrameData::U8(v) => v.iter().map(|&s| f64::from(s)).collect(),
            FrameData::U16(v) => v.iter().map(|&s| f64::from(s >> shift)).collect(),
        };
        if samples.is_empty() {
            return Err((format!("camera {} sent an empty frame", hw.camera), None));
        }
        let mean = samples.iter().sum::<f64>() / samples.len() as f64 / full;
        let clipped = samples.iter().filter(|&&s| s >= full).count() as f64 / samples.len() as f64;
        let verdict = if clipped > 0.001 {
            Verdict::TooBright
        } else if mean < 0.2 {
            Verdict::TooDark
        } else {
            Verdict::Good
        };
        let (w, h) = (frame.width as usize, frame.height as usize);
        let channels = samples.len() / (w * h).max(1);
        let step = (w / 240).max(1);
        let (tw, th) = (w / step, h / step);
        let mut rgba = Vec::with_capacity(tw * th * 4);
        for y in 0..th {
            for x in 0..tw {
                let i = ((y * step) * w + x * step) * channels;
                let v = samples.get(i).copied().unwrap_or(0.0) / full;
                let g = wedgelight_processing::maps::srgb8(v as f32);
                rgba.extend_from_slice(&[g, g, g, 255]);
            }
        }
        Ok(ExposureReport {
            exposure_ms: applied.exposure_ms,
            mean,
            clipped,
            verdict,
            thumbnail: (tw, th, rgba),
        })
    };
    match run() {
        Ok(r) => {
            let _ = tx.send(JobEvent::Exposure(r));
        }
        Err((m, k)) => failed(tx, m, k),
    }
}

fn forward<'a>(tx: &'a Events, stage: &str) -> impl FnMut(Event) + 'a {
    let stage = stage.to_owned();
    move |e| {
        let msg = match e {
            Event::Started { total, done } => JobEvent::Progress {
                stage: stage.clone(),
                done,
                total,
                eta_s: None,
            },
            Event::Lit { led } => JobEvent::Lit(led),
            Event::Saved {
                led,
                state,
                done,
                total,
                eta_s,
            } => {
                let _ = tx.send(JobEvent::Saved { led, state });
                JobEvent::Progress {
                    stage: stage.clone(),
                    done,
                    total,
                    eta_s,
                }
            }
            Event::Warning(w) => JobEvent::Warning(w),
            Event::Paused | Event::Resumed => return,
        };
        let _ = tx.send(msg);
    }
}

fn session_failed(tx: &Events, e: session::SessionError) {
    let _ = tx.send(JobEvent::Failed {
        message: e.message.to_string(),
        kind: e.kind,
        aborted: e.aborted,
    });
}

/// White-sheet capture into `frames`, then the calibration file `out`.
pub fn calibrate(
    hw: &Hardware,
    frames: &Path,
    out: &Path,
    resume: bool,
    tx: &Events,
    control: &Control,
) {
    let mut devices = match open_devices(&hw.dome, &hw.camera, hal_subject(Subject::WhiteSheet)) {
        Ok(d) => d,
        Err(e) => return failed(tx, e.to_string(), None),
    };
    if let Ok(d) = devices.dome.directions() {
        let _ = tx.send(JobEvent::Dome(d));
    }
    let mut opts = hw.session(frames, Subject::WhiteSheet);
    opts.resume = resume;
    let mut events = forward(tx, "White sheet");
    if let Err(e) = session::run(
        &mut devices.camera,
        &mut devices.dome,
        &opts,
        control,
        &mut events,
    ) {
        return session_failed(tx, e);
    }
    let _ = tx.send(JobEvent::Progress {
        stage: "Calibrating".into(),
        done: 0,
        total: 1,
        eta_s: None,
    });
    let cal = match wedgelight_core::calibration::from_folder(frames, true, None) {
        Ok(c) => c,
        Err(e) => return failed(tx, e.to_string(), None),
    };
    for w in &cal.warnings {
        let _ = tx.send(JobEvent::Warning(w.clone()));
    }
    if let Err(e) = folder::write_atomic(out, cal.to_json().as_bytes()) {
        return failed(tx, format!("cannot write {}: {e}", out.display()), None);
    }
    let _ = tx.send(JobEvent::Calibrated(out.to_path_buf()));
}

/// What a capture job is asked to do: the kiosk's devices, the capture
/// folder, the light calibration to use and the tablet's metadata.
#[derive(Debug, Clone)]
pub struct CaptureJob {
    pub hardware: Hardware,
    pub folder: PathBuf,
    pub calibration: Option<PathBuf>,
    pub metadata: std::collections::BTreeMap<String, String>,
    /// Continue the folder's interrupted capture.
    pub resume: bool,
}

/// The tablet capture, decoding frames as they are saved, then the quick
/// preview from them.
pub fn capture(job: CaptureJob, handoff: &StackHandoff, tx: &Events, control: &Control) {
    let CaptureJob {
        hardware,
        folder,
        calibration,
        metadata,
        resume,
    } = job;
    let (hw, out, calibration) = (&hardware, folder.as_path(), calibration.as_deref());
    let mut devices = match open_devices(&hw.dome, &hw.camera, hal_subject(Subject::Tablet)) {
        Ok(d) => d,
        Err(e) => return failed(tx, e.to_string(), None),
    };
    let directions = devices.dome.directions().ok();
    if let Some(d) = &directions {
        let _ = tx.send(JobEvent::Dome(d.clone()));
    }
    let feed = online_feed(&devices, directions.as_deref(), calibration);
    let mut opts = hw.session(out, Subject::Tablet);
    opts.resume = resume;
    opts.calibration = calibration.map(Path::to_path_buf);
    opts.metadata = metadata;

    // The decoder thread: frames are read back from disk as they are
    // saved (which also proves each file readable), shrunk for the quick
    // preview, and written at full resolution into the band store that
    // the full-resolution solve starts from; and added to the online
    // solve, whose sums give the first full-resolution maps at the last frame.
    let (frame_tx, frame_rx) = mpsc::sync_channel::<(usize, PathBuf, usize)>(FRAME_QUEUE);
    let decoder = match spawn_decoder(frame_rx, feed, results_folder(out)) {
        Ok(d) => d,
        Err(e) => return failed(tx, format!("the decoder thread cannot start: {e}"), None),
    };
    let mut led_count = 0usize;
    let mut last_frame = Instant::now();
    let folder_dir = out.to_path_buf();
    {
        let mut fwd = forward(tx, "Capture");
        let mut events = |e: Event| {
            match &e {
                Event::Started { total, .. } => led_count = *total,
                Event::Saved { led, state, .. } if *state == FrameState::Ok => {
                    last_frame = Instant::now();
                    let name = folder::frame_file_name(*led, led_count.max(led + 1));
                    // Never wait on the decoder: a frame it has no room for is
                    // read back from its file after the capture (below).
                    let _ =
                        frame_tx.try_send((*led, folder_dir.join(name), led_count.max(led + 1)));
                }
                _ => {}
            }
            fwd(e);
        };
        let result = session::run(
            &mut devices.camera,
            &mut devices.dome,
            &opts,
            control,
            &mut events,
        );
        drop(frame_tx);
        match result {
            Ok(summary) => {
                let _ = tx.send(JobEvent::Captured(summary));
            }
            Err(e) => return session_failed(tx, e),
        }
    }
    let joined = decoder.join();
    let decode_tail_s = last_frame.elapsed().as_secs_f64();
    let Ok((mut live, mut full, mut feed, errors)) = joined else {
        return failed(tx, "the frame decoder stopped unexpectedly".into(), None);
    };
    for e in errors {
        let _ = tx.send(JobEvent::Warning(format!(
            "a frame could not be read back: {e}"
        )));
    }
    // On a resume the frames saved before the interruption were never
    // seen by this run's decoder, nor those it had no room for: read them now.
    let manifest = match Manifest::read(out) {
        Ok(m) => m,
        Err(e) => return failed(tx, e.to_string(), None),
    };
    for f in &manifest.frames {
        if f.state == FrameState::Ok && !live.has(f.led) {
            let path = out.join(&f.file);
            match wedgelight_processing::stack::open_image(&path, &Default::default()) {
                Ok(img) => {
                    live.add(f.led, &img);
                    feed.add(f.led, &path, &img);
                    full.add(f.led, &path, img, manifest.frames.len());
                }
                Err(e) => {
                    let _ = tx.send(JobEvent::Warning(e.to_string()));
                }
            }
        }
    }
    // The first full-resolution maps: one solve of the sums. The quick
    // preview is then those maps shrunk, and the shrunk stack need not be
    // solved: the final maps (which the ui starts on the first ones) get
    // both cores.
    let t_first = Instant::now();
    let first = feed.maps().map(Arc::new);
    // Hand the full-resolution stack over, with the near-light heights of
    // the first maps, before the preview is announced: the UI starts the
    // final solve on that event, and it then skips the reduced passes.
    let heights_mm = first.as_deref().and_then(|m| feed.heights_mm(m));
    drop(feed);
    handoff.put(
        out,
        wedgelight_core::pipeline::HeadStart {
            stack: full.finish(),
            heights_mm,
        },
    );
    if let Some(maps) = &first {
        let _ = tx.send(JobEvent::FirstMaps {
            maps: Arc::clone(maps),
            after_last_frame_s: last_frame.elapsed().as_secs_f64(),
        });
        let quick = maps.shrunk();
        let _ = tx.send(JobEvent::Preview {
            maps: Arc::new(quick),
            after_last_frame_s: last_frame.elapsed().as_secs_f64(),
            decode_tail_s,
            solve_s: t_first.elapsed().as_secs_f64(),
        });
        return;
    }
    let cal = manifest
        .calibration
        .as_ref()
        .and_then(|c| LightCalibration::load(&out.join(&c.file)).ok());
    let progress_tx = tx.clone();
    let report = move |_stage: &str, done: usize, total: usize| {
        let _ = progress_tx.send(JobEvent::Progress {
            stage: "Quick preview".into(),
            done,
            total,
            eta_s: None,
        });
    };
    let progress = wedgelight_processing::Progress::new(&report);
    let t_solve = Instant::now();
    match live.solve(&manifest, cal.as_ref(), &progress) {
        Ok(maps) => {
            let _ = tx.send(JobEvent::Preview {
                maps: Arc::new(maps),
                after_last_frame_s: last_frame.elapsed().as_secs_f64(),
                decode_tail_s,
                solve_s: t_solve.elapsed().as_secs_f64(),
            });
        }
        Err(e) => failed(tx, e, None),
    }
}

/// What the decoder thread gives back: the quick preview's stack, the
/// full-resolution store, the online solve and the frames it could not read.
type Decoded = (LiveStack, FullStack, OnlineFeed, Vec<String>);

/// The decoder thread of [`capture`]: each `(led, path, leds)` it receives
/// is read back from its file and added to the three.
fn spawn_decoder(
    frames: mpsc::Receiver<(usize, PathBuf, usize)>,
    mut feed: OnlineFeed,
    results: PathBuf,
) -> std::io::Result<std::thread::JoinHandle<Decoded>> {
    std::thread::Builder::new()
        .name("wedgelight-decode".into())
        .spawn(move || {
            let mut live = LiveStack::new();
            let mut full = FullStack::new(results);
            let mut errors = Vec::new();
            for (led, path, leds) in frames {
                match wedgelight_processing::stack::open_image(&path, &Default::default()) {
                    Ok(img) => {
                        live.add(led, &img);
                        feed.add(led, &path, &img);
                        full.add(led, &path, img, leds);
                    }
                    Err(e) => errors.push(e.to_string()),
                }
            }
            (live, full, feed, errors)
        })
}

/// The online solve of a capture on these devices: the dome's directions,
/// its near-light geometry (as the session records it) and the calibration.
fn online_feed(
    devices: &wedgelight_core::capture::Devices,
    directions: Option<&[[f64; 3]]>,
    calibration: Option<&Path>,
) -> OnlineFeed {
    let near = match (
        devices.dome.positions_mm().ok().flatten(),
        devices.camera.field_width_mm().ok().flatten(),
    ) {
        (Some(p), Some(w)) if w > 0.0 => Some(wedgelight_processing::dome::NearGeometry {
            leds_mm: p
                .iter()
                .map(|q| wedgelight_processing::Vec3::new(q[0] as f32, q[1] as f32, q[2] as f32))
                .collect(),
            image_width_mm: w,
        }),
        _ => None,
    };
    let cal = calibration.and_then(|p| LightCalibration::load(p).ok());
    OnlineFeed::new(directions.unwrap_or_default(), near, cal.as_ref())
}

/// Where the results of a capture folder go: `results-NAME` beside `capture-NAME`.
#[must_use]
pub fn results_folder(capture: &Path) -> PathBuf {
    capture.with_file_name(format!(
        "results-{}",
        capture
            .file_name()
            .map(|n| n
                .to_string_lossy()
                .trim_start_matches("capture-")
                .to_owned())
            .unwrap_or_default()
    ))
}

/// The full-resolution frames of a capture, decoded once on the decoder
/// thread into a band store (in the results folder) as they are saved.
struct FullStack {
    results: PathBuf,
    writer: Option<bands::BandWriter>,
    /// Set when the store cannot be used; the solve then reads the files.
    failed: bool,
}

impl FullStack {
    fn new(results: PathBuf) -> Self {
        Self {
            results,
            writer: None,
            failed: false,
        }
    }

    /// Stores LED `led`'s frame; `leds` is the dome's LED count (the slots).
    fn add(&mut self, led: usize, path: &Path, img: image::DynamicImage, leds: usize) {
        if self.failed {
            return;
        }
        if self.writer.is_none() {
            let Ok(info) = wedgelight_processing::stack::probe(path) else {
                self.failed = true;
                return;
            };
            // The store takes samples as they are: frames that are not linear
            // (a webcam's sRGB) are left to the read-back, which linearises.
            use wedgelight_processing::transfer as tf;
            let linear = tf::read_tags(path).is_ok_and(|tags| {
                tf::decide(&tags, tf::TransferRequest::Auto, "")
                    .transfer
                    .is_linear()
            });
            if !linear {
                self.failed = true;
                return;
            }
            let budget = bands::Budget {
                limit_bytes: wedgelight_core::pipeline::default_memory_limit(),
                per_pixel_bytes: wedgelight_core::pipeline::per_pixel_bytes(
                    &wedgelight_core::pipeline::Options::default(),
                ),
                force_bands: true,
            };
            let planned = bands::plan(
                &info,
                leds.max(led + 1),
                &budget,
                rayon::current_num_threads(),
            );
            let made = std::fs::create_dir_all(&self.results)
                .map_err(|e| e.to_string())
                .and_then(|()| match planned {
                    Ok(bands::Layout::Banded(plan)) => {
                        bands::BandWriter::create(plan, &self.results).map_err(|e| e.to_string())
                    }
                    Ok(bands::Layout::InMemory) => Err("not banded".to_owned()),
                    Err(e) => Err(e.to_string()),
                });
            match made {
                Ok(w) => self.writer = Some(w),
                Err(_) => {
                    self.failed = true;
                    return;
                }
            }
        }
        if let Some(w) = &self.writer {
            if w.put_image(led, path, img).is_err() {
                self.failed = true;
                self.writer = None;
            }
        }
    }

    fn finish(self) -> Option<bands::BandStore> {
        if self.failed {
            return None;
        }
        self.writer.and_then(|w| w.finish().ok())
    }
}

/// What a finished capture worked out (its band store, the near-light
/// heights of its first maps), passed from the capture job to the
/// full-resolution job through the app (which starts the latter).
#[derive(Debug, Clone, Default)]
pub struct StackHandoff(
    Arc<std::sync::Mutex<Option<(PathBuf, wedgelight_core::pipeline::HeadStart)>>>,
);

impl StackHandoff {
    fn put(&self, capture: &Path, start: wedgelight_core::pipeline::HeadStart) {
        let mut slot = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        *slot = Some((capture.to_path_buf(), start));
    }

    /// The head start of `capture`, if the capture job left one (else none).
    pub fn take(&self, capture: &Path) -> wedgelight_core::pipeline::HeadStart {
        let mut slot = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        match slot.take() {
            Some((c, s)) if c == capture => s,
            _ => wedgelight_core::pipeline::HeadStart::default(),
        }
    }
}

/// Full resolution: the pipeline on the capture folder, into `results`,
/// from what the capture worked out (the frames decoded during the capture,
/// the first maps' near-light heights) when it is there.
pub fn process<S: EventSink + Clone + Sync + 'static>(
    capture: &Path,
    results: &Path,
    start: wedgelight_core::pipeline::HeadStart,
    tx: &S,
) {
    let progress_tx = tx.clone();
    let t0 = Instant::now();
    let hook = move |stage: &str, done: usize, total: usize| {
        let elapsed = t0.elapsed().as_secs_f64();
        progress_tx.send_event(JobEvent::Progress {
            stage: stage.to_owned(),
            done,
            total,
            eta_s: (done > 0 && total > done)
                .then(|| elapsed / done as f64 * (total - done) as f64),
        });
    };
    let options = wedgelight_core::pipeline::Options {
        input: capture.to_path_buf(),
        out: results.to_path_buf(),
        progress: Some(Arc::new(hook)),
        ..Default::default()
    };
    match wedgelight_core::pipeline::run_with_head_start(&options, start) {
        // The maps the run wrote, as it solved them: not read back.
        Ok(outcome) => {
            tx.send_event(JobEvent::Processed {
                maps: Arc::new(Maps::from_result(outcome.result)),
                results: results.to_path_buf(),
            });
        }
        Err(e) => failed(tx, e.to_string(), None),
    }
}

/// A view at full resolution, as `wedgelight relight` renders it.
pub fn export(request: &wedgelight_publish::view::ExportRequest, tx: &Events) {
    match wedgelight_publish::view::export(request) {
        Ok(_) => {
            let _ = tx.send(JobEvent::Exported(request.out.clone()));
        }
        Err(e) => failed(tx, e.to_string(), None),
    }
}

/// Every side of the tablet in one picture, as `wedgelight fatcross` makes it.
pub fn fatcross(request: &wedgelight_publish::fatcross::FatcrossRequest, tx: &Events) {
    if let Some(parent) = request.out.parent() {
        if let Err(e) = std::fs::create_dir_all(parent) {
            return failed(
                tx,
                format!("the folder {} cannot be made: {e}", parent.display()),
                None,
            );
        }
    }
    let mut warn = |w: String| {
        let _ = tx.send(JobEvent::Warning(w));
    };
    match wedgelight_publish::fatcross::make(request, &mut warn) {
        Ok(outcome) => {
            let _ = tx.send(JobEvent::Exported(outcome.out));
        }
        Err(e) => failed(tx, e.to_string(), None),
    }
}
