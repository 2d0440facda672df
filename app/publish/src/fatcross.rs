//! Every side of a tablet in one picture, the CDLI's "fatcross": each side
//! relit exactly as `wedgelight relight` renders it, at one scale, with a
//! scale bar and the museum number. The layout and the edges' capture
//! convention are `wedgelight_formats::fatcross`'s; `wedgelight
//! fatcross` and the kiosk's sides screen both make it here.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;
use wedgelight_formats::fatcross::{self, Layout, Side, SideSize};

use crate::view::{ViewRenderer, ViewSpec};
use wedgelight_core::plugins::PluginDirs;
use wedgelight_core::{Error, Setting};

/// A fatcross to make.
#[derive(Debug, Clone)]
pub struct FatcrossRequest {
    /// Each side's `process` result folder (normals.exr, albedo.exr,
    /// report.json), one per side; the obverse must be among them.
    pub sides: Vec<(Side, PathBuf)>,
    /// The picture to write: .png or .tif/.tiff (8-bit sRGB).
    pub out: PathBuf,
    /// The view of every side, as the obverse is lit on the page.
    pub view: ViewSpec,
    /// Every side's scale, overriding what their reports and captures record.
    pub mm_per_pixel: Option<f64>,
    /// The text under the picture (default: the capture manifest's museum number).
    pub museum_number: Option<String>,
    /// Render on the GPU.
    pub gpu: bool,
    pub plugins: PluginDirs,
}

impl FatcrossRequest {
    /// These sides (the first folder given for each), lit and drawn as
    /// `view`, with default plugins, on the CPU, at the scale the sides
    /// record: what the kiosk makes. `None` without the obverse.
    #[must_use]
    pub fn new(
        sides: &[(Side, PathBuf)],
        view: ViewSpec,
        museum_number: Option<String>,
        out: PathBuf,
    ) -> Option<Self> {
        let request = Self {
            sides: sides.to_vec(),
            out,
            view,
            mm_per_pixel: None,
            museum_number,
            gpu: false,
            plugins: PluginDirs::default(),
        };
        request
            .sides
            .iter()
            .any(|(s, _)| *s == Side::Obverse)
            .then_some(request)
    }

    /// The sides in the order they are rendered (the obverse first), one each.
    fn ordered_sides(&self) -> Vec<(Side, PathBuf)> {
        Side::ALL
            .into_iter()
            .filter_map(|side| self.sides.iter().find(|(s, _)| *s == side).cloned())
            .collect()
    }
}

/// What one side's folder says about it.
#[derive(Debug, Clone)]
struct SideInfo {
    side: Side,
    results: PathBuf,
    width: usize,
    height: usize,
    mm_per_pixel: Option<f64>,
    museum_number: Option<String>,
}

/// The capture manifest a report names, when it can be found.
fn manifest_of(results: &Path, report: &serde_json::Value) -> Option<serde_json::Value> {
    let input = PathBuf::from(report.get("input")?.as_str()?);
    if input.file_name()? != wedgelight_processing::capture::MANIFEST_NAME {
        return None;
    }
    // As recorded (absolute, or relative to where `process` ran), else
    // relative to the folder beside the results.
    let beside = results.parent().map(|p| p.join(&input));
    [Some(input), beside]
        .into_iter()
        .flatten()
        .find_map(|p| std::fs::read_to_string(p).ok())
        .and_then(|t| serde_json::from_str(&t).ok())
}

fn positive(v: Option<&serde_json::Value>) -> Option<f64> {
    v.and_then(serde_json::Value::as_f64)
        .filter(|v| *v > 0.0 && v.is_finite())
}

fn read_side(side: Side, results: &Path) -> Result<SideInfo, Error> {
    if !results.is_dir() {
        return Err(Error::new(format!(
            "the {side} folder {} does not exist",
            results.display()
        )));
    }
    let report_path = results.join("report.json");
    let text = std::fs::read_to_string(&report_path).map_err(|e| {
        Error::new(format!(
            "the {side} folder {} has no readable report.json ({e}); give a finished `wedgelight process` result",
            results.display()
        ))
    })?;
    let report: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        Error::new(format!(
            "the {side}'s report {} is not JSON ({e})",
            report_path.display()
        ))
    })?;
    let dim = |key: &str| {
        report
            .get(key)
            .and_then(serde_json::Value::as_u64)
            .and_then(|v| usize::try_from(v).ok())
            .ok_or_else(|| {
                Error::new(format!(
                    "the {side}'s report {} has no {key}",
                    report_path.display()
                ))
            })
    };
    let (width, height) = (dim("width")?, dim("height")?);
    let manifest = manifest_of(results, &report);
    let detail = |key: &str| {
        manifest
            .as_ref()
            .and_then(|m| m.get("metadata")?.get(key)?.as_str().map(str::to_owned))
    };
    let mm_per_pixel = positive(report.get("mm_per_pixel"))
        .or_else(|| positive(report.get("depth").and_then(|d| d.get("mm_per_pixel"))))
        .or_else(|| {
            detail("mm-per-pixel")
                .and_then(|v| v.trim().parse::<f64>().ok())
                .filter(|v| *v > 0.0 && v.is_finite())
        });
    Ok(SideInfo {
        side,
        results: results.to_path_buf(),
        width,
        height,
        mm_per_pixel,
        museum_number: detail("museum-number").filter(|n| !n.trim().is_empty()),
    })
}

/// Text drawn through egui's own font machinery (its default fonts, and
/// the kiosk's DejaVu Sans for what they lack, such as transliterations).
struct Text {
    fonts: epaint::text::Fonts,
}

/// The kiosk's fallback font (the same file as `kiosk::theme`'s).
const FALLBACK_FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// A line of text as coverage (0..=255), `width` x `height`.
struct TextBitmap {
    width: usize,
    height: usize,
    alpha: Vec<u8>,
}

impl Text {
    fn new() -> Self {
        let mut defs = epaint::text::FontDefinitions::default();
        defs.font_data.insert(
            "DejaVuSans".into(),
            Arc::new(epaint::text::FontData::from_static(FALLBACK_FONT)),
        );
        defs.families
            .entry(epaint::FontFamily::Proportional)
            .or_default()
            .push("DejaVuSans".into());
        Self {
            fonts: epaint::text::Fonts::new(epaint::text::TextOptions::default(), defs),
        }
    }

    /// `text` on one line at `size_px`.
    fn render(&mut self, text: &str, size_px: f32) -> TextBitmap {
        let galley = self.fonts.with_pixels_per_point(1.0).layout_no_wrap(
            text.to_owned(),
            epaint::FontId::proportional(size_px),
            epaint::Color32::WHITE,
        );
        let atlas = self.fonts.image();
        let width = galley.rect.width().ceil().max(1.0) as usize;
        let height = galley.rect.height().ceil().max(1.0) as usize;
        let mut alpha = vec![0u8; width * height];
        for row in &galley.rows {
            for g in &row.row.glyphs {
                let uv = g.uv_rect;
                if uv.is_nothing() {
                    continue;
                }
                let left_top = row.pos + g.pos.to_vec2() + uv.offset;
                let (x0, y0) = (left_top.x.round() as i64, left_top.y.round() as i64);
                for v in uv.min[1]..uv.max[1] {
                    for u in uv.min[0]..uv.max[0] {
                        let x = x0 + i64::from(u - uv.min[0]);
                        let y = y0 + i64::from(v - uv.min[1]);
                        if x < 0 || y < 0 || x as usize >= width || y as usize >= height {
                            continue;
                        }
                        let a = atlas.pixels[usize::from(v) * atlas.size[0] + usize::from(u)].a();
                        let o = &mut alpha[y as usize * width + x as usize];
                        *o = (*o).max(a);
                    }
                }
            }
        }
        TextBitmap {
            width,
            height,
            alpha,
        }
    }
}

/// Draws white `bitmap` onto the canvas with its top-left at `(x, y)`.
fn draw(canvas: &mut RgbImage, bitmap: &TextBitmap, x: usize, y: usize) {
    let (cw, ch) = (canvas.width() as usize, canvas.height() as usize);
    for by in 0..bitmap.height {
        for bx in 0..bitmap.width {
            let (px, py) = (x + bx, y + by);
            let a = bitmap.alpha[by * bitmap.width + bx];
            if a == 0 || px >= cw || py >= ch {
                continue;
            }
            let p = canvas.get_pixel_mut(px as u32, py as u32);
            for c in &mut p.0 {
                // Coverage is linear in the atlas: blend toward white.
                *c = (u16::from(*c) + (u16::from(255 - *c) * u16::from(a) + 127) / 255) as u8;
            }
        }
    }
}

/// The footer's parts, measured before the canvas is sized.
struct Footer {
    label: Option<TextBitmap>,
    bar: Option<(usize, TextBitmap)>,
    thickness_px: usize,
    gap_px: usize,
}

impl Footer {
    fn size(&self) -> (usize, usize) {
        let label = self.label.as_ref().map_or((0, 0), |t| (t.width, t.height));
        let bar = self.bar.as_ref().map_or((0, 0), |(len, t)| {
            (
                (*len).max(t.width),
                t.height + self.gap_px / 2 + self.thickness_px,
            )
        });
        let between = if label.0 > 0 && bar.0 > 0 {
            2 * self.gap_px
        } else {
            0
        };
        (label.0 + between + bar.0, label.1.max(bar.1))
    }
}

/// What a fatcross run made.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub out: PathBuf,
    pub sidecar: PathBuf,
    pub layout: Layout,
}

/// What the sidecar records, so that the picture can be explained and redone.
#[derive(Debug, serde::Serialize)]
struct Sidecar<'a> {
    format: &'static str,
    version: u32,
    sides: std::collections::BTreeMap<&'static str, String>,
    museum_number: Option<&'a str>,
    layout: &'a Layout,
    style: &'a str,
    setup: &'a wedgelight_processing::relight::LightSetup,
    options: &'a wedgelight_processing::relight::StyleOptions,
    filter_plugin: Option<String>,
    created: String,
}

/// The `format` of a fatcross's sidecar.
const SIDECAR_FORMAT: &str = "wedgelight-fatcross";

impl Footer {
    /// Draws the museum number at the footer's left and the scale bar, its
    /// label centred over it, at its right.
    fn draw(&self, canvas: &mut RgbImage, layout: &fatcross::Layout) {
        let (cw, ch) = (canvas.width() as usize, canvas.height() as usize);
        let (f, gap) = (layout.footer, self.gap_px);
        if let Some(label) = &self.label {
            draw(canvas, label, f.x, f.y + (f.height - label.height) / 2);
        }
        if let Some((len, label)) = &self.bar {
            let right = f.x + f.width;
            let x = right - (*len).max(label.width);
            let bar_x = x + ((*len).max(label.width) - len) / 2;
            let top = f.y + f.height - (label.height + gap / 2 + self.thickness_px);
            draw(
                canvas,
                label,
                x + ((*len).max(label.width) - label.width) / 2,
                top,
            );
            let bar_y = top + label.height + gap / 2;
            for y in bar_y..(bar_y + self.thickness_px).min(ch) {
                for x in bar_x..(bar_x + len).min(cw) {
                    canvas.put_pixel(x as u32, y as u32, image::Rgb([255; 3]));
                }
            }
        }
    }
}

/// Makes the fatcross; `warn` hears what a user should know (an unknown scale).
pub fn make(req: &FatcrossRequest, warn: &mut dyn FnMut(String)) -> Result<Outcome, Error> {
    let ext = req
        .out
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if !matches!(ext.as_str(), "png" | "tif" | "tiff") {
        return Err(Error::options(wedgelight_core::sentence!(
            Setting::Out,
            format!(
                " {} must end in .png, .tif or .tiff: a fatcross is written as PNG or TIFF",
                req.out.display()
            ),
        )));
    }
    // Checked before the long part: never a side's own file, nor a file
    // beside the picture that Wedgelight did not write.
    let inputs: Vec<_> = req
        .sides
        .iter()
        .flat_map(|(_, dir)| crate::view::result_inputs(dir))
        .collect();
    wedgelight_core::outputs::check_named(&req.out, &inputs)?;
    wedgelight_core::outputs::check_sidecar(
        &crate::view::sidecar_path(&req.out),
        SIDECAR_FORMAT,
        &inputs,
    )?;
    let view = &req.view;
    let infos = req
        .ordered_sides()
        .into_iter()
        .map(|(side, dir)| read_side(side, &dir))
        .collect::<Result<Vec<_>, _>>()?;
    let Some(obverse) = infos.first().filter(|i| i.side == Side::Obverse) else {
        return Err(Error::options(
            "a fatcross is laid out around the obverse: give its result folder",
        ));
    };
    let sizes: Vec<SideSize> = infos
        .iter()
        .map(|i| SideSize {
            side: i.side,
            width_px: i.width,
            height_px: i.height,
            mm_per_pixel: i.mm_per_pixel,
        })
        .collect();
    let gap = fatcross::default_gap_px(obverse.width, obverse.height);
    let layout = fatcross::layout(&sizes, gap, req.mm_per_pixel)
        .map_err(|e| Error::new(format!("no fatcross can be made: {e}")))?;
    if !layout.unknown_scale.is_empty() {
        let names: Vec<&str> = layout.unknown_scale.iter().map(|s| s.name()).collect();
        let (what, verb) = if names.len() == 1 {
            ("scale", "is")
        } else {
            ("scales", "are")
        };
        warn(format!(
            "the {what} of the {} {verb} not known (no mm_per_pixel in report.json, no mm-per-pixel in the capture manifest), so every side is placed at its native pixels and no scale bar is drawn; give --mm-per-pixel to state it",
            names.join(", ")
        ));
    }
    let museum_number = req
        .museum_number
        .clone()
        .or_else(|| infos.iter().find_map(|i| i.museum_number.clone()))
        .filter(|n| !n.trim().is_empty());

    // The footer: the museum number left, the scale bar right; text sized
    // to the obverse so that it reads at any resolution.
    let o = layout.placement(Side::Obverse).copied();
    let (ow, oh) = o.map_or((obverse.width, obverse.height), |p| (p.width, p.height));
    let size_px = (ow.max(oh) as f32 / 16.0).clamp(14.0, 160.0);
    let mut text = Text::new();
    let footer = Footer {
        label: museum_number.as_deref().map(|n| text.render(n, size_px)),
        bar: layout.mm_per_pixel.and_then(|mm| {
            let (len_mm, len_px) = fatcross::scale_bar(mm, (ow / 3).max(1))?;
            Some((
                len_px,
                text.render(&fatcross::scale_label(len_mm), size_px * 0.75),
            ))
        }),
        thickness_px: (size_px / 5.0).round().max(2.0) as usize,
        gap_px: gap,
    };
    let (fw, fh) = footer.size();
    let layout = layout.with_footer(fw, fh);

    let renderer = ViewRenderer::new(&req.plugins, req.gpu)?;
    if let Some(w) = renderer.fallback_warning() {
        warn(w.to_owned());
    }
    let (cw, ch) = (layout.width as u32, layout.height as u32);
    let mut canvas = RgbImage::new(cw, ch);
    // One side at a time: its maps and picture are dropped before the next.
    for info in &infos {
        let Some(p) = layout.placement(info.side).copied() else {
            continue;
        };
        let img = renderer
            .render_folder_rgb8(&info.results, &view.turned(p.rotation))
            .map_err(|e| Error::new(format!("the {}: {e}", info.side)))?;
        if (img.width() as usize, img.height() as usize) != (info.width, info.height) {
            return Err(Error::new(format!(
                "the {} maps in {} are {}x{} but its report.json says {}x{}; they come from different runs",
                info.side,
                info.results.display(),
                img.width(),
                img.height(),
                info.width,
                info.height
            )));
        }
        let img = if (p.scaled_width, p.scaled_height) == (info.width, info.height) {
            img
        } else {
            // Lanczos: sharp, and without the blocks of nearest-neighbour.
            image::imageops::resize(
                &img,
                p.scaled_width as u32,
                p.scaled_height as u32,
                image::imageops::FilterType::Lanczos3,
            )
        };
        fatcross::paste_rgb8(&mut canvas, layout.width, img.as_raw(), &p);
    }
    footer.draw(&mut canvas, &layout);
    // Never a half-written picture, nor one written through a link: a
    // temporary of our own, synced and renamed when complete.
    wedgelight_core::outputs::write_named(&req.out, &inputs, |p| {
        wedgelight_processing::maps::save_image(p, &canvas)
    })?;
    let sidecar = Sidecar {
        format: SIDECAR_FORMAT,
        version: 1,
        sides: infos
            .iter()
            .map(|i| (i.side.name(), i.results.display().to_string()))
            .collect(),
        museum_number: museum_number.as_deref(),
        layout: &layout,
        style: &view.style_name,
        setup: &view.setup,
        options: &view.options,
        filter_plugin: renderer.plugin().map(|p| p.path.display().to_string()),
        created: wedgelight_processing::time::now_rfc3339(),
    };
    let side = crate::view::write_sidecar(&req.out, &sidecar)?;
    Ok(Outcome {
        out: req.out.clone(),
        sidecar: side,
        layout,
    })
}
