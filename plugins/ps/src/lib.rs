//! The photometric-stereo solvers as a plugin: a thin shim over
//! `wedgelight_processing::ps`, under the ids `--solver` takes. Every
//! conversion is `wedgelight_plugin_bridge`'s.

use wedgelight_plugin_api::{
    export_plugins, Context, PluginError, SolveBuffers, SolveRequest, Solver,
};
use wedgelight_plugin_bridge::options::{SolveAnswer, SolverOptions, SOLVER_OPTIONS};
use wedgelight_plugin_bridge::{lights, maps, parse_versioned, progress, stack, ToPluginError};
use wedgelight_processing::ps::{self, PsInput, PsOptions, SolverId};

struct PsSolver(SolverId);

impl Solver for PsSolver {
    fn solve(
        &self,
        req: &SolveRequest<'_>,
        ctx: &Context<'_>,
        out: &mut SolveBuffers<'_>,
    ) -> Result<String, PluginError> {
        let opts: SolverOptions = parse_versioned(req.options_json, SOLVER_OPTIONS)?;
        let view = stack::stack_view(&req.stack)?;
        let directions = lights::directions(req.directions);
        let calibration = lights::read_calibration(req.calibration_json)?;
        let mask = lights::mask_bools(req.mask);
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
        let stats = progress::with_progress(ctx, |p| {
            ps::solve_into(&input, &options, p, maps::ps_outputs(out))
        })
        .map_err(|e| e.to_plugin_error())?;
        SolveAnswer::json(&stats)
    }
}

export_plugins! {
    solver "ps-robust", "Robust photometric stereo: the Portable Light Dome's shadow and highlight rejection" => PsSolver(SolverId::Robust),
    solver "ps-l2", "Least-squares photometric stereo over every unsaturated measurement" => PsSolver(SolverId::L2),
}

#[cfg(test)]
mod tests {
    use super::*;
    use wedgelight_plugin_api::{Status, JSON_VERSION};
    use wedgelight_plugin_bridge::maps::SolveMaps;
    use wedgelight_processing::ps::PsOutputs;
    use wedgelight_processing::stack::{self as pstack, StackView};
    use wedgelight_processing::{Progress, Vec3};

    /// A tiny Lambertian stack: 7x5 pixels, 8 lights, 3 channels, u8, with
    /// a shadowed and a saturated sample so the robust path has work.
    fn synthetic() -> (Vec<u8>, Vec<Vec3>, usize, usize) {
        let (w, h, channels) = (7usize, 5usize, 3usize);
        let dirs: Vec<Vec3> = (0..8)
            .map(|i| {
                let a = i as f32 * std::f32::consts::TAU / 8.0;
                let (x, y) = (0.5 * a.cos(), 0.5 * a.sin());
                Vec3::new(x, y, (1.0 - x * x - y * y).sqrt())
            })
            .collect();
        let lights = dirs.len();
        let tiles = (w * h).div_ceil(pstack::TILE_PIXELS);
        let mut samples = vec![0u8; tiles * pstack::TILE_PIXELS * lights * channels];
        for p in 0..w * h {
            let (x, y) = ((p % w) as f32 - 3.0, (p / w) as f32 - 2.0);
            let n = Vec3::new(0.1 * x, -0.1 * y, 1.0)
                .normalized()
                .expect("not zero");
            let (tile, within) = (p / pstack::TILE_PIXELS, p % pstack::TILE_PIXELS);
            for (l, d) in dirs.iter().enumerate() {
                for c in 0..channels {
                    let albedo = [0.8, 0.6, 0.4][c];
                    let mut v = (255.0 * albedo * n.dot(*d).max(0.0)).round();
                    if p == 9 && l == 2 {
                        v = 255.0;
                    }
                    let at = ((tile * pstack::TILE_PIXELS + within) * lights + l) * channels + c;
                    samples[at] = v as u8;
                }
            }
        }
        (samples, dirs, w, h)
    }

    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    #[test]
    fn solving_through_the_trait_matches_solve_into_bit_for_bit() {
        let (samples, dirs, w, h) = synthetic();
        let view = StackView::new(w, h, 3, dirs.len(), pstack::Samples::U8(&samples), 255.0)
            .expect("view");
        let flat = lights::flat_directions(&dirs);
        let mask: Vec<bool> = (0..w * h).map(|p| p != 4).collect();
        let mask_bytes = lights::mask_bytes(Some(&mask));
        for (id, solver) in [("ps-robust", SolverId::Robust), ("ps-l2", SolverId::L2)] {
            let options_json = SolverOptions::json(&Default::default());
            let req = SolveRequest {
                stack: stack::stack_ref(&view),
                directions: &flat,
                mask: mask_bytes.as_deref(),
                calibration_json: None,
                options_json: &options_json,
            };
            let mut via = SolveMaps::new(w * h);
            let answer = wedgelight_plugin_api::in_process(None, None, |ctx| {
                PsSolver(solver).solve(&req, ctx, &mut via.buffers())
            })
            .expect("solve");
            let answer: SolveAnswer = serde_json::from_str(&answer).expect("answer");
            assert_eq!(answer.version, JSON_VERSION);

            let mut direct = SolveMaps::new(w * h);
            let stats = ps::solve_into(
                &PsInput {
                    stack: view,
                    directions: &dirs,
                    calibration: None,
                    mask: Some(&mask),
                    near: None,
                    cfa: None,
                },
                &PsOptions {
                    solver,
                    ..PsOptions::default()
                },
                &Progress::none(),
                PsOutputs {
                    normals: &mut direct.normals,
                    albedo: &mut direct.albedo,
                    inliers: &mut direct.inliers,
                    residual: &mut direct.residual,
                },
            )
            .expect("direct");
            assert!(stats.solved > 0, "{id}: {stats:?}");
            assert_eq!(answer.stats, stats, "{id}");
            assert!(
                same_bits(via.normals.as_flattened(), direct.normals.as_flattened()),
                "{id}"
            );
            assert!(
                same_bits(via.albedo.as_flattened(), direct.albedo.as_flattened()),
                "{id}"
            );
            assert!(same_bits(&via.residual, &direct.residual), "{id}");
            assert_eq!(via.inliers, direct.inliers, "{id}");
            assert!(via.normals[4][0].is_nan(), "{id}: the masked-out pixel");
        }
    }

    #[test]
    fn bad_options_and_a_cancel_are_reported_not_solved() {
        let (samples, dirs, w, h) = synthetic();
        let view = StackView::new(w, h, 3, dirs.len(), pstack::Samples::U8(&samples), 255.0)
            .expect("view");
        let flat = lights::flat_directions(&dirs);
        let req = |options_json| SolveRequest {
            stack: stack::stack_ref(&view),
            directions: &flat,
            mask: None,
            calibration_json: None,
            options_json,
        };
        let mut maps = SolveMaps::new(w * h);
        let run = |req: &SolveRequest<'_>, maps: &mut SolveMaps, cancel: bool| {
            let cancelled = move || cancel;
            wedgelight_plugin_api::in_process(None, Some(&cancelled), |ctx| {
                PsSolver(SolverId::Robust).solve(req, ctx, &mut maps.buffers())
            })
        };
        let e = run(&req(r#"{"version":2}"#), &mut maps, false).expect_err("version");
        assert_eq!(
            e.message,
            "the solver options are version 2, and this plugin reads version 1"
        );
        let e = run(&req(r#"{"version":1,"speed":9}"#), &mut maps, false).expect_err("field");
        assert_eq!(e.status, Status::BadInput);
        assert!(
            e.message.starts_with("the solver options are not valid"),
            "{e}"
        );
        let e = run(&req(""), &mut maps, true).expect_err("cancelled");
        assert_eq!(e.status, Status::Cancelled);
    }
}
