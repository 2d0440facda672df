//! Screen 5: processing. The first maps, at full resolution, come from the
//! solve fed frame by frame during the capture (a quick low-resolution
//! preview where the frames could not be solved as they came); the final
//! maps follow in the background once they are up.

use egui::RichText;

use super::theme;
use super::{KioskApp, Screen};

impl KioskApp {
    pub(super) fn processing_screen(&mut self, ui: &mut egui::Ui) {
        ui.heading("Making the virtual tablet");
        ui.add_space(10.0);
        if self.job.is_some() {
            ui.label(
                RichText::new(
                    "Step 1 of 2: the first maps, from the frames solved as they arrived.",
                )
                .size(24.0),
            );
            match &self.progress {
                Some((stage, done, total, eta)) if stage == "Quick preview" => {
                    theme::progress(ui, stage, *done, *total, *eta);
                }
                _ => {
                    ui.add(
                        egui::ProgressBar::new(0.0)
                            .desired_height(36.0)
                            .animate(true),
                    );
                }
            }
            ui.add_space(16.0);
            ui.label(
                RichText::new(
                    "Step 2 of 2, the final maps, follows while you relight the first ones.",
                )
                .color(theme::MUTED),
            );
        }
        match &self.background_progress {
            Some((stage, done, total, eta)) => {
                ui.label(RichText::new("Step 2 of 2: the final maps.").size(24.0));
                theme::progress(ui, stage, *done, *total, *eta);
            }
            None if self.background.is_some() => {
                ui.label("Final maps: starting…");
                ui.add(egui::ProgressBar::new(0.0).desired_height(36.0));
            }
            None => {}
        }
        if self.job.is_none() && self.background.is_none() && self.maps.is_none() {
            ui.label("Nothing is being processed.");
            if theme::primary(ui, "Process the capture", self.saved.capture.is_some()).clicked() {
                self.error = None;
                self.start_processing();
            }
        }
        if self.maps.is_some() && theme::primary(ui, "Show the relit tablet", true).clicked() {
            self.go(Screen::Preview);
        }
    }
}
