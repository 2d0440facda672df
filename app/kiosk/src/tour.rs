//! `wedgelight kiosk --tour DIR`: the kiosk walks itself through every
//! screen on simulated hardware and saves a screenshot of each, for
//! docs/kiosk.md (`scripts/screenshots.sh` runs it under Xvfb).

use std::path::PathBuf;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use super::{KioskApp, Screen};

#[derive(Debug)]
pub struct Tour {
    dir: PathBuf,
    step: usize,
    since: Instant,
    /// A screenshot asked for and not yet written.
    pending: Arc<Mutex<Option<String>>>,
    pub done: bool,
}

impl Tour {
    #[must_use]
    pub fn new(dir: PathBuf) -> Self {
        Self {
            dir,
            step: 0,
            since: Instant::now(),
            pending: Arc::new(Mutex::new(None)),
            done: false,
        }
    }
}

fn shoot(app: &mut KioskApp, ctx: &egui::Context, name: &str) {
    let Some(t) = &mut app.tour else {
        return;
    };
    let path = t.dir.join(format!("{name}.png"));
    *t.pending.lock().unwrap_or_else(PoisonError::into_inner) = Some(name.to_owned());
    let pending = Arc::clone(&t.pending);
    let ctx2 = ctx.clone();
    ctx.send_viewport_cmd(egui::ViewportCommand::Screenshot(
        egui::ScreenshotCallback::new(move |img| {
            let (w, h) = (img.size[0] as u32, img.size[1] as u32);
            let bytes: Vec<u8> = img.pixels.iter().flat_map(|c| c.to_array()).collect();
            if let Some(buf) = image::RgbaImage::from_raw(w, h, bytes) {
                if let Err(e) = buf.save(&path) {
                    eprintln!(
                        "wedgelight: the screenshot {} cannot be written: {e}",
                        path.display()
                    );
                }
            }
            *pending.lock().unwrap_or_else(PoisonError::into_inner) = None;
            ctx2.request_repaint();
        }),
    ));
}

/// The relight screen's lights in its screenshot: a warm key light from the
/// upper left and a cool fill from the lower right.
fn two_lights() -> wedgelight_processing::relight::LightSetup {
    use wedgelight_processing::relight::{Light, LightSetup};
    LightSetup {
        lights: vec![
            Light {
                direction: [-0.75, 0.45, 0.48],
                colour: [1.0, 0.8, 0.55],
                intensity: 1.0,
            },
            Light {
                direction: [0.7, -0.3, 0.65],
                colour: [0.65, 0.8, 1.0],
                intensity: 0.4,
            },
        ],
        ambient: [0.03; 3],
    }
}

/// One tick of the tour: wait for the screen to settle, shoot, act.
pub fn step(app: &mut KioskApp, ctx: &egui::Context) {
    ctx.request_repaint_after(Duration::from_millis(100));
    let Some(t) = &app.tour else {
        return;
    };
    if t.pending
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .is_some()
        || t.done
    {
        return;
    }
    let settled = t.since.elapsed() > Duration::from_millis(1200);
    let step = t.step;
    let mut next = false;
    match step {
        0 if settled => {
            let _ = std::fs::create_dir_all(&t.dir);
            shoot(app, ctx, "1-hardware");
            next = true;
        }
        1 if settled => {
            app.go(Screen::Calibration);
            app.saved.hardware.exposure_ms = 0.0;
            app.start_exposure_check();
            next = true;
        }
        2 if settled && app.job.is_none() && app.exposure.is_some() => {
            shoot(app, ctx, "2-calibration");
            next = true;
        }
        3 if settled => {
            app.start_calibration();
            next = true;
        }
        4 if app.saved.screen == Screen::Tablet && app.job.is_none() => {
            app.saved.museum_number = "BM 92670".into();
            next = true;
        }
        5 if settled => {
            shoot(app, ctx, "3-tablet");
            next = true;
        }
        6 if settled => {
            app.start_capture(false);
            next = true;
        }
        7 if app
            .progress
            .as_ref()
            .is_some_and(|p| p.1 * 2 >= p.2 && p.2 > 0) =>
        {
            shoot(app, ctx, "4-capture");
            next = true;
        }
        8 if app.saved.screen == Screen::Processing || app.saved.screen == Screen::Preview => {
            if app.saved.screen == Screen::Processing {
                shoot(app, ctx, "5-processing");
            }
            next = true;
        }
        9 if app.saved.screen == Screen::Preview
            && app.preview.has_picture()
            && app.saved.results.is_some() =>
        {
            app.saved.setup = two_lights();
            app.saved.style = "wet".into();
            app.preview.invalidate();
            next = true;
        }
        10 if settled && !app.preview.waiting() => {
            shoot(app, ctx, "6-relight");
            next = true;
        }
        11 if settled => {
            app.go(Screen::Annotate);
            next = true;
        }
        12 if settled && app.annotate.side_id.is_some() => {
            if let Some(m) = &app.maps {
                let (w, h) = (m.width as f32, m.height as f32);
                app.annotate.points = vec![[0.18 * w, 0.28 * h], [0.52 * w, 0.42 * h]];
            }
            app.annotate.kind = 1;
            app.annotate.text = "ᵈUTU ša₂ ṭup-pí ḫa-am-mu-ra-pí".into();
            app.annotate.author = "M. Šulgi".into();
            app.save_annotation();
            // A second one, drawn and not yet saved, to show the tools.
            next = true;
        }
        13 if settled && !app.annotate.annotations.is_empty() => {
            if let Some(m) = &app.maps {
                let (w, h) = (m.width as f32, m.height as f32);
                app.annotate.tool = super::annotate::Tool::Polygon;
                app.annotate.points = vec![
                    [0.55 * w, 0.55 * h],
                    [0.75 * w, 0.52 * h],
                    [0.78 * w, 0.68 * h],
                    [0.58 * w, 0.7 * h],
                ];
            }
            app.annotate.kind = 2;
            app.annotate.text = "erased sign, collate".into();
            next = true;
        }
        14 if settled => {
            shoot(app, ctx, "7-annotate");
            next = true;
        }
        // The reverse too, so that the sides can be seen side by side.
        15 if settled => {
            app.annotate.points.clear();
            app.annotate.text.clear();
            app.next_side();
            app.start_capture(false);
            next = true;
        }
        16 if app.saved.screen == Screen::Preview && app.saved.results.is_some() => {
            app.sides.reset();
            app.go(Screen::Sides);
            next = true;
        }
        17 if settled && app.sides.shown() > 1 => {
            shoot(app, ctx, "8-sides");
            next = true;
        }
        18 if settled => {
            if let Some(t) = &mut app.tour {
                t.done = true;
            }
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
        _ => {}
    }
    if next {
        if let Some(t) = &mut app.tour {
            t.step += 1;
            t.since = Instant::now();
        }
    }
}
