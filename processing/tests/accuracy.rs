//! Accuracy of the solvers and the calibration against the simulated
//! tablet's exact ground truth (the bars of issue 2 / DESIGN.md section 7).

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use wedgelight_processing::calibration::{DomeIdentity, LightCalibration, WhiteSheetOptions};
use wedgelight_processing::geometry::fibonacci_hemisphere;
use wedgelight_processing::progress::Progress;
use wedgelight_processing::ps::{angular_error_deg, solve, PsInput, PsOptions, SolverId};
use wedgelight_processing::sim::{CaptureOptions, SimLight, TabletSpec, VirtualTablet};
use wedgelight_processing::stack::{ImageStack, SampleDepth};
use wedgelight_processing::Vec3;

const LIGHTS: usize = 96;

fn tablet() -> VirtualTablet {
    VirtualTablet::generate(&TabletSpec {
        width: 240,
        height: 180,
        seed: 11,
        lines: 4,
    })
}

fn capture(t: &VirtualTablet, lights: &[SimLight], opt: &CaptureOptions) -> ImageStack {
    let imgs = lights
        .iter()
        .enumerate()
        .map(|(j, l)| t.render(l, opt, j as u64))
        .collect();
    ImageStack::from_images(imgs, &[]).unwrap()
}

fn white(t: &VirtualTablet, lights: &[SimLight], opt: &CaptureOptions) -> ImageStack {
    let imgs = lights
        .iter()
        .enumerate()
        .map(|(j, l)| t.render_white_sheet(l, opt, j as u64))
        .collect();
    ImageStack::from_images(imgs, &[]).unwrap()
}

fn error(
    t: &VirtualTablet,
    stack: &ImageStack,
    dirs: &[Vec3],
    cal: Option<&LightCalibration>,
    solver: SolverId,
) -> f64 {
    let input = PsInput {
        stack: stack.view(),
        directions: dirs,
        calibration: cal,
        mask: None,
        near: None,
        cfa: None,
    };
    let opts = PsOptions {
        solver,
        ..PsOptions::default()
    };
    let r = solve(&input, &opts, &Progress::none()).unwrap();
    let (mean, max, n) = angular_error_deg(&r.normals, &t.normals, Some(&t.tablet_mask));
    eprintln!(
        "{solver:?}: mean {mean:.4} deg, max {max:.2} deg over {n} px; undefined {}",
        r.stats.undefined
    );
    mean
}

fn dome() -> DomeIdentity {
    DomeIdentity {
        model: "sim".into(),
        firmware: "1".into(),
        led_count: LIGHTS,
    }
}

#[test]
fn ideal_lambertian_8_and_16_bit_below_a_tenth_of_a_degree() {
    let t = tablet();
    let dirs = fibonacci_hemisphere(LIGHTS, 12.0);
    let lights = SimLight::white(&dirs);
    for depth in [SampleDepth::U8, SampleDepth::U16] {
        let stack = capture(&t, &lights, &CaptureOptions::ideal(depth));
        let e = error(&t, &stack, &dirs, None, SolverId::Robust);
        assert!(e < 0.1, "{depth:?}: {e} deg");
    }
}

#[test]
fn robust_beats_least_squares_with_shadows_highlights_and_noise() {
    let t = tablet();
    let dirs = fibonacci_hemisphere(LIGHTS, 12.0);
    let lights = SimLight::white(&dirs);
    let mut opt = CaptureOptions::realistic(SampleDepth::U8);
    opt.near_lights = None;
    opt.vignetting = 0.0;
    let stack = capture(&t, &lights, &opt);
    let l2 = error(&t, &stack, &dirs, None, SolverId::L2);
    let robust = error(&t, &stack, &dirs, None, SolverId::Robust);
    assert!(robust < 0.5, "robust {robust} deg");
    assert!(robust <= l2 / 3.0, "robust {robust} vs l2 {l2}");
    // Iterating to a tight convergence buys a little more accuracy.
    let input = PsInput {
        stack: stack.view(),
        directions: &dirs,
        calibration: None,
        mask: None,
        near: None,
        cfa: None,
    };
    let mut precise = PsOptions::default();
    precise.robust.convergence_rad =
        wedgelight_processing::ps::RobustOptions::PRECISE_CONVERGENCE_RAD;
    let r = solve(&input, &precise, &Progress::none()).unwrap();
    let (precise_err, _, _) = angular_error_deg(&r.normals, &t.normals, Some(&t.tablet_mask));
    eprintln!("precise: {precise_err:.4} deg");
    assert!(
        precise_err < robust,
        "precise {precise_err} vs default {robust}"
    );
}

#[test]
fn dark_16_bit_capture_keeps_its_accuracy() {
    // Real 16-bit captures are dark: most values under 5 % of full scale.
    let t = tablet();
    let dirs = fibonacci_hemisphere(LIGHTS, 12.0);
    let lights = SimLight::white(&dirs);
    let mut opt = CaptureOptions::realistic(SampleDepth::U16);
    opt.exposure = 0.05;
    opt.near_lights = None;
    opt.noise = Some(wedgelight_processing::sim::Noise {
        read_sigma: 0.0002,
        shot_sigma_at_full_scale: 0.004,
    });
    let stack = capture(&t, &lights, &opt);
    let l2 = error(&t, &stack, &dirs, None, SolverId::L2);
    let robust = error(&t, &stack, &dirs, None, SolverId::Robust);
    assert!(robust < 0.5, "robust {robust} deg");
    assert!(robust < l2 / 2.0, "robust {robust} vs l2 {l2}");
}

#[test]
fn white_sheet_calibration_matches_true_intensities() {
    let t = tablet();
    let dirs = fibonacci_hemisphere(LIGHTS, 12.0);
    let lights = SimLight::uneven(&dirs, 5, 0.25, 0.1);
    let mut opt = CaptureOptions::ideal(SampleDepth::U16);
    opt.noise = CaptureOptions::realistic(SampleDepth::U16).noise;
    let stack = capture(&t, &lights, &opt);
    let sheet = white(&t, &lights, &opt);
    let truth: Vec<[f32; 3]> = lights.iter().map(|l| l.rgb).collect();
    let true_cal = LightCalibration::from_intensities(&truth, &dirs, dome(), "truth");
    let sheet_cal = LightCalibration::from_white_sheet(
        &sheet,
        &dirs,
        dome(),
        "sheet",
        &WhiteSheetOptions::default(),
    )
    .unwrap();
    let with_truth = error(&t, &stack, &dirs, Some(&true_cal), SolverId::Robust);
    let with_sheet = error(&t, &stack, &dirs, Some(&sheet_cal), SolverId::Robust);
    let without = error(&t, &stack, &dirs, None, SolverId::Robust);
    assert!(
        (with_sheet - with_truth).abs() < 0.05,
        "sheet {with_sheet} vs truth {with_truth}"
    );
    assert!(
        without > 3.0 * with_sheet && without > 0.3,
        "uncalibrated {without} vs {with_sheet}"
    );
}

#[test]
fn falloff_field_corrects_near_lights() {
    let t = tablet();
    let dirs = fibonacci_hemisphere(LIGHTS, 12.0);
    let lights = SimLight::uneven(&dirs, 9, 0.25, 0.1);
    let mut opt = CaptureOptions::ideal(SampleDepth::U16);
    opt.near_lights = CaptureOptions::realistic(SampleDepth::U16).near_lights;
    let stack = capture(&t, &lights, &opt);
    let sheet = white(&t, &lights, &opt);
    let with_field = LightCalibration::from_white_sheet(
        &sheet,
        &dirs,
        dome(),
        "sheet",
        &WhiteSheetOptions::default(),
    )
    .unwrap();
    let flat = LightCalibration::from_white_sheet(
        &sheet,
        &dirs,
        dome(),
        "sheet",
        &WhiteSheetOptions {
            falloff: false,
            ..WhiteSheetOptions::default()
        },
    )
    .unwrap();
    let e_field = error(&t, &stack, &dirs, Some(&with_field), SolverId::Robust);
    let e_flat = error(&t, &stack, &dirs, Some(&flat), SolverId::Robust);
    assert!(e_field < 0.7 * e_flat, "field {e_field} vs flat {e_flat}");
}

#[test]
fn float_input_with_nan_samples_drops_only_those_samples() {
    // HDR float images in [0, 1] with a clipped patch and a few NaN samples.
    let t = tablet();
    let dirs = fibonacci_hemisphere(LIGHTS, 12.0);
    let lights = SimLight::white(&dirs);
    let opt = CaptureOptions::ideal(SampleDepth::F32);
    let imgs = lights
        .iter()
        .enumerate()
        .map(|(j, l)| {
            let mut img = t.render(l, &opt, j as u64).to_rgb32f();
            if j % 7 == 0 {
                img.put_pixel(100, 90, image::Rgb([f32::NAN, f32::INFINITY, 0.5]));
            }
            image::DynamicImage::ImageRgb32F(img)
        })
        .collect();
    let stack = ImageStack::from_images(imgs, &[]).unwrap();
    let input = PsInput {
        stack: stack.view(),
        directions: &dirs,
        calibration: None,
        mask: None,
        near: None,
        cfa: None,
    };
    let r = solve(&input, &PsOptions::default(), &Progress::none()).unwrap();
    assert_eq!(
        r.stats.undefined, 0,
        "a bad sample must not undefine its pixel"
    );
    let (mean, _, _) = angular_error_deg(&r.normals, &t.normals, Some(&t.tablet_mask));
    assert!(mean < 0.1, "{mean}");
}

#[test]
fn a_vanishing_light_intensity_only_loses_that_light() {
    let t = tablet();
    let dirs = fibonacci_hemisphere(24, 12.0);
    let lights = SimLight::white(&dirs);
    let stack = capture(&t, &lights, &CaptureOptions::ideal(SampleDepth::U8));
    let mut rgb = vec![[1.0f32; 3]; dirs.len()];
    rgb[3] = [1e-39, 1.0, 1.0];
    let cal = LightCalibration::from_intensities(&rgb, &dirs, dome(), "test");
    let input = PsInput {
        stack: stack.view(),
        directions: &dirs,
        calibration: Some(&cal),
        mask: None,
        near: None,
        cfa: None,
    };
    let r = solve(&input, &PsOptions::default(), &Progress::none()).unwrap();
    assert_eq!(r.stats.undefined, 0);
    assert!(r.stats.residual_median.is_finite());
}
