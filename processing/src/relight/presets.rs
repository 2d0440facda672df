//! Light presets: named light setups saved beside a view, and the built-in
//! ones.

use super::*;

/// A named, reusable light setup (JSON), as the kiosk saves them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preset {
    /// `"wedgelight-light-preset"`.
    pub format: String,
    pub version: u32,
    pub name: String,
    pub setup: LightSetup,
}

pub const PRESET_FORMAT: &str = "wedgelight-light-preset";

impl Preset {
    #[must_use]
    pub fn new(name: &str, setup: LightSetup) -> Self {
        Self {
            format: PRESET_FORMAT.into(),
            version: 1,
            name: name.into(),
            setup,
        }
    }

    /// Parses a preset file's text; the message says what is wrong.
    pub fn from_json(text: &str) -> Result<Self, String> {
        let p: Self =
            serde_json::from_str(text).map_err(|e| format!("it is not a light preset ({e})"))?;
        if p.format != PRESET_FORMAT || p.version != 1 {
            return Err(format!(
                "it is a {:?} version {} file, not a {PRESET_FORMAT} version 1",
                p.format, p.version
            ));
        }
        if p.setup.lights.len() > MAX_LIGHTS {
            return Err(format!(
                "it has {} lights; at most {MAX_LIGHTS} are allowed",
                p.setup.lights.len()
            ));
        }
        if let Some(i) = p
            .setup
            .lights
            .iter()
            .position(|l| normalize(l.direction).is_none())
        {
            return Err(format!("its light {i} has no direction"));
        }
        Ok(p)
    }

    #[must_use]
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

pub(super) fn light_at(azimuth_deg: f32, elevation_deg: f32) -> Light {
    let (a, e) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
    Light {
        direction: [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()],
        colour: [1.0; 3],
        intensity: 1.0,
    }
}

/// The built-in presets: raking light (15° up) from each quadrant, overhead,
/// and the classic upper-left light (45° up).
#[must_use]
pub fn builtin_presets() -> Vec<Preset> {
    let one = |name: &str, l: Light| {
        Preset::new(
            name,
            LightSetup {
                lights: vec![l],
                ambient: [0.0; 3],
            },
        )
    };
    vec![
        one("upper-left", light_at(135.0, 45.0)),
        one("overhead", light_at(0.0, 90.0)),
        one("raking-upper-left", light_at(135.0, 15.0)),
        one("raking-upper-right", light_at(45.0, 15.0)),
        one("raking-lower-left", light_at(225.0, 15.0)),
        one("raking-lower-right", light_at(315.0, 15.0)),
    ]
}

#[cfg(test)]
mod preset_tests {
    use super::*;

    #[test]
    fn presets_round_trip_and_bad_ones_are_refused() {
        for p in builtin_presets() {
            assert_eq!(Preset::from_json(&p.to_json()).as_ref(), Ok(&p));
        }
        let upper_left = &builtin_presets()[0].setup.lights[0].direction;
        assert!(
            upper_left[0] < 0.0 && upper_left[1] > 0.0,
            "upper left: -x, +y"
        );
        assert!(Preset::from_json("{}").is_err());
        let mut p = builtin_presets()[0].clone();
        p.setup.lights = vec![p.setup.lights[0]; 5];
        assert!(Preset::from_json(&p.to_json())
            .expect_err("five")
            .contains("at most 4"));
    }
}
