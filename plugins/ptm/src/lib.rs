//! The PTM fitter as a plugin: a thin shim over `wedgelight_processing::ptm`.
//! Options: `{"version": 1, "format": "lrgb" | "rgb"}` (default LRGB).

use std::sync::atomic::{AtomicBool, Ordering};

use serde::Deserialize;
use wedgelight_plugin_api::{export_plugins, Context, FitRequest, PluginError, PtmFitter, Samples};
use wedgelight_processing::ptm::{self, PtmError, PtmFormat};
use wedgelight_processing::stack::{self, StackView};
use wedgelight_processing::{Progress, Vec3};

#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Options {
    version: u32,
    format: PtmFormat,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            version: wedgelight_plugin_api::JSON_VERSION,
            format: PtmFormat::Lrgb,
        }
    }
}

struct Fitter;

impl PtmFitter for Fitter {
    fn fit(
        &self,
        req: &FitRequest<'_>,
        ctx: &Context<'_>,
        coefficients: &mut [f32],
        rgb: &mut [f32],
    ) -> Result<String, PluginError> {
        let opts: Options = if req.options_json.trim().is_empty() {
            Options::default()
        } else {
            serde_json::from_str(req.options_json).map_err(|e| {
                PluginError::bad_input(format!("the PTM options are not valid: {e}"))
            })?
        };
        if opts.version != wedgelight_plugin_api::JSON_VERSION {
            return Err(PluginError::bad_input(format!(
                "the PTM options are version {}, not {}",
                opts.version,
                wedgelight_plugin_api::JSON_VERSION
            )));
        }
        let view = view_of(req)?;
        let directions: Vec<Vec3> = req
            .directions
            .chunks_exact(3)
            .map(|d| Vec3::new(d[0], d[1], d[2]))
            .collect();
        let cancel = AtomicBool::new(false);
        let callback = |stage: &str, done: usize, total: usize| {
            ctx.progress(stage, done as u64, total as u64);
            if ctx.is_cancelled() {
                cancel.store(true, Ordering::Relaxed);
            }
        };
        let progress = Progress::new(&callback).with_cancel(&cancel);
        ptm::fit_into(view, &directions, opts.format, coefficients, rgb, &progress).map_err(
            |e| match e {
                PtmError::Cancelled => PluginError::cancelled(),
                PtmError::OutputSize(m) => PluginError::bad_input(m),
                other => PluginError::failed(other.to_string()),
            },
        )?;
        Ok(serde_json::json!({ "version": wedgelight_plugin_api::JSON_VERSION, "format": opts.format }).to_string())
    }
}

/// The second-order hemispherical harmonics of RTIBuilder's `.rti` files:
/// 27 coefficients per pixel (9 per channel), options `{"version": 1}`.
struct Hsh;

impl PtmFitter for Hsh {
    fn fit(
        &self,
        req: &FitRequest<'_>,
        _ctx: &Context<'_>,
        coefficients: &mut [f32],
        _rgb: &mut [f32],
    ) -> Result<String, PluginError> {
        let view = view_of(req)?;
        let directions: Vec<Vec3> = req
            .directions
            .chunks_exact(3)
            .map(|d| Vec3::new(d[0], d[1], d[2]))
            .collect();
        wedgelight_processing::hsh::fit_into(view, &directions, coefficients)
            .map_err(|e| PluginError::failed(e.to_string()))?;
        Ok(serde_json::json!({ "version": wedgelight_plugin_api::JSON_VERSION, "format": "hsh", "terms": wedgelight_processing::hsh::TERMS }).to_string())
    }
}

fn view_of<'a>(req: &FitRequest<'a>) -> Result<StackView<'a>, PluginError> {
    let s = req.stack;
    if s.tile_pixels != stack::TILE_PIXELS {
        return Err(PluginError::bad_input(
            "the stack's tiles are not this plugin's size",
        ));
    }
    let samples = match s.samples {
        Samples::U8(v) => stack::Samples::U8(v),
        Samples::U16(v) => stack::Samples::U16(v),
        Samples::F32(v) => stack::Samples::F32(v),
    };
    StackView::new(
        s.width,
        s.height,
        s.channels,
        s.lights,
        samples,
        s.saturation_level,
    )
    .ok_or_else(|| PluginError::bad_input("the stack's size and samples do not agree"))
}

export_plugins! {
    ptm_fitter "ptm", "Polynomial Texture Map fitting (LRGB and RGB, per-pixel least squares)" => Fitter,
    ptm_fitter "hsh", "Hemispherical-harmonics RTI fitting (second order, 9 terms per channel)" => Hsh,
}
