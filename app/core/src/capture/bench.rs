//! The simulated bench's scene: the virtual tablet of `processing`, lit by
//! the LEDs of whatever dome is in use, with exact ground truth. `hal` may
//! not depend on `processing`, so the two meet here.

use std::sync::Arc;

use wedgelight_hal::sim::{Scene, Subject};
use wedgelight_processing::sim::{CaptureOptions, SimLight, TabletSpec, VirtualTablet};
use wedgelight_processing::stack::SampleDepth;
use wedgelight_processing::Vec3;

/// Seed of the simulated tablet (its wedges and clay).
pub const TABLET_SEED: u64 = 7;
/// Seed of the simulated LEDs' uneven brightness and tint.
pub const LED_SEED: u64 = 11;

/// The virtual tablet under a dome, as the simulated camera's scene.
#[derive(Debug)]
pub struct TabletScene {
    pub tablet: VirtualTablet,
    /// Each LED's true direction, colour and brightness.
    pub lights: Vec<SimLight>,
    pub options: CaptureOptions,
}

impl TabletScene {
    /// A tablet of `width`x`height` pixels under LEDs at `directions`:
    /// realistic optics (cast shadows, sheen, near-light fall-off,
    /// vignetting); noise and quantisation come from the camera's sensor.
    #[must_use]
    pub fn new(width: u32, height: u32, directions: &[[f64; 3]]) -> Self {
        let tablet = VirtualTablet::generate(&TabletSpec {
            width: width as usize,
            height: height as usize,
            seed: TABLET_SEED,
            lines: 5,
        });
        let dirs: Vec<Vec3> = directions
            .iter()
            .map(|d| Vec3::new(d[0] as f32, d[1] as f32, d[2] as f32))
            .collect();
        let lights = SimLight::uneven(&dirs, LED_SEED, 0.15, 0.04);
        let mut options = CaptureOptions::realistic(SampleDepth::F32);
        options.noise = None;
        options.exposure = 0.8;
        // The LEDs sit where the simulated dome says they are.
        if let Some(n) = &mut options.near_lights {
            n.dome_radius_mm = wedgelight_hal::sim::SIM_DOME_RADIUS_MM as f32;
        }
        Self {
            tablet,
            lights,
            options,
        }
    }

    /// As a shared scene for the simulated camera.
    #[must_use]
    pub fn shared(width: u32, height: u32, directions: &[[f64; 3]]) -> Arc<dyn Scene> {
        Arc::new(Self::new(width, height, directions))
    }
}

impl Scene for TabletScene {
    fn size(&self) -> (u32, u32) {
        (self.tablet.width as u32, self.tablet.height as u32)
    }

    fn render(&self, subject: Subject, led: usize) -> Vec<f32> {
        let Some(light) = self.lights.get(led) else {
            return vec![0.0; self.tablet.width * self.tablet.height * 3];
        };
        match subject {
            Subject::Tablet => self.tablet.render_linear(light, &self.options, led as u64),
            Subject::WhiteSheet => {
                self.tablet
                    .render_white_sheet_linear(light, &self.options, led as u64)
            }
        }
    }

    fn field_width_mm(&self) -> Option<f64> {
        self.options
            .near_lights
            .map(|n| f64::from(n.field_width_mm))
    }
}
