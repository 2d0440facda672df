//! Screen 6: the relit tablet. Drag a light across the tablet with a
//! finger, up to four lights with their colour and intensity, six styles,
//! zoom and pan, light presets, and an export at full resolution.

use std::path::PathBuf;

use egui::{pos2, vec2, Color32, Rect, RichText, Sense, Stroke, Vec2};
use wedgelight_processing::relight::{builtin_presets, Light, Preset, StyleOptions, MAX_LIGHTS};

use super::render::{Renderer, ViewRequest};
use super::state::SIDES;
use super::theme;
use super::{jobs, KioskApp, Screen};

/// The styles offered, as (button, style name).
pub const STYLES: [(&str, &str); 6] = [
    ("Dry", "dry"),
    ("Wet", "wet"),
    ("Shaded", "shaded"),
    ("Exaggerated", "exaggerated"),
    ("Curvature", "curvature"),
    ("Normals", "normals"),
];

/// Light colours offered, as (button, linear RGB).
pub const COLOURS: [(&str, [f32; 3]); 6] = [
    ("White", [1.0, 1.0, 1.0]),
    ("Warm", [1.0, 0.8, 0.55]),
    ("Cool", [0.65, 0.8, 1.0]),
    ("Red", [1.0, 0.25, 0.2]),
    ("Green", [0.3, 1.0, 0.35]),
    ("Blue", [0.3, 0.45, 1.0]),
];

/// The sections of the controls, one shown at a time.
pub const SECTIONS: [&str; 5] = ["Lights", "Style", "View", "Presets", "Save & next"];

/// What a drag on the picture does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DragMode {
    #[default]
    Light,
    Pan,
}

/// The preview's view state (not persisted; the lights and style are).
pub struct PreviewUi {
    renderer: Option<Renderer>,
    texture: Option<egui::TextureHandle>,
    requested: u64,
    shown: u64,
    pub(super) dirty: bool,
    pub selected: usize,
    pub zoom: f32,
    pub pan: Vec2,
    pub mode: DragMode,
    dragging_light: bool,
    pub exaggeration: f32,
    /// The controls' section shown (an index into [`SECTIONS`]).
    pub section: usize,
    pub preset_name: String,
    pub exported: Option<PathBuf>,
    pub last_render_ms: Option<f64>,
    /// Seconds from the last frame to the first relit picture on screen.
    pub first_view_s: Option<f64>,
    first_request: Option<std::time::Instant>,
}

impl std::fmt::Debug for PreviewUi {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PreviewUi")
            .field("selected", &self.selected)
            .field("zoom", &self.zoom)
            .finish_non_exhaustive()
    }
}

impl Default for PreviewUi {
    fn default() -> Self {
        Self {
            renderer: None,
            texture: None,
            requested: 0,
            shown: 0,
            dirty: true,
            selected: 0,
            zoom: 1.0,
            pan: Vec2::ZERO,
            mode: DragMode::Light,
            dragging_light: false,
            exaggeration: 4.0,
            section: 0,
            preset_name: String::new(),
            exported: None,
            last_render_ms: None,
            first_view_s: None,
            first_request: None,
        }
    }
}

impl PreviewUi {
    /// New maps or settings: render again.
    pub fn invalidate(&mut self) {
        self.dirty = true;
    }

    /// Whether a picture is on its way.
    #[must_use]
    pub fn waiting(&self) -> bool {
        self.requested > self.shown
    }

    /// Whether a relit picture is on screen.
    #[must_use]
    pub fn has_picture(&self) -> bool {
        self.texture.is_some()
    }
}

/// Direction toward a light whose handle is at `p` over a disc (`centre`,
/// `radius`): the hemisphere seen from above, kept 12° or more above the tablet.
#[must_use]
pub fn direction_at(p: egui::Pos2, centre: egui::Pos2, radius: f32) -> [f32; 3] {
    let mut x = (p.x - centre.x) / radius;
    let mut y = -(p.y - centre.y) / radius;
    let r = (x * x + y * y).sqrt();
    let max = 0.978; // cos 12°
    if r > max {
        x *= max / r;
        y *= max / r;
    }
    [x, y, (1.0 - x * x - y * y).max(0.0).sqrt()]
}

/// Where a light's handle sits over the disc.
#[must_use]
pub fn handle_at(d: [f32; 3], centre: egui::Pos2, radius: f32) -> egui::Pos2 {
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-6);
    pos2(centre.x + radius * d[0] / n, centre.y - radius * d[1] / n)
}

fn display_colour(c: [f32; 3]) -> Color32 {
    let m = c.iter().copied().fold(1e-6, f32::max);
    let s = |v: f32| wedgelight_processing::maps::srgb8(v / m);
    Color32::from_rgb(s(c[0]), s(c[1]), s(c[2]))
}

impl KioskApp {
    /// The style string for the renderer.
    #[must_use]
    pub fn style_name(&self) -> String {
        if self.saved.style.starts_with("exaggerated") {
            format!("exaggerated:{}", self.preview.exaggeration)
        } else {
            self.saved.style.clone()
        }
    }

    pub(super) fn request_view(&mut self) {
        let Some(maps) = self.maps.clone() else {
            return;
        };
        if self.preview.renderer.is_none() {
            match Renderer::with_waker(self.waker.clone()) {
                Ok(r) => self.preview.renderer = Some(r),
                Err(e) => {
                    self.error = Some(super::UserError::new(e, None));
                    return;
                }
            }
        }
        let request = ViewRequest {
            maps,
            setup: self.saved.setup.clone(),
            style: self.style_name(),
            options: StyleOptions::default(),
        };
        if let Some(r) = &mut self.preview.renderer {
            self.preview.requested = r.request(0, request);
            self.preview
                .first_request
                .get_or_insert_with(std::time::Instant::now);
        }
        self.preview.dirty = false;
    }

    pub(super) fn collect_view(&mut self, ctx: &egui::Context) {
        let Some(r) = &self.preview.renderer else {
            return;
        };
        for done in r.poll() {
            if done.slot != 0 {
                continue;
            }
            self.preview.shown = self.preview.shown.max(done.generation);
            self.preview.last_render_ms = Some(done.render_ms);
            match done.image {
                Ok(img) => match &mut self.preview.texture {
                    Some(t) => t.set(img, egui::TextureOptions::LINEAR),
                    None => {
                        self.preview.texture =
                            Some(ctx.load_texture("relit", img, egui::TextureOptions::LINEAR));
                        if let (Some(t0), Some(after)) =
                            (self.preview.first_request, self.preview_after_last_frame_s)
                        {
                            self.preview.first_view_s = Some(after + t0.elapsed().as_secs_f64());
                        }
                    }
                },
                Err(e) => self.error = Some(super::UserError::new(e, None)),
            }
        }
    }

    pub(super) fn preview_screen(&mut self, ui: &mut egui::Ui) {
        self.collect_view(ui.ctx());
        if self.preview.dirty {
            self.request_view();
        }
        let Some(maps) = self.maps.clone() else {
            ui.heading("No result yet");
            if theme::primary(ui, "Back to the tablet", true).clicked() {
                self.go(Screen::Tablet);
            }
            return;
        };
        ui.horizontal(|ui| {
            ui.heading(format!(
                "{} · {}",
                self.saved.museum_number, self.saved.side
            ));
            // Which maps are shown: quick preview, first or final full resolution.
            let text = format!("{}, {}x{}", maps.kind.label(), maps.width, maps.height);
            let res = if maps.kind == super::live::MapsKind::Final {
                RichText::new(text).color(theme::GOOD)
            } else {
                RichText::new(text).color(theme::ACCENT)
            };
            ui.label(res);
            if let Some(s) = self.preview.first_view_s {
                ui.label(
                    RichText::new(format!("up {s:.2} s after the last frame")).color(theme::MUTED),
                );
            }
        });
        if let Some((stage, done, total, eta)) = &self.background_progress {
            theme::progress(
                ui,
                &format!("Full resolution, {stage}"),
                *done,
                *total,
                *eta,
            );
        }
        let avail = ui.available_size();
        let controls_w = 440.0_f32.min(avail.x * 0.42);
        ui.horizontal_top(|ui| {
            let (rect, resp) = ui.allocate_exact_size(
                vec2(avail.x - controls_w - 16.0, avail.y),
                Sense::click_and_drag(),
            );
            self.picture(ui, rect, &resp);
            ui.vertical(|ui| {
                egui::ScrollArea::vertical()
                    .id_salt("preview-controls")
                    .max_height(avail.y)
                    .scroll_bar_visibility(egui::scroll_area::ScrollBarVisibility::AlwaysVisible)
                    .show(ui, |ui| {
                        // Room for the scroll bar at the screen's edge.
                        ui.set_width(controls_w - 36.0);
                        // A slider, its value box and its label on one line.
                        ui.spacing_mut().slider_width = (controls_w - 266.0).max(100.0);
                        self.preview_controls(ui, maps.kind == super::live::MapsKind::Final);
                    });
            });
        });
    }

    /// Draws the relit picture into `rect` with the view's zoom and pan
    /// (pinch or ctrl + wheel zooms, two-finger scroll pans); returns where
    /// the picture lies on screen.
    pub(super) fn draw_relit(&mut self, ui: &mut egui::Ui, rect: Rect) -> Option<Rect> {
        let painter = ui.painter_at(rect);
        painter.rect_filled(rect, 0.0, Color32::from_gray(12));
        let (zoom_delta, scroll, hover) =
            ui.input(|i| (i.zoom_delta(), i.smooth_scroll_delta, i.pointer.hover_pos()));
        if hover.is_some_and(|p| rect.contains(p)) {
            if zoom_delta != 1.0 {
                self.preview.zoom = (self.preview.zoom * zoom_delta).clamp(0.5, 16.0);
            }
            self.preview.pan += scroll;
        }
        let Some(t) = &self.preview.texture else {
            painter.text(
                rect.center(),
                egui::Align2::CENTER_CENTER,
                "Relighting…",
                egui::FontId::proportional(28.0),
                Color32::WHITE,
            );
            return None;
        };
        let size = t.size_vec2();
        let fit = (rect.width() / size.x).min(rect.height() / size.y);
        let shown = Rect::from_center_size(
            rect.center() + self.preview.pan,
            size * fit * self.preview.zoom,
        );
        painter.image(
            t.id(),
            shown,
            Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)),
            Color32::WHITE,
        );
        Some(shown)
    }

    fn picture(&mut self, ui: &mut egui::Ui, rect: Rect, resp: &egui::Response) {
        self.draw_relit(ui, rect);
        let painter = ui.painter_at(rect);
        let centre = rect.center();
        let radius = rect.width().min(rect.height()) / 2.0 * 0.95;
        // The light handles.
        if resp.drag_started() {
            let p = resp.interact_pointer_pos().unwrap_or(centre);
            let near = self
                .saved
                .setup
                .lights
                .iter()
                .enumerate()
                .map(|(i, l)| (i, handle_at(l.direction, centre, radius).distance(p)))
                .filter(|(_, d)| *d < 40.0)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((i, _)) = near {
                self.preview.selected = i;
            }
            self.preview.dragging_light = near.is_some() || self.preview.mode == DragMode::Light;
        }
        let moved = resp.dragged() || resp.clicked();
        if moved {
            if self.preview.dragging_light
                || (resp.clicked() && self.preview.mode == DragMode::Light)
            {
                if let (Some(p), Some(l)) = (
                    resp.interact_pointer_pos(),
                    self.saved.setup.lights.get_mut(self.preview.selected),
                ) {
                    l.direction = direction_at(p, centre, radius);
                    self.preview.dirty = true;
                }
            } else {
                self.preview.pan += resp.drag_delta();
            }
        }
        if resp.drag_stopped() {
            self.save();
        }
        painter.circle_stroke(
            centre,
            radius,
            Stroke::new(1.0, Color32::from_white_alpha(40)),
        );
        for (i, l) in self.saved.setup.lights.iter().enumerate() {
            let h = handle_at(l.direction, centre, radius);
            let selected = i == self.preview.selected;
            painter.circle_filled(h, 22.0, display_colour(l.colour));
            painter.circle_stroke(
                h,
                if selected { 26.0 } else { 23.0 },
                Stroke::new(
                    if selected { 4.0 } else { 2.0 },
                    if selected {
                        theme::ACCENT
                    } else {
                        Color32::BLACK
                    },
                ),
            );
            painter.text(
                h,
                egui::Align2::CENTER_CENTER,
                format!("{}", i + 1),
                egui::FontId::proportional(22.0),
                Color32::BLACK,
            );
        }
    }

    fn preview_controls(&mut self, ui: &mut egui::Ui, full_resolution: bool) {
        // One section at a time: everything fits a 1280x800 screen, with
        // no scrolling and no small targets.
        ui.horizontal_wrapped(|ui| {
            ui.spacing_mut().item_spacing.x = 8.0;
            for (i, name) in SECTIONS.iter().enumerate() {
                if theme::tab(ui, self.preview.section == i, name).clicked() {
                    self.preview.section = i;
                }
            }
        });
        ui.separator();
        match self.preview.section {
            0 => self.lights_controls(ui),
            1 => self.style_controls(ui),
            2 => self.view_controls(ui),
            3 => self.presets_ui(ui),
            _ => self.save_controls(ui, full_resolution),
        }
        if let Some(ms) = self.preview.last_render_ms {
            ui.label(
                RichText::new(format!("Last frame rendered in {ms:.0} ms"))
                    .size(15.0)
                    .color(theme::MUTED),
            );
        }
    }

    /// The "Lights" section: which light, add and remove, colour, intensity, ambient.
    fn lights_controls(&mut self, ui: &mut egui::Ui) {
        ui.horizontal_wrapped(|ui| {
            for i in 0..self.saved.setup.lights.len() {
                if theme::choice(ui, self.preview.selected == i, &format!("Light {}", i + 1))
                    .clicked()
                {
                    self.preview.selected = i;
                }
            }
        });
        ui.horizontal_wrapped(|ui| {
            let n = self.saved.setup.lights.len();
            if theme::button(ui, "Add light", n < MAX_LIGHTS).clicked() {
                // A new light opposite the first, so the two do not overlap.
                let d = self
                    .saved
                    .setup
                    .lights
                    .first()
                    .map_or([-0.5, 0.5, 0.7], |l| {
                        [-l.direction[0], -l.direction[1], l.direction[2]]
                    });
                self.saved.setup.lights.push(Light {
                    direction: d,
                    colour: [1.0; 3],
                    intensity: 0.6,
                });
                self.preview.selected = n;
                self.preview.dirty = true;
                self.save();
            }
            if theme::button(ui, "Remove light", n > 1).clicked() {
                let i = self.preview.selected.min(n - 1);
                self.saved.setup.lights.remove(i);
                self.preview.selected = i.saturating_sub(1);
                self.preview.dirty = true;
                self.save();
            }
        });
        let sel = self
            .preview
            .selected
            .min(self.saved.setup.lights.len().saturating_sub(1));
        ui.horizontal_wrapped(|ui| {
            for (name, c) in COLOURS {
                let current = self
                    .saved
                    .setup
                    .lights
                    .get(sel)
                    .is_some_and(|l| l.colour == c);
                let b = egui::Button::selectable(
                    current,
                    RichText::new(name).color(Color32::BLACK).strong(),
                )
                .fill(display_colour(c))
                .min_size(vec2(100.0, theme::TOUCH_PX + 4.0));
                if ui.add(b).clicked() {
                    if let Some(l) = self.saved.setup.lights.get_mut(sel) {
                        l.colour = c;
                        self.preview.dirty = true;
                        self.save();
                    }
                }
            }
        });
        if let Some(l) = self.saved.setup.lights.get_mut(sel) {
            let r = ui.add(egui::Slider::new(&mut l.intensity, 0.0..=3.0).text("Intensity"));
            if r.changed() {
                self.preview.dirty = true;
            }
            if r.drag_stopped() || r.lost_focus() {
                self.save();
            }
        }
        let r =
            ui.add(egui::Slider::new(&mut self.saved.setup.ambient[0], 0.0..=0.5).text("Ambient"));
        if r.changed() {
            let a = self.saved.setup.ambient[0];
            self.saved.setup.ambient = [a; 3];
            self.preview.dirty = true;
        }
    }

    /// The "Style" section: the styles, and the exaggeration of "exaggerated".
    fn style_controls(&mut self, ui: &mut egui::Ui) {
        ui.horizontal_wrapped(|ui| {
            for (label, name) in STYLES {
                let current = self.saved.style.split(':').next() == Some(name);
                if theme::choice(ui, current, label).clicked() {
                    self.saved.style = name.to_owned();
                    self.preview.dirty = true;
                    self.save();
                }
            }
        });
        if self.saved.style.starts_with("exaggerated")
            && ui
                .add(
                    egui::Slider::new(&mut self.preview.exaggeration, 1.0..=10.0)
                        .text("Exaggeration"),
                )
                .changed()
        {
            self.preview.dirty = true;
        }
    }

    /// The "View" section: zoom, fit, and what a drag does.
    fn view_controls(&mut self, ui: &mut egui::Ui) {
        ui.horizontal_wrapped(|ui| {
            if theme::button(ui, "Zoom in", true).clicked() {
                self.preview.zoom = (self.preview.zoom * 1.5).min(16.0);
            }
            if theme::button(ui, "Zoom out", true).clicked() {
                self.preview.zoom = (self.preview.zoom / 1.5).max(0.5);
            }
            if theme::button(ui, "Fit", true).clicked() {
                self.preview.zoom = 1.0;
                self.preview.pan = Vec2::ZERO;
            }
        });
        ui.horizontal_wrapped(|ui| {
            ui.label("A drag");
            if theme::choice(ui, self.preview.mode == DragMode::Light, "moves the light").clicked()
            {
                self.preview.mode = DragMode::Light;
            }
            if theme::choice(ui, self.preview.mode == DragMode::Pan, "moves the tablet").clicked() {
                self.preview.mode = DragMode::Pan;
            }
        });
    }

    /// The "Save & next" section: export, retry, and on to the next side or tablet.
    fn save_controls(&mut self, ui: &mut egui::Ui, full_resolution: bool) {
        let exporting = self.side_job.as_ref().is_some_and(|j| j.name == "export");
        if theme::button(ui, "Export full resolution", full_resolution && !exporting).clicked() {
            self.export_view();
        }
        if !full_resolution {
            ui.label(
                RichText::new("Export is ready once the final full-resolution maps are.")
                    .size(17.0)
                    .color(theme::MUTED),
            );
            // The background processing failed or was interrupted: retry it.
            if self.background.is_none()
                && self.saved.capture_complete
                && theme::button(ui, "Retry full resolution", true).clicked()
            {
                self.error = None;
                self.start_processing();
            }
        }
        if let Some(p) = &self.preview.exported {
            ui.label(RichText::new(format!("Saved: {}", p.display())).size(17.0));
        }
        ui.horizontal_wrapped(|ui| {
            if theme::button(ui, "Annotate", true).clicked() {
                self.go(Screen::Annotate);
            }
            if theme::button(ui, "All sides", true).clicked() {
                self.sides.reset();
                self.go(Screen::Sides);
            }
            if theme::button(ui, "Next side", !self.busy()).clicked() {
                self.next_side();
            }
            if theme::button(ui, "Next tablet", !self.busy()).clicked() {
                self.next_tablet();
            }
        });
    }

    fn presets_dir(&self) -> PathBuf {
        self.dir.join("presets")
    }

    /// The built-in presets, then the saved ones.
    #[must_use]
    pub fn presets(&self) -> Vec<Preset> {
        let mut all = builtin_presets();
        if let Ok(entries) = std::fs::read_dir(self.presets_dir()) {
            let mut saved: Vec<Preset> = entries
                .flatten()
                .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
                .filter_map(|e| std::fs::read_to_string(e.path()).ok())
                .filter_map(|t| Preset::from_json(&t).ok())
                .collect();
            saved.sort_by(|a, b| a.name.cmp(&b.name));
            all.extend(saved);
        }
        all
    }

    fn presets_ui(&mut self, ui: &mut egui::Ui) {
        ui.label(RichText::new("Light presets").strong());
        ui.horizontal_wrapped(|ui| {
            for p in self.presets() {
                if theme::button(ui, &p.name, true).clicked() {
                    self.saved.setup = p.setup.clone();
                    self.preview.selected = 0;
                    self.preview.dirty = true;
                    self.save();
                }
            }
        });
        ui.horizontal(|ui| {
            let label = ui.label("Name");
            ui.add(
                egui::TextEdit::singleline(&mut self.preview.preset_name)
                    .hint_text("my raking light")
                    .desired_width(180.0)
                    .min_size(vec2(180.0, theme::TOUCH_PX)),
            )
            .labelled_by(label.id);
            let name = self.preview.preset_name.trim().to_owned();
            if theme::button(ui, "Save preset", !name.is_empty()).clicked() {
                self.save_preset(&name);
            }
        });
    }

    /// Saves the current lights as a named preset.
    pub fn save_preset(&mut self, name: &str) {
        let file: String = name
            .chars()
            .map(|c| {
                if c.is_alphanumeric() || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let dir = self.presets_dir();
        let path = dir.join(format!("{file}.json"));
        let text = Preset::new(name, self.saved.setup.clone()).to_json();
        let r = std::fs::create_dir_all(&dir)
            .and_then(|()| wedgelight_processing::capture::write_atomic(&path, text.as_bytes()));
        match r {
            Ok(()) => self.notice = Some(format!("Preset \"{name}\" saved.")),
            Err(e) => {
                self.error = Some(super::UserError::new(
                    format!("The preset cannot be saved to {}: {e}.", path.display()),
                    None,
                ))
            }
        }
    }

    /// Exports the current view at full resolution (PNG and its sidecar).
    pub fn export_view(&mut self) {
        let Some(results) = self.saved.results.clone() else {
            return;
        };
        let stamp = wedgelight_processing::time::now_rfc3339().replace([':', '-'], "");
        let out = export_path(&results.join("exports"), &stamp);
        let Some(view) = self.shown_view() else {
            return;
        };
        let request = wedgelight_publish::view::ExportRequest::new(results, out.clone(), view);
        self.side_job = self.spawn("export", move |tx, _| {
            if let Some(parent) = out.parent() {
                let _ = std::fs::create_dir_all(parent);
            }
            jobs::export(&request, tx);
        });
    }

    /// The sides of the current tablet that have results.
    #[must_use]
    pub fn sides_done(&self) -> Vec<String> {
        self.saved
            .sides
            .iter()
            .filter(|s| s.museum_number == self.saved.museum_number)
            .map(|s| s.side.clone())
            .collect()
    }

    /// The next side of the same tablet.
    pub fn next_side(&mut self) {
        let done = self.sides_done();
        if let Some(next) = SIDES.iter().find(|s| !done.iter().any(|d| d == *s)) {
            self.saved.side = (*next).to_owned();
        }
        self.clear_side();
    }

    /// A new tablet.
    pub fn next_tablet(&mut self) {
        self.saved.museum_number.clear();
        self.saved.side = SIDES[0].to_owned();
        self.clear_side();
    }

    fn clear_side(&mut self) {
        self.saved.capture = None;
        self.saved.capture_complete = false;
        self.saved.results = None;
        self.maps = None;
        self.background = None;
        self.background_progress = None;
        self.preview = PreviewUi::default();
        self.preview_after_last_frame_s = None;
        self.go(Screen::Tablet);
    }
}

/// `exports/view-STAMP.png`, or `-2`, `-3`... when taken: two exports
/// within a second are two files, never one over the other.
fn export_path(exports: &std::path::Path, stamp: &str) -> std::path::PathBuf {
    (1..=1000)
        .map(|n| match n {
            1 => exports.join(format!("view-{stamp}.png")),
            n => exports.join(format!("view-{stamp}-{n}.png")),
        })
        .find(|p| std::fs::symlink_metadata(p).is_err())
        .unwrap_or_else(|| exports.join(format!("view-{stamp}.png")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_export_in_the_same_second_keeps_the_first() {
        let dir = tempfile::tempdir().expect("tmp");
        let first = export_path(dir.path(), "20261221T200000Z");
        std::fs::write(&first, "first").expect("write");
        let second = export_path(dir.path(), "20261221T200000Z");
        assert_ne!(first, second);
        assert!(
            second.ends_with("view-20261221T200000Z-2.png"),
            "{second:?}"
        );
    }

    #[test]
    fn a_light_handle_and_its_direction_agree() {
        let (c, r) = (pos2(400.0, 300.0), 200.0);
        // Straight overhead at the centre; upper left is -x, +y (y up).
        assert_eq!(direction_at(c, c, r), [0.0, 0.0, 1.0]);
        let d = direction_at(pos2(300.0, 200.0), c, r);
        assert!(d[0] < 0.0 && d[1] > 0.0 && d[2] > 0.0, "{d:?}");
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        assert!((n - 1.0).abs() < 1e-5);
        let h = handle_at(d, c, r);
        assert!(
            (h.x - 300.0).abs() < 1e-3 && (h.y - 200.0).abs() < 1e-3,
            "{h:?}"
        );
        // Beyond the rim the light stays 12° or more above the tablet.
        let low = direction_at(pos2(400.0 + 5.0 * r, 300.0), c, r);
        assert!(low[2] >= (12f32).to_radians().sin() - 1e-4, "{low:?}");
        assert!(low[0] > 0.97 && low[1].abs() < 1e-6);
    }
}
