//! The near-light iteration's helpers: the surface's heights from the
//! normals, and how far a pass moved them.

use wedgelight_processing::calibration::{CalibrationMethod, LightCalibration};
use wedgelight_processing::dome::NearGeometry;
use wedgelight_processing::ps::PsResult;

use crate::CliError;

/// Heights above the object plane in mm: the normals integrated over the
/// whole image (undefined ones count as flat), then shifted so that the
/// lowest 2 % of the image lies on the plane. A tablet on its support shows
/// the support around it; one that fills the frame is placed a little low.
pub(crate) fn surface_heights_mm(result: &PsResult, mm_per_px: f64) -> Result<Vec<f32>, CliError> {
    let z = wedgelight_processing::depth::integrate_poisson(
        &result.normals,
        result.width,
        result.height,
    )
    .map_err(|e| {
        CliError::new(format!(
            "the normals cannot be integrated for the near-light model: {e}"
        ))
    })?;
    let mut sorted: Vec<f32> = z.iter().copied().filter(|v| v.is_finite()).collect();
    if sorted.is_empty() {
        return Ok(vec![0.0; z.len()]);
    }
    let k = sorted.len() / 50;
    let (_, floor, _) = sorted.select_nth_unstable_by(k, f32::total_cmp);
    let floor = *floor;
    let mm = mm_per_px as f32;
    Ok(z.iter()
        .map(|&v| {
            if v.is_finite() {
                ((v - floor) * mm).max(0.0)
            } else {
                0.0
            }
        })
        .collect())
}

/// The light model a calibration allows: a white sheet calibrated for
/// distant lights has the near lights' fall-off in its field already, so
/// the near model would count it twice; one calibrated under near lights
/// brings its geometry along.
pub(crate) fn reconcile(
    near: Option<(NearGeometry, String)>,
    calibration: Option<&LightCalibration>,
    flagged: bool,
    warnings: &mut Vec<String>,
) -> Option<(NearGeometry, String)> {
    let Some(cal) = calibration else {
        return near;
    };
    match (near, cal.near_geometry()) {
        (None, Some(g)) => Some((g, format!("the light calibration {}", cal.source))),
        (Some(n), None)
            if cal.method == CalibrationMethod::WhiteSheet
                && cal.lights.iter().any(|l| l.falloff.is_some()) =>
        {
            if flagged {
                warnings.push(format!(
                    "the light calibration ({}) was made for distant lights, so its fall-off field already holds part of what the near-light model of {} explains; calibrate the white sheet with the same geometry",
                    cal.source, n.1
                ));
                Some(n)
            } else {
                warnings.push(format!(
                    "the light calibration ({}) was made for distant lights: the near-light model of {} is not used",
                    cal.source, n.1
                ));
                None
            }
        }
        (near, _) => near,
    }
}

/// Mean angle in degrees between two normal maps, over pixels defined in both.
pub(crate) fn mean_change_deg(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (p, q) in a.iter().zip(b) {
        if p[0].is_nan() || q[0].is_nan() {
            continue;
        }
        let dot = f64::from(p[0] * q[0] + p[1] * q[1] + p[2] * q[2]).clamp(-1.0, 1.0);
        sum += dot.acos().to_degrees();
        n += 1;
    }
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn change_is_the_mean_angle_over_defined_pixels() {
        let up = [0.0, 0.0, 1.0];
        let tilted = [0.0, 1.0f32.to_radians().sin(), 1.0f32.to_radians().cos()];
        let nan = [f32::NAN; 3];
        let c = mean_change_deg(&[up, up, nan], &[tilted, up, up]);
        assert!((c - 0.5).abs() < 1e-4, "{c}");
    }
}
