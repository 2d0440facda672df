//! A relit view of a result folder, shared by `relight`, `fatcross` and the
//! kiosk: what it is lit and drawn with ([`ViewSpec`]), the renderer of
//! full-resolution views ([`ViewRenderer`]: the GPU, the `npr` filter
//! plugin, or the built-in renderer, band by band), and the export of one
//! view as an image with the sidecar that reproduces it ([`export`]).

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Rgb};
use wedgelight_plugin_api::Kind;
use wedgelight_processing::maps::{Maps, MapsRef};
use wedgelight_processing::relight::{self, LightSetup, Preset, RelightError, Style, StyleOptions};

use wedgelight_core::plugins::PluginDirs;
use wedgelight_core::{Error, Setting};

/// Pixels a band of the full-resolution render holds (about 12 MB of linear RGB).
const BAND_PIXELS: usize = 1 << 20;

/// What a view is lit and drawn with.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewSpec {
    pub setup: LightSetup,
    /// As given (`exaggerated:4+curvature`), for the plugin and the sidecar.
    pub style_name: String,
    pub style: Style,
    pub options: StyleOptions,
}

impl ViewSpec {
    /// The view of `setup` in the style named `style_name`.
    pub fn new(
        setup: LightSetup,
        style_name: &str,
        options: StyleOptions,
    ) -> Result<Self, RelightError> {
        Ok(Self {
            setup,
            style: Style::parse(style_name)?,
            style_name: style_name.to_owned(),
            options,
        })
    }

    /// The same view with its lights turned the other way from `rotation`,
    /// into the frame of a side that is turned on a fatcross's canvas, so
    /// that every side of the picture is lit from the same direction on the
    /// page (shadows of the left and right edges fall as the obverse's do).
    #[must_use]
    pub fn turned(&self, rotation: wedgelight_formats::fatcross::Rotation) -> Self {
        use wedgelight_formats::fatcross::Rotation;
        let mut v = self.clone();
        for l in &mut v.setup.lights {
            let [x, y, z] = l.direction;
            l.direction = match rotation {
                Rotation::None => [x, y, z],
                // Turned counter-clockwise on the page: a light from the page's
                // left comes from the side's top.
                Rotation::CounterClockwise => [y, -x, z],
                Rotation::Clockwise => [-y, x, z],
            };
        }
        v
    }
}

/// A built-in preset by name, or a preset file.
pub fn load_preset(name: &str) -> Result<Preset, Error> {
    if let Some(p) = relight::builtin_presets()
        .into_iter()
        .find(|p| p.name == name)
    {
        return Ok(p);
    }
    let path = Path::new(name);
    if !path.exists() {
        return Err(Error::options(format!(
            "preset {name:?} is neither a built-in preset ({}) nor a file",
            relight::builtin_presets()
                .iter()
                .map(|p| p.name.clone())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    // Size-capped, and a device or FIFO refused (`/dev/zero` would be read
    // until memory runs out); a preset is a few hundred bytes.
    let bytes = wedgelight_processing::small_file::read(path, 1 << 20)
        .map_err(|e| Error::new(format!("preset file {} {e}.", path.display())))?;
    let text = String::from_utf8(bytes).map_err(|_| {
        Error::new(format!(
            "preset file {} is not a preset: it is not UTF-8 text.",
            path.display()
        ))
    })?;
    Preset::from_json(&text).map_err(|e| Error::new(format!("preset file {}: {e}", path.display())))
}

/// The renderer of full-resolution views: the GPU when asked, else the
/// `npr` filter plugin, else the built-in one (the same formulas).
pub struct ViewRenderer {
    host: std::sync::Arc<wedgelight_plugin_api::PluginHost>,
    gpu: Option<wedgelight_gpu::GpuRelighter>,
    use_plugin: bool,
}

impl std::fmt::Debug for ViewRenderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewRenderer")
            .field("gpu", &self.gpu.as_ref().map(|g| g.adapter.clone()))
            .field("plugin", &self.plugin().map(|p| p.path.clone()))
            .finish()
    }
}

impl ViewRenderer {
    pub fn new(plugins: &PluginDirs, gpu: bool) -> Result<Self, Error> {
        let gpu = if gpu {
            Some(wedgelight_gpu::GpuRelighter::new().map_err(|e| {
                Error::new(wedgelight_core::sentence!(
                    Setting::Gpu,
                    format!(": {e}; leave out "),
                    Setting::Gpu,
                    " to render on the CPU",
                ))
            })?)
        } else {
            None
        };
        Ok(Self {
            host: plugins.host(),
            use_plugin: gpu.is_none(),
            gpu,
        })
    }

    /// The filter plugin that renders, when it is the plugin.
    #[must_use]
    pub fn plugin(&self) -> Option<&wedgelight_plugin_api::LoadedPlugin> {
        if self.use_plugin {
            self.host.find(Kind::Filter, "npr-relight")
        } else {
            None
        }
    }

    /// A warning to show when the built-in renderer stands in for the plugin.
    #[must_use]
    pub fn fallback_warning(&self) -> Option<&'static str> {
        (self.gpu.is_none() && self.plugin().is_none())
            .then_some("the npr filter plugin was not found; the built-in renderer was used")
    }

    /// Renders by bands of rows, each with the neighbours its style reads
    /// and the whole view's statistics fixed, handing each band's linear
    /// rows to `sink` with its first row: no linear frame of the whole view
    /// is held (288 MB at 24 MP).
    pub fn render_bands(
        &self,
        maps: MapsRef<'_>,
        view: &ViewSpec,
        sink: &mut dyn FnMut(usize, &[[f32; 3]]),
    ) -> Result<(), Error> {
        let (w, h) = (maps.width, maps.height);
        if !maps.sizes_match() {
            return Err(Error::new(format!(
                "the maps have {} and {} pixels but the view is {w}x{h}",
                maps.normals.len(),
                maps.albedo.len()
            )));
        }
        let (band_opts, halo) =
            relight::band_options(maps.normals, w, h, &view.style, &view.options);
        let rows_per_band = (BAND_PIXELS / w.max(1)).max(1);
        let plugin = self.plugin();
        let params = serde_json::json!({
            "version": wedgelight_plugin_api::JSON_VERSION,
            "style": view.style_name,
            "setup": view.setup,
            "options": band_opts,
        })
        .to_string();
        let mut y = 0;
        while y < h {
            let end = (y + rows_per_band).min(h);
            let (r0, r1) = (y.saturating_sub(halo), (end + halo).min(h));
            let band_maps = maps.rows(r0..r1).ok_or_else(|| {
                Error::new(format!("rows {r0}..{r1} are not inside a {w}x{h} view"))
            })?;
            let band = if let Some(gpu) = &self.gpu {
                gpu.render(band_maps, &view.setup, &view.style, &band_opts)
                    .map_err(|e| {
                        Error::new(wedgelight_core::sentence!(
                            Setting::Gpu,
                            format!(" ({}): {e}", gpu.adapter)
                        ))
                    })?
            } else if let Some(p) = plugin {
                let b = band_maps;
                wedgelight_core::plugins::filter(p, b.normals, b.albedo, w, b.height, &params)?
            } else {
                relight::render(band_maps, &view.setup, &view.style, &band_opts)
                    .map_err(|e| Error::new(e.to_string()))?
            };
            sink(y, &band[(y - r0) * w..(end - r0) * w]);
            y = end;
        }
        Ok(())
    }

    /// The view as an RGB image, each linear channel value turned into a
    /// sample by `encode`: the one sink of the bands for every bit depth.
    pub fn render_image<T>(
        &self,
        maps: MapsRef<'_>,
        view: &ViewSpec,
        encode: impl Fn(f32) -> T,
    ) -> Result<ImageBuffer<Rgb<T>, Vec<T>>, Error>
    where
        Rgb<T>: image::Pixel<Subpixel = T>,
    {
        let (w32, h32) = dims_u32(maps.width, maps.height)?;
        let width = maps.width;
        let mut img: ImageBuffer<Rgb<T>, Vec<T>> = ImageBuffer::new(w32, h32);
        self.render_bands(maps, view, &mut |y, rows| {
            let out = &mut img.as_mut()[y * width * 3..(y * width + rows.len()) * 3];
            for (o, c) in out.chunks_exact_mut(3).zip(rows) {
                for k in 0..3 {
                    o[k] = encode(c[k]);
                }
            }
        })?;
        Ok(img)
    }

    /// The view as 8-bit sRGB, exactly as `wedgelight relight` writes it.
    pub fn render_rgb8(
        &self,
        maps: MapsRef<'_>,
        view: &ViewSpec,
    ) -> Result<image::RgbImage, Error> {
        self.render_image(maps, view, wedgelight_processing::maps::srgb8)
    }

    /// The view as 16-bit linear values, as `wedgelight relight --linear`
    /// writes it (clamped to 0..=1; non-finite values are 0).
    pub fn render_rgb16_linear(
        &self,
        maps: MapsRef<'_>,
        view: &ViewSpec,
    ) -> Result<ImageBuffer<Rgb<u16>, Vec<u16>>, Error> {
        self.render_image(maps, view, |v| {
            (if v.is_finite() {
                v.clamp(0.0, 1.0)
            } else {
                0.0
            } * 65535.0)
                .round() as u16
        })
    }

    /// A result folder's view as 8-bit sRGB: what `relight` writes and
    /// `fatcross` places.
    pub fn render_folder_rgb8(
        &self,
        results: &Path,
        view: &ViewSpec,
    ) -> Result<image::RgbImage, Error> {
        self.render_rgb8(read_maps(results)?.view(), view)
    }
}

fn dims_u32(width: usize, height: usize) -> Result<(u32, u32), Error> {
    match (u32::try_from(width), u32::try_from(height)) {
        (Ok(w), Ok(h)) => Ok((w, h)),
        _ => Err(Error::new(format!(
            "a view of {width}x{height} pixels is larger than an image can be"
        ))),
    }
}

/// `normals.exr` and `albedo.exr` of a result folder, which must match.
pub fn read_maps(results: &Path) -> Result<Maps, Error> {
    let (w, h, normals) = wedgelight_processing::maps::read_exr_rgb(&results.join("normals.exr"))?;
    let (aw, ah, albedo) = wedgelight_processing::maps::read_exr_rgb(&results.join("albedo.exr"))?;
    if (aw, ah) != (w, h) {
        return Err(Error::new(format!(
            "{} is {aw}x{ah} but normals.exr is {w}x{h}; they come from different runs",
            results.join("albedo.exr").display()
        )));
    }
    Ok(Maps {
        width: w,
        height: h,
        normals,
        albedo,
    })
}

/// One view of a result folder to write as an image, with its sidecar.
#[derive(Debug, Clone)]
pub struct ExportRequest {
    /// A `process` output folder (normals.exr and albedo.exr).
    pub results: PathBuf,
    /// The image to write: .png, .tif/.tiff or .jpg.
    pub out: PathBuf,
    pub view: ViewSpec,
    /// 16-bit linear values instead of 8-bit sRGB (not for .jpg).
    pub linear: bool,
    /// Render on the GPU.
    pub gpu: bool,
    pub plugins: PluginDirs,
    /// Also save the light setup as a preset file here.
    pub save_preset: Option<PathBuf>,
}

impl ExportRequest {
    /// An 8-bit view rendered on the CPU with the default plugins, nothing
    /// else saved: what the kiosk exports.
    #[must_use]
    pub fn new(results: PathBuf, out: PathBuf, view: ViewSpec) -> Self {
        Self {
            results,
            out,
            view,
            linear: false,
            gpu: false,
            plugins: PluginDirs::default(),
            save_preset: None,
        }
    }
}

/// What the sidecar records so that the view can be reproduced.
#[derive(Debug, serde::Serialize)]
struct Sidecar<'a> {
    format: &'static str,
    version: u32,
    source: String,
    style: &'a str,
    setup: &'a LightSetup,
    options: &'a StyleOptions,
    linear: bool,
    filter_plugin: Option<String>,
    created: String,
}

/// Renders and writes the view, then its sidecar (and the preset when
/// asked); returns the sidecar's path.
pub fn export(req: &ExportRequest) -> Result<PathBuf, Error> {
    let view = &req.view;
    let ext = req
        .out
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if !matches!(ext.as_str(), "png" | "tif" | "tiff" | "jpg" | "jpeg") {
        return Err(Error::options(wedgelight_core::sentence!(
            Setting::Out,
            format!(
                " {} must end in .png, .tif, .tiff or .jpg",
                req.out.display()
            ),
        )));
    }
    if req.linear && matches!(ext.as_str(), "jpg" | "jpeg") {
        return Err(Error::options(wedgelight_core::sentence!(
            Setting::Linear,
            " writes 16 bits: use a .png or .tif output",
        )));
    }
    // Checked before the long part: never an input, nor a file beside it
    // that Wedgelight did not write.
    let inputs = result_inputs(&req.results);
    wedgelight_core::outputs::check_named(&req.out, &inputs)?;
    wedgelight_core::outputs::check_sidecar(&sidecar_path(&req.out), VIEW_FORMAT, &inputs)?;
    if let Some(p) = &req.save_preset {
        wedgelight_core::outputs::check_named(p, &inputs)?;
    }
    let maps = read_maps(&req.results)?;
    let renderer = ViewRenderer::new(&req.plugins, req.gpu)?;
    if let Some(warning) = renderer.fallback_warning() {
        eprintln!("warning: {warning}");
    }
    if req.linear {
        let img16 = renderer.render_rgb16_linear(maps.view(), view)?;
        wedgelight_core::outputs::write_named(&req.out, &inputs, |p| {
            wedgelight_processing::maps::save_image(p, &img16)
        })?;
    } else {
        let img8 = renderer.render_rgb8(maps.view(), view)?;
        wedgelight_core::outputs::write_named(&req.out, &inputs, |p| {
            wedgelight_processing::maps::save_image(p, &img8)
        })?;
    }
    let sidecar = Sidecar {
        format: VIEW_FORMAT,
        version: 1,
        source: req.results.display().to_string(),
        style: &view.style_name,
        setup: &view.setup,
        options: &view.options,
        linear: req.linear,
        filter_plugin: renderer.plugin().map(|p| p.path.display().to_string()),
        created: wedgelight_processing::time::now_rfc3339(),
    };
    let side = write_sidecar(&req.out, &sidecar)?;
    if let Some(p) = &req.save_preset {
        let name = p
            .file_stem()
            .map_or_else(|| "preset".to_owned(), |s| s.to_string_lossy().into_owned());
        let text = Preset::new(&name, view.setup.clone()).to_json();
        wedgelight_core::outputs::write_named(p, &inputs, |t| std::fs::write(t, &text))?;
    }
    Ok(side)
}

/// The `format` of a view's sidecar.
const VIEW_FORMAT: &str = "wedgelight-view";

/// The files of a result folder a view is made from.
#[must_use]
pub fn result_inputs(results: &Path) -> Vec<wedgelight_core::outputs::InputFile> {
    ["normals.exr", "albedo.exr", "report.json"]
        .into_iter()
        .map(|name| wedgelight_core::outputs::InputFile {
            path: results.join(name),
            what: format!("the result {name}").into(),
        })
        .collect()
}

/// Writes `sidecar` as `IMAGE.json` beside `image`, atomically; returns its path.
pub fn write_sidecar(image: &Path, sidecar: &impl serde::Serialize) -> Result<PathBuf, Error> {
    let side = sidecar_path(image);
    let json = serde_json::to_string_pretty(sidecar).unwrap_or_default();
    wedgelight_processing::capture::write_atomic(&side, json.as_bytes())
        .map_err(|e| Error::new(format!("{} cannot be written: {e}", side.display())))?;
    Ok(side)
}

/// `IMAGE.json` beside the image.
#[must_use]
pub fn sidecar_path(image: &Path) -> PathBuf {
    let mut name = image
        .file_name()
        .map(std::ffi::OsStr::to_os_string)
        .unwrap_or_default();
    name.push(".json");
    image.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wedgelight_formats::fatcross::Rotation;

    #[test]
    fn a_turned_view_turns_its_lights_back_into_the_sides_frame() {
        let view =
            ViewSpec::new(LightSetup::default(), "dry", StyleOptions::default()).expect("dry");
        let [x, y, z] = view.setup.lights[0].direction;
        assert_eq!(view.turned(Rotation::None), view);
        let ccw = view.turned(Rotation::CounterClockwise);
        assert_eq!(ccw.setup.lights[0].direction, [y, -x, z]);
        let cw = view.turned(Rotation::Clockwise);
        assert_eq!(cw.setup.lights[0].direction, [-y, x, z]);
        assert_eq!(cw.turned(Rotation::CounterClockwise), view);
        assert!(ViewSpec::new(LightSetup::default(), "glitter", StyleOptions::default()).is_err());
    }
}
