//! The touch kiosk (eframe): a guided flow from hardware and white-sheet
//! calibration through capture and processing to a relit tablet, for a
//! scholar with no manual. Shaped like egui's demo app: the app lives here
//! so tests can build it; one screen per file; `ui` never blocks (devices
//! and processing run on named worker threads, see [`jobs`]); every change
//! of state is saved at once (see [`state`]), so a restart reopens where
//! the kiosk was and offers to resume a half-done capture.

pub mod jobs;
pub mod live;
pub mod render;
pub mod state;
mod theme;

mod annotate;
mod calibration;
mod capture;
mod hardware;
mod preview;
mod processing;
mod sides;
mod tablet;
mod tour;

use std::path::PathBuf;
use std::sync::Arc;

use egui::RichText;
use wedgelight_hal::ErrorKind;
use wedgelight_processing::capture::{CaptureState, FrameState, Manifest};

use jobs::{ExposureReport, Job, JobEvent};
use live::Maps;
pub use state::{Saved, Screen};
use wedgelight_core::Error;

/// How the kiosk is started.
#[derive(Debug, Clone)]
pub struct KioskOptions {
    /// Where the kiosk keeps its state, calibrations, captures and results.
    pub dir: PathBuf,
    /// Devices to use instead of the remembered ones (default: simulated).
    pub dome: Option<String>,
    pub camera: Option<String>,
    /// A window instead of full screen.
    pub windowed: bool,
    /// Walk through every screen on simulated hardware and save a
    /// screenshot of each into this folder, then quit.
    pub tour: Option<PathBuf>,
}

impl KioskOptions {
    /// The default folder: `$WEDGELIGHT_HOME`, else `~/wedgelight`.
    #[must_use]
    pub fn default_dir() -> PathBuf {
        if let Some(d) = std::env::var_os("WEDGELIGHT_HOME") {
            return PathBuf::from(d);
        }
        std::env::var_os("HOME").map_or_else(
            || PathBuf::from("wedgelight"),
            |h| PathBuf::from(h).join("wedgelight"),
        )
    }
}

/// An error for a person: what happened and what to do.
#[derive(Debug, Clone, PartialEq)]
pub struct UserError {
    pub message: String,
    pub fix: String,
    /// The device error's kind, when a device failed.
    pub kind: Option<ErrorKind>,
}

impl UserError {
    #[must_use]
    pub fn new(message: String, kind: Option<ErrorKind>) -> Self {
        // hal owns the advice for every kind; no kind reads as "other".
        let fix = kind.unwrap_or(ErrorKind::Other).kiosk_advice().to_owned();
        Self { message, fix, kind }
    }

    /// Whether the fix is to reconnect rather than to retry.
    #[must_use]
    pub fn needs_reconnect(&self) -> bool {
        self.kind == Some(ErrorKind::Disconnected)
    }
}

/// The capture in progress, for the dome diagram.
#[derive(Debug, Clone, Default)]
pub struct CaptureView {
    pub directions: Vec<[f64; 3]>,
    pub states: Vec<Option<FrameState>>,
    pub lit: Option<usize>,
    pub paused: bool,
}

/// The kiosk. Its state is private to the kiosk's screens; the methods
/// below are what a test (or a front end) reads and changes.
pub struct KioskApp {
    dir: PathBuf,
    saved: Saved,
    /// The job the current screen waits on (calibration, capture...).
    job: Option<Job>,
    /// Full-resolution processing, which runs while the preview is shown.
    background: Option<Job>,
    /// Exports and loading of other sides.
    side_job: Option<Job>,
    progress: Option<JobProgress>,
    background_progress: Option<JobProgress>,
    error: Option<UserError>,
    notice: Option<String>,
    warnings: Vec<String>,
    exposure: Option<ExposureReport>,
    exposure_texture: Option<egui::TextureHandle>,
    capture: CaptureView,
    maps: Option<Arc<Maps>>,
    /// Seconds from the last frame saved to the quick preview.
    preview_after_last_frame_s: Option<f64>,
    preview: preview::PreviewUi,
    sides: sides::SidesUi,
    tour: Option<tour::Tour>,
    discovered: Option<wedgelight_hal::spec::Discovered>,
    pending_calibration: Option<state::CalibrationEntry>,
    annotate: annotate::AnnotateUi,
    themed: bool,
    /// The capture's frames, decoded into a band store as they were saved,
    /// for the full-resolution solve to start without reading them back.
    handoff: jobs::StackHandoff,
    /// Wakes the ui when a worker has news (set on the first frame).
    waker: jobs::Waker,
}

/// A long step's `(stage, done, total, eta_s)`.
pub type JobProgress = (String, usize, usize, Option<f64>);

impl std::fmt::Debug for KioskApp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KioskApp")
            .field("dir", &self.dir)
            .field("screen", &self.saved.screen)
            .finish_non_exhaustive()
    }
}

impl KioskApp {
    /// The kiosk over `options.dir`, reopened where it was.
    #[must_use]
    pub fn new(options: &KioskOptions) -> Self {
        let (mut saved, note) = Saved::load(&options.dir);
        if let Some(d) = &options.dome {
            saved.hardware.dome.clone_from(d);
        }
        if let Some(c) = &options.camera {
            saved.hardware.camera.clone_from(c);
        }
        let waker = jobs::Waker::default();
        let mut app = Self {
            dir: options.dir.clone(),
            saved,
            job: None,
            background: None,
            side_job: None,
            progress: None,
            background_progress: None,
            error: None,
            notice: note,
            warnings: Vec::new(),
            exposure: None,
            exposure_texture: None,
            capture: CaptureView::default(),
            maps: None,
            preview_after_last_frame_s: None,
            preview: preview::PreviewUi::default(),
            sides: sides::SidesUi::default(),
            tour: options.tour.clone().map(tour::Tour::new),
            discovered: None,
            pending_calibration: None,
            annotate: annotate::AnnotateUi::new(waker.clone()),
            themed: false,
            handoff: jobs::StackHandoff::default(),
            waker,
        };
        app.reopen();
        app
    }

    /// After a restart: a capture left half-done is offered for resuming,
    /// results are reloaded, a finished capture without results is processed.
    fn reopen(&mut self) {
        match self.saved.screen {
            Screen::Capture | Screen::Processing => {
                let Some(folder) = self.saved.capture.clone() else {
                    self.saved.screen = Screen::Tablet;
                    return;
                };
                match Manifest::read(&folder) {
                    Ok(m) if m.state == CaptureState::InProgress => {
                        let (ok, dark, faulty, _) = m.counts();
                        self.saved.screen = Screen::Capture;
                        self.capture.directions = m.frames.iter().map(|f| f.direction).collect();
                        self.capture.states = m
                            .frames
                            .iter()
                            .map(|f| (f.state != FrameState::Pending).then_some(f.state))
                            .collect();
                        self.error = Some(UserError {
                            message: format!(
                                "The capture of {} {} was interrupted with {} of {} frames saved.",
                                self.saved.museum_number,
                                self.saved.side,
                                ok + dark + faulty,
                                m.frames.len()
                            ),
                            fix: "Leave the tablet where it is and press Resume capture: only the missing frames are taken.".into(),
                            kind: Some(ErrorKind::Disconnected),
                        });
                    }
                    Ok(_) => {
                        self.saved.capture_complete = true;
                        self.saved.screen = Screen::Processing;
                        self.start_processing();
                    }
                    Err(_) => {
                        // Nothing was saved yet: start the side again.
                        self.saved.capture = None;
                        self.saved.screen = Screen::Tablet;
                    }
                }
            }
            Screen::Preview | Screen::Sides | Screen::Annotate => {
                match self.saved.results.clone() {
                    Some(r) => match Maps::load(&r) {
                        Ok(m) => self.maps = Some(Arc::new(m)),
                        Err(e) => {
                            self.notice = Some(format!("The results of this side could not be reopened ({e}); they are processed again."));
                            self.saved.screen = Screen::Processing;
                            self.start_processing();
                        }
                    },
                    None if self.saved.capture_complete => {
                        self.saved.screen = Screen::Processing;
                        self.start_processing();
                    }
                    None => self.saved.screen = Screen::Tablet,
                }
            }
            _ => {}
        }
        self.save();
    }

    /// Saves the state; a failure is shown, never fatal.
    pub fn save(&mut self) {
        if let Err(e) = self.saved.store(&self.dir) {
            self.notice = Some(format!(
                "The kiosk's state cannot be saved ({e}); check the disk."
            ));
        }
    }

    pub fn go(&mut self, screen: Screen) {
        self.saved.screen = screen;
        self.error = None;
        self.save();
    }

    /// Whether a job that the current screen waits on is running.
    #[must_use]
    pub fn busy(&self) -> bool {
        self.job.is_some()
    }

    fn spawn(
        &mut self,
        name: &'static str,
        work: impl FnOnce(&jobs::Events, &wedgelight_core::capture::session::Control) + Send + 'static,
    ) -> Option<Job> {
        match Job::spawn_waking(name, &self.waker, work) {
            Ok(j) => Some(j),
            Err(e) => {
                self.error = Some(UserError::new(e, None));
                None
            }
        }
    }

    /// Full resolution from the capture folder (in the background).
    pub fn start_processing(&mut self) {
        let Some(capture) = self.saved.capture.clone() else {
            return;
        };
        let results = jobs::results_folder(&capture);
        self.background_progress = None;
        let stack = self.handoff.take(&capture);
        self.background = self.spawn("process", move |tx, _| {
            jobs::process(&capture, &results, stack, tx)
        });
    }

    /// Drains every job's events; never waits.
    fn poll_jobs(&mut self) {
        let mut events = Vec::new();
        for (which, job) in [
            (0, &mut self.job),
            (1, &mut self.background),
            (2, &mut self.side_job),
        ] {
            if let Some(j) = job {
                events.extend(j.drain().into_iter().map(|e| (which, e)));
                if j.is_finished() {
                    *job = None;
                }
            }
        }
        for (which, e) in events {
            self.handle(which, e);
        }
    }

    fn handle(&mut self, which: usize, e: JobEvent) {
        match e {
            JobEvent::Progress {
                stage,
                done,
                total,
                eta_s,
            } => {
                let p = Some((stage, done, total, eta_s));
                if which == 1 {
                    self.background_progress = p;
                } else {
                    self.progress = p;
                }
            }
            JobEvent::Dome(directions) => {
                let n = directions.len();
                self.capture.directions = directions;
                if self.capture.states.len() != n {
                    self.capture.states = vec![None; n];
                }
            }
            JobEvent::Lit(led) => self.capture.lit = Some(led),
            JobEvent::Saved { led, state } => {
                if let Some(s) = self.capture.states.get_mut(led) {
                    *s = Some(state);
                }
            }
            JobEvent::Warning(w) => self.warnings.push(w),
            JobEvent::Exposure(r) => {
                self.exposure_texture = None;
                self.exposure = Some(r);
            }
            JobEvent::Calibrated(path) => {
                if let Some(entry) = self.pending_calibration.take() {
                    self.saved.calibrations.push(entry);
                }
                self.saved.calibration = Some(path);
                self.notice = Some(
                    "Calibration saved. It can be reused for later tablets on this dome.".into(),
                );
                self.go(Screen::Tablet);
            }
            JobEvent::Captured(summary) => {
                self.saved.capture_complete = true;
                self.capture.lit = None;
                if !summary.dark_leds.is_empty() || !summary.faulty_leds.is_empty() {
                    self.warnings.push(format!(
                        "LEDs left out: {} dark, {} reported faulty; the result uses the other {}.",
                        summary.dark_leds.len(),
                        summary.faulty_leds.len(),
                        summary.kept
                    ));
                }
                self.progress = None;
                self.go(Screen::Processing);
            }
            JobEvent::FirstMaps { maps, .. } => {
                // Full resolution from the capture's own solve: relit at
                // once, while `process` makes the final maps.
                self.maps = Some(maps);
                self.preview.invalidate();
                self.start_processing();
                self.go(Screen::Preview);
            }
            JobEvent::Preview {
                maps,
                after_last_frame_s,
                ..
            } => {
                self.preview_after_last_frame_s = Some(after_last_frame_s);
                self.progress = None;
                // The first full-resolution maps came first: they stay.
                if !self.maps.as_ref().is_some_and(|m| m.full_resolution) {
                    self.maps = Some(maps);
                    self.preview.invalidate();
                    self.start_processing();
                    self.go(Screen::Preview);
                }
            }
            JobEvent::Processed { maps, results } => {
                self.maps = Some(maps);
                self.preview.invalidate();
                self.background_progress = None;
                self.saved.results = Some(results.clone());
                if let Some(capture) = self.saved.capture.clone() {
                    let rec = state::SideRecord {
                        museum_number: self.saved.museum_number.clone(),
                        side: self.saved.side.clone(),
                        capture,
                        results,
                    };
                    self.saved
                        .sides
                        .retain(|s| !(s.museum_number == rec.museum_number && s.side == rec.side));
                    self.saved.sides.push(rec);
                }
                if self.saved.screen == Screen::Processing {
                    self.saved.screen = Screen::Preview;
                }
                self.save();
            }
            JobEvent::SideMaps { index, maps } => self.sides.loaded(index, maps),
            JobEvent::Devices(d) => self.discovered = Some(d),
            JobEvent::Exported(path) => {
                self.notice = Some(format!(
                    "Saved the view at full resolution to {}.",
                    path.display()
                ));
                self.preview.exported = Some(path);
            }
            JobEvent::Failed {
                message,
                kind,
                aborted,
            } => {
                if which == 1 {
                    self.background_progress = None;
                }
                if aborted {
                    self.notice = Some(message);
                } else {
                    self.error = Some(UserError::new(message, kind));
                }
                self.capture.lit = None;
            }
        }
    }

    /// The whole kiosk, inside `ui` (the eframe app and the tests call this).
    pub fn show(&mut self, ui: &mut egui::Ui) {
        if !self.themed {
            theme::apply(ui.ctx());
            self.themed = true;
        }
        // From now on the workers wake the ui when they have news.
        self.waker.set(ui.ctx());
        self.poll_jobs();
        self.poll_annotations();
        if self.tour.is_some() {
            tour::step(self, ui.ctx());
        }
        egui::Panel::top("steps").show(ui, |ui| self.steps_bar(ui));
        egui::Panel::bottom("messages").show(ui, |ui| self.messages(ui));
        egui::CentralPanel::default_margins().show(ui, |ui| match self.saved.screen {
            Screen::Hardware => self.hardware_screen(ui),
            Screen::Calibration => self.calibration_screen(ui),
            Screen::Tablet => self.tablet_screen(ui),
            Screen::Capture => self.capture_screen(ui),
            Screen::Processing => self.processing_screen(ui),
            Screen::Preview => self.preview_screen(ui),
            Screen::Sides => self.sides_screen(ui),
            Screen::Annotate => {
                self.collect_view(ui.ctx());
                if self.preview.dirty {
                    self.request_view();
                }
                self.annotate_screen(ui);
            }
        });
        // The workers, the relighting and the annotation threads wake the ui
        // themselves; what is left to time is an ETA on screen.
        let eta_shown = [&self.progress, &self.background_progress]
            .iter()
            .any(|p| p.as_ref().is_some_and(|(_, _, _, eta)| eta.is_some()));
        if eta_shown {
            ui.ctx()
                .request_repaint_after(std::time::Duration::from_secs(1));
        }
    }

    /// The folder of the kiosk's state, calibrations, captures and results.
    #[must_use]
    pub fn dir(&self) -> &std::path::Path {
        &self.dir
    }

    /// What survives a restart: the screen, the tablet, the devices, the view.
    #[must_use]
    pub fn saved(&self) -> &Saved {
        &self.saved
    }

    /// The devices and exposure to use, as the Hardware and Calibration
    /// screens set them (saved with the next change of state).
    pub fn hardware_mut(&mut self) -> &mut jobs::Hardware {
        &mut self.saved.hardware
    }

    /// The screen shown.
    #[must_use]
    pub fn screen(&self) -> Screen {
        self.saved.screen
    }

    /// The error shown, with what to do.
    #[must_use]
    pub fn error(&self) -> Option<&UserError> {
        self.error.as_ref()
    }

    /// The notice shown (a success, or a problem that needs no action).
    #[must_use]
    pub fn notice(&self) -> Option<&str> {
        self.notice.as_deref()
    }

    /// The notes gathered (LEDs left out, frames read back, ...).
    #[must_use]
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// The progress of the job the screen waits on.
    #[must_use]
    pub fn progress(&self) -> Option<&JobProgress> {
        self.progress.as_ref()
    }

    /// The progress of the full-resolution processing.
    #[must_use]
    pub fn background_progress(&self) -> Option<&JobProgress> {
        self.background_progress.as_ref()
    }

    /// The name of the job the screen waits on, while it runs.
    #[must_use]
    pub fn job_name(&self) -> Option<&'static str> {
        self.job.as_ref().map(|j| j.name)
    }

    /// The name of the background job (full resolution), while it runs.
    #[must_use]
    pub fn background_job_name(&self) -> Option<&'static str> {
        self.background.as_ref().map(|j| j.name)
    }

    /// The name of the side job (export, other sides, discovery), while it runs.
    #[must_use]
    pub fn side_job_name(&self) -> Option<&'static str> {
        self.side_job.as_ref().map(|j| j.name)
    }

    /// The last exposure check of the calibration screen.
    #[must_use]
    pub fn exposure(&self) -> Option<&ExposureReport> {
        self.exposure.as_ref()
    }

    /// The capture in progress, as the dome diagram shows it.
    #[must_use]
    pub fn capture_view(&self) -> &CaptureView {
        &self.capture
    }

    /// The maps shown: the quick preview's, then the full resolution's.
    #[must_use]
    pub fn maps(&self) -> Option<&Arc<Maps>> {
        self.maps.as_ref()
    }

    /// Seconds from the last frame saved to the quick preview.
    #[must_use]
    pub fn preview_after_last_frame_s(&self) -> Option<f64> {
        self.preview_after_last_frame_s
    }

    /// The relit view's state.
    #[must_use]
    pub fn preview(&self) -> &preview::PreviewUi {
        &self.preview
    }

    /// The sides screen's state.
    #[must_use]
    pub fn sides(&self) -> &sides::SidesUi {
        &self.sides
    }

    /// The devices found on this machine, once discovery has run.
    #[must_use]
    pub fn discovered(&self) -> Option<&wedgelight_hal::spec::Discovered> {
        self.discovered.as_ref()
    }

    /// The annotation screen's state.
    #[must_use]
    pub fn annotate(&self) -> &annotate::AnnotateUi {
        &self.annotate
    }

    /// The view on screen (lights and style) for an export or a fatcross;
    /// `None` with the error shown when the style cannot be rendered.
    fn shown_view(&mut self) -> Option<wedgelight_publish::view::ViewSpec> {
        match wedgelight_publish::view::ViewSpec::new(
            self.saved.setup.clone(),
            &self.style_name(),
            wedgelight_processing::relight::StyleOptions::default(),
        ) {
            Ok(v) => Some(v),
            Err(e) => {
                self.error = Some(UserError::new(e.to_string(), None));
                None
            }
        }
    }

    /// Wakes the ui from a worker thread (the annotation thread's answers).
    #[must_use]
    pub fn waker(&self) -> jobs::Waker {
        self.waker.clone()
    }

    fn steps_bar(&mut self, ui: &mut egui::Ui) {
        ui.add_space(6.0);
        ui.horizontal(|ui| {
            ui.label(
                RichText::new("Wedgelight")
                    .size(28.0)
                    .strong()
                    .color(theme::ACCENT),
            );
            ui.add_space(20.0);
            let current = Screen::FLOW
                .iter()
                .position(|s| *s == self.saved.screen)
                .unwrap_or(Screen::FLOW.len() - 1);
            for (i, s) in Screen::FLOW.iter().enumerate() {
                let text = format!("{}. {}", i + 1, s.title());
                let t = if i == current {
                    RichText::new(text).strong().color(theme::ACCENT)
                } else if i < current {
                    RichText::new(text).color(theme::GOOD)
                } else {
                    RichText::new(text).color(theme::MUTED)
                };
                ui.label(t);
            }
            if !self.saved.museum_number.is_empty() {
                ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
                    ui.label(
                        RichText::new(format!(
                            "{} · {}",
                            self.saved.museum_number, self.saved.side
                        ))
                        .size(22.0),
                    );
                });
            }
        });
        ui.add_space(6.0);
    }

    fn messages(&mut self, ui: &mut egui::Ui) {
        ui.add_space(4.0);
        if let Some(err) = self.error.clone() {
            egui::Frame::new()
                .fill(egui::Color32::from_rgb(90, 20, 20))
                .inner_margin(12.0)
                .corner_radius(6.0)
                .show(ui, |ui| {
                    ui.label(RichText::new(&err.message).size(24.0).strong());
                    ui.label(RichText::new(format!("What to do: {}", err.fix)).size(22.0));
                    if theme::button(ui, "Dismiss", true).clicked() {
                        self.error = None;
                    }
                });
        }
        if let Some(n) = self.notice.clone() {
            ui.horizontal_wrapped(|ui| {
                ui.label(RichText::new(n).size(20.0));
                if theme::button(ui, "OK", true).clicked() {
                    self.notice = None;
                }
            });
        }
        if !self.warnings.is_empty() {
            ui.horizontal_wrapped(|ui| {
                ui.label(
                    RichText::new(format!("Note: {}", self.warnings.join(" ")))
                        .size(18.0)
                        .color(theme::ACCENT),
                );
                if theme::button(ui, "Clear notes", true).clicked() {
                    self.warnings.clear();
                }
            });
        }
        ui.add_space(4.0);
    }
}

impl eframe::App for KioskApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.show(ui);
    }
}

/// `wedgelight` with no arguments, or `wedgelight kiosk`.
pub fn run(options: KioskOptions) -> Result<(), Error> {
    let has_display =
        std::env::var_os("DISPLAY").is_some() || std::env::var_os("WAYLAND_DISPLAY").is_some();
    if !has_display {
        return Err(Error::options(
            "the kiosk needs a display and there is none (DISPLAY is not set); run `wedgelight demo --out DIR` for the whole workflow headless",
        ));
    }
    std::fs::create_dir_all(&options.dir).map_err(|e| {
        Error::new(format!(
            "the kiosk's folder {} cannot be made: {e}",
            options.dir.display()
        ))
    })?;
    let mut viewport = egui::ViewportBuilder::default()
        .with_title("Wedgelight")
        .with_inner_size([1280.0, 800.0])
        .with_min_inner_size([1024.0, 700.0]);
    if !options.windowed && options.tour.is_none() {
        viewport = viewport.with_fullscreen(true);
    }
    let native = eframe::NativeOptions {
        viewport,
        ..Default::default()
    };
    eframe::run_native(
        "Wedgelight",
        native,
        Box::new(move |_cc| Ok(Box::new(KioskApp::new(&options)))),
    )
    .map_err(|e| Error::new(format!("the kiosk cannot open its window: {e}")))
}
