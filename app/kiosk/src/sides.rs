//! Every side of the tablet side by side, under the same lights, for
//! reading signs that run across the edges.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use egui::{Color32, RichText};
use wedgelight_formats::fatcross::Side;
use wedgelight_processing::relight::StyleOptions;

use wedgelight_publish::fatcross::FatcrossRequest;

use super::jobs::{self, Job, JobEvent};
use super::live::Maps;
use super::render::{Renderer, ViewRequest};
use super::theme;
use super::{KioskApp, Screen};

#[derive(Default)]
pub struct SidesUi {
    maps: HashMap<usize, Arc<Maps>>,
    textures: HashMap<usize, egui::TextureHandle>,
    renderer: Option<Renderer>,
    loading: bool,
    /// The setup and style last rendered, to notice changes.
    rendered: Option<(String, String)>,
    /// The fatcross being saved, on its own worker.
    fatcross: Option<Job>,
    /// The last fatcross saved.
    pub fatcross_saved: Option<PathBuf>,
}

impl std::fmt::Debug for SidesUi {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SidesUi")
            .field("sides", &self.maps.len())
            .finish_non_exhaustive()
    }
}

impl SidesUi {
    /// Forgets the pictures (to load them afresh); a fatcross being saved
    /// goes on and still reports.
    pub fn reset(&mut self) {
        let fatcross = self.fatcross.take();
        *self = Self {
            fatcross,
            ..Self::default()
        };
    }

    pub fn loaded(&mut self, index: usize, maps: Arc<Maps>) {
        self.maps.insert(index, maps);
        self.rendered = None;
    }

    /// How many sides have a picture.
    #[must_use]
    pub fn shown(&self) -> usize {
        self.textures.len()
    }
}

impl KioskApp {
    pub(super) fn sides_screen(&mut self, ui: &mut egui::Ui) {
        ui.heading(format!(
            "All sides of {}, under the same lights",
            self.saved.museum_number
        ));
        let records: Vec<_> = self
            .saved
            .sides
            .iter()
            .filter(|s| s.museum_number == self.saved.museum_number)
            .cloned()
            .collect();
        if !self.sides.loading && self.side_job.is_none() {
            self.sides.loading = true;
            self.load_all_sides_annotations();
            let list: Vec<(usize, std::path::PathBuf)> = records
                .iter()
                .enumerate()
                .map(|(i, r)| (i, r.results.clone()))
                .collect();
            self.side_job = self.spawn("load-sides", move |tx, _| {
                for (index, results) in list {
                    match Maps::load(&results) {
                        Ok(m) => {
                            let _ = tx.send(JobEvent::SideMaps {
                                index,
                                maps: Arc::new(m),
                            });
                        }
                        Err(e) => {
                            let _ = tx.send(JobEvent::Warning(e));
                        }
                    }
                }
            });
        }
        self.refresh_side_pictures(ui.ctx());
        if records.is_empty() {
            ui.label("No side of this tablet has full-resolution results yet.");
        }
        let cols = records.len().clamp(1, 3);
        let avail = ui.available_size();
        let cell = egui::vec2(
            avail.x / cols as f32 - 16.0,
            (avail.y - 150.0) / records.len().div_ceil(cols).max(1) as f32 - 40.0,
        );
        egui::Grid::new("sides")
            .spacing([12.0, 12.0])
            .show(ui, |ui| {
                for (i, rec) in records.iter().enumerate() {
                    ui.vertical(|ui| {
                        ui.label(RichText::new(&rec.side).strong());
                        match self.sides.textures.get(&i) {
                            Some(t) => {
                                let s = t.size_vec2();
                                let k = (cell.x / s.x).min(cell.y / s.y);
                                let shown = ui.image((t.id(), s * k)).rect;
                                // This side's annotations, where they were drawn.
                                let notes = self
                                    .annotate
                                    .all_sides
                                    .iter()
                                    .find(|(name, _)| *name == rec.side)
                                    .map(|(_, n)| n.clone())
                                    .unwrap_or_default();
                                let size = self
                                    .sides
                                    .maps
                                    .get(&i)
                                    .map_or([1, 1], |m| [m.width, m.height]);
                                super::annotate::draw_outlines(
                                    ui.painter(),
                                    shown,
                                    size,
                                    &notes,
                                    None,
                                );
                                if !notes.is_empty() {
                                    ui.label(
                                        RichText::new(format!("{} annotations", notes.len()))
                                            .size(17.0),
                                    );
                                }
                            }
                            None => {
                                let (r, _) = ui.allocate_exact_size(cell, egui::Sense::hover());
                                ui.painter().rect_filled(r, 4.0, Color32::from_gray(25));
                                ui.painter().text(
                                    r.center(),
                                    egui::Align2::CENTER_CENTER,
                                    "Loading…",
                                    egui::FontId::proportional(22.0),
                                    Color32::WHITE,
                                );
                            }
                        }
                    });
                    if (i + 1) % cols == 0 {
                        ui.end_row();
                    }
                }
            });
        self.poll_fatcross();
        let sides: Vec<(Side, PathBuf)> = records
            .iter()
            .filter_map(|r| Side::from_name(&r.side).map(|s| (s, r.results.clone())))
            .collect();
        let has_obverse = sides.iter().any(|(s, _)| *s == Side::Obverse);
        ui.horizontal(|ui| {
            if theme::primary(ui, "Back to relighting", true).clicked() {
                self.go(Screen::Preview);
            }
            if theme::button(ui, "Next side", !self.busy()).clicked() {
                self.next_side();
            }
            let saving = self.sides.fatcross.is_some();
            if theme::button(ui, "Save fatcross", has_obverse && !saving).clicked() {
                self.save_fatcross(&sides);
            }
            if saving {
                ui.label("Saving the fatcross…");
            } else if !has_obverse && !records.is_empty() {
                ui.label(
                    RichText::new("A fatcross is laid out around the obverse: capture it first.")
                        .color(theme::MUTED),
                );
            }
        });
    }

    /// Renders every loaded side again whenever the lights or style change,
    /// and takes the pictures the renderer has finished as textures.
    fn refresh_side_pictures(&mut self, ctx: &egui::Context) {
        // Render every loaded side whenever the lights or style change.
        let key = (format!("{:?}", self.saved.setup), self.style_name());
        if self.sides.rendered.as_ref() != Some(&key) && !self.sides.maps.is_empty() {
            if self.sides.renderer.is_none() {
                self.sides.renderer = Renderer::with_waker(self.waker()).ok();
            }
            let setup = self.saved.setup.clone();
            let style = self.style_name();
            if let Some(r) = &mut self.sides.renderer {
                for (i, m) in &self.sides.maps {
                    r.request(
                        *i,
                        ViewRequest {
                            maps: Arc::clone(m),
                            setup: setup.clone(),
                            style: style.clone(),
                            options: StyleOptions::default(),
                        },
                    );
                }
            }
            self.sides.rendered = Some(key);
        }
        if let Some(r) = &self.sides.renderer {
            for done in r.poll() {
                if let Ok(img) = done.image {
                    match self.sides.textures.get_mut(&done.slot) {
                        Some(t) => t.set(img, egui::TextureOptions::LINEAR),
                        None => {
                            let t = ctx.load_texture(
                                format!("side-{}", done.slot),
                                img,
                                egui::TextureOptions::LINEAR,
                            );
                            self.sides.textures.insert(done.slot, t);
                        }
                    }
                }
            }
        }
    }

    /// Every side of this tablet in one picture under the current lights
    /// and style, rendered on a worker into the tablet's folder.
    fn save_fatcross(&mut self, sides: &[(Side, PathBuf)]) {
        let Some(view) = self.shown_view() else {
            return;
        };
        // The tablet's folder, which holds a folder per side.
        let side_dir = self.saved.side_dir(&self.dir);
        let tablet_dir = side_dir.parent().map_or(side_dir.clone(), PathBuf::from);
        let stamp = wedgelight_processing::time::now_rfc3339().replace([':', '-'], "");
        let out = tablet_dir.join(format!("fatcross-{stamp}.png"));
        let number = self.saved.museum_number.trim();
        let number = (!number.is_empty()).then(|| number.to_owned());
        let Some(request) = FatcrossRequest::new(sides, view, number, out) else {
            return;
        };
        self.sides.fatcross = self.spawn("fatcross", move |tx, _| jobs::fatcross(&request, tx));
    }

    /// The fatcross worker's news; never waits.
    fn poll_fatcross(&mut self) {
        let Some(job) = &mut self.sides.fatcross else {
            return;
        };
        let events = job.drain();
        let finished = job.is_finished();
        for e in events {
            match e {
                JobEvent::Exported(path) => {
                    self.notice = Some(format!(
                        "Saved the fatcross of {} to {}.",
                        self.saved.museum_number,
                        path.display()
                    ));
                    self.sides.fatcross_saved = Some(path);
                }
                JobEvent::Warning(w) => self.warnings.push(w),
                JobEvent::Failed { message, kind, .. } => {
                    self.error = Some(super::UserError::new(message, kind));
                }
                _ => {}
            }
        }
        // The job wakes the ui with each event and when it ends.
        if finished {
            self.sides.fatcross = None;
        }
    }
}
