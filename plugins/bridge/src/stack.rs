//! The image stack across the boundary: `processing`'s borrowed
//! [`StackView`] on both sides, the API's [`StackRef`] in between. No
//! sample is copied either way.

use wedgelight_plugin_api::{PluginError, Samples, StackRef};
use wedgelight_processing::stack::{self, StackView};

/// Host side: the view as a plugin call takes it.
#[must_use]
pub fn stack_ref<'a>(view: &StackView<'a>) -> StackRef<'a> {
    StackRef {
        width: view.width(),
        height: view.height(),
        channels: view.channels(),
        lights: view.len(),
        tile_pixels: stack::TILE_PIXELS,
        samples: match view.samples() {
            stack::Samples::U8(v) => Samples::U8(v),
            stack::Samples::U16(v) => Samples::U16(v),
            stack::Samples::F32(v) => Samples::F32(v),
        },
        saturation_level: view.saturation_level(),
    }
}

/// Plugin side: the host's stack as a view `processing` solves on.
/// Refused (bad input) when its tiles are not this build's, or its size and
/// samples disagree.
pub fn stack_view<'a>(s: &StackRef<'a>) -> Result<StackView<'a>, PluginError> {
    if s.tile_pixels != stack::TILE_PIXELS {
        return Err(PluginError::bad_input(format!(
            "the stack has tiles of {} pixels, this plugin's processing uses {}",
            s.tile_pixels,
            stack::TILE_PIXELS
        )));
    }
    let samples = match s.samples {
        Samples::U8(v) => stack::Samples::U8(v),
        Samples::U16(v) => stack::Samples::U16(v),
        Samples::F32(v) => stack::Samples::F32(v),
    };
    StackView::new(
        s.width,
        s.height,
        s.channels,
        s.lights,
        samples,
        s.saturation_level,
    )
    .ok_or_else(|| PluginError::bad_input("the stack's size and samples do not agree"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use wedgelight_plugin_api::Status;

    #[test]
    fn a_view_goes_there_and_back_unchanged() {
        let (w, h, lights, channels) = (5usize, 3usize, 4usize, 3usize);
        let len = (w * h).div_ceil(stack::TILE_PIXELS) * stack::TILE_PIXELS * lights * channels;
        let samples: Vec<u16> = (0..len).map(|i| (i * 7 % 65_521) as u16).collect();
        let view = StackView::new(
            w,
            h,
            channels,
            lights,
            stack::Samples::U16(&samples),
            60_000.0,
        )
        .expect("view");
        let back = stack_view(&stack_ref(&view)).expect("back");
        assert_eq!(
            (back.width(), back.height(), back.channels(), back.len()),
            (w, h, channels, lights)
        );
        assert_eq!(back.saturation_level().to_bits(), 60_000f32.to_bits());
        let stack::Samples::U16(v) = back.samples() else {
            panic!("the samples changed type");
        };
        assert!(std::ptr::eq(v, samples.as_slice()), "borrowed, not copied");
    }

    #[test]
    fn foreign_tiles_and_short_samples_are_bad_input() {
        let samples = vec![0u8; 10];
        let mut s = StackRef {
            width: 4,
            height: 4,
            channels: 3,
            lights: 2,
            tile_pixels: stack::TILE_PIXELS * 2,
            samples: Samples::U8(&samples),
            saturation_level: 255.0,
        };
        let e = stack_view(&s).expect_err("tiles");
        assert_eq!(e.status, Status::BadInput);
        assert!(e.message.contains("tiles of"), "{e}");
        s.tile_pixels = stack::TILE_PIXELS;
        let e = stack_view(&s).expect_err("short");
        assert_eq!(e.message, "the stack's size and samples do not agree");
    }
}
