//! Screen 2: white-sheet calibration. A picture of what to do, a live
//! exposure check, and a recent calibration of the same dome to reuse.

use egui::{pos2, vec2, Color32, RichText, Stroke};

use super::state::CalibrationEntry;
use super::theme;
use super::{jobs, KioskApp, Screen};

impl KioskApp {
    pub(super) fn calibration_screen(&mut self, ui: &mut egui::Ui) {
        ui.heading("Calibrate the lights with the white sheet");
        let recent = self.recent_calibration();
        ui.columns(2, |cols| {
            let ui = &mut cols[0];
            sheet_picture(ui);
            ui.label("1. Take the tablet out and lay the white sheet flat under the dome, filling the whole view.");
            ui.label("2. Check the exposure: the sheet should be bright with nothing clipped.");
            ui.label("3. Press Calibrate. Every LED lights once; it takes a few minutes.");

            let ui = &mut cols[1];
            ui.label(RichText::new("Exposure").strong());
            let mut auto = self.saved.hardware.exposure_ms <= 0.0;
            if ui.checkbox(&mut auto, "Automatic exposure").changed() {
                self.saved.hardware.exposure_ms = if auto { 0.0 } else { 20.0 };
                self.save();
            }
            if !auto {
                let mut ms = self.saved.hardware.exposure_ms;
                if ui
                    .add(egui::Slider::new(&mut ms, 1.0..=500.0).logarithmic(true).text("ms"))
                    .changed()
                {
                    self.saved.hardware.exposure_ms = ms;
                    self.save();
                }
            }
            if theme::button(ui, "Check exposure", !self.busy()).clicked() {
                self.start_exposure_check();
            }
            if let Some(r) = &self.exposure {
                let tex = self.exposure_texture.get_or_insert_with(|| {
                    let (w, h, rgba) = &r.thumbnail;
                    ui.ctx().load_texture(
                        "exposure",
                        egui::ColorImage::from_rgba_unmultiplied([*w, *h], rgba),
                        egui::TextureOptions::LINEAR,
                    )
                });
                let size = tex.size_vec2();
                let scale = (240.0 / size.x.max(1.0)).min(1.0);
                ui.image((tex.id(), size * scale));
                let colour = if r.verdict == jobs::Verdict::Good { theme::GOOD } else { theme::BAD };
                ui.label(RichText::new(r.verdict.advice()).color(colour).strong());
                ui.label(format!(
                    "Mean level {:.0} %, clipped {:.2} %{}",
                    r.mean * 100.0,
                    r.clipped * 100.0,
                    r.exposure_ms.map(|e| format!(", exposure {e:.1} ms")).unwrap_or_default()
                ));
            }
            ui.add_space(12.0);
            if let Some((stage, done, total, eta)) = &self.progress {
                if self.busy() {
                    theme::progress(ui, stage, *done, *total, *eta);
                    if theme::button(ui, "Stop calibration", true).clicked() {
                        if let Some(j) = &self.job {
                            j.control.abort();
                        }
                    }
                }
            }
            if let Some(entry) = &recent {
                ui.label(format!("A calibration of this dome from {} is on file.", entry.created));
                if theme::button(ui, "Use the recent calibration", !self.busy()).clicked() {
                    self.saved.calibration = Some(entry.path.clone());
                    self.go(Screen::Tablet);
                }
            }
            if theme::primary(ui, "Calibrate", !self.busy()).clicked() {
                self.start_calibration();
            }
            if theme::button(ui, "Continue without calibration", !self.busy()).clicked() {
                self.go(Screen::Tablet);
            }
        });
    }

    /// One white-sheet frame with the current exposure, on a worker.
    pub(super) fn start_exposure_check(&mut self) {
        let hw = self.saved.hardware.clone();
        self.exposure = None;
        self.job = self.spawn("exposure", move |tx, _| jobs::check_exposure(&hw, tx));
    }

    /// The newest calibration made with the same dome and camera.
    fn recent_calibration(&self) -> Option<CalibrationEntry> {
        self.saved
            .calibrations
            .iter()
            .rev()
            .find(|c| {
                c.dome == self.saved.hardware.dome
                    && c.camera == self.saved.hardware.camera
                    && c.path.is_file()
            })
            .cloned()
    }

    pub(super) fn start_calibration(&mut self) {
        let stamp = wedgelight_processing::time::now_rfc3339().replace([':', '-'], "");
        let dir = self.dir.join("calibrations");
        // Two calibrations may start within one second (a quick camera):
        // each gets a name of its own.
        let (out, frames) = (1..)
            .map(|n| {
                let name = if n == 1 {
                    format!("calibration-{stamp}")
                } else {
                    format!("calibration-{stamp}-{n}")
                };
                (
                    dir.join(format!("{name}.json")),
                    dir.join(format!("{name}.white")),
                )
            })
            .find(|(out, frames)| !out.exists() && !frames.exists())
            .unwrap_or_else(|| (dir.join("calibration.json"), dir.join("calibration.white")));
        let hw = self.saved.hardware.clone();
        self.progress = None;
        self.error = None;
        self.pending_calibration = Some(CalibrationEntry {
            path: out.clone(),
            dome: hw.dome.clone(),
            camera: hw.camera.clone(),
            created: wedgelight_processing::time::now_rfc3339(),
        });
        // The session makes the frames folder, and with it `dir`.
        self.job = self.spawn("calibrate", move |tx, control| {
            jobs::calibrate(&hw, &frames, &out, false, tx, control);
        });
    }
}

/// The instructions' picture: the dome, the camera on top, the sheet below.
fn sheet_picture(ui: &mut egui::Ui) {
    let (rect, _) = ui.allocate_exact_size(vec2(360.0, 240.0), egui::Sense::hover());
    let p = ui.painter_at(rect);
    let c = pos2(rect.center().x, rect.bottom() - 44.0);
    let r = 150.0;
    // Dome: a half circle of LEDs.
    let arc: Vec<egui::Pos2> = (0..=40)
        .map(|i| {
            let a = std::f32::consts::PI * i as f32 / 40.0;
            pos2(c.x + r * a.cos(), c.y - r * a.sin())
        })
        .collect();
    p.add(egui::Shape::line(
        arc,
        Stroke::new(3.0, Color32::from_gray(170)),
    ));
    for i in 1..12 {
        let a = std::f32::consts::PI * i as f32 / 12.0;
        p.circle_filled(
            pos2(c.x + r * a.cos(), c.y - r * a.sin()),
            5.0,
            theme::ACCENT,
        );
    }
    // Camera on top.
    p.rect_filled(
        egui::Rect::from_center_size(pos2(c.x, c.y - r - 14.0), vec2(44.0, 26.0)),
        4.0,
        Color32::from_gray(90),
    );
    // The white sheet on the table.
    p.rect_filled(
        egui::Rect::from_center_size(pos2(c.x, c.y + 6.0), vec2(2.0 * r * 0.8, 12.0)),
        2.0,
        Color32::WHITE,
    );
    p.line_segment(
        [
            pos2(rect.left(), c.y + 14.0),
            pos2(rect.right(), c.y + 14.0),
        ],
        Stroke::new(2.0, Color32::from_gray(120)),
    );
    p.text(
        pos2(c.x, c.y + 26.0),
        egui::Align2::CENTER_CENTER,
        "white sheet, flat, filling the view",
        egui::FontId::proportional(17.0),
        Color32::from_gray(220),
    );
}
