//! Polynomial Texture Map fitting (Malzbender et al. 2001): per pixel, the
//! biquadratic L(u, v) = a0 u² + a1 v² + a2 uv + a3 u + a4 v + a5 in the
//! light's (u, v) = (x, y), fitted by least squares over the lights.
//!
//! Every pixel shares the design matrix, so the fit is one 6 x N
//! pseudo-inverse applied to each pixel's samples. Coefficients are in
//! 0..255 intensity units (full scale = 255), as PTM files store them.
//!
//! - RGB: six coefficients per channel.
//! - LRGB: six coefficients of the luminance Y = (R + G + B) / 3, and a
//!   per-pixel colour in 0..255 such that a channel renders as
//!   `colour * L / 255` (what RTIViewer does).

use nalgebra::{DMatrix, SMatrix, SVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::Vec3;
use crate::stack::{Samples, StackView, TILE_PIXELS};

/// Which PTM layout to fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum PtmFormat {
    #[default]
    Lrgb,
    Rgb,
}

/// A fitted PTM, rows top to bottom (files store them bottom-up; the
/// writer flips).
#[derive(Debug, Clone, PartialEq)]
pub struct PtmFit {
    pub width: usize,
    pub height: usize,
    pub format: PtmFormat,
    /// LRGB: 6 per pixel. RGB: 18 per pixel (R's six, then G's, then B's).
    pub coefficients: Vec<f32>,
    /// LRGB: the colour per pixel, 0..255. Empty for RGB.
    pub rgb: Vec<[f32; 3]>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PtmError {
    #[error("a PTM needs at least 6 lights, and there are {0}")]
    TooFewLights(usize),
    #[error("there are {lights} light directions for {images} images")]
    LightCountMismatch { lights: usize, images: usize },
    #[error("the lights do not constrain the six PTM coefficients (they lie on one curve of the (u, v) plane); spread them over the dome")]
    Degenerate,
    #[error("the output buffers do not match the image ({0})")]
    OutputSize(String),
    #[error("cancelled")]
    Cancelled,
}

/// The biquadratic basis at light direction (u, v).
#[must_use]
pub fn basis(u: f32, v: f32) -> [f32; 6] {
    [u * u, v * v, u * v, u, v, 1.0]
}

/// Evaluates six coefficients at (u, v).
#[must_use]
pub fn eval(a: &[f32], u: f32, v: f32) -> f32 {
    let b = basis(u, v);
    a.iter().zip(b).map(|(c, b)| c * b).sum()
}

/// The 6 x N least-squares operator: coefficients = P * samples.
fn pseudo_inverse(directions: &[Vec3]) -> Result<Vec<[f32; 6]>, PtmError> {
    let n = directions.len();
    let a = DMatrix::<f64>::from_fn(n, 6, |j, k| {
        f64::from(basis(directions[j].x, directions[j].y)[k])
    });
    let ata: SMatrix<f64, 6, 6> = (a.transpose() * &a).fixed_view::<6, 6>(0, 0).into_owned();
    // Condition check: relative to the largest eigenvalue.
    let eig = ata.symmetric_eigenvalues();
    let (lo, hi) = eig.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| {
        (lo.min(e), hi.max(e))
    });
    if !(lo > hi * 1e-10) {
        return Err(PtmError::Degenerate);
    }
    let inv = ata.try_inverse().ok_or(PtmError::Degenerate)?;
    Ok((0..n)
        .map(|j| {
            let b = basis(directions[j].x, directions[j].y);
            let col: SVector<f64, 6> = inv * SVector::<f64, 6>::from_fn(|k, _| f64::from(b[k]));
            std::array::from_fn(|k| col[k] as f32)
        })
        .collect())
}

/// Fits a PTM into caller-owned buffers (a plugin writes into the host's):
/// `coefficients` holds 6 (LRGB) or 18 (RGB) floats per pixel, `rgb` 3 per
/// pixel for LRGB (empty for RGB).
pub fn fit_into(
    stack: StackView<'_>,
    directions: &[Vec3],
    format: PtmFormat,
    coefficients: &mut [f32],
    rgb: &mut [f32],
    progress: &crate::Progress<'_>,
) -> Result<(), PtmError> {
    let n = stack.len();
    if directions.len() != n {
        return Err(PtmError::LightCountMismatch {
            lights: directions.len(),
            images: n,
        });
    }
    if n < 6 {
        return Err(PtmError::TooFewLights(n));
    }
    let pixels = stack.pixel_count();
    let per_pixel = match format {
        PtmFormat::Lrgb => 6,
        PtmFormat::Rgb => 18,
    };
    let rgb_len = if format == PtmFormat::Lrgb {
        3 * pixels
    } else {
        0
    };
    if coefficients.len() != per_pixel * pixels || rgb.len() != rgb_len {
        return Err(PtmError::OutputSize(format!(
            "{} coefficients and {} colours for {pixels} pixels",
            coefficients.len(),
            rgb.len()
        )));
    }
    let p = pseudo_inverse(directions)?;
    // Samples to 0..255 intensity units; float samples have 1 as full scale.
    let full = stack.depth().full_scale();
    let to255 = if full.is_finite() && full > 0.0 {
        255.0 / full
    } else {
        255.0
    };
    let channels = stack.channels();
    let tile_len = stack.tile_len();
    let tiles = stack.tile_count();
    progress.start("ptm fit", tiles);
    let rgb_tiles: Vec<&mut [f32]> = if rgb.is_empty() {
        (0..tiles).map(|_| &mut [][..]).collect()
    } else {
        rgb.chunks_mut(3 * TILE_PIXELS).collect()
    };
    coefficients
        .par_chunks_mut(per_pixel * TILE_PIXELS)
        .zip(rgb_tiles)
        .enumerate()
        .for_each(|(t, (coef, col))| {
            if progress.is_cancelled() {
                return;
            }
            let range = t * tile_len..(t + 1) * tile_len;
            let sample = |i: usize| -> f32 {
                match stack.samples() {
                    Samples::U8(d) => f32::from(d[range.start + i]),
                    Samples::U16(d) => f32::from(d[range.start + i]),
                    Samples::F32(d) => d[range.start + i],
                }
            };
            let in_tile = coef.len() / per_pixel;
            for q in 0..in_tile {
                let base = q * n * channels;
                let value = |j: usize, c: usize| sample(base + j * channels + c) * to255;
                let lum = |j: usize| {
                    if channels == 1 {
                        value(j, 0)
                    } else {
                        (value(j, 0) + value(j, 1) + value(j, 2)) / 3.0
                    }
                };
                let out = &mut coef[q * per_pixel..(q + 1) * per_pixel];
                match format {
                    PtmFormat::Lrgb => {
                        let mut a = [0f32; 6];
                        let mut sums = [0f32; 4];
                        for (j, pj) in p.iter().enumerate() {
                            let y = lum(j);
                            for k in 0..6 {
                                a[k] += pj[k] * y;
                            }
                            sums[3] += y;
                            for c in 0..3 {
                                sums[c] += value(j, c.min(channels - 1));
                            }
                        }
                        // Colour such that colour * Y / 255 gives each channel.
                        let mut colour: [f32; 3] = std::array::from_fn(|c| {
                            if sums[3] > 0.0 {
                                (255.0 * sums[c] / sums[3]).max(0.0)
                            } else {
                                0.0
                            }
                        });
                        // A saturated hue needs a colour above 255: move the
                        // excess into L (the product is what renders).
                        let top = colour.iter().copied().fold(0.0f32, f32::max);
                        if top > 255.0 {
                            let s = top / 255.0;
                            colour = colour.map(|c| c / s);
                            a = a.map(|x| x * s);
                        }
                        out.copy_from_slice(&a);
                        col[3 * q..3 * q + 3].copy_from_slice(&colour);
                    }
                    PtmFormat::Rgb => {
                        out.fill(0.0);
                        for (j, pj) in p.iter().enumerate() {
                            for c in 0..3 {
                                let y = value(j, c.min(channels - 1));
                                for k in 0..6 {
                                    out[6 * c + k] += pj[k] * y;
                                }
                            }
                        }
                    }
                }
            }
            progress.advance("ptm fit", 1, tiles);
        });
    if progress.is_cancelled() {
        return Err(PtmError::Cancelled);
    }
    Ok(())
}

/// Fits a PTM of `stack` under `directions`.
pub fn fit(
    stack: StackView<'_>,
    directions: &[Vec3],
    format: PtmFormat,
    progress: &crate::Progress<'_>,
) -> Result<PtmFit, PtmError> {
    let pixels = stack.pixel_count();
    let per_pixel = if format == PtmFormat::Lrgb { 6 } else { 18 };
    let mut coefficients = vec![0f32; per_pixel * pixels];
    let mut rgb = vec![
        0f32;
        if format == PtmFormat::Lrgb {
            3 * pixels
        } else {
            0
        }
    ];
    fit_into(
        stack,
        directions,
        format,
        &mut coefficients,
        &mut rgb,
        progress,
    )?;
    Ok(PtmFit {
        width: stack.width(),
        height: stack.height(),
        format,
        coefficients,
        rgb: rgb.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
    })
}

/// The surface normal a PTM implies at a pixel (Malzbender et al. 2001):
/// the light direction (u0, v0) at which the luminance biquadratic peaks,
/// u0 = (a2 a4 - 2 a1 a3) / (4 a0 a1 - a2²), v0 = (a2 a3 - 2 a0 a4) / (4 a0 a1 - a2²),
/// lifted onto the unit hemisphere. `None` when the quadratic has no
/// maximum (a flat or saddle-shaped response).
#[must_use]
pub fn normal_from_coefficients(a: &[f32]) -> Option<[f32; 3]> {
    let (a0, a1, a2, a3, a4) = (
        f64::from(a[0]),
        f64::from(a[1]),
        f64::from(a[2]),
        f64::from(a[3]),
        f64::from(a[4]),
    );
    let det = 4.0 * a0 * a1 - a2 * a2;
    // A maximum needs a negative-definite quadratic part.
    if !(det > 1e-12) || !(a0 < 0.0) {
        return None;
    }
    let mut u = (a2 * a4 - 2.0 * a1 * a3) / det;
    let mut v = (a2 * a3 - 2.0 * a0 * a4) / det;
    let r2 = u * u + v * v;
    if r2 > 1.0 {
        let r = r2.sqrt();
        u /= r;
        v /= r;
    }
    let z = (1.0 - u * u - v * v).max(0.0).sqrt();
    Some([u as f32, v as f32, z as f32])
}

impl PtmFit {
    /// The luminance coefficients of pixel `p` (RGB fits: the channel mean).
    #[must_use]
    pub fn luminance(&self, p: usize) -> [f32; 6] {
        match self.format {
            PtmFormat::Lrgb => std::array::from_fn(|k| self.coefficients[6 * p + k]),
            PtmFormat::Rgb => std::array::from_fn(|k| {
                (0..3)
                    .map(|c| self.coefficients[18 * p + 6 * c + k])
                    .sum::<f32>()
                    / 3.0
            }),
        }
    }

    /// PTM-derived normals, NaN where the fit has no maximum.
    #[must_use]
    pub fn normals(&self) -> Vec<[f32; 3]> {
        (0..self.width * self.height)
            .into_par_iter()
            .map(|p| normal_from_coefficients(&self.luminance(p)).unwrap_or([f32::NAN; 3]))
            .collect()
    }

    /// The colour this PTM renders at pixel `p` under light (u, v), in 0..255.
    #[must_use]
    pub fn render_pixel(&self, p: usize, u: f32, v: f32) -> [f32; 3] {
        match self.format {
            PtmFormat::Lrgb => {
                let l = eval(&self.coefficients[6 * p..6 * p + 6], u, v);
                self.rgb[p].map(|c| c * l / 255.0)
            }
            PtmFormat::Rgb => std::array::from_fn(|c| {
                eval(&self.coefficients[18 * p + 6 * c..18 * p + 6 * c + 6], u, v)
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stack::ImageStack;
    use image::{DynamicImage, ImageBuffer, Rgb};

    fn dirs() -> Vec<Vec3> {
        crate::geometry::fibonacci_hemisphere(40, 15.0)
    }

    /// A stack whose pixels follow known biquadratics exactly (float samples).
    fn exact_stack(w: u32, h: u32, truth: &dyn Fn(usize, usize, f32, f32) -> f32) -> ImageStack {
        let images: Vec<DynamicImage> = dirs()
            .iter()
            .map(|d| {
                DynamicImage::ImageRgb32F(ImageBuffer::from_fn(w, h, |x, y| {
                    let p = (y * w + x) as usize;
                    Rgb(std::array::from_fn(|c| truth(p, c, d.x, d.y)))
                }))
            })
            .collect();
        ImageStack::from_images(images, &[]).expect("stack")
    }

    fn coeffs(p: usize, c: usize) -> [f32; 6] {
        let s = (p as f32 * 0.37 + c as f32).sin();
        [0.1 * s, -0.2, 0.05 * s, 0.3, -0.1 * s, 0.5 + 0.1 * c as f32]
    }

    #[test]
    fn rgb_fit_recovers_exact_biquadratics() {
        // 70 pixels: more than one tile, the last one partial.
        let stack = exact_stack(10, 7, &|p, c, u, v| eval(&coeffs(p, c), u, v));
        let fit = fit(
            stack.view(),
            &dirs(),
            PtmFormat::Rgb,
            &crate::Progress::none(),
        )
        .expect("fit");
        for p in 0..70 {
            for c in 0..3 {
                let got = &fit.coefficients[18 * p + 6 * c..18 * p + 6 * c + 6];
                for (g, t) in got.iter().zip(coeffs(p, c)) {
                    // Samples are 0..1 floats; coefficients come out in 0..255 units.
                    assert!(
                        (g - 255.0 * t).abs() < 1e-2,
                        "pixel {p} channel {c}: {got:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn lrgb_reproduces_a_grey_world_lambertian_pixel() {
        // One colour times a luminance that is itself biquadratic.
        let colour = [0.9f32, 0.6, 0.3];
        let stack = exact_stack(9, 9, &|p, c, u, v| {
            colour[c] * eval(&coeffs(p, 0), u, v).max(0.0)
        });
        let fit = fit(
            stack.view(),
            &dirs(),
            PtmFormat::Lrgb,
            &crate::Progress::none(),
        )
        .expect("fit");
        for p in [0, 40, 80] {
            for d in dirs() {
                let want: [f32; 3] = std::array::from_fn(|c| {
                    255.0 * colour[c] * eval(&coeffs(p, 0), d.x, d.y).max(0.0)
                });
                let got = fit.render_pixel(p, d.x, d.y);
                for c in 0..3 {
                    assert!(
                        (got[c] - want[c]).abs() < 0.05,
                        "pixel {p}: {got:?} vs {want:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn normals_from_a_ptm_peak_where_the_light_is_brightest() {
        // L = -(u - 0.3)^2 - (v + 0.2)^2 + 1 peaks at (0.3, -0.2).
        let a = [-1.0, -1.0, 0.0, 0.6, -0.4, 1.0 - 0.09 - 0.04];
        let n = normal_from_coefficients(&a).expect("a maximum");
        assert!((n[0] - 0.3).abs() < 1e-6 && (n[1] + 0.2).abs() < 1e-6);
        assert!((n[0] * n[0] + n[1] * n[1] + n[2] * n[2] - 1.0).abs() < 1e-6);
        assert_eq!(
            normal_from_coefficients(&[1.0, 1.0, 0.0, 0.0, 0.0, 0.0]),
            None,
            "a minimum"
        );
        assert_eq!(normal_from_coefficients(&[0.0; 6]), None, "flat");
    }

    #[test]
    fn degenerate_and_short_light_sets_are_refused() {
        let line: Vec<Vec3> = (0..10)
            .map(|i| {
                Vec3::new(0.1 * i as f32 - 0.5, 0.0, 0.8)
                    .normalized()
                    .expect("unit")
            })
            .collect();
        let images: Vec<DynamicImage> = (0..10)
            .map(|_| DynamicImage::ImageRgb8(ImageBuffer::new(4, 4)))
            .collect();
        let stack = ImageStack::from_images(images, &[]).expect("stack");
        assert_eq!(
            fit(
                stack.view(),
                &line,
                PtmFormat::Lrgb,
                &crate::Progress::none()
            ),
            Err(PtmError::Degenerate)
        );
        let images: Vec<DynamicImage> = (0..5)
            .map(|_| DynamicImage::ImageRgb8(ImageBuffer::new(4, 4)))
            .collect();
        let stack = ImageStack::from_images(images, &[]).expect("stack");
        assert_eq!(
            fit(
                stack.view(),
                &dirs()[..5],
                PtmFormat::Rgb,
                &crate::Progress::none()
            ),
            Err(PtmError::TooFewLights(5))
        );
    }
}
