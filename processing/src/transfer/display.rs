//! Display encoding: linear samples back to codes (for PTM and HSH), and
//! PNGs of linear or encoded data.

use super::*;

/// Maps linearised 16-bit stack samples back to display-referred codes.
#[derive(Debug, Clone)]
pub struct DisplayEncoder {
    /// Per distinct transfer, per channel: linear value to code.
    pub(super) tables: Vec<Vec<Vec<u16>>>,
    /// Frame j's table.
    pub(super) which: Vec<usize>,
    pub(super) source: SampleDepth,
    pub(super) channels: usize,
}

/// A stack's samples in display-referred codes (see [`DisplayEncoder`]).
#[derive(Debug)]
pub struct DisplayStack {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) channels: usize,
    pub(super) count: usize,
    pub(super) data: crate::stack::StackData,
    pub(super) saturation: f32,
}

impl DisplayStack {
    #[must_use]
    pub fn view(&self) -> crate::stack::StackView<'_> {
        use crate::stack::{Samples, StackData, StackView};
        let samples = match &self.data {
            StackData::U8(v) => Samples::U8(v),
            StackData::U16(v) => Samples::U16(v),
            StackData::F32(v) => Samples::F32(v),
        };
        StackView::new(
            self.width,
            self.height,
            self.channels,
            self.count,
            samples,
            self.saturation,
        )
        .expect("built with the shape of a valid view")
    }
}

impl DisplayEncoder {
    /// `view`'s samples re-encoded, at the frames' own depth; `None` when the
    /// view is not one of linearised 16-bit samples of this encoder's frames.
    #[must_use]
    pub fn encode(&self, view: &crate::stack::StackView<'_>) -> Option<DisplayStack> {
        use crate::stack::{Samples, StackData};
        let Samples::U16(src) = view.samples() else {
            return None;
        };
        let (count, ch) = (view.len(), view.channels());
        if ch != self.channels || count != self.which.len() {
            return None;
        }
        let block = count * ch;
        let code = |i: usize, s: u16| -> u16 {
            let r = i % block;
            self.tables[self.which[r / ch]][r % ch][usize::from(s)]
        };
        let map = |out: &mut [u16], from: usize, src: &[u16]| {
            for (k, (o, &s)) in out.iter_mut().zip(src).enumerate() {
                *o = code(from + k, s);
            }
        };
        let chunk = block * 64;
        let wide: Vec<u16> = {
            let mut out = vec![0u16; src.len()];
            out.par_chunks_mut(chunk)
                .zip(src.par_chunks(chunk))
                .enumerate()
                .for_each(|(c, (o, s))| map(o, c * chunk, s));
            out
        };
        let sat = view.saturation_level();
        let saturation = if sat.is_finite() {
            f32::from(self.tables[0][0][sat.clamp(0.0, 65535.0) as usize])
        } else {
            sat
        };
        let data = if self.source == SampleDepth::U8 {
            StackData::U8(wide.into_iter().map(|v| v as u8).collect())
        } else {
            StackData::U16(wide)
        };
        Some(DisplayStack {
            width: view.width(),
            height: view.height(),
            channels: ch,
            count,
            data,
            saturation,
        })
    }
}

/// Encodes linear data as PNG with a gAMA chunk of 1.0, so that every tool
/// reads it as linear. `fast` trades file size for speed (Sub filter, fast
/// deflate), as a camera writer needs.
pub fn linear_png_bytes(img: &image::DynamicImage, fast: bool) -> Result<Vec<u8>, String> {
    png_bytes(img, fast, FrameTransfer::Linear)
}

/// The transfer a PNG of ours declares: linear (gAMA 1.0) or sRGB (the
/// sRGB chunk), so that no reader has to guess.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameTransfer {
    Linear,
    Srgb,
}

/// PNG bytes of `img` that declare `transfer`; `fast` as in [`linear_png_bytes`].
pub fn png_bytes(
    img: &image::DynamicImage,
    fast: bool,
    transfer: FrameTransfer,
) -> Result<Vec<u8>, String> {
    use image::DynamicImage as D;
    let (w, h) = (img.width(), img.height());
    let (color, depth, data): (png::ColorType, png::BitDepth, std::borrow::Cow<'_, [u8]>) =
        match img {
            D::ImageLuma8(i) => (
                png::ColorType::Grayscale,
                png::BitDepth::Eight,
                i.as_raw().into(),
            ),
            D::ImageRgb8(i) => (png::ColorType::Rgb, png::BitDepth::Eight, i.as_raw().into()),
            D::ImageRgba8(i) => (
                png::ColorType::Rgba,
                png::BitDepth::Eight,
                i.as_raw().into(),
            ),
            D::ImageLuma16(_) | D::ImageRgb16(_) | D::ImageRgba16(_) => {
                let (c, raw): (png::ColorType, &[u16]) = match img {
                    D::ImageLuma16(i) => (png::ColorType::Grayscale, i.as_raw()),
                    D::ImageRgba16(i) => (png::ColorType::Rgba, i.as_raw()),
                    D::ImageRgb16(i) => (png::ColorType::Rgb, i.as_raw()),
                    _ => unreachable!("matched above"),
                };
                // PNG stores 16-bit samples big-endian.
                let bytes: Vec<u8> = raw.iter().flat_map(|s| s.to_be_bytes()).collect();
                (c, png::BitDepth::Sixteen, bytes.into())
            }
            other => return Err(format!("{:?} cannot be written as PNG", other.color())),
        };
    let mut out = Vec::with_capacity(data.len() / 2 + 1024);
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(color);
        enc.set_depth(depth);
        match transfer {
            FrameTransfer::Linear => enc.set_source_gamma(png::ScaledFloat::new(1.0)),
            FrameTransfer::Srgb => enc.set_source_srgb(png::SrgbRenderingIntent::Perceptual),
        }
        if fast {
            enc.set_compression(png::Compression::Fast);
            enc.set_filter(png::Filter::Sub);
        } else {
            enc.set_compression(png::Compression::Balanced);
            enc.set_filter(png::Filter::Adaptive);
        }
        let mut writer = enc.write_header().map_err(|e| e.to_string())?;
        writer.write_image_data(&data).map_err(|e| e.to_string())?;
        writer.finish().map_err(|e| e.to_string())?;
    }
    Ok(out)
}
