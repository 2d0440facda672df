//! The photometric-stereo solvers as a plugin: a thin shim over
//! `wedgelight_processing::ps`, under the ids `--solver` takes.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Deserialize;
use wedgelight_plugin_api::{
    export_plugins, Context, PluginError, Samples, SolveBuffers, SolveRequest, Solver,
};
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::ps::{
    self, PsError, PsInput, PsOptions, PsOutputs, RobustOptions, SolverId,
};
use wedgelight_processing::stack::{self, StackView};
use wedgelight_processing::{Progress, Vec3};

/// `{"version": 1, "robust": {...}}`; every field optional.
#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Options {
    version: u32,
    robust: RobustOptions,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            version: wedgelight_plugin_api::JSON_VERSION,
            robust: RobustOptions::default(),
        }
    }
}

struct PsSolver(SolverId);

impl Solver for PsSolver {
    fn solve(
        &self,
        req: &SolveRequest<'_>,
        ctx: &Context<'_>,
        out: &mut SolveBuffers<'_>,
    ) -> Result<String, PluginError> {
        let opts: Options = if req.options_json.trim().is_empty() {
            Options::default()
        } else {
            serde_json::from_str(req.options_json).map_err(|e| {
                PluginError::bad_input(format!("the solver options are not valid: {e}"))
            })?
        };
        if opts.version != wedgelight_plugin_api::JSON_VERSION {
            return Err(PluginError::bad_input(format!(
                "the solver options are version {}, and this plugin reads version {}",
                opts.version,
                wedgelight_plugin_api::JSON_VERSION
            )));
        }
        let s = req.stack;
        if s.tile_pixels != stack::TILE_PIXELS {
            return Err(PluginError::bad_input(format!(
                "the stack has tiles of {} pixels, this plugin's processing uses {}",
                s.tile_pixels,
                stack::TILE_PIXELS
            )));
        }
        let samples = match s.samples {
            Samples::U8(v) => stack::Samples::U8(v),
            Samples::U16(v) => stack::Samples::U16(v),
            Samples::F32(v) => stack::Samples::F32(v),
        };
        let view = StackView::new(
            s.width,
            s.height,
            s.channels,
            s.lights,
            samples,
            s.saturation_level,
        )
        .ok_or_else(|| PluginError::bad_input("the stack's size and samples do not agree"))?;
        let directions: Vec<Vec3> = req
            .directions
            .chunks_exact(3)
            .map(|d| Vec3::new(d[0], d[1], d[2]))
            .collect();
        let calibration = req
            .calibration_json
            .map(|j| LightCalibration::from_json(j, Path::new("the host's calibration")))
            .transpose()
            .map_err(|e| PluginError::bad_input(e.to_string()))?;
        let mask: Option<Vec<bool>> = req.mask.map(|m| m.iter().map(|&b| b != 0).collect());
        let cancel = AtomicBool::new(false);
        let callback = |stage: &str, done: usize, total: usize| {
            ctx.progress(stage, done as u64, total as u64);
            if ctx.is_cancelled() {
                cancel.store(true, Ordering::Relaxed);
            }
        };
        let progress = Progress::new(&callback).with_cancel(&cancel);
        let input = PsInput {
            stack: view,
            directions: &directions,
            calibration: calibration.as_ref(),
            mask: mask.as_deref(),
            near: None,
            cfa: None,
        };
        let options = PsOptions {
            solver: self.0,
            robust: opts.robust,
        };
        // Straight into the host's buffers: no copy of the maps.
        let (normals, _) = out.normals.as_chunks_mut::<3>();
        let (albedo, _) = out.albedo.as_chunks_mut::<3>();
        let outputs = PsOutputs {
            normals,
            albedo,
            inliers: out.inliers,
            residual: out.residual,
        };
        let stats = ps::solve_into(&input, &options, &progress, outputs).map_err(|e| match e {
            PsError::Cancelled => PluginError::cancelled(),
            other => PluginError::failed(other.to_string()),
        })?;
        serde_json::to_string(&serde_json::json!({
            "version": wedgelight_plugin_api::JSON_VERSION,
            "stats": stats,
        }))
        .map_err(|e| PluginError::failed(format!("the statistics cannot be encoded: {e}")))
    }
}

export_plugins! {
    solver "ps-robust", "Robust photometric stereo: the Portable Light Dome's shadow and highlight rejection" => PsSolver(SolverId::Robust),
    solver "ps-l2", "Least-squares photometric stereo over every unsaturated measurement" => PsSolver(SolverId::L2),
}
