//! Dome geometry: where each LED is, for the near-light model.
//!
//! A 50 cm dome over a 10 cm field is not a set of distant lights: across
//! the field the direction to one LED turns by up to 6 degrees and its
//! irradiance changes by 20 %. [`DomeGeometry::Near`] places each LED at its
//! 3-D position in millimetres, in the image frame of DESIGN.md section 3
//! (x right, y toward the image's top, z up toward the camera, origin at the
//! centre of the imaged field on the object plane).
//!
//! Read from Relight's `.dome` JSON in both spellings ([`DomeGeometry::parse`]):
//! Relight's own (`domeDiameter`, `verticalOffset`, `imageWidth`,
//! `lightConfiguration` of `directional`, `spherical` or `lights3d`) and
//! RelightLab's (`diameter`, `positions`).

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::Vec3;

/// Where the lights are.
#[derive(Debug, Clone, PartialEq)]
pub enum DomeGeometry {
    /// Lights at infinity: the `.lp` directions hold everywhere.
    Directional,
    Near(NearGeometry),
}

/// LEDs as point sources at known positions over a field of known width.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NearGeometry {
    /// Each LED's position in mm, image frame, in the order of the lights.
    pub leds_mm: Vec<Vec3>,
    /// Width of the imaged field in mm (the image's full width).
    pub image_width_mm: f64,
}

/// Why a `.dome` file cannot be used. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum DomeError {
    #[error("dome file {0} cannot be read: {1}")]
    Read(PathBuf, String),
    #[error("dome file {0} is not valid JSON: {1}")]
    Json(PathBuf, String),
    #[error("dome file {0} {1}")]
    Invalid(PathBuf, String),
    #[error("dome file {path} places {found} LEDs, but the capture has {expected} lights; use the dome file of this dome")]
    Count {
        path: PathBuf,
        found: usize,
        expected: usize,
    },
}

fn number(v: &Value, keys: &[&str]) -> Option<f64> {
    keys.iter().find_map(|k| v.get(*k)).and_then(Value::as_f64)
}

fn points(v: &Value, key: &str) -> Result<Option<Vec<Vec3>>, String> {
    let Some(list) = v.get(key) else {
        return Ok(None);
    };
    let list = list
        .as_array()
        .ok_or_else(|| format!("has a {key:?} that is not an array"))?;
    list.iter()
        .enumerate()
        .map(|(i, p)| {
            let c = |k: &str| p.get(k).and_then(Value::as_f64);
            // Both {x, y, z} objects and [x, y, z] arrays appear in the wild.
            let xyz = match (c("x"), c("y"), c("z")) {
                (Some(x), Some(y), Some(z)) => Some([x, y, z]),
                _ => p.as_array().and_then(|a| match a.as_slice() {
                    [x, y, z] => Some([x.as_f64()?, y.as_f64()?, z.as_f64()?]),
                    _ => None,
                }),
            };
            match xyz {
                Some([x, y, z]) if x.is_finite() && y.is_finite() && z.is_finite() => {
                    Ok(Vec3::new(x as f32, y as f32, z as f32))
                }
                _ => Err(format!(
                    "has entry {i} of {key:?} that is not a point {{x, y, z}}"
                )),
            }
        })
        .collect::<Result<_, _>>()
        .map(Some)
}

impl DomeGeometry {
    /// Reads a `.dome` file; `lights` is the capture's light count.
    pub fn read(path: &Path, lights: usize) -> Result<Self, DomeError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| DomeError::Read(path.to_path_buf(), e.to_string()))?;
        Self::parse(&text, lights, path)
    }

    /// Parses `.dome` JSON (`path` names it in errors).
    pub fn parse(text: &str, lights: usize, path: &Path) -> Result<Self, DomeError> {
        let invalid = |why: String| DomeError::Invalid(path.to_path_buf(), why);
        let v: Value = serde_json::from_str(text)
            .map_err(|e| DomeError::Json(path.to_path_buf(), e.to_string()))?;
        if !v.is_object() {
            return Err(invalid("is not a JSON object".to_owned()));
        }
        let config = v
            .get("lightConfiguration")
            .and_then(Value::as_str)
            .map(str::to_ascii_lowercase);
        let width = number(&v, &["imageWidth"]);
        let diameter = number(&v, &["domeDiameter", "diameter"]);
        let offset = number(&v, &["verticalOffset"]).unwrap_or(0.0);
        if !offset.is_finite() {
            return Err(invalid(
                "has a verticalOffset that is not a number".to_owned(),
            ));
        }
        let positive = |name: &str, x: Option<f64>| -> Result<f64, DomeError> {
            match x {
                Some(x) if x.is_finite() && x > 0.0 => Ok(x),
                Some(x) => Err(invalid(format!(
                    "has {name} {x}, but it must be a positive length in mm"
                ))),
                None => Err(invalid(format!(
                    "gives no {name}, which near lights need (in mm)"
                ))),
            }
        };
        let directions = points(&v, "directions").map_err(invalid)?;
        let sphere = points(&v, "positionsSphere").map_err(invalid)?;
        let positions3d = points(&v, "positions3d")
            .map_err(invalid)?
            .or(points(&v, "positions").map_err(invalid)?);
        let leds: Vec<Vec3> = match config.as_deref() {
            Some("directional") => {
                if let Some(d) = &directions {
                    check_count(path, d.len(), lights)?;
                }
                return Ok(Self::Directional);
            }
            Some("spherical") | None if positions3d.is_none() => {
                let dirs = sphere.or(directions).ok_or_else(|| {
                    invalid("gives neither directions nor positions for its LEDs".to_owned())
                })?;
                if config.is_none() && diameter.is_none() {
                    // Directions alone, no dome size: distant lights.
                    check_count(path, dirs.len(), lights)?;
                    return Ok(Self::Directional);
                }
                let r = positive("domeDiameter", diameter)? / 2.0;
                dirs.iter()
                    .enumerate()
                    .map(|(i, d)| {
                        let len = d.norm();
                        if !(len > 1e-6) {
                            return Err(invalid(format!("has a zero direction for LED {i}")));
                        }
                        // On the sphere of that diameter, whose centre is
                        // verticalOffset above the object plane.
                        let u = d.scale(1.0 / len);
                        Ok(Vec3::new(
                            (f64::from(u.x) * r) as f32,
                            (f64::from(u.y) * r) as f32,
                            (f64::from(u.z) * r + offset) as f32,
                        ))
                    })
                    .collect::<Result<_, _>>()?
            }
            Some("lights3d") | None => positions3d.ok_or_else(|| {
                invalid("has lightConfiguration lights3d but no positions3d".to_owned())
            })?,
            Some("spherical") => {
                return Err(invalid(
                    "has lightConfiguration spherical but gives positions3d, not directions"
                        .to_owned(),
                ))
            }
            Some(other) => {
                return Err(invalid(format!(
                    "has lightConfiguration {other:?}; use directional, spherical or lights3d"
                )))
            }
        };
        check_count(path, leds.len(), lights)?;
        let image_width_mm = positive("imageWidth", width)?;
        if let Some(i) = leds.iter().position(|p| !(p.z > 0.0)) {
            return Err(invalid(format!(
                "places LED {i} at or below the object plane (z = {} mm)",
                leds[i].z
            )));
        }
        Ok(Self::Near(NearGeometry {
            leds_mm: leds,
            image_width_mm,
        }))
    }
}

fn check_count(path: &Path, found: usize, expected: usize) -> Result<(), DomeError> {
    if found == expected {
        Ok(())
    } else {
        Err(DomeError::Count {
            path: path.to_path_buf(),
            found,
            expected,
        })
    }
}

impl NearGeometry {
    /// The geometry of LEDs `leds` (indices into these), in that order;
    /// `None` if one is out of range.
    #[must_use]
    pub fn subset(&self, leds: &[usize]) -> Option<Self> {
        Some(Self {
            leds_mm: leds
                .iter()
                .map(|&l| self.leds_mm.get(l).copied())
                .collect::<Option<_>>()?,
            image_width_mm: self.image_width_mm,
        })
    }

    /// Millimetres per pixel for images `width` pixels wide.
    #[must_use]
    pub fn mm_per_px(&self, width: usize) -> f64 {
        self.image_width_mm / width.max(1) as f64
    }

    /// The surface point of pixel (x, y) (row 0 at the top) at `height_mm`.
    #[must_use]
    pub fn point_mm(
        &self,
        x: usize,
        y: usize,
        width: usize,
        height: usize,
        height_mm: f32,
    ) -> Vec3 {
        let mm = self.mm_per_px(width) as f32;
        Vec3::new(
            (x as f32 + 0.5 - width as f32 / 2.0) * mm,
            (height as f32 / 2.0 - y as f32 - 0.5) * mm,
            height_mm,
        )
    }

    /// Unit direction from `point` to LED `j`, and the irradiance factor there
    /// relative to the field's centre: the inverse square of the distance
    /// times the LED's emission cosine (its axis aims at the field's centre).
    #[must_use]
    pub fn light_at(&self, j: usize, point: Vec3) -> (Vec3, f32) {
        let led = self.leds_mm[j];
        let d = led - point;
        let d2 = d.dot(d);
        let r = d2.sqrt();
        let dir = d.scale(1.0 / r);
        let r0 = led.norm();
        let axis = led.scale(1.0 / r0);
        let emission = dir.dot(axis).max(0.0);
        (dir, r0 * r0 / d2 * emission)
    }

    /// The LEDs seen from the field's centre: the directions a `.lp` would give.
    #[must_use]
    pub fn central_directions(&self) -> Vec<Vec3> {
        self.leds_mm
            .iter()
            .map(|p| p.scale(1.0 / p.norm()))
            .collect()
    }

    /// A dome of LEDs at `radius_mm` along `directions`, over a field `image_width_mm` wide.
    #[must_use]
    pub fn on_sphere(directions: &[Vec3], radius_mm: f64, image_width_mm: f64) -> Self {
        Self {
            leds_mm: directions
                .iter()
                .map(|d| d.scale((f64::from(d.norm()).recip() * radius_mm) as f32))
                .collect(),
            image_width_mm,
        }
    }

    /// As Relight's `.dome` JSON (`lights3d`), which [`DomeGeometry::parse`] reads back.
    #[must_use]
    pub fn to_dome_json(&self, label: &str) -> String {
        let positions: Vec<Value> = self
            .leds_mm
            .iter()
            .map(|p| serde_json::json!({"x": p.x, "y": p.y, "z": p.z}))
            .collect();
        let v = serde_json::json!({
            "label": label,
            "notes": "written by Wedgelight",
            "imageWidth": self.image_width_mm,
            "domeDiameter": 2.0 * self.leds_mm.iter().map(|p| f64::from(p.norm())).fold(0.0, f64::max),
            "verticalOffset": 0.0,
            "lightConfiguration": "lights3d",
            "positions3d": positions,
        });
        serde_json::to_string_pretty(&v).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn p() -> &'static Path {
        Path::new("d.dome")
    }

    #[test]
    fn relight_spherical_places_leds_on_the_sphere_above_the_offset() {
        let text = r#"{"label":"pld","imageWidth":100,"domeDiameter":1000,"verticalOffset":20,
            "lightConfiguration":"spherical",
            "directions":[{"x":0,"y":0,"z":1},{"x":0.6,"y":0,"z":0.8},{"x":0,"y":-3,"z":4}]}"#;
        let DomeGeometry::Near(g) = DomeGeometry::parse(text, 3, p()).unwrap() else {
            panic!()
        };
        assert_eq!(g.image_width_mm, 100.0);
        assert!((g.leds_mm[0].z - 520.0).abs() < 1e-3);
        assert!((g.leds_mm[1].x - 300.0).abs() < 1e-3 && (g.leds_mm[1].z - 420.0).abs() < 1e-3);
        assert!((g.leds_mm[2].y + 300.0).abs() < 1e-3);
    }

    #[test]
    fn both_spellings_of_positions_are_read() {
        let relight = r#"{"imageWidth":80,"lightConfiguration":"lights3d",
            "positions3d":[{"x":1,"y":2,"z":300},{"x":-100,"y":0,"z":250}]}"#;
        let lab = r#"{"imageWidth":80,"diameter":700,"positions":[[1,2,300],[-100,0,250]]}"#;
        let a = DomeGeometry::parse(relight, 2, p()).unwrap();
        let b = DomeGeometry::parse(lab, 2, p()).unwrap();
        assert_eq!(a, b);
        let g = NearGeometry::on_sphere(&[Vec3::new(0.0, 0.0, 1.0)], 500.0, 100.0);
        let back = DomeGeometry::parse(&g.to_dome_json("x"), 1, p()).unwrap();
        assert_eq!(back, DomeGeometry::Near(g));
    }

    #[test]
    fn directional_domes_stay_directional() {
        let text = r#"{"lightConfiguration":"directional","directions":[{"x":0,"y":0,"z":1}]}"#;
        assert_eq!(
            DomeGeometry::parse(text, 1, p()).unwrap(),
            DomeGeometry::Directional
        );
    }

    #[test]
    fn bad_domes_are_one_sentence_naming_the_file() {
        let sphere = |extra: &str| {
            format!(
                r#"{{"lightConfiguration":"spherical","directions":[{{"x":0,"y":0,"z":1}}]{extra}}}"#
            )
        };
        for (text, lights, needle) in [
            ("{not json".to_owned(), 1, "not valid JSON"),
            ("[1,2]".to_owned(), 1, "not a JSON object"),
            (sphere(r#","imageWidth":100,"domeDiameter":0"#), 1, "domeDiameter 0"),
            (sphere(r#","imageWidth":0,"domeDiameter":500"#), 1, "imageWidth 0"),
            (sphere(r#","domeDiameter":500"#), 1, "no imageWidth"),
            (sphere(r#","imageWidth":100,"domeDiameter":500"#), 4, "places 1 LEDs"),
            (
                r#"{"lightConfiguration":"cone","positions3d":[]}"#.to_owned(),
                0,
                "lightConfiguration \"cone\"",
            ),
            (
                r#"{"lightConfiguration":"lights3d","imageWidth":9,"positions3d":[{"x":0,"y":0}]}"#
                    .to_owned(),
                1,
                "not a point",
            ),
            (
                r#"{"lightConfiguration":"lights3d","imageWidth":9,"positions3d":[{"x":0,"y":0,"z":-5}]}"#
                    .to_owned(),
                1,
                "below the object plane",
            ),
        ] {
            let e = DomeGeometry::parse(&text, lights, p()).unwrap_err().to_string();
            assert!(e.contains("d.dome"), "{e}");
            assert!(e.contains(needle), "{e} lacks {needle}");
            assert!(!e.contains('\n'), "{e}");
        }
    }

    #[test]
    fn light_at_the_centre_is_the_central_direction_at_unit_irradiance() {
        let g = NearGeometry::on_sphere(&[Vec3::new(0.6, 0.0, 0.8)], 500.0, 100.0);
        let (d, a) = g.light_at(0, Vec3::new(0.0, 0.0, 0.0));
        assert!((d.x - 0.6).abs() < 1e-6 && (a - 1.0).abs() < 1e-5);
        // Toward the LED: closer, so brighter; and the direction tilts up.
        let (d2, a2) = g.light_at(0, Vec3::new(50.0, 0.0, 0.0));
        assert!(a2 > 1.0 && d2.z > 0.8);
    }

    proptest! {
        #[test]
        fn parsing_never_panics(text in ".{0,200}", n in 0usize..5) {
            let _ = DomeGeometry::parse(&text, n, p());
        }

        #[test]
        fn parsing_json_shapes_never_panics(
            w in proptest::option::of(-10.0f64..200.0),
            d in proptest::option::of(-10.0f64..2000.0),
            pts in proptest::collection::vec((-500.0f64..500.0, -500.0f64..500.0, -50.0f64..600.0), 0..4),
            cfg in 0usize..4,
        ) {
            let cfg = ["spherical", "lights3d", "directional", "x"][cfg];
            let list: Vec<Value> = pts.iter().map(|(x, y, z)| serde_json::json!({"x": x, "y": y, "z": z})).collect();
            let mut v = serde_json::json!({"lightConfiguration": cfg, "directions": list, "positions3d": list});
            if let Some(w) = w { v["imageWidth"] = w.into(); }
            if let Some(d) = d { v["domeDiameter"] = d.into(); }
            let _ = DomeGeometry::parse(&v.to_string(), pts.len(), p());
        }
    }
}
