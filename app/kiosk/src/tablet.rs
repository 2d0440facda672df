//! Screen 3: which tablet and which side.

use egui::RichText;

use super::state::SIDES;
use super::theme;
use super::{KioskApp, Screen};

impl KioskApp {
    pub(super) fn tablet_screen(&mut self, ui: &mut egui::Ui) {
        ui.heading("Which tablet, which side?");
        ui.add_space(8.0);
        let label = ui.label(RichText::new("Museum number").strong());
        let edit = ui
            .add(
                egui::TextEdit::singleline(&mut self.saved.museum_number)
                    .hint_text("for example BM 92670")
                    .font(egui::TextStyle::Heading)
                    .desired_width(520.0)
                    .min_size(egui::vec2(520.0, theme::TOUCH_PX + 8.0)),
            )
            .labelled_by(label.id);
        if edit.lost_focus() || edit.changed() {
            self.save();
        }
        ui.add_space(8.0);
        ui.label(RichText::new("Side").strong());
        ui.horizontal_wrapped(|ui| {
            for side in SIDES {
                let mut name = side.to_owned();
                if let Some(first) = name.get_mut(0..1) {
                    first.make_ascii_uppercase();
                }
                if theme::choice(ui, self.saved.side == side, &name).clicked() {
                    self.saved.side = side.to_owned();
                    self.save();
                }
            }
        });
        let done = self.sides_done();
        if !done.is_empty() {
            ui.label(format!(
                "Already captured for this tablet: {}.",
                done.join(", ")
            ));
        }
        ui.add_space(8.0);
        match &self.saved.calibration {
            Some(c) => ui.label(
                RichText::new(format!("Light calibration: {}", c.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()))
                    .color(theme::MUTED),
            ),
            None => ui.label(
                RichText::new("No light calibration: the result will be less accurate. Calibrate first if you can.")
                    .color(theme::ACCENT),
            ),
        };
        // Sides may need another camera (a DSLR for the faces, a small
        // machine-vision one for the edges): each capture folder's manifest
        // records the camera it was taken with.
        ui.label(
            RichText::new(format!(
                "Camera for this side: {}",
                self.saved.hardware.camera
            ))
            .color(theme::MUTED),
        );
        ui.horizontal(|ui| {
            if theme::button(ui, "Back to calibration", true).clicked() {
                self.go(Screen::Calibration);
            }
            if theme::button(ui, "Change camera", !self.busy()).clicked() {
                self.go(Screen::Hardware);
            }
        });
        ui.add_space(12.0);
        ui.label("Place the tablet in the middle of the dome, this side up, then start.");
        let ready = !self.saved.museum_number.trim().is_empty();
        if !ready {
            ui.label(RichText::new("Type the museum number first.").color(theme::MUTED));
        }
        if theme::primary(ui, "Start capture", ready && !self.busy()).clicked() {
            self.start_capture(false);
        }
    }
}
