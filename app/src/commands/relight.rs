//! `wedgelight relight RESULT_DIR --out IMAGE`: a view of the relit tablet
//! at full resolution, the way the kiosk renders it (through the `npr`
//! filter plugin), with the light setup saved beside it. The rendering and
//! the export are [`wedgelight_publish::view`]'s.

use std::path::PathBuf;

use wedgelight_processing::relight::{Light, LightSetup, Style, StyleOptions, MAX_LIGHTS};

use crate::cli::PluginArgs;
use crate::CliError;
pub use wedgelight_publish::view::sidecar_path;
use wedgelight_publish::view::{load_preset, ExportRequest, ViewSpec};

/// How a view is lit and drawn: the flags `relight` and `fatcross` share.
#[derive(Debug, Clone, clap::Args)]
pub struct ViewArgs {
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
    /// Beckmann roughness of `wet`.
    #[arg(long, default_value_t = 0.3)]
    pub roughness: f32,
    /// Specular strength of `wet`.
    #[arg(long, default_value_t = 1.0)]
    pub strength: f32,
}

impl ViewArgs {
    /// The preset's lights (else the default light), replaced by `--light`
    /// when any are given, the ambient by `--ambient`.
    pub fn spec(&self) -> Result<ViewSpec, CliError> {
        let parsed = Style::parse(&self.style).map_err(|e| CliError::usage(e.to_string()))?;
        let mut setup = match &self.preset {
            Some(name) => load_preset(name)?.setup,
            None => LightSetup::default(),
        };
        if !self.lights.is_empty() {
            if self.lights.len() > MAX_LIGHTS {
                return Err(CliError::usage(format!(
                    "{} lights were given; at most {MAX_LIGHTS} are allowed",
                    self.lights.len()
                )));
            }
            setup.lights = self.lights.clone();
        }
        if let Some(a) = self.ambient {
            setup.ambient = a;
        }
        Ok(ViewSpec {
            setup,
            style_name: self.style.clone(),
            style: parsed,
            options: StyleOptions {
                roughness: self.roughness,
                strength: self.strength,
                ..StyleOptions::default()
            },
        })
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct RelightArgs {
    /// A `process` output folder (normals.exr and albedo.exr).
    pub results: PathBuf,
    /// The image to write: .png (8-bit sRGB, or 16-bit linear with --linear), .tif/.tiff, or .jpg.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub view: ViewArgs,
    /// Save the light setup used as a preset file, for reuse.
    #[arg(long = "save-preset")]
    pub save_preset: Option<PathBuf>,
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

/// The command: renders and writes the view; returns the sidecar's path.
pub fn run(args: &RelightArgs) -> Result<PathBuf, CliError> {
    // A preset file read is an input: neither the image nor the saved preset replaces it.
    if let Some(p) = args.view.preset.as_deref().map(std::path::Path::new) {
        if p.is_file() {
            let input = [wedgelight_core::outputs::InputFile {
                path: p.to_path_buf(),
                what: "--preset".into(),
            }];
            wedgelight_core::outputs::check_named(&args.out, &input)?;
            if let Some(save) = &args.save_preset {
                wedgelight_core::outputs::check_named(save, &input)?;
            }
        }
    }
    Ok(wedgelight_publish::view::export(&ExportRequest {
        results: args.results.clone(),
        out: args.out.clone(),
        view: args.view.spec()?,
        linear: args.linear,
        gpu: args.gpu,
        plugins: args.plugins.dirs(),
        save_preset: args.save_preset.clone(),
    })?)
}
