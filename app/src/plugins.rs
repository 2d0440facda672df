//! The app's side of the plugin host: finding plugins, and calling the
//! solver (and, as they arrive, the fitter and filters) through them with
//! `processing`'s types.

use std::path::PathBuf;

use wedgelight_plugin_api::{Kind, LoadedPlugin, PluginHost, SolveBuffers, SolveRequest, StackRef};
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::ps::{PsResult, PsStats, RobustOptions, SolverId};
use wedgelight_processing::stack::{self, StackView};
use wedgelight_processing::{Progress, Vec3};

use crate::CliError;

/// `--plugins DIR`, shared by every command that loads plugins.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct PluginArgs {
    /// A folder of plugins, searched before $WEDGELIGHT_PLUGINS and the
    /// executable's folder (repeatable). Every shared library in it is
    /// tried, whatever its name; `wedgelight plugins` lists each refused.
    #[arg(long = "plugins", value_name = "DIR")]
    pub plugin_dirs: Vec<PathBuf>,
}

impl PluginArgs {
    /// Loads the plugins these folders, the environment and the executable's folder hold.
    #[must_use]
    pub fn host(&self) -> PluginHost {
        PluginHost::discover(&self.plugin_dirs)
    }
}

fn api_stack<'a>(view: &StackView<'a>) -> StackRef<'a> {
    use wedgelight_plugin_api::Samples as A;
    StackRef {
        width: view.width(),
        height: view.height(),
        channels: view.channels(),
        lights: view.len(),
        tile_pixels: stack::TILE_PIXELS,
        samples: match view.samples() {
            stack::Samples::U8(v) => A::U8(v),
            stack::Samples::U16(v) => A::U16(v),
            stack::Samples::F32(v) => A::F32(v),
        },
        saturation_level: view.saturation_level(),
    }
}

/// Solves through a solver plugin; the same answer as `ps::solve`.
pub fn solve(
    plugin: &LoadedPlugin,
    solver: SolverId,
    view: StackView<'_>,
    directions: &[Vec3],
    calibration: Option<&LightCalibration>,
    mask: Option<&[bool]>,
    robust: &RobustOptions,
    progress: &Progress<'_>,
) -> Result<PsResult, CliError> {
    let pixels = view.width() * view.height();
    let dirs: Vec<f32> = directions.iter().flat_map(|d| d.to_array()).collect();
    let mask_bytes: Option<Vec<u8>> = mask.map(|m| m.iter().map(|&b| u8::from(b)).collect());
    let calibration_json = calibration.map(LightCalibration::to_json);
    let options_json = serde_json::json!({
        "version": wedgelight_plugin_api::JSON_VERSION,
        "robust": robust,
    })
    .to_string();
    let request = SolveRequest {
        stack: api_stack(&view),
        directions: &dirs,
        mask: mask_bytes.as_deref(),
        calibration_json: calibration_json.as_deref(),
        options_json: &options_json,
    };
    let mut normals = vec![[f32::NAN; 3]; pixels];
    let mut albedo = vec![[f32::NAN; 3]; pixels];
    let mut inliers = vec![0u16; pixels];
    let mut residual = vec![f32::NAN; pixels];
    let mut buffers = SolveBuffers {
        normals: normals.as_flattened_mut(),
        albedo: albedo.as_flattened_mut(),
        inliers: &mut inliers,
        residual: &mut residual,
    };
    let on_progress =
        |stage: &str, done: u64, total: u64| progress.set(stage, done as usize, total as usize);
    let cancelled = || progress.is_cancelled();
    let json = plugin
        .solve(&request, &mut buffers, Some(&on_progress), Some(&cancelled))
        .map_err(|e| {
            CliError::new(format!(
                "solver plugin {} ({}) failed: {}",
                plugin.id,
                plugin.path.display(),
                e.message
            ))
        })?;
    #[derive(serde::Deserialize)]
    struct Answer {
        version: u32,
        stats: PsStats,
    }
    let answer: Answer = serde_json::from_str(&json).map_err(|e| {
        CliError::new(format!(
            "solver plugin {} ({}) returned statistics that are not valid: {e}",
            plugin.id,
            plugin.path.display()
        ))
    })?;
    if answer.version != wedgelight_plugin_api::JSON_VERSION {
        return Err(CliError::new(format!(
            "solver plugin {} ({}) answers in JSON version {}, not {}",
            plugin.id,
            plugin.path.display(),
            answer.version,
            wedgelight_plugin_api::JSON_VERSION
        )));
    }
    Ok(PsResult {
        width: view.width(),
        height: view.height(),
        solver,
        normals,
        albedo,
        inliers,
        residual,
        stats: answer.stats,
    })
}

/// The solver plugins available, for messages.
#[must_use]
pub fn solver_ids(host: &PluginHost) -> Vec<&str> {
    host.ids(Kind::Solver)
}

/// Fits a PTM through a fitter plugin; the same answer as `ptm::fit`.
pub fn fit_ptm(
    plugin: &LoadedPlugin,
    view: StackView<'_>,
    directions: &[Vec3],
    format: wedgelight_processing::ptm::PtmFormat,
    progress: &Progress<'_>,
) -> Result<wedgelight_processing::ptm::PtmFit, CliError> {
    use wedgelight_processing::ptm::PtmFormat;
    let pixels = view.width() * view.height();
    let dirs: Vec<f32> = directions.iter().flat_map(|d| d.to_array()).collect();
    let options_json =
        serde_json::json!({ "version": wedgelight_plugin_api::JSON_VERSION, "format": format })
            .to_string();
    let request = wedgelight_plugin_api::FitRequest {
        stack: api_stack(&view),
        directions: &dirs,
        options_json: &options_json,
    };
    let per_pixel = if format == PtmFormat::Lrgb { 6 } else { 18 };
    let mut coefficients = vec![0f32; per_pixel * pixels];
    let mut rgb = vec![[0f32; 3]; if format == PtmFormat::Lrgb { pixels } else { 0 }];
    let on_progress =
        |stage: &str, done: u64, total: u64| progress.set(stage, done as usize, total as usize);
    plugin
        .fit(
            &request,
            &mut coefficients,
            rgb.as_flattened_mut(),
            Some(&on_progress),
        )
        .map_err(|e| {
            CliError::new(format!(
                "PTM fitter plugin {} ({}) failed: {}",
                plugin.id,
                plugin.path.display(),
                e.message
            ))
        })?;
    Ok(wedgelight_processing::ptm::PtmFit {
        width: view.width(),
        height: view.height(),
        format,
        coefficients,
        rgb,
    })
}

/// Runs a filter plugin on normal and albedo maps; linear RGB out.
pub fn filter(
    plugin: &LoadedPlugin,
    normals: &[[f32; 3]],
    albedo: &[[f32; 3]],
    width: usize,
    height: usize,
    params_json: &str,
) -> Result<Vec<[f32; 3]>, CliError> {
    let mut rgb = vec![[0f32; 3]; width * height];
    let request = wedgelight_plugin_api::FilterRequest {
        width,
        height,
        normals: normals.as_flattened(),
        albedo: albedo.as_flattened(),
        params_json,
    };
    plugin
        .filter(&request, rgb.as_flattened_mut())
        .map_err(|e| {
            CliError::new(format!(
                "filter plugin {} ({}) failed: {}",
                plugin.id,
                plugin.path.display(),
                e.message
            ))
        })?;
    Ok(rgb)
}

/// Fits the HSH RTI through its fitter plugin (`hsh`).
pub fn fit_hsh(
    plugin: &LoadedPlugin,
    view: StackView<'_>,
    directions: &[Vec3],
) -> Result<wedgelight_processing::hsh::HshFit, CliError> {
    let pixels = view.width() * view.height();
    let dirs: Vec<f32> = directions.iter().flat_map(|d| d.to_array()).collect();
    let options_json =
        serde_json::json!({ "version": wedgelight_plugin_api::JSON_VERSION }).to_string();
    let request = wedgelight_plugin_api::FitRequest {
        stack: api_stack(&view),
        directions: &dirs,
        options_json: &options_json,
    };
    let mut coefficients = vec![0f32; pixels * 3 * wedgelight_processing::hsh::TERMS];
    plugin
        .fit(&request, &mut coefficients, &mut [], None)
        .map_err(|e| {
            CliError::new(format!(
                "RTI fitter plugin {} ({}) failed: {}",
                plugin.id,
                plugin.path.display(),
                e.message
            ))
        })?;
    Ok(wedgelight_processing::hsh::HshFit {
        width: view.width(),
        height: view.height(),
        coefficients,
    })
}
