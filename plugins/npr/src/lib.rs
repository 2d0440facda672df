//! The relighting and non-photorealistic filters as a plugin: a thin shim
//! over `wedgelight_processing::relight`.
//!
//! Parameters: `{"version": 1, "style": "wet", "setup": {"lights": [...],
//! "ambient": [r, g, b]}, "options": {...}, "exaggeration": 4}`, every field
//! optional. `npr-relight` takes the style from the parameters; the others
//! are fixed styles. Every conversion is `wedgelight_plugin_bridge`'s.

use serde::Deserialize;
use wedgelight_plugin_api::{export_plugins, Context, Filter, FilterRequest, PluginError};
use wedgelight_plugin_bridge::options::FILTER_PARAMETERS;
use wedgelight_plugin_bridge::{maps, parse_versioned, ToPluginError, Versioned};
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

impl Versioned for Params {
    fn version(&self) -> u32 {
        self.version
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
        let params: Params = parse_versioned(req.params_json, FILTER_PARAMETERS)?;
        let name = match (self.style, &params.style) {
            (Some("exaggerated"), _) => {
                format!("exaggerated:{}", params.exaggeration.unwrap_or(4.0))
            }
            (Some(fixed), _) => fixed.to_owned(),
            (None, Some(s)) => s.clone(),
            (None, None) => "dry".to_owned(),
        };
        let style = Style::parse(&name).map_err(|e| e.to_plugin_error())?;
        let (normals, albedo) = maps::filter_maps(req);
        let out = maps::rgb_mut(rgb);
        relight::render_into(
            wedgelight_processing::maps::MapsRef::new(normals, albedo, req.width, req.height),
            &params.setup,
            &style,
            &params.options,
            out,
        )
        .map_err(|e| e.to_plugin_error())?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use wedgelight_plugin_api::Status;
    use wedgelight_plugin_bridge::maps::filter_request;
    use wedgelight_processing::maps::MapsRef;

    fn maps(w: usize, h: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let normals = (0..w * h)
            .map(|p| {
                let (x, y) = ((p % w) as f32 - 2.0, (p / w) as f32 - 1.5);
                let l = (0.01 * x * x + 0.01 * y * y + 1.0f32).sqrt();
                if p == 3 {
                    [f32::NAN; 3]
                } else {
                    [0.1 * x / l, -0.1 * y / l, 1.0 / l]
                }
            })
            .collect();
        let albedo = (0..w * h)
            .map(|p| [0.2 + 0.03 * p as f32, 0.5, 0.7])
            .collect();
        (normals, albedo)
    }

    fn apply(npr: &Npr, req: &FilterRequest<'_>) -> Result<Vec<f32>, PluginError> {
        let mut rgb = vec![-1f32; 3 * req.width * req.height];
        wedgelight_plugin_api::in_process(None, None, |ctx| npr.apply(req, ctx, &mut rgb))?;
        Ok(rgb)
    }

    #[test]
    fn each_filter_renders_what_processing_renders_bit_for_bit() {
        let (w, h) = (5, 4);
        let (normals, albedo) = maps(w, h);
        for (npr, params, style) in [
            (Npr { style: None }, "", "dry"),
            (Npr { style: None }, r#"{"version":1,"style":"wet"}"#, "wet"),
            (
                Npr {
                    style: Some("shaded"),
                },
                "",
                "shaded",
            ),
            (
                Npr {
                    style: Some("exaggerated"),
                },
                r#"{"version":1,"exaggeration":3}"#,
                "exaggerated:3",
            ),
            (
                Npr {
                    style: Some("unsharp+dry"),
                },
                "",
                "unsharp+dry",
            ),
        ] {
            let via = apply(&npr, &filter_request(&normals, &albedo, w, h, params))
                .unwrap_or_else(|e| panic!("{style}: {e}"));
            let direct = relight::render(
                MapsRef::new(&normals, &albedo, w, h),
                &LightSetup::default(),
                &Style::parse(style).expect("style"),
                &StyleOptions::default(),
            )
            .expect("render");
            let direct: Vec<u32> = direct.as_flattened().iter().map(|v| v.to_bits()).collect();
            let via: Vec<u32> = via.iter().map(|v| v.to_bits()).collect();
            assert_eq!(via, direct, "{style}");
        }
    }

    #[test]
    fn a_bad_style_or_version_is_bad_input_in_one_sentence() {
        let (w, h) = (5, 4);
        let (normals, albedo) = maps(w, h);
        let npr = Npr { style: None };
        let e = apply(
            &npr,
            &filter_request(
                &normals,
                &albedo,
                w,
                h,
                r#"{"version":1,"style":"glitter"}"#,
            ),
        )
        .expect_err("style");
        assert_eq!(e.status, Status::BadInput);
        assert!(e.message.contains("glitter"), "{e}");
        let e = apply(
            &npr,
            &filter_request(&normals, &albedo, w, h, r#"{"version":0}"#),
        )
        .expect_err("version");
        assert_eq!(e.message, "the filter parameters are version 0, not 1");
    }
}
