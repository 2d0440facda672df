//! Screen 4: the capture. The LED lit now on a diagram of the dome, live
//! progress with an ETA, pause and abort, and resume after any interruption.

use egui::{pos2, vec2, Color32, RichText, Stroke};
use wedgelight_processing::capture::FrameState;

use super::theme;
use super::{jobs, CaptureView, KioskApp, Screen};

impl KioskApp {
    /// Starts the capture of the current side (or continues it).
    pub fn start_capture(&mut self, resume: bool) {
        let folder = match (&self.saved.capture, resume) {
            (Some(f), true) => f.clone(),
            _ => {
                let stamp = wedgelight_processing::time::now_rfc3339().replace([':', '-'], "");
                self.saved
                    .side_dir(&self.dir)
                    .join(format!("capture-{stamp}"))
            }
        };
        if !resume {
            self.capture = CaptureView::default();
        }
        self.capture.paused = false;
        self.saved.capture = Some(folder.clone());
        self.saved.capture_complete = false;
        self.saved.results = None;
        self.maps = None;
        self.preview_after_last_frame_s = None;
        self.progress = None;
        self.background = None;
        self.go(Screen::Capture);
        let hw = self.saved.hardware.clone();
        let calibration = self.saved.calibration.clone().filter(|c| c.is_file());
        let mut metadata = std::collections::BTreeMap::new();
        metadata.insert("museum-number".to_owned(), self.saved.museum_number.clone());
        metadata.insert("side".to_owned(), self.saved.side.clone());
        let handoff = self.handoff.clone();
        // The session makes the capture folder and its parents.
        let job = jobs::CaptureJob {
            hardware: hw,
            folder,
            calibration,
            metadata,
            resume,
        };
        self.job = self.spawn("capture", move |tx, control| {
            jobs::capture(job, &handoff, tx, control);
        });
    }

    pub(super) fn capture_screen(&mut self, ui: &mut egui::Ui) {
        ui.heading(format!(
            "Capturing {} · {}",
            self.saved.museum_number, self.saved.side
        ));
        ui.columns(2, |cols| {
            dome_diagram(&mut cols[0], &self.capture);
            let ui = &mut cols[1];
            let running = self.job.as_ref().is_some_and(|j| j.name == "capture");
            if let Some((stage, done, total, eta)) = &self.progress {
                theme::progress(ui, stage, *done, *total, *eta);
            } else if running {
                ui.label("Connecting to the dome and camera…");
            }
            if let Some(led) = self.capture.lit {
                ui.label(RichText::new(format!("LED {} is lit", led + 1)).size(24.0));
            }
            ui.add_space(10.0);
            if running {
                ui.label("Keep the dome closed and the tablet still.");
                ui.horizontal(|ui| {
                    if self.capture.paused {
                        if theme::button(ui, "Continue", true).clicked() {
                            if let Some(j) = &self.job {
                                j.control.resume();
                            }
                            self.capture.paused = false;
                        }
                    } else if theme::button(ui, "Pause", true).clicked() {
                        if let Some(j) = &self.job {
                            j.control.pause();
                        }
                        self.capture.paused = true;
                    }
                    if theme::button(ui, "Abort", true).clicked() {
                        if let Some(j) = &self.job {
                            j.control.resume();
                            j.control.abort();
                        }
                    }
                });
                if self.capture.paused {
                    ui.label(RichText::new("Paused: every frame taken so far is saved.").color(theme::ACCENT));
                }
            } else if !self.saved.capture_complete && self.saved.capture.is_some() {
                ui.label("The capture is not finished. The frames already saved are kept; resuming takes only the missing ones.");
                if theme::primary(ui, "Resume capture", true).clicked() {
                    self.error = None;
                    self.start_capture(true);
                }
                if theme::button(ui, "Start this side again", true).clicked() {
                    self.start_capture(false);
                }
                if theme::button(ui, "Back to tablet details", true).clicked() {
                    self.go(Screen::Tablet);
                }
            }
        });
    }
}

/// The dome seen from above: every LED, coloured by how its frame stands.
fn dome_diagram(ui: &mut egui::Ui, view: &CaptureView) {
    let side = ui
        .available_width()
        .min(ui.available_height() - 40.0)
        .clamp(200.0, 520.0);
    let (rect, _) = ui.allocate_exact_size(vec2(side, side), egui::Sense::hover());
    let p = ui.painter_at(rect);
    let c = rect.center();
    let r = side / 2.0 - 16.0;
    p.circle_stroke(c, r, Stroke::new(2.0, Color32::from_gray(120)));
    p.circle_stroke(c, r * 0.5, Stroke::new(1.0, Color32::from_gray(70)));
    for (i, d) in view.directions.iter().enumerate() {
        let pos = pos2(c.x + r * d[0] as f32, c.y - r * d[1] as f32);
        let colour = match view.states.get(i).copied().flatten() {
            Some(FrameState::Ok) => theme::GOOD,
            Some(FrameState::Dark | FrameState::Faulty) => theme::BAD,
            Some(FrameState::Pending) | None => Color32::from_gray(80),
        };
        p.circle_filled(pos, 5.0, colour);
    }
    if let Some(led) = view.lit {
        if let Some(d) = view.directions.get(led) {
            let pos = pos2(c.x + r * d[0] as f32, c.y - r * d[1] as f32);
            p.circle_filled(pos, 11.0, theme::ACCENT);
            p.circle_stroke(pos, 16.0, Stroke::new(2.0, Color32::WHITE));
        }
    }
    ui.label(
        RichText::new("The dome from above: green saved, yellow lit now, red gave no light.")
            .size(17.0)
            .color(theme::MUTED),
    );
}
