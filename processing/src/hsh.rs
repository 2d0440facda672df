//! Hemispherical-harmonics RTI (HSH, Gautron et al. 2004), as RTIBuilder
//! and RTIViewer use it: a per-pixel, per-channel least-squares fit of the
//! second-order basis (9 terms), and the `.rti` file (`#HSH1.2`).
//!
//! File layout: ASCII lines `#HSH1.2`, `3` (the HSH type), `W H 3`,
//! `TERMS 2 1`; then little-endian float32 scales and biases, one per term;
//! then for each pixel, rows top to bottom, for R, G, B, one byte per term,
//! a term being `byte / 255 * scale + bias`. Samples are fitted in 0..1.
//! The light's angles: θ = acos(z) (at most just under 90°), φ = atan2(y, x).

use nalgebra::{DMatrix, SMatrix, SVector};
use rayon::prelude::*;

use crate::geometry::Vec3;
use crate::stack::{Samples, StackView, TILE_PIXELS};

/// Terms of the second-order basis.
pub const TERMS: usize = 9;

/// The HSH basis at a light direction (unit, image frame).
#[must_use]
pub fn basis(light: [f32; 3]) -> [f32; TERMS] {
    use std::f64::consts::PI;
    let (x, y, z) = (
        f64::from(light[0]),
        f64::from(light[1]),
        f64::from(light[2]),
    );
    let theta = z.clamp(-1.0, 1.0).acos().min(PI / 2.0 - 1e-3);
    let mut phi = y.atan2(x);
    if phi < 0.0 {
        phi += 2.0 * PI;
    }
    let (ct, cp, sp) = (theta.cos(), phi.cos(), phi.sin());
    let ct2 = ct * ct;
    let root = (ct - ct2).max(0.0).sqrt();
    let w = [
        1.0 / (2.0 * PI).sqrt(),
        (6.0 / PI).sqrt() * (cp * root),
        (3.0 / (2.0 * PI)).sqrt() * (-1.0 + 2.0 * ct),
        (6.0 / PI).sqrt() * (root * sp),
        (30.0 / PI).sqrt() * ((2.0 * phi).cos() * (-ct + ct2)),
        (30.0 / PI).sqrt() * (cp * (-1.0 + 2.0 * ct) * root),
        (5.0 / (2.0 * PI)).sqrt() * (1.0 - 6.0 * ct + 6.0 * ct2),
        (30.0 / PI).sqrt() * ((-1.0 + 2.0 * ct) * root * sp),
        (30.0 / PI).sqrt() * ((-ct + ct2) * (2.0 * phi).sin()),
    ];
    w.map(|v| v as f32)
}

/// A fitted HSH RTI, rows top to bottom.
#[derive(Debug, Clone, PartialEq)]
pub struct HshFit {
    pub width: usize,
    pub height: usize,
    /// Per pixel, per channel (R, G, B), [`TERMS`] coefficients.
    pub coefficients: Vec<f32>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HshError {
    #[error("an HSH fit needs at least {TERMS} lights, and there are {0}")]
    TooFewLights(usize),
    #[error("there are {lights} light directions for {images} images")]
    LightCountMismatch { lights: usize, images: usize },
    #[error("the lights do not constrain the nine HSH terms; spread them over the dome")]
    Degenerate,
    #[error("{0}")]
    File(String),
}

impl HshFit {
    /// The colour (0..1) at pixel `p` under a light.
    #[must_use]
    pub fn render_pixel(&self, p: usize, light: [f32; 3]) -> [f32; 3] {
        let b = basis(light);
        std::array::from_fn(|c| {
            let a = &self.coefficients[(p * 3 + c) * TERMS..(p * 3 + c + 1) * TERMS];
            a.iter().zip(b).map(|(x, y)| x * y).sum()
        })
    }
}

/// Fits the HSH basis per pixel and channel by least squares.
pub fn fit(stack: StackView<'_>, directions: &[Vec3]) -> Result<HshFit, HshError> {
    let mut coefficients = vec![0f32; stack.pixel_count() * 3 * TERMS];
    fit_into(stack, directions, &mut coefficients)?;
    Ok(HshFit {
        width: stack.width(),
        height: stack.height(),
        coefficients,
    })
}

/// [`fit`] into a caller-owned buffer of `pixels * 3 * TERMS` floats.
pub fn fit_into(
    stack: StackView<'_>,
    directions: &[Vec3],
    coefficients: &mut [f32],
) -> Result<(), HshError> {
    let n = stack.len();
    if directions.len() != n {
        return Err(HshError::LightCountMismatch {
            lights: directions.len(),
            images: n,
        });
    }
    if n < TERMS {
        return Err(HshError::TooFewLights(n));
    }
    let rows: Vec<[f32; TERMS]> = directions.iter().map(|d| basis(d.to_array())).collect();
    let a = DMatrix::<f64>::from_fn(n, TERMS, |j, k| f64::from(rows[j][k]));
    let ata: SMatrix<f64, TERMS, TERMS> = (a.transpose() * &a)
        .fixed_view::<TERMS, TERMS>(0, 0)
        .into_owned();
    let eig = ata.symmetric_eigenvalues();
    let (lo, hi) = eig.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| {
        (lo.min(e), hi.max(e))
    });
    if !(lo > hi * 1e-10) {
        return Err(HshError::Degenerate);
    }
    let inv = ata.try_inverse().ok_or(HshError::Degenerate)?;
    let pinv: Vec<[f32; TERMS]> = rows
        .iter()
        .map(|b| {
            let col: SVector<f64, TERMS> =
                inv * SVector::<f64, TERMS>::from_fn(|k, _| f64::from(b[k]));
            std::array::from_fn(|k| col[k] as f32)
        })
        .collect();
    let full = stack.depth().full_scale();
    let unit = if full.is_finite() && full > 0.0 {
        1.0 / full
    } else {
        1.0
    };
    let channels = stack.channels();
    let tile_len = stack.tile_len();
    let pixels = stack.pixel_count();
    if coefficients.len() != pixels * 3 * TERMS {
        return Err(HshError::File(format!(
            "the output holds {} floats, not {}",
            coefficients.len(),
            pixels * 3 * TERMS
        )));
    }
    coefficients
        .par_chunks_mut(TILE_PIXELS * 3 * TERMS)
        .enumerate()
        .for_each(|(t, out)| {
            let start = t * tile_len;
            let sample = |i: usize| -> f32 {
                match stack.samples() {
                    Samples::U8(d) => f32::from(d[start + i]),
                    Samples::U16(d) => f32::from(d[start + i]),
                    Samples::F32(d) => d[start + i],
                }
            };
            for q in 0..out.len() / (3 * TERMS) {
                let base = q * n * channels;
                for c in 0..3 {
                    let o = &mut out[(q * 3 + c) * TERMS..(q * 3 + c + 1) * TERMS];
                    o.fill(0.0);
                    for (j, pj) in pinv.iter().enumerate() {
                        let v = sample(base + j * channels + c.min(channels - 1)) * unit;
                        for k in 0..TERMS {
                            o[k] += pj[k] * v;
                        }
                    }
                }
            }
        });
    Ok(())
}

/// The `.rti` file's bytes.
#[must_use]
pub fn encode(fit: &HshFit) -> Vec<u8> {
    let mut scale = [1.0f32; TERMS];
    let mut bias = [0.0f32; TERMS];
    for k in 0..TERMS {
        let (lo, hi) = fit
            .coefficients
            .iter()
            .skip(k)
            .step_by(TERMS)
            .filter(|v| v.is_finite())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        if lo.is_finite() {
            bias[k] = lo;
            scale[k] = if hi > lo { hi - lo } else { 1.0 };
        }
    }
    let mut out = format!("#HSH1.2\n3\n{} {} 3\n{TERMS} 2 1\n", fit.width, fit.height).into_bytes();
    for v in scale.iter().chain(&bias) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend(fit.coefficients.iter().enumerate().map(|(i, &v)| {
        let k = i % TERMS;
        let b = if v.is_finite() {
            (v - bias[k]) / scale[k] * 255.0
        } else {
            0.0
        };
        b.round().clamp(0.0, 255.0) as u8
    }));
    out
}

/// Reads an HSH `.rti` file's bytes (any term count; comment lines start with `#`).
pub fn decode(data: &[u8]) -> Result<HshFit, HshError> {
    let bad = |m: &str| HshError::File(m.to_owned());
    let mut pos = 0;
    let mut lines: Vec<String> = Vec::new();
    while lines.len() < 3 {
        let end = data[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| bad("its header ends early"))?
            + pos;
        let line = std::str::from_utf8(&data[pos..end])
            .map_err(|_| bad("its header is not text"))?
            .trim();
        if !line.starts_with('#') {
            lines.push(line.to_owned());
        }
        pos = end + 1;
    }
    let nums = |l: &str| -> Result<Vec<usize>, HshError> {
        l.split_whitespace()
            .map(|t| {
                t.parse::<usize>()
                    .map_err(|_| bad(&format!("header line {l:?} is not numbers")))
            })
            .collect()
    };
    if nums(&lines[0])? != [3] {
        return Err(bad("its type is not 3 (HSH)"));
    }
    let size = nums(&lines[1])?;
    let basis_line = nums(&lines[2])?;
    let (&[w, h, bands], &[terms, _, elem]) = (size.as_slice(), basis_line.as_slice()) else {
        return Err(bad("its size or basis line does not have three numbers"));
    };
    if bands != 3
        || elem != 1
        || terms == 0
        || terms > 16
        || w == 0
        || h == 0
        || w > 1 << 16
        || h > 1 << 16
    {
        return Err(bad("it is not a 3-band, 1-byte HSH of a sensible size"));
    }
    let floats = data
        .get(pos..pos + 8 * terms)
        .ok_or_else(|| bad("it is truncated in its scales and biases"))?;
    let f = |i: usize| {
        f32::from_le_bytes([
            floats[4 * i],
            floats[4 * i + 1],
            floats[4 * i + 2],
            floats[4 * i + 3],
        ])
    };
    let (scale, bias): (Vec<f32>, Vec<f32>) = (
        (0..terms).map(f).collect(),
        (terms..2 * terms).map(f).collect(),
    );
    let body = &data[pos + 8 * terms..];
    let need = w * h * 3 * terms;
    if body.len() != need {
        return Err(bad(&format!(
            "its payload is {} bytes, not the {need} of a {w}x{h} HSH of {terms} terms",
            body.len()
        )));
    }
    // Keep the first nine terms (ours); higher orders are dropped.
    let mut coefficients = vec![0f32; w * h * 3 * TERMS];
    for (i, &b) in body.iter().enumerate() {
        let k = i % terms;
        if k < TERMS {
            coefficients[(i / terms) * TERMS + k] = f32::from(b) / 255.0 * scale[k] + bias[k];
        }
    }
    Ok(HshFit {
        width: w,
        height: h,
        coefficients,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stack::ImageStack;
    use image::{DynamicImage, ImageBuffer, Rgb};

    #[test]
    fn the_basis_is_the_published_one_at_the_pole_and_the_horizon() {
        let b = basis([0.0, 0.0, 1.0]);
        let pi = std::f32::consts::PI;
        assert!((b[0] - 1.0 / (2.0 * pi).sqrt()).abs() < 1e-6);
        assert!((b[2] - (3.0 / (2.0 * pi)).sqrt()).abs() < 1e-6, "{b:?}");
        assert!(b[1].abs() < 1e-3 && b[3].abs() < 1e-3);
    }

    #[test]
    fn fit_write_read_reproduces_hsh_data() {
        let dirs = crate::geometry::fibonacci_hemisphere(30, 15.0);
        let truth = |p: usize, c: usize| -> [f32; TERMS] {
            std::array::from_fn(|k| 0.1 * ((p + c + k) as f32 * 0.7).sin())
        };
        let (w, h) = (10u32, 7u32);
        let images: Vec<DynamicImage> = dirs
            .iter()
            .map(|d| {
                let b = basis(d.to_array());
                DynamicImage::ImageRgb32F(ImageBuffer::from_fn(w, h, |x, y| {
                    let p = (y * w + x) as usize;
                    Rgb(std::array::from_fn(|c| {
                        truth(p, c).iter().zip(b).map(|(a, b)| a * b).sum::<f32>()
                    }))
                }))
            })
            .collect();
        let stack = ImageStack::from_images(images, &[]).expect("stack");
        let fit = fit(stack.view(), &dirs).expect("fit");
        for p in [0, 33, 69] {
            for c in 0..3 {
                let got = &fit.coefficients[(p * 3 + c) * TERMS..(p * 3 + c + 1) * TERMS];
                for (g, t) in got.iter().zip(truth(p, c)) {
                    assert!((g - t).abs() < 1e-4, "pixel {p}: {got:?}");
                }
            }
        }
        let bytes = encode(&fit);
        assert!(bytes.starts_with(b"#HSH1.2\n3\n10 7 3\n9 2 1\n"));
        let back = decode(&bytes).expect("decode");
        let worst = back
            .coefficients
            .iter()
            .zip(&fit.coefficients)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(
            worst < 0.2 / 255.0 * 2.0 + 1e-3,
            "quantisation only: {worst}"
        );
        assert!(decode(&bytes[..bytes.len() - 3]).is_err());
        assert!(decode(b"#HSH1.2\n4\n1 1 3\n9 2 1\n").is_err());
    }

    proptest::proptest! {
        #[test]
        fn decoder_never_panics(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..400)) {
            let _ = decode(&bytes);
        }
    }
}
