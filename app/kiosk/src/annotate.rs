//! Annotation on the relit view: draw a box or a polygon, type a reading,
//! a transliteration line or a comment, and it is stored (with the light
//! setup it was made under) in the annotation database through the
//! `annotations` plugin. The list jumps to any annotation; the sides screen
//! shows every side's. Database calls run on the `wedgelight-annotations`
//! thread, so a database busy with another writer never stalls the UI.

use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, Sender};

use egui::{pos2, vec2, Color32, Rect, RichText, Sense, Stroke};
use serde_json::{json, Value};
use wedgelight_plugin_api::store::{Table, TabletQuery};

use wedgelight_core::store::{record_id, Store, StoreError};

use super::theme;
use super::{KioskApp, Screen};

/// What the UI asks of the database thread.
#[derive(Debug, Clone)]
pub enum DbRequest {
    /// Find or make the tablet and side, and list the side's annotations.
    OpenSide {
        museum_number: String,
        side: String,
        source: String,
        results: String,
    },
    /// Store an annotation on a side, then list the side's again.
    Put {
        side_id: i64,
        annotation: Value,
        author: String,
    },
    /// Every annotation of every side of a tablet, by side name.
    AllSides { museum_number: String },
}

/// What it answers.
#[derive(Debug, Clone)]
pub enum DbAnswer {
    Side {
        side_id: i64,
        annotations: Vec<Value>,
    },
    AllSides(Vec<(String, Vec<Value>)>),
    Failed(String),
}

/// The database thread's handle.
#[derive(Debug)]
pub struct Db {
    tx: Sender<DbRequest>,
    rx: Receiver<DbAnswer>,
    pub pending: usize,
}

impl Db {
    /// Starts the thread over the database file `path`; it wakes the ui
    /// through `waker` after each answer.
    pub fn start(path: PathBuf, waker: super::jobs::Waker) -> Result<Self, String> {
        // Requests come one per user action, and each answer is read on the
        // next frame, which the answer itself wakes: neither side can run far
        // ahead, so the channels stay small without a bound.
        let (tx, req_rx) = mpsc::channel::<DbRequest>();
        let (ans_tx, rx) = mpsc::channel();
        std::thread::Builder::new()
            .name("wedgelight-annotations".into())
            .spawn(move || serve(&path, &req_rx, &ans_tx, &waker))
            .map_err(|e| format!("the annotation thread cannot start: {e}"))?;
        Ok(Self { tx, rx, pending: 0 })
    }

    pub fn send(&mut self, r: DbRequest) {
        if self.tx.send(r).is_ok() {
            self.pending += 1;
        }
    }

    pub fn poll(&mut self) -> Vec<DbAnswer> {
        let out: Vec<DbAnswer> = self.rx.try_iter().collect();
        self.pending = self.pending.saturating_sub(out.len());
        out
    }
}

fn serve(
    path: &std::path::Path,
    rx: &Receiver<DbRequest>,
    tx: &Sender<DbAnswer>,
    waker: &super::jobs::Waker,
) {
    let host = wedgelight_core::plugins::PluginDirs::default().host();
    let Some(plugin) = Store::plugin(&host) else {
        let _ = tx.send(DbAnswer::Failed(
            "the annotation store plugin `annotations` was not found beside the kiosk; annotations cannot be saved".into(),
        ));
        waker.wake();
        return;
    };
    // Dropped when the UI hangs up: closing checkpoints the WAL.
    let store = Store::new(plugin, path.display().to_string());
    for req in rx {
        let answer = answer(&store, req).map_err(|e| match e {
            StoreError::Refused(said) => said,
            StoreError::Json { error, .. } => {
                format!("the annotation store answered with invalid JSON: {error}")
            }
        });
        if tx.send(answer.unwrap_or_else(DbAnswer::Failed)).is_err() {
            break;
        }
        waker.wake();
    }
}

fn answer(store: &Store<'_>, req: DbRequest) -> Result<DbAnswer, StoreError> {
    match req {
        DbRequest::OpenSide {
            museum_number,
            side,
            source,
            results,
        } => {
            let tid = match find_tablet(store, &museum_number)? {
                Some(id) => id,
                None => {
                    let record = json!({ "museum_number": museum_number });
                    store.put(Table::Tablets, record, Some("kiosk"))?.id
                }
            };
            let existing = store
                .list_sides(Some(tid))?
                .iter()
                .find(|s| s.get("side").and_then(Value::as_str) == Some(side.as_str()))
                .and_then(record_id);
            let side_id = match existing {
                Some(id) => id,
                None => {
                    let record = json!({ "tablet_id": tid, "side": side, "source": source, "results": results });
                    store.put(Table::Sides, record, Some("kiosk"))?.id
                }
            };
            Ok(DbAnswer::Side {
                side_id,
                annotations: store.side_annotations(side_id)?,
            })
        }
        DbRequest::Put {
            side_id,
            annotation,
            author,
        } => {
            store.put(Table::Annotations, annotation, Some(&author))?;
            Ok(DbAnswer::Side {
                side_id,
                annotations: store.side_annotations(side_id)?,
            })
        }
        DbRequest::AllSides { museum_number } => {
            let mut all = Vec::new();
            if let Some(tid) = find_tablet(store, &museum_number)? {
                for s in store.list_sides(Some(tid))? {
                    let name = s
                        .get("side")
                        .and_then(Value::as_str)
                        .unwrap_or("?")
                        .to_owned();
                    if let Some(id) = record_id(&s) {
                        all.push((name, store.side_annotations(id)?));
                    }
                }
            }
            Ok(DbAnswer::AllSides(all))
        }
    }
}

/// The id of the tablet with this museum number, if there is one.
fn find_tablet(store: &Store<'_>, museum: &str) -> Result<Option<i64>, StoreError> {
    let found = store.find_tablets(TabletQuery {
        museum_number: Some(museum.to_owned()),
        ..TabletQuery::default()
    })?;
    Ok(found.first().and_then(record_id))
}

/// The kinds of text, as (button, record kind).
pub const KINDS: [(&str, &str); 3] = [
    ("Sign reading", "reading"),
    ("Transliteration", "transliteration"),
    ("Comment", "comment"),
];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Tool {
    #[default]
    Box,
    Polygon,
}

/// The annotation screen's state.
#[derive(Debug, Default)]
pub struct AnnotateUi {
    pub db: Option<Db>,
    pub tool: Tool,
    /// The region being drawn, in image pixels.
    pub points: Vec<[f32; 2]>,
    drag_from: Option<[f32; 2]>,
    pub text: String,
    pub kind: usize,
    pub author: String,
    pub side_id: Option<i64>,
    pub annotations: Vec<Value>,
    /// Annotations of every side of the tablet (the sides screen).
    pub all_sides: Vec<(String, Vec<Value>)>,
    pub selected: Option<i64>,
    opened_for: Option<(String, String)>,
    /// Wakes the ui when the database thread answers.
    waker: super::jobs::Waker,
}

impl AnnotateUi {
    /// The annotation screen's state; `waker` wakes the ui on each answer.
    #[must_use]
    pub fn new(waker: super::jobs::Waker) -> Self {
        Self {
            waker,
            ..Self::default()
        }
    }

    fn db(&mut self, dir: &std::path::Path) -> Result<&mut Db, String> {
        if self.db.is_none() {
            self.db = Some(Db::start(
                dir.join("annotations.sqlite"),
                self.waker.clone(),
            )?);
        }
        self.db.as_mut().ok_or_else(|| "no database".to_owned())
    }

    /// The region being drawn, as a record region.
    #[must_use]
    pub fn region(&self) -> Option<Value> {
        match self.tool {
            Tool::Box if self.points.len() == 2 => {
                let [a, b] = [self.points[0], self.points[1]];
                let (x, y) = (a[0].min(b[0]), a[1].min(b[1]));
                let (w, h) = ((a[0] - b[0]).abs(), (a[1] - b[1]).abs());
                (w >= 1.0 && h >= 1.0)
                    .then(|| json!({ "box": [x.round(), y.round(), w.round(), h.round()] }))
            }
            Tool::Polygon if self.points.len() >= 3 => Some(json!({
                "polygon": self.points.iter().map(|p| [p[0].round(), p[1].round()]).collect::<Vec<_>>()
            })),
            _ => None,
        }
    }
}

/// A record region's outline, in image pixels.
#[must_use]
pub fn outline(region: &Value) -> Vec<[f32; 2]> {
    let num = |v: &Value| v.as_f64().unwrap_or(0.0) as f32;
    if let Some(b) = region.get("box").and_then(Value::as_array) {
        if b.len() == 4 {
            let (x, y, w, h) = (num(&b[0]), num(&b[1]), num(&b[2]), num(&b[3]));
            return vec![[x, y], [x + w, y], [x + w, y + h], [x, y + h]];
        }
    }
    region
        .get("polygon")
        .and_then(Value::as_array)
        .map(|pts| {
            pts.iter()
                .filter_map(Value::as_array)
                .filter(|p| p.len() == 2)
                .map(|p| [num(&p[0]), num(&p[1])])
                .collect()
        })
        .unwrap_or_default()
}

/// Where image pixel `p` of a picture of `image_size` shown in `shown` is on screen.
#[must_use]
pub fn image_to_screen(shown: Rect, image_size: [usize; 2], p: [f32; 2]) -> egui::Pos2 {
    pos2(
        shown.min.x + p[0] / image_size[0].max(1) as f32 * shown.width(),
        shown.min.y + p[1] / image_size[1].max(1) as f32 * shown.height(),
    )
}

/// Draws annotation outlines over a picture of `image_size` shown in `shown`.
pub fn draw_outlines(
    painter: &egui::Painter,
    shown: Rect,
    image_size: [usize; 2],
    annotations: &[Value],
    selected: Option<i64>,
) {
    let to_screen = |p| image_to_screen(shown, image_size, p);
    for a in annotations {
        let pts: Vec<egui::Pos2> = a
            .get("region")
            .map(outline)
            .unwrap_or_default()
            .into_iter()
            .map(to_screen)
            .collect();
        if pts.len() < 2 {
            continue;
        }
        let is_sel = a
            .get("id")
            .and_then(Value::as_i64)
            .is_some_and(|id| Some(id) == selected);
        let colour = if is_sel {
            theme::ACCENT
        } else {
            Color32::from_rgb(80, 220, 255)
        };
        let mut closed = pts.clone();
        closed.push(pts[0]);
        painter.add(egui::Shape::line(
            closed,
            Stroke::new(if is_sel { 4.0 } else { 2.5 }, colour),
        ));
    }
}

fn summary(a: &Value) -> String {
    let kind = a
        .pointer("/body/kind")
        .and_then(Value::as_str)
        .unwrap_or("note");
    let text = a
        .pointer("/body/text")
        .and_then(Value::as_str)
        .unwrap_or("");
    let short: String = text.chars().take(40).collect();
    format!(
        "{kind}: {short}{}",
        if text.chars().count() > 40 { "…" } else { "" }
    )
}

impl KioskApp {
    /// Collects the database thread's answers.
    pub(super) fn poll_annotations(&mut self) {
        let Some(db) = &mut self.annotate.db else {
            return;
        };
        for a in db.poll() {
            match a {
                DbAnswer::Side {
                    side_id,
                    annotations,
                } => {
                    self.annotate.side_id = Some(side_id);
                    self.annotate.annotations = annotations;
                }
                DbAnswer::AllSides(all) => self.annotate.all_sides = all,
                DbAnswer::Failed(e) => self.error = Some(super::UserError::new(e, None)),
            }
        }
    }

    fn open_side_in_db(&mut self) {
        let key = (self.saved.museum_number.clone(), self.saved.side.clone());
        if self.annotate.opened_for.as_ref() == Some(&key) {
            return;
        }
        self.annotate.opened_for = Some(key);
        self.annotate.side_id = None;
        self.annotate.annotations.clear();
        let source = self
            .saved
            .capture
            .as_ref()
            .map(|c| c.display().to_string())
            .unwrap_or_default();
        let results = self
            .saved
            .results
            .as_ref()
            .map(|c| c.display().to_string())
            .unwrap_or_default();
        let req = DbRequest::OpenSide {
            museum_number: self.saved.museum_number.clone(),
            side: self.saved.side.clone(),
            source,
            results,
        };
        match self.annotate.db(&self.dir) {
            Ok(db) => db.send(req),
            Err(e) => self.error = Some(super::UserError::new(e, None)),
        }
    }

    /// Asks for every side's annotations (the sides screen).
    pub(super) fn load_all_sides_annotations(&mut self) {
        let req = DbRequest::AllSides {
            museum_number: self.saved.museum_number.clone(),
        };
        match self.annotate.db(&self.dir) {
            Ok(db) => db.send(req),
            Err(e) => self.error = Some(super::UserError::new(e, None)),
        }
    }

    /// Stores the region drawn and the note typed.
    pub fn save_annotation(&mut self) {
        let (Some(region), Some(side_id)) = (self.annotate.region(), self.annotate.side_id) else {
            return;
        };
        let text = self.annotate.text.trim().to_owned();
        if text.is_empty() {
            return;
        }
        let kind = KINDS[self.annotate.kind.min(KINDS.len() - 1)].1;
        let author = if self.annotate.author.trim().is_empty() {
            "kiosk".to_owned()
        } else {
            self.annotate.author.trim().to_owned()
        };
        let annotation = json!({
            "side_id": side_id,
            "region": region,
            "body": { "kind": kind, "text": text, "language": if kind == "comment" { "en" } else { "akk-Latn" } },
            "author": author,
            "created": wedgelight_processing::time::now_rfc3339(),
            // What the annotator saw: the lights and the style.
            "light_setup": self.saved.setup,
            "style": self.style_name(),
        });
        let req = DbRequest::Put {
            side_id,
            annotation,
            author,
        };
        match self.annotate.db(&self.dir) {
            Ok(db) => db.send(req),
            Err(e) => self.error = Some(super::UserError::new(e, None)),
        }
        self.annotate.points.clear();
        self.annotate.text.clear();
        self.notice = Some("Annotation saved.".into());
    }

    pub(super) fn annotate_screen(&mut self, ui: &mut egui::Ui) {
        self.open_side_in_db();
        let Some(maps) = self.maps.clone() else {
            ui.heading("No result to annotate yet");
            return;
        };
        ui.heading(format!(
            "Annotate {} · {}",
            self.saved.museum_number, self.saved.side
        ));
        if maps.kind != super::live::MapsKind::Final {
            ui.label(RichText::new("Annotation opens once the final full-resolution maps are ready (regions are saved with them).").color(theme::ACCENT));
            if let Some((stage, done, total, eta)) = &self.background_progress {
                theme::progress(ui, stage, *done, *total, *eta);
            }
            if theme::primary(ui, "Back to relighting", true).clicked() {
                self.go(Screen::Preview);
            }
            return;
        }
        let avail = ui.available_size();
        let controls_w = 400.0_f32.min(avail.x * 0.4);
        ui.horizontal_top(|ui| {
            let (rect, resp) = ui.allocate_exact_size(
                vec2(avail.x - controls_w - 16.0, avail.y),
                Sense::click_and_drag(),
            );
            let shown = self.draw_relit(ui, rect);
            if let Some(shown) = shown {
                self.draw_region_input(ui, rect, shown, &resp, [maps.width, maps.height]);
            }
            ui.vertical(|ui| {
                egui::ScrollArea::vertical()
                    .id_salt("annotate-controls")
                    .max_height(avail.y)
                    .scroll_bar_visibility(egui::scroll_area::ScrollBarVisibility::AlwaysVisible)
                    .show(ui, |ui| {
                        // Room for the scroll bar at the screen's edge.
                        ui.set_width(controls_w - 36.0);
                        self.annotate_controls(ui, [maps.width, maps.height], rect);
                    });
            });
        });
    }

    fn draw_region_input(
        &mut self,
        ui: &egui::Ui,
        rect: Rect,
        shown: Rect,
        resp: &egui::Response,
        size: [usize; 2],
    ) {
        let to_image = |p: egui::Pos2| {
            [
                ((p.x - shown.min.x) / shown.width() * size[0] as f32).clamp(0.0, size[0] as f32),
                ((p.y - shown.min.y) / shown.height() * size[1] as f32).clamp(0.0, size[1] as f32),
            ]
        };
        match self.annotate.tool {
            Tool::Box => {
                if resp.drag_started() {
                    if let Some(p) = resp.interact_pointer_pos() {
                        self.annotate.drag_from = Some(to_image(p));
                    }
                }
                if let (Some(from), Some(p)) =
                    (self.annotate.drag_from, resp.interact_pointer_pos())
                {
                    if resp.dragged() || resp.drag_stopped() {
                        self.annotate.points = vec![from, to_image(p)];
                    }
                }
                if resp.drag_stopped() {
                    self.annotate.drag_from = None;
                }
            }
            Tool::Polygon => {
                if resp.clicked() {
                    if let Some(p) = resp.interact_pointer_pos() {
                        self.annotate.points.push(to_image(p));
                    }
                }
            }
        }
        let painter = ui.painter_at(rect);
        draw_outlines(
            &painter,
            shown,
            size,
            &self.annotate.annotations,
            self.annotate.selected,
        );
        // The region being drawn.
        let to_screen = |p| image_to_screen(shown, size, p);
        let pts: Vec<egui::Pos2> = match (self.annotate.tool, self.annotate.points.len()) {
            (Tool::Box, 2) => outline(&{
                let [a, b] = [self.annotate.points[0], self.annotate.points[1]];
                let corners = [
                    a[0].min(b[0]),
                    a[1].min(b[1]),
                    (a[0] - b[0]).abs(),
                    (a[1] - b[1]).abs(),
                ];
                json!({ "box": corners })
            })
            .into_iter()
            .map(to_screen)
            .collect(),
            _ => self
                .annotate
                .points
                .iter()
                .copied()
                .map(to_screen)
                .collect(),
        };
        for p in &pts {
            painter.circle_filled(*p, 6.0, theme::ACCENT);
        }
        if pts.len() >= 2 {
            let mut line = pts.clone();
            if self.annotate.tool == Tool::Box || pts.len() >= 3 {
                line.push(pts[0]);
            }
            painter.add(egui::Shape::line(line, Stroke::new(3.0, theme::ACCENT)));
        }
    }

    fn annotate_controls(&mut self, ui: &mut egui::Ui, size: [usize; 2], rect: Rect) {
        ui.label(RichText::new("Draw").strong());
        ui.horizontal_wrapped(|ui| {
            if theme::choice(ui, self.annotate.tool == Tool::Box, "Box").clicked() {
                self.annotate.tool = Tool::Box;
                self.annotate.points.clear();
            }
            if theme::choice(ui, self.annotate.tool == Tool::Polygon, "Polygon").clicked() {
                self.annotate.tool = Tool::Polygon;
                self.annotate.points.clear();
            }
            if theme::button(ui, "Clear region", !self.annotate.points.is_empty()).clicked() {
                self.annotate.points.clear();
            }
        });
        ui.label(
            RichText::new(match self.annotate.tool {
                Tool::Box => "Drag across the signs to draw a box.",
                Tool::Polygon => "Tap the corners one by one (three or more).",
            })
            .size(18.0)
            .color(theme::MUTED),
        );
        ui.horizontal_wrapped(|ui| {
            for (i, (label, _)) in KINDS.iter().enumerate() {
                if theme::choice(ui, self.annotate.kind == i, label).clicked() {
                    self.annotate.kind = i;
                }
            }
        });
        let label = ui.label("Note");
        ui.add(
            egui::TextEdit::multiline(&mut self.annotate.text)
                .hint_text("e.g. {d}UTU ša₂-ṭu-ur")
                .desired_rows(2)
                .desired_width(f32::INFINITY),
        )
        .labelled_by(label.id);
        let ready = self.annotate.region().is_some()
            && !self.annotate.text.trim().is_empty()
            && self.annotate.side_id.is_some();
        if theme::primary(ui, "Save annotation", ready).clicked() {
            self.save_annotation();
        }
        ui.horizontal(|ui| {
            let label = ui.label("Your name");
            ui.add(
                egui::TextEdit::singleline(&mut self.annotate.author)
                    .desired_width(180.0)
                    .min_size(vec2(180.0, theme::TOUCH_PX)),
            )
            .labelled_by(label.id);
        });
        ui.separator();
        ui.label(
            RichText::new(format!(
                "Annotations on this side ({})",
                self.annotate.annotations.len()
            ))
            .strong(),
        );
        let list = self.annotate.annotations.clone();
        for a in &list {
            let id = a.get("id").and_then(Value::as_i64);
            if theme::choice(
                ui,
                id.is_some() && id == self.annotate.selected,
                &summary(a),
            )
            .clicked()
            {
                self.annotate.selected = id;
                // Jump: centre the region and zoom in on it.
                let pts = a.get("region").map(outline).unwrap_or_default();
                if !pts.is_empty() {
                    let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
                    for p in &pts {
                        for k in 0..2 {
                            lo[k] = lo[k].min(p[k]);
                            hi[k] = hi[k].max(p[k]);
                        }
                    }
                    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
                    let extent = ((hi[0] - lo[0]) / size[0] as f32)
                        .max((hi[1] - lo[1]) / size[1] as f32)
                        .max(0.02);
                    self.preview.zoom = (0.4 / extent).clamp(1.0, 16.0);
                    let fit = (rect.width() / size[0] as f32).min(rect.height() / size[1] as f32)
                        * self.preview.zoom;
                    self.preview.pan = vec2(
                        (size[0] as f32 / 2.0 - centre[0]) * fit,
                        (size[1] as f32 / 2.0 - centre[1]) * fit,
                    );
                }
            }
        }
        ui.separator();
        if theme::button(ui, "Fit view", true).clicked() {
            self.preview.zoom = 1.0;
            self.preview.pan = egui::Vec2::ZERO;
        }
        if theme::button(ui, "Back to relighting", true).clicked() {
            self.go(Screen::Preview);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wait(db: &mut Db) -> DbAnswer {
        for _ in 0..2000 {
            if let Some(a) = db.poll().into_iter().next() {
                return a;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        panic!("the annotation thread did not answer");
    }

    /// The kiosk's database thread against the real plugin (built by
    /// `cargo build --workspace`, found beside the test binaries' folder).
    #[test]
    fn annotations_are_stored_per_side_and_listed_for_every_side() {
        let plugins = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/debug");
        if !plugins.join("libwedgelight_plugin_annotations.so").exists() {
            eprintln!("SKIPPED: the annotations plugin is not built (cargo build --workspace)");
            return;
        }
        std::env::set_var("WEDGELIGHT_PLUGINS", &plugins);
        let dir = tempfile::tempdir().expect("tmp");
        let mut db = Db::start(
            dir.path().join("a.sqlite"),
            super::super::jobs::Waker::default(),
        )
        .expect("start");
        let open = |side: &str| DbRequest::OpenSide {
            museum_number: "BM 92670".into(),
            side: side.into(),
            source: format!("/captures/{side}"),
            results: String::new(),
        };
        db.send(open("obverse"));
        let DbAnswer::Side {
            side_id,
            annotations,
        } = wait(&mut db)
        else {
            panic!("no side");
        };
        assert!(annotations.is_empty());
        let text = "ᵈUTU ša₂ ṭup-pí ḫa-am-mu-ra-pí₃";
        db.send(DbRequest::Put {
            side_id,
            annotation: json!({"side_id": side_id, "region": {"box": [1, 2, 30, 40]},
                "body": {"kind": "transliteration", "text": text}, "light_setup": {"lights": []}}),
            author: "M. Šulgi".into(),
        });
        let DbAnswer::Side { annotations, .. } = wait(&mut db) else {
            panic!("no list");
        };
        assert_eq!(annotations.len(), 1);
        assert_eq!(
            annotations[0].pointer("/body/text").and_then(Value::as_str),
            Some(text)
        );
        // Opening the same side again finds it; the reverse is a new side of the same tablet.
        db.send(open("obverse"));
        let DbAnswer::Side {
            side_id: again,
            annotations,
        } = wait(&mut db)
        else {
            panic!("no side");
        };
        assert_eq!((again, annotations.len()), (side_id, 1));
        db.send(open("reverse"));
        let DbAnswer::Side { side_id: rev, .. } = wait(&mut db) else {
            panic!("no side");
        };
        assert_ne!(rev, side_id);
        db.send(DbRequest::AllSides {
            museum_number: "BM 92670".into(),
        });
        let DbAnswer::AllSides(all) = wait(&mut db) else {
            panic!("no sides");
        };
        let names: Vec<(&str, usize)> = all.iter().map(|(n, a)| (n.as_str(), a.len())).collect();
        assert_eq!(names, vec![("obverse", 1), ("reverse", 0)]);
        let region = outline(&annotations_of(&all, "obverse")[0]["region"]);
        assert_eq!(
            region,
            vec![[1.0, 2.0], [31.0, 2.0], [31.0, 42.0], [1.0, 42.0]]
        );
    }

    fn annotations_of<'a>(all: &'a [(String, Vec<Value>)], side: &str) -> &'a [Value] {
        all.iter()
            .find(|(n, _)| n == side)
            .map(|(_, a)| &a[..])
            .unwrap_or(&[])
    }
}
