//! Screen 1: which dome and camera. Simulated hardware is the default; the
//! devices found on this machine are listed beside it. A technician who has
//! installed a plugin reloads the plugins here without restarting the kiosk.

use std::sync::{Arc, Mutex, PoisonError};

use egui::RichText;

use super::jobs::JobEvent;
use super::theme;
use super::{KioskApp, Screen};

/// The simulated choices: (label, dome spec, camera spec).
pub const SIMULATED: [(&str, &str, &str); 2] = [
    ("Simulated dome and camera (quick, 640x480)", "mock", "mock"),
    (
        "Simulated dome and camera (full size, 1600x1200)",
        "mock",
        "mock:1600x1200",
    ),
];

impl KioskApp {
    pub(super) fn hardware_screen(&mut self, ui: &mut egui::Ui) {
        ui.heading("Which dome and camera?");
        ui.label("Choose the light dome and the camera on top of it. Without hardware, the simulated ones let you try everything.");
        ui.add_space(10.0);
        if self.discovered.is_none() && self.side_job.is_none() {
            self.side_job = self.spawn("discover", |tx, _| {
                let _ = tx.send(JobEvent::Devices(wedgelight_hal::spec::discover()));
            });
        }
        let hw = self.saved.hardware.clone();
        egui::ScrollArea::vertical()
            .max_height(ui.available_height() - 100.0)
            .show(ui, |ui| {
                for (label, dome, camera) in SIMULATED {
                    let selected = hw.dome == dome && hw.camera == camera;
                    if theme::choice(ui, selected, label).clicked() {
                        self.saved.hardware.dome = dome.into();
                        self.saved.hardware.camera = camera.into();
                        self.save();
                    }
                }
                ui.add_space(10.0);
                match &self.discovered {
                    None => {
                        ui.label("Looking for devices…");
                    }
                    Some(found) => {
                        let found = found.clone();
                        if found.cameras.is_empty()
                            && found.serial_ports.is_empty()
                            && found.usb_domes.is_empty()
                        {
                            ui.label(
                                RichText::new("No dome or camera is connected to this machine.")
                                    .color(theme::MUTED),
                            );
                        }
                        for d in &found.usb_domes {
                            let label = format!("Dome: {} (USB)", d.name);
                            if theme::choice(ui, hw.dome == d.spec, &label).clicked() {
                                self.saved.hardware.dome.clone_from(&d.spec);
                                self.save();
                            }
                        }
                        for p in &found.serial_ports {
                            let spec = format!("serial:{}", p.path);
                            let label = format!(
                                "Dome on {}{}",
                                p.path,
                                p.usb
                                    .as_ref()
                                    .map(|u| format!(" ({u})"))
                                    .unwrap_or_default()
                            );
                            if theme::choice(ui, hw.dome == spec, &label).clicked() {
                                self.saved.hardware.dome = spec;
                                self.save();
                            }
                        }
                        for c in &found.cameras {
                            let kind = match c.backend.as_str() {
                                "genicam" => "machine-vision camera",
                                "gphoto2" => "tethered DSLR",
                                _ => "USB camera",
                            };
                            let label = format!("Camera: {} ({kind}, {})", c.name, c.description);
                            if theme::choice(ui, hw.camera == c.spec, &label).clicked() {
                                self.saved.hardware.camera.clone_from(&c.spec);
                                self.save();
                            }
                        }
                        // Each backend this machine cannot use, with what
                        // to install for it.
                        for b in found.backends.iter().filter(|b| !b.available) {
                            let why = b.missing.as_deref().unwrap_or("it is not available");
                            ui.label(
                                RichText::new(format!("No {}: {why}.", b.drives))
                                    .color(theme::MUTED),
                            );
                        }
                        if theme::button(ui, "Look for devices again", self.side_job.is_none())
                            .clicked()
                        {
                            self.discovered = None;
                        }
                    }
                }
                ui.add_space(10.0);
                reload_plugins(ui);
            });
        ui.add_space(10.0);
        ui.label(
            RichText::new(format!(
                "Dome: {}    Camera: {}",
                self.saved.hardware.dome, self.saved.hardware.camera
            ))
            .color(theme::MUTED),
        );
        if theme::primary(ui, "Next: calibration", true).clicked() {
            self.go(Screen::Calibration);
        }
    }
}

/// The "Reload plugins" row's state, kept in egui's memory: whether a
/// reload runs, and the last one's result.
#[derive(Debug, Clone, Default)]
struct PluginReload(Arc<Mutex<ReloadState>>);

#[derive(Debug, Default)]
struct ReloadState {
    running: bool,
    summary: Option<String>,
}

/// "Reload plugins": looks in the plugin folders again on a thread (a new
/// library's `init` may take a while; the ui never waits), makes the result
/// the host every later job uses, and shows what changed.
fn reload_plugins(ui: &mut egui::Ui) {
    let id = egui::Id::unique("wedgelight-plugin-reload");
    let shared = ui.data_mut(|d| d.get_temp_mut_or_default::<PluginReload>(id).clone());
    let (running, summary) = {
        let s = shared.0.lock().unwrap_or_else(PoisonError::into_inner);
        (s.running, s.summary.clone())
    };
    if theme::button(ui, "Reload plugins", !running).clicked() {
        shared
            .0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .running = true;
        let ctx = ui.ctx().clone();
        let state = Arc::clone(&shared.0);
        let started = std::thread::Builder::new()
            .name("wedgelight-reload-plugins".into())
            .spawn(move || {
                let summary = wedgelight_core::plugins::PluginDirs::default()
                    .reload()
                    .summary();
                let mut s = state.lock().unwrap_or_else(PoisonError::into_inner);
                s.summary = Some(summary);
                s.running = false;
                drop(s);
                ctx.request_repaint();
            });
        if let Err(e) = started {
            let mut s = shared.0.lock().unwrap_or_else(PoisonError::into_inner);
            s.summary = Some(format!("The plugins cannot be reloaded: {e}."));
            s.running = false;
        }
    }
    if running {
        ui.label(RichText::new("Reloading the plugins…").color(theme::MUTED));
    } else if let Some(summary) = summary {
        ui.label(RichText::new(summary).color(theme::MUTED));
    }
}
