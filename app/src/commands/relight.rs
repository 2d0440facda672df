//! `wedgelight relight RESULT_DIR --out IMAGE`: a view of the relit tablet
//! at full resolution, the way the kiosk renders it (through the `npr`
//! filter plugin), with the light setup saved beside it.

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Rgb};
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

fn parse_triple(s: &str) -> Result<[f32; 3], String> {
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

fn load_preset(name: &str) -> Result<Preset, CliError> {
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

pub fn run(args: &RelightArgs) -> Result<PathBuf, CliError> {
    let style = Style::parse(&args.style).map_err(|e| CliError::usage(e.to_string()))?;
    let mut setup = match &args.preset {
        Some(name) => load_preset(name)?.setup,
        None => LightSetup::default(),
    };
    if !args.lights.is_empty() {
        if args.lights.len() > MAX_LIGHTS {
            return Err(CliError::usage(format!(
                "{} lights were given; at most {MAX_LIGHTS} are allowed",
                args.lights.len()
            )));
        }
        setup.lights.clone_from(&args.lights);
    }
    if let Some(a) = args.ambient {
        setup.ambient = a;
    }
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
    let (w, h, normals) =
        wedgelight_processing::maps::read_exr_rgb(&args.results.join("normals.exr"))?;
    let (aw, ah, albedo) =
        wedgelight_processing::maps::read_exr_rgb(&args.results.join("albedo.exr"))?;
    if (aw, ah) != (w, h) {
        return Err(CliError::new(format!(
            "{} is {aw}x{ah} but normals.exr is {w}x{h}; they come from different runs",
            args.results.join("albedo.exr").display()
        )));
    }
    let options = StyleOptions {
        roughness: args.roughness,
        strength: args.strength,
        ..StyleOptions::default()
    };
    let host = args.plugins.host();
    let plugin = if args.gpu {
        None
    } else {
        host.find(Kind::Filter, "npr-relight")
    };
    // By bands of rows, each with the neighbours its style reads and the
    // whole view's statistics fixed, written straight into the image: no
    // linear frame of the whole view is held (288 MB at 24 MP).
    let (band_opts, halo) = relight::band_options(&normals, w, h, &style, &options);
    let rows_per_band = (BAND_PIXELS / w.max(1)).max(1);
    let gpu = if args.gpu {
        Some(crate::gpu::GpuRelighter::new().map_err(|e| {
            CliError::new(format!("--gpu: {e}; leave out --gpu to render on the CPU"))
        })?)
    } else {
        None
    };
    if gpu.is_none() && plugin.is_none() {
        eprintln!("warning: the npr filter plugin was not found; the built-in renderer was used");
    }
    let params = serde_json::json!({
        "version": wedgelight_plugin_api::JSON_VERSION,
        "style": args.style,
        "setup": setup,
        "options": band_opts,
    })
    .to_string();
    let (w32, h32) = (w as u32, h as u32);
    let mut img8: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::new(
        if args.linear { 0 } else { w32 },
        if args.linear { 0 } else { h32 },
    );
    let mut img16: ImageBuffer<Rgb<u16>, Vec<u16>> = ImageBuffer::new(
        if args.linear { w32 } else { 0 },
        if args.linear { h32 } else { 0 },
    );
    let mut y = 0;
    while y < h {
        let end = (y + rows_per_band).min(h);
        let (r0, r1) = (y.saturating_sub(halo), (end + halo).min(h));
        let (n, a) = (&normals[r0 * w..r1 * w], &albedo[r0 * w..r1 * w]);
        let band = if let Some(gpu) = &gpu {
            gpu.render(n, a, w, r1 - r0, &setup, &style, &band_opts)
                .map_err(|e| CliError::new(format!("--gpu ({}): {e}", gpu.adapter)))?
        } else if let Some(p) = plugin {
            crate::plugins::filter(p, n, a, w, r1 - r0, &params)?
        } else {
            relight::render(n, a, w, r1 - r0, &setup, &style, &band_opts)
                .map_err(|e| CliError::new(e.to_string()))?
        };
        let rows = &band[(y - r0) * w..(end - r0) * w];
        if args.linear {
            let out = &mut img16.as_mut()[y * w * 3..end * w * 3];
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
        } else {
            let out = &mut img8.as_mut()[y * w * 3..end * w * 3];
            for (o, c) in out.chunks_exact_mut(3).zip(rows) {
                for k in 0..3 {
                    o[k] = wedgelight_processing::maps::srgb8(c[k]);
                }
            }
        }
        y = end;
    }
    let save = |r: Result<(), wedgelight_processing::maps::MapError>| {
        r.map_err(|e| CliError::new(e.to_string()))
    };
    if args.linear {
        save(wedgelight_processing::maps::save_image(&args.out, &img16))?;
    } else {
        save(wedgelight_processing::maps::save_image(&args.out, &img8))?;
    }
    let sidecar = Sidecar {
        format: "wedgelight-view",
        version: 1,
        source: args.results.display().to_string(),
        style: &args.style,
        setup: &setup,
        options: &options,
        linear: args.linear,
        filter_plugin: plugin.map(|p| p.path.display().to_string()),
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
        std::fs::write(p, Preset::new(&name, setup.clone()).to_json())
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
