//! The PTM fitter as a plugin: a thin shim over `wedgelight_processing::ptm`.
//! Options: `{"version": 1, "format": "lrgb" | "rgb"}` (default LRGB).
//! Every conversion is `wedgelight_plugin_bridge`'s.

use wedgelight_plugin_api::{
    export_plugins, Context, FitRequest, PluginError, PtmFitter, JSON_VERSION,
};
use wedgelight_plugin_bridge::options::{PtmOptions, PTM_OPTIONS};
use wedgelight_plugin_bridge::{lights, parse_versioned, progress, stack, ToPluginError};
use wedgelight_processing::{hsh, ptm};

struct Fitter;

impl PtmFitter for Fitter {
    fn fit(
        &self,
        req: &FitRequest<'_>,
        ctx: &Context<'_>,
        coefficients: &mut [f32],
        rgb: &mut [f32],
    ) -> Result<String, PluginError> {
        let opts: PtmOptions = parse_versioned(req.options_json, PTM_OPTIONS)?;
        let view = stack::stack_view(&req.stack)?;
        let directions = lights::directions(req.directions);
        progress::with_progress(ctx, |p| {
            ptm::fit_into(view, &directions, opts.format, coefficients, rgb, p)
        })
        .map_err(|e| e.to_plugin_error())?;
        Ok(serde_json::json!({ "version": JSON_VERSION, "format": opts.format }).to_string())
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
        let view = stack::stack_view(&req.stack)?;
        let directions = lights::directions(req.directions);
        hsh::fit_into(view, &directions, coefficients).map_err(|e| e.to_plugin_error())?;
        Ok(
            serde_json::json!({ "version": JSON_VERSION, "format": "hsh", "terms": hsh::TERMS })
                .to_string(),
        )
    }
}

export_plugins! {
    ptm_fitter "ptm", "Polynomial Texture Map fitting (LRGB and RGB, per-pixel least squares)" => Fitter,
    ptm_fitter "hsh", "Hemispherical-harmonics RTI fitting (second order, 9 terms per channel)" => Hsh,
}

#[cfg(test)]
mod tests {
    use super::*;
    use wedgelight_plugin_api::Status;
    use wedgelight_processing::ptm::PtmFormat;
    use wedgelight_processing::stack::{self as pstack, StackView};
    use wedgelight_processing::{Progress, Vec3};

    /// 6x4 pixels under 9 lights, 3 channels, u16: a smooth relief.
    fn synthetic() -> (Vec<u16>, Vec<Vec3>, usize, usize) {
        let (w, h, channels) = (6usize, 4usize, 3usize);
        let dirs: Vec<Vec3> = (0..9)
            .map(|i| {
                let a = i as f32 * std::f32::consts::TAU / 9.0;
                let r = 0.2 + 0.07 * i as f32;
                let (x, y) = (r * a.cos(), r * a.sin());
                Vec3::new(x, y, (1.0 - x * x - y * y).sqrt())
            })
            .collect();
        let lights = dirs.len();
        let tiles = (w * h).div_ceil(pstack::TILE_PIXELS);
        let mut samples = vec![0u16; tiles * pstack::TILE_PIXELS * lights * channels];
        for p in 0..w * h {
            let (tile, within) = (p / pstack::TILE_PIXELS, p % pstack::TILE_PIXELS);
            for (l, d) in dirs.iter().enumerate() {
                for c in 0..channels {
                    let v = 20_000.0 * (1.0 + 0.1 * c as f32) * (d.z + 0.05 * (p as f32) * d.x);
                    let at = ((tile * pstack::TILE_PIXELS + within) * lights + l) * channels + c;
                    samples[at] = v.clamp(0.0, 65_535.0) as u16;
                }
            }
        }
        (samples, dirs, w, h)
    }

    #[test]
    fn fitting_through_the_trait_matches_fit_into_bit_for_bit() {
        let (samples, dirs, w, h) = synthetic();
        let view = StackView::new(
            w,
            h,
            3,
            dirs.len(),
            pstack::Samples::U16(&samples),
            65_535.0,
        )
        .expect("view");
        let flat = lights::flat_directions(&dirs);
        for format in [PtmFormat::Lrgb, PtmFormat::Rgb] {
            let options_json = PtmOptions::json(format);
            let req = FitRequest {
                stack: stack::stack_ref(&view),
                directions: &flat,
                options_json: &options_json,
            };
            let per_pixel = if format == PtmFormat::Lrgb { 6 } else { 18 };
            let rgb_len = if format == PtmFormat::Lrgb {
                3 * w * h
            } else {
                0
            };
            let (mut coefficients, mut rgb) = (vec![0f32; per_pixel * w * h], vec![0f32; rgb_len]);
            let answer = wedgelight_plugin_api::in_process(None, None, |ctx| {
                Fitter.fit(&req, ctx, &mut coefficients, &mut rgb)
            })
            .expect("fit");
            assert!(answer.contains(r#""version":1"#), "{answer}");
            let (mut c2, mut rgb2) = (vec![0f32; per_pixel * w * h], vec![0f32; rgb_len]);
            ptm::fit_into(view, &dirs, format, &mut c2, &mut rgb2, &Progress::none())
                .expect("direct");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&coefficients), bits(&c2), "{format:?}");
            assert_eq!(bits(&rgb), bits(&rgb2), "{format:?}");
            assert!(
                coefficients.iter().any(|&c| c != 0.0),
                "{format:?}: fitted something"
            );
        }
        // The HSH fitter too.
        let req = FitRequest {
            stack: stack::stack_ref(&view),
            directions: &flat,
            options_json: r#"{"version":1}"#,
        };
        let mut via = vec![0f32; w * h * 3 * hsh::TERMS];
        wedgelight_plugin_api::in_process(None, None, |ctx| Hsh.fit(&req, ctx, &mut via, &mut []))
            .expect("hsh");
        let mut direct = vec![0f32; w * h * 3 * hsh::TERMS];
        hsh::fit_into(view, &dirs, &mut direct).expect("direct hsh");
        assert!(via
            .iter()
            .zip(&direct)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn wrong_buffers_and_options_are_bad_input() {
        let (samples, dirs, w, h) = synthetic();
        let view = StackView::new(
            w,
            h,
            3,
            dirs.len(),
            pstack::Samples::U16(&samples),
            65_535.0,
        )
        .expect("view");
        let flat = lights::flat_directions(&dirs);
        let fit = |options_json: &str, coefficients: &mut [f32]| {
            let req = FitRequest {
                stack: stack::stack_ref(&view),
                directions: &flat,
                options_json,
            };
            let mut rgb = vec![0f32; 3 * w * h];
            wedgelight_plugin_api::in_process(None, None, |ctx| {
                Fitter.fit(&req, ctx, coefficients, &mut rgb)
            })
        };
        let e = fit(r#"{"version":1,"format":"lrgb"}"#, &mut [0f32; 5]).expect_err("short");
        assert_eq!(e.status, Status::BadInput);
        let e = fit(r#"{"version":4}"#, &mut vec![0f32; 6 * w * h]).expect_err("version");
        assert_eq!(e.message, "the PTM options are version 4, not 1");
    }
}
