//! The relighting and non-photorealistic filters as a plugin: a thin shim
//! over `wedgelight_processing::relight`.
//!
//! Parameters: `{"version": 1, "style": "wet", "setup": {"lights": [...],
//! "ambient": [r, g, b]}, "options": {...}, "exaggeration": 4}`, every field
//! optional. `npr-relight` takes the style from the parameters; the others
//! are fixed styles.

use serde::Deserialize;
use wedgelight_plugin_api::{export_plugins, Context, Filter, FilterRequest, PluginError};
use wedgelight_processing::relight::{self, LightSetup, Style, StyleOptions};

#[derive(Debug, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Params {
    version: u32,
    style: Option<String>,
    setup: LightSetup,
    options: StyleOptions,
    exaggeration: Option<f32>,
}

impl Default for Params {
    fn default() -> Self {
        Self {
            version: wedgelight_plugin_api::JSON_VERSION,
            style: None,
            setup: LightSetup::default(),
            options: StyleOptions::default(),
            exaggeration: None,
        }
    }
}

struct Npr {
    /// `None`: the style comes from the parameters.
    style: Option<&'static str>,
}

impl Filter for Npr {
    fn apply(
        &self,
        req: &FilterRequest<'_>,
        _ctx: &Context<'_>,
        rgb: &mut [f32],
    ) -> Result<String, PluginError> {
        let params: Params = if req.params_json.trim().is_empty() {
            Params::default()
        } else {
            serde_json::from_str(req.params_json).map_err(|e| {
                PluginError::bad_input(format!("the filter parameters are not valid: {e}"))
            })?
        };
        if params.version != wedgelight_plugin_api::JSON_VERSION {
            return Err(PluginError::bad_input(format!(
                "the filter parameters are version {}, not {}",
                params.version,
                wedgelight_plugin_api::JSON_VERSION
            )));
        }
        let name = match (self.style, &params.style) {
            (Some("exaggerated"), _) => {
                format!("exaggerated:{}", params.exaggeration.unwrap_or(4.0))
            }
            (Some(fixed), _) => fixed.to_owned(),
            (None, Some(s)) => s.clone(),
            (None, None) => "dry".to_owned(),
        };
        let style = Style::parse(&name).map_err(|e| PluginError::bad_input(e.to_string()))?;
        let (normals, _) = req.normals.as_chunks::<3>();
        let (albedo, _) = req.albedo.as_chunks::<3>();
        let (out, _) = rgb.as_chunks_mut::<3>();
        relight::render_into(
            normals,
            albedo,
            req.width,
            req.height,
            &params.setup,
            &style,
            &params.options,
            out,
        )
        .map_err(|e| PluginError::bad_input(e.to_string()))?;
        Ok(
            serde_json::json!({ "version": wedgelight_plugin_api::JSON_VERSION, "style": name })
                .to_string(),
        )
    }
}

export_plugins! {
    filter "npr-relight", "Relighting in any style (dry, wet, shaded, exaggerated:S, curvature, normals, combinations)" => Npr { style: None },
    filter "npr-shaded", "Shading with uniform albedo" => Npr { style: Some("shaded") },
    filter "npr-exaggerated", "Slope exaggeration, n* = normalize(nx, ny, nz / S)" => Npr { style: Some("exaggerated") },
    filter "npr-curvature", "Mean curvature on a diverging colour map" => Npr { style: Some("curvature") },
    filter "npr-normals", "Normal visualisation, (n + 1) / 2" => Npr { style: Some("normals") },
    filter "npr-specular-enhancement", "RTIViewer's specular enhancement" => Npr { style: Some("specular-enhancement") },
    filter "npr-unsharp", "Unsharp masking of the normals, then dry shading" => Npr { style: Some("unsharp+dry") },
}
