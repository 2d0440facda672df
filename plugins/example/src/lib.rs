//! The smallest working Wedgelight plugin: a filter that shades the
//! tablet's albedo under one directional light, `albedo * max(0, n . l)`.
//! Parameters: `{"version": 1, "light": [x, y, z]}` (default: upper left).

use wedgelight_plugin_api::{export_plugins, Context, Filter, FilterRequest, PluginError};

struct Shade;

impl Filter for Shade {
    fn apply(
        &self,
        req: &FilterRequest<'_>,
        _ctx: &Context<'_>,
        rgb: &mut [f32],
    ) -> Result<String, PluginError> {
        let light = parse_light(req.params_json).unwrap_or([-0.5, 0.5, 0.707]);
        let norm = light.iter().map(|v| v * v).sum::<f32>().sqrt();
        if !(norm > 0.0) {
            return Err(PluginError::bad_input("the light direction is zero"));
        }
        let l = light.map(|v| v / norm);
        for ((out, n), a) in rgb
            .chunks_exact_mut(3)
            .zip(req.normals.chunks_exact(3))
            .zip(req.albedo.chunks_exact(3))
        {
            let shade = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
            for c in 0..3 {
                // Undefined pixels (NaN normals) come out black.
                out[c] = if shade.is_nan() { 0.0 } else { a[c] * shade };
            }
        }
        Ok(String::new())
    }
}

/// Reads `"light": [x, y, z]` without a JSON library: the example stays dependency-free.
fn parse_light(json: &str) -> Option<[f32; 3]> {
    let start = json.find("\"light\"")?;
    let open = start + json[start..].find('[')? + 1;
    let close = open + json[open..].find(']')?;
    let v: Vec<f32> = json[open..close]
        .split(',')
        .map(|t| t.trim().parse().ok())
        .collect::<Option<_>>()?;
    (v.len() == 3).then(|| [v[0], v[1], v[2]])
}

export_plugins! {
    filter "example-shade", "Example: the albedo shaded under one light" => Shade,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shades_under_the_given_light_and_blackens_undefined_pixels() {
        let normals = [0.0, 0.0, 1.0, 0.6, 0.0, 0.8, f32::NAN, f32::NAN, f32::NAN];
        let albedo = [0.5, 0.25, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let req = FilterRequest {
            width: 3,
            height: 1,
            normals: &normals,
            albedo: &albedo,
            params_json: r#"{"version":1,"light":[1,0,0]}"#,
        };
        let mut rgb = [9.0f32; 9];
        wedgelight_plugin_api::in_process(None, None, |ctx| Shade.apply(&req, ctx, &mut rgb))
            .expect("apply");
        assert_eq!(rgb, [0.0, 0.0, 0.0, 0.6, 0.6, 0.6, 0.0, 0.0, 0.0]);
        let zero = FilterRequest {
            params_json: r#"{"light":[0,0,0]}"#,
            ..req
        };
        let e =
            wedgelight_plugin_api::in_process(None, None, |ctx| Shade.apply(&zero, ctx, &mut rgb))
                .expect_err("zero light");
        assert_eq!(e.message, "the light direction is zero");
    }
}
