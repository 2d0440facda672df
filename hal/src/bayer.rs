//! Demosaicing of the Bayer mosaics that machine-vision cameras send
//! (`BayerRG8`, `BayerGB12`, ...), into interleaved RGB of the same depth.
//!
//! The rule is bilinear: a pixel keeps its own photosite, and each other
//! colour is the mean of that colour's photosites in its 3x3 neighbourhood
//! (as `processing`'s RAW path does for Bayer sensors; `hal` may not call it).
//! A full-scale photosite makes every value interpolated from it full
//! scale, so that clipping stays visible to the solver.

/// The colour of the top-left 2x2 block, in reading order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BayerPattern {
    Rggb,
    Bggr,
    Grbg,
    Gbrg,
}

impl BayerPattern {
    /// The channel (0 red, 1 green, 2 blue) of the photosite at (x, y).
    #[must_use]
    pub fn colour(self, x: usize, y: usize) -> usize {
        let i = (y & 1) * 2 + (x & 1);
        let block: [usize; 4] = match self {
            Self::Rggb => [0, 1, 1, 2],
            Self::Bggr => [2, 1, 1, 0],
            Self::Grbg => [1, 0, 2, 1],
            Self::Gbrg => [1, 2, 0, 1],
        };
        block[i]
    }
}

/// Demosaics `mosaic` (`width` x `height`, one sample a pixel) into RGB.
/// `full_scale` is the clipping level (255, or 65535 for left-aligned
/// 16-bit samples). Returns `None` when the buffer does not match the size.
#[must_use]
pub fn demosaic<T>(
    mosaic: &[T],
    width: usize,
    height: usize,
    pattern: BayerPattern,
    full_scale: T,
) -> Option<Vec<T>>
where
    T: Copy + Into<u32> + TryFrom<u32> + PartialEq,
{
    if width == 0 || height == 0 || mosaic.len() != width * height {
        return None;
    }
    let full: u32 = full_scale.into();
    let mut out = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        for x in 0..width {
            let own = pattern.colour(x, y);
            for c in 0..3 {
                let v = if c == own {
                    mosaic[y * width + x].into()
                } else {
                    let (mut sum, mut n, mut clipped) = (0u32, 0u32, false);
                    for yy in y.saturating_sub(1)..(y + 2).min(height) {
                        for xx in x.saturating_sub(1)..(x + 2).min(width) {
                            if pattern.colour(xx, yy) == c {
                                let s: u32 = mosaic[yy * width + xx].into();
                                clipped |= s >= full;
                                sum += s;
                                n += 1;
                            }
                        }
                    }
                    // A 1-pixel-wide image lacks some colours nearby.
                    match (clipped, n) {
                        (true, _) => full,
                        (false, 0) => 0,
                        (false, n) => (sum + n / 2) / n,
                    }
                };
                out.push(T::try_from(v).ok()?);
            }
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_place_their_colours() {
        assert_eq!(
            (0..4)
                .map(|i| BayerPattern::Grbg.colour(i % 2, i / 2))
                .collect::<Vec<_>>(),
            vec![1, 0, 2, 1]
        );
        assert_eq!(BayerPattern::Bggr.colour(2, 2), 2);
    }

    #[test]
    fn a_flat_colour_comes_back_flat() {
        // A uniformly lit scene of colour (100, 50, 25) seen through RGGB.
        let (w, h) = (6, 4);
        let rgb = [100u16, 50, 25];
        let mosaic: Vec<u16> = (0..w * h)
            .map(|i| rgb[BayerPattern::Rggb.colour(i % w, i / w)])
            .collect();
        let out = demosaic(&mosaic, w, h, BayerPattern::Rggb, 65535).expect("size");
        for px in out.chunks(3) {
            assert_eq!(px, rgb);
        }
    }

    #[test]
    fn a_clipped_photosite_clips_its_neighbours_and_sizes_are_checked() {
        let mut mosaic = vec![10u8; 16];
        mosaic[5] = 255; // (1, 1): blue in RGGB
        let out = demosaic(&mosaic, 4, 4, BayerPattern::Rggb, 255).expect("size");
        // (0, 0) is red; its blue comes from (1, 1) alone.
        assert_eq!(out[2], 255);
        // (3, 3) is blue itself and far from (1, 1)'s reach for blue.
        assert_eq!(out[(3 * 4 + 3) * 3 + 2], 10);
        assert!(demosaic(&mosaic, 5, 4, BayerPattern::Rggb, 255).is_none());
    }
}
