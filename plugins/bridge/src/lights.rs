//! The lights across the boundary: directions (`Vec3` ⇄ three flat `f32`
//! each), the solve mask (`bool` ⇄ a byte each), and the light calibration
//! as `processing`'s own JSON.

use std::path::Path;

use wedgelight_plugin_api::PluginError;
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::Vec3;

use crate::ToPluginError;

/// Host side: unit directions as the flat `3 * lights` floats of a call.
#[must_use]
pub fn flat_directions(directions: &[Vec3]) -> Vec<f32> {
    directions.iter().flat_map(|d| d.to_array()).collect()
}

/// Plugin side: a call's flat directions as vectors (a trailing partial
/// triple, which the host never sends, is dropped).
#[must_use]
pub fn directions(flat: &[f32]) -> Vec<Vec3> {
    flat.chunks_exact(3)
        .map(|d| Vec3::new(d[0], d[1], d[2]))
        .collect()
}

/// Host side: a mask as one byte per pixel, non-zero = solve.
#[must_use]
pub fn mask_bytes(mask: Option<&[bool]>) -> Option<Vec<u8>> {
    mask.map(|m| m.iter().map(|&b| u8::from(b)).collect())
}

/// Plugin side: a call's mask bytes as `processing`'s mask.
#[must_use]
pub fn mask_bools(mask: Option<&[u8]>) -> Option<Vec<bool>> {
    mask.map(|m| m.iter().map(|&b| b != 0).collect())
}

/// Host side: the calibration as the JSON a solver call carries.
#[must_use]
pub fn calibration_json(calibration: Option<&LightCalibration>) -> Option<String> {
    calibration.map(LightCalibration::to_json)
}

/// Plugin side: the host's calibration JSON, read back (bad input if it
/// does not parse; the sentence names it "the host's calibration").
pub fn read_calibration(json: Option<&str>) -> Result<Option<LightCalibration>, PluginError> {
    json.map(|j| LightCalibration::from_json(j, Path::new("the host's calibration")))
        .transpose()
        .map_err(|e| e.to_plugin_error())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directions_and_masks_go_there_and_back_bit_for_bit() {
        let dirs = vec![
            Vec3::new(0.1, -0.2, 0.974_679_4),
            Vec3::new(-0.6, 0.0, 0.8),
            Vec3::new(f32::MIN_POSITIVE, 1e-30, 1.0),
        ];
        let flat = flat_directions(&dirs);
        assert_eq!(flat.len(), 9);
        let back = directions(&flat);
        for (a, b) in dirs.iter().zip(&back) {
            assert_eq!(
                a.to_array().map(f32::to_bits),
                b.to_array().map(f32::to_bits)
            );
        }
        let mask = [true, false, true];
        let bytes = mask_bytes(Some(&mask)).expect("bytes");
        assert_eq!(bytes, [1, 0, 1]);
        assert_eq!(mask_bools(Some(&bytes)).as_deref(), Some(&mask[..]));
        assert_eq!(mask_bools(None), None);
    }

    #[test]
    fn a_calibration_goes_there_and_back_unchanged() {
        use wedgelight_processing::calibration::DomeIdentity;
        let cal = LightCalibration::from_intensities(
            &[[1.0, 0.9, 0.8], [0.7, 0.61, 0.5]],
            &[Vec3::new(0.0, 0.0, 1.0), Vec3::new(0.6, 0.0, 0.8)],
            DomeIdentity {
                model: "test".into(),
                firmware: "1".into(),
                led_count: 2,
            },
            "a test",
        );
        let json = calibration_json(Some(&cal)).expect("json");
        let back = read_calibration(Some(&json)).expect("parse").expect("some");
        assert_eq!(back, cal);
    }

    #[test]
    fn a_calibration_that_does_not_parse_is_bad_input_naming_the_host() {
        assert!(read_calibration(None).expect("none").is_none());
        let e = read_calibration(Some("{not json")).expect_err("bad");
        assert_eq!(e.status, wedgelight_plugin_api::Status::BadInput);
        assert!(e.message.contains("the host's calibration"), "{e}");
    }
}
