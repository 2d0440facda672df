//! `wedgelight relight RESULT_DIR --out IMAGE`: a view of the relit tablet
//! at full resolution, the way the kiosk renders it (through the `npr`
//! filter plugin), with the light setup saved beside it.

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Rgb, RgbImage};
use wedgelight_plugin_api::Kind;
use wedgelight_processing::relight::{
    self, Light, LightSetup, Preset, Style, StyleOptions, MAX_LIGHTS,
};

use crate::plugins::PluginArgs;
use crate::CliError;

#[derive(Debug, Clone, clap::Args)]
pub struct RelightArgs {
    /// A `process` output folder (normals.exr and albedo.exr).
    pub results: PathBuf,
    /// The image to write: .png (8-bit sRGB, or 16-bit linear with --linear), .tif/.tiff, or .jpg.
    #[arg(long)]
    pub out: PathBuf,
    /// A light, x,y,z[:r,g,b[:intensity]] (toward the light, image frame); up to four.
    #[arg(long = "light", value_parser = parse_light, allow_hyphen_values = true)]
    pub lights: Vec<Light>,
    /// Ambient light, r,g,b.
    #[arg(long, value_parser = parse_triple, allow_hyphen_values = true)]
    pub ambient: Option<[f32; 3]>,
    /// dry (default), wet, shaded, exaggerated:S, curvature, normals,
    /// specular-enhancement, unsharp, or combinations with + (exaggerated:4+curvature).
    #[arg(long, default_value = "dry")]
    pub style: String,
    /// A light preset: a built-in name (upper-left, overhead, raking-upper-left,
    /// raking-upper-right, raking-lower-left, raking-lower-right) or a preset file.
    #[arg(long)]
    pub preset: Option<String>,
    /// Save the light setup used as a preset file, for reuse.
    #[arg(long = "save-preset")]
    pub save_preset: Option<PathBuf>,
    /// Beckmann roughness of `wet`.
    #[arg(long, default_value_t = 0.3)]
    pub roughness: f32,
    /// Specular strength of `wet`.
    #[arg(long, default_value_t = 1.0)]
    pub strength: f32,
    /// Write 16-bit linear values instead of 8-bit sRGB.
    #[arg(long)]
    pub linear: bool,
    /// Render on the GPU (wgpu), as the kiosk's live view does.
    #[arg(long)]
    pub gpu: bool,
    #[command(flatten)]
    pub plugins: PluginArgs,
}

/// Parses `a,b,c` (finite numbers).
pub fn parse_triple(s: &str) -> Result<[f32; 3], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|t| t.trim().parse::<f32>().ok().filter(|x| x.is_finite()))
        .collect::<Option<_>>()
        .ok_or_else(|| format!("{s:?} is not three numbers a,b,c"))?;
    match v.as_slice() {
        [a, b, c] => Ok([*a, *b, *c]),
        _ => Err(format!("{s:?} is not three numbers a,b,c")),
    }
}

/// Parses `x,y,z[:r,g,b[:intensity]]`.
pub fn parse_light(s: &str) -> Result<Light, String> {
    let mut parts = s.split(':');
    let direction = parse_triple(parts.next().unwrap_or(""))?;
    let n = direction.iter().map(|v| v * v).sum::<f32>().sqrt();
    if !(n > 0.0) {
        return Err(format!("{s:?}: the light direction is zero"));
    }
    let colour = parts
        .next()
        .map(parse_triple)
        .transpose()?
        .unwrap_or([1.0; 3]);
    let intensity = match parts.next() {
        Some(t) => t
            .trim()
            .parse::<f32>()
            .ok()
            .filter(|x| x.is_finite() && *x >= 0.0)
            .ok_or_else(|| format!("{s:?}: the intensity {t:?} is not a number of at least 0"))?,
        None => 1.0,
    };
    if parts.next().is_some() {
        return Err(format!("{s:?} is not x,y,z[:r,g,b[:intensity]]"));
    }
    Ok(Light {
        direction: direction.map(|v| v / n),
        colour,
        intensity,
    })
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

/// A built-in preset by name, or a preset file.
pub fn load_preset(name: &str) -> Result<Preset, CliError> {
    if let Some(p) = relight::builtin_presets()
        .into_iter()
        .find(|p| p.name == name)
    {
        return Ok(p);
    }
    let path = Path::new(name);
    let text = std::fs::read_to_string(path).map_err(|e| {
        CliError::usage(format!(
            "preset {name:?} is neither a built-in preset ({}) nor a readable file ({e})",
            relight::builtin_presets()
                .iter()
                .map(|p| p.name.clone())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    })?;
    Preset::from_json(&text)
        .map_err(|e| CliError::new(format!("preset file {}: {e}", path.display())))
}

/// Pixels a band of the full-resolution render holds (about 12 MB of linear RGB).
const BAND_PIXELS: usize = 1 << 20;

/// What a view is lit and drawn with: `relight` and `fatcross` build it
/// from the same flags.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewSpec {
    pub setup: LightSetup,
    /// As given (`exaggerated:4+curvature`), for the plugin and the sidecar.
    pub style_name: String,
    pub style: Style,
    pub options: StyleOptions,
}

impl ViewSpec {
    /// The preset's lights (else the default light), replaced by `lights`
    /// when any are given, the ambient by `ambient`.
    pub fn from_flags(
        preset: Option<&str>,
        lights: &[Light],
        ambient: Option<[f32; 3]>,
        style: &str,
        roughness: f32,
        strength: f32,
    ) -> Result<Self, CliError> {
        let parsed = Style::parse(style).map_err(|e| CliError::usage(e.to_string()))?;
        let mut setup = match preset {
            Some(name) => load_preset(name)?.setup,
            None => LightSetup::default(),
        };
        if !lights.is_empty() {
            if lights.len() > MAX_LIGHTS {
                return Err(CliError::usage(format!(
                    "{} lights were given; at most {MAX_LIGHTS} are allowed",
                    lights.len()
                )));
            }
            setup.lights = lights.to_vec();
        }
        if let Some(a) = ambient {
            setup.ambient = a;
        }
        Ok(Self {
            setup,
            style_name: style.to_owned(),
            style: parsed,
            options: StyleOptions {
                roughness,
                strength,
                ..StyleOptions::default()
            },
        })
    }
}

/// The renderer of full-resolution views: the GPU when asked, else the
/// `npr` filter plugin, else the built-in one (the same formulas).
pub struct ViewRenderer {
    host: wedgelight_plugin_api::PluginHost,
    gpu: Option<crate::gpu::GpuRelighter>,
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
    pub fn new(plugins: &crate::plugins::PluginArgs, gpu: bool) -> Result<Self, CliError> {
        let gpu = if gpu {
            Some(crate::gpu::GpuRelighter::new().map_err(|e| {
                CliError::new(format!("--gpu: {e}; leave out --gpu to render on the CPU"))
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
        normals: &[[f32; 3]],
        albedo: &[[f32; 3]],
        width: usize,
        height: usize,
        view: &ViewSpec,
        sink: &mut dyn FnMut(usize, &[[f32; 3]]),
    ) -> Result<(), CliError> {
        let (w, h) = (width, height);
        if normals.len() != w * h || albedo.len() != w * h {
            return Err(CliError::new(format!(
                "the maps have {} and {} pixels but the view is {w}x{h}",
                normals.len(),
                albedo.len()
            )));
        }
        let (band_opts, halo) = relight::band_options(normals, w, h, &view.style, &view.options);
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
            let (n, a) = (&normals[r0 * w..r1 * w], &albedo[r0 * w..r1 * w]);
            let band = if let Some(gpu) = &self.gpu {
                gpu.render(n, a, w, r1 - r0, &view.setup, &view.style, &band_opts)
                    .map_err(|e| CliError::new(format!("--gpu ({}): {e}", gpu.adapter)))?
            } else if let Some(p) = plugin {
                crate::plugins::filter(p, n, a, w, r1 - r0, &params)?
            } else {
                relight::render(n, a, w, r1 - r0, &view.setup, &view.style, &band_opts)
                    .map_err(|e| CliError::new(e.to_string()))?
            };
            sink(y, &band[(y - r0) * w..(end - r0) * w]);
            y = end;
        }
        Ok(())
    }

    /// The view as 8-bit sRGB, exactly as `wedgelight relight` writes it.
    pub fn render_rgb8(
        &self,
        normals: &[[f32; 3]],
        albedo: &[[f32; 3]],
        width: usize,
        height: usize,
        view: &ViewSpec,
    ) -> Result<RgbImage, CliError> {
        let (w32, h32) = dims_u32(width, height)?;
        let mut img = RgbImage::new(w32, h32);
        self.render_bands(normals, albedo, width, height, view, &mut |y, rows| {
            let out = &mut img.as_mut()[y * width * 3..(y * width + rows.len()) * 3];
            for (o, c) in out.chunks_exact_mut(3).zip(rows) {
                for k in 0..3 {
                    o[k] = wedgelight_processing::maps::srgb8(c[k]);
                }
            }
        })?;
        Ok(img)
    }

    /// A result folder's view as 8-bit sRGB: what `relight` writes and
    /// `fatcross` places.
    pub fn render_folder_rgb8(
        &self,
        results: &Path,
        view: &ViewSpec,
    ) -> Result<RgbImage, CliError> {
        let m = read_maps(results)?;
        self.render_rgb8(&m.normals, &m.albedo, m.width, m.height, view)
    }
}

fn dims_u32(width: usize, height: usize) -> Result<(u32, u32), CliError> {
    match (u32::try_from(width), u32::try_from(height)) {
        (Ok(w), Ok(h)) => Ok((w, h)),
        _ => Err(CliError::new(format!(
            "a view of {width}x{height} pixels is larger than an image can be"
        ))),
    }
}

/// A result folder's maps.
#[derive(Debug, Clone)]
pub struct ResultMaps {
    pub width: usize,
    pub height: usize,
    pub normals: Vec<[f32; 3]>,
    pub albedo: Vec<[f32; 3]>,
}

/// `normals.exr` and `albedo.exr` of a result folder, which must match.
pub fn read_maps(results: &Path) -> Result<ResultMaps, CliError> {
    let (w, h, normals) = wedgelight_processing::maps::read_exr_rgb(&results.join("normals.exr"))?;
    let (aw, ah, albedo) = wedgelight_processing::maps::read_exr_rgb(&results.join("albedo.exr"))?;
    if (aw, ah) != (w, h) {
        return Err(CliError::new(format!(
            "{} is {aw}x{ah} but normals.exr is {w}x{h}; they come from different runs",
            results.join("albedo.exr").display()
        )));
    }
    Ok(ResultMaps {
        width: w,
        height: h,
        normals,
        albedo,
    })
}

pub fn run(args: &RelightArgs) -> Result<PathBuf, CliError> {
    let view = ViewSpec::from_flags(
        args.preset.as_deref(),
        &args.lights,
        args.ambient,
        &args.style,
        args.roughness,
        args.strength,
    )?;
    let ext = args
        .out
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    if !matches!(ext.as_str(), "png" | "tif" | "tiff" | "jpg" | "jpeg") {
        return Err(CliError::usage(format!(
            "--out {} must end in .png, .tif, .tiff or .jpg",
            args.out.display()
        )));
    }
    if args.linear && matches!(ext.as_str(), "jpg" | "jpeg") {
        return Err(CliError::usage(
            "--linear writes 16 bits: use a .png or .tif output",
        ));
    }
    let ResultMaps {
        width: w,
        height: h,
        normals,
        albedo,
    } = read_maps(&args.results)?;
    let renderer = ViewRenderer::new(&args.plugins, args.gpu)?;
    if let Some(warning) = renderer.fallback_warning() {
        eprintln!("warning: {warning}");
    }
    let save = |r: Result<(), wedgelight_processing::maps::MapError>| {
        r.map_err(|e| CliError::new(e.to_string()))
    };
    if args.linear {
        let (w32, h32) = dims_u32(w, h)?;
        let mut img16: ImageBuffer<Rgb<u16>, Vec<u16>> = ImageBuffer::new(w32, h32);
        renderer.render_bands(&normals, &albedo, w, h, &view, &mut |y, rows| {
            let out = &mut img16.as_mut()[y * w * 3..(y * w + rows.len()) * 3];
            for (o, c) in out.chunks_exact_mut(3).zip(rows) {
                for k in 0..3 {
                    let v = c[k];
                    o[k] = (if v.is_finite() {
                        v.clamp(0.0, 1.0)
                    } else {
                        0.0
                    } * 65535.0)
                        .round() as u16;
                }
            }
        })?;
        save(wedgelight_processing::maps::save_image(&args.out, &img16))?;
    } else {
        let img8 = renderer.render_rgb8(&normals, &albedo, w, h, &view)?;
        save(wedgelight_processing::maps::save_image(&args.out, &img8))?;
    }
    let sidecar = Sidecar {
        format: "wedgelight-view",
        version: 1,
        source: args.results.display().to_string(),
        style: &args.style,
        setup: &view.setup,
        options: &view.options,
        linear: args.linear,
        filter_plugin: renderer.plugin().map(|p| p.path.display().to_string()),
        created: wedgelight_processing::time::now_rfc3339(),
    };
    let side = sidecar_path(&args.out);
    std::fs::write(
        &side,
        serde_json::to_string_pretty(&sidecar).unwrap_or_default(),
    )
    .map_err(|e| CliError::new(format!("{} cannot be written: {e}", side.display())))?;
    if let Some(p) = &args.save_preset {
        let name = p
            .file_stem()
            .map_or_else(|| "preset".to_owned(), |s| s.to_string_lossy().into_owned());
        std::fs::write(p, Preset::new(&name, view.setup.clone()).to_json())
            .map_err(|e| CliError::new(format!("{} cannot be written: {e}", p.display())))?;
    }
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
