//! Every side of the tablet side by side, under the same lights, for
//! reading signs that run across the edges.

use std::collections::HashMap;
use std::sync::Arc;

use egui::{Color32, RichText};
use wedgelight_processing::relight::StyleOptions;

use super::jobs::JobEvent;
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
}

impl std::fmt::Debug for SidesUi {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SidesUi")
            .field("sides", &self.maps.len())
            .finish_non_exhaustive()
    }
}

impl SidesUi {
    pub fn reset(&mut self) {
        *self = Self::default();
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
        // Render every loaded side whenever the lights or style change.
        let key = (format!("{:?}", self.saved.setup), self.style_name());
        if self.sides.rendered.as_ref() != Some(&key) && !self.sides.maps.is_empty() {
            if self.sides.renderer.is_none() {
                self.sides.renderer = Renderer::new().ok();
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
                            let t = ui.ctx().load_texture(
                                format!("side-{}", done.slot),
                                img,
                                egui::TextureOptions::LINEAR,
                            );
                            self.sides.textures.insert(done.slot, t);
                        }
                    }
                }
            }
            if r.busy() {
                ui.ctx().request_repaint();
            }
        }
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
        ui.horizontal(|ui| {
            if theme::primary(ui, "Back to relighting", true).clicked() {
                self.go(Screen::Preview);
            }
            if theme::button(ui, "Next side", !self.busy()).clicked() {
                self.next_side();
            }
        });
    }
}
