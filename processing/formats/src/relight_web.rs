//! Relight's web format, which OpenLIME sites serve: a folder with
//! `info.json` and `plane_0.jpg`, `plane_1.jpg`, ..., each JPEG holding three
//! coefficient planes as its R, G and B.
//!
//! What the format is, from the sources that write and read it
//! (cnr-isti-vclab/relight `src/cli/rtibuilder.cpp` `RtiBuilder::saveJSON`,
//! `src/rti.cpp` `Rti::load`/`Rti::render`, `src/material.h`;
//! cnr-isti-vclab/openlime `src/LayerRTI.js`, `src/ShaderRTI.js`):
//!
//! - `info.json`: `width`, `height`, `format` (`"jpg"`), `type` (`"ptm"`,
//!   `"hsh"`), `colorspace` (`"lrgb"`, `"rgb"`), `nplanes`, `quality`, and
//!   `materials: [{ scale: [..], bias: [..] }]` with one number per plane.
//!   Plane `q` lives in `plane_{q / 3}.jpg`, channel `q % 3`.
//! - A plane byte `b` means `(b / 255 - bias) * scale` (the shader's
//!   `(c - bias) * scale`; Relight's `dequantize` is the same times 255), in
//!   units where 1 is full scale.
//! - `lrgb` (PTM): planes 0..3 are the base colour (Relight writes them with
//!   scale 1, bias 0), planes 3..9 the luminance coefficients in the order
//!   `1, x, y, x², xy, y²`. OpenLIME's fragment is `l * vec4(basecolor, 1)`
//!   with `l = Σ weight × coefficient`, so `l` is also the pixel's alpha
//!   (blended `SRC_ALPHA, ONE_MINUS_SRC_ALPHA` over a clear canvas: what
//!   shows is about `basecolor × l × min(l, 1)`). Relight's `toPrincipal`
//!   (src/cli/rtibuilder.cpp) therefore stores as the base the pixel's mean
//!   colour over the lights, each light weighted by
//!   `0.25 - (asin(z) / (π/2) - 0.5)²` (top and raking lights count less),
//!   and fits the luminance relative to it, `(r + g + b) / (mean r + g + b)`:
//!   its constant term is near 1 and a pixel stays opaque. An absolute
//!   luminance (0..1) renders dark *and* transparent.
//! - `lights` (the capture's directions, 3 floats each, 3 decimals) and
//!   `colorprofile` (`"sRGB"` when the planes hold sRGB codes, as Relight's
//!   `-I srgb` writes) sit beside them; OpenLIME 1.2.6 reads neither to draw.
//! - Ranges: Relight quantises each plane between its 0.25 % and 99.75 %
//!   quantiles over the pixels (`rangeQuantile = 0.995`, `minmaxMaterial`),
//!   clamping the rest, so that a few wild pixels do not coarsen every other
//!   one; so do we, over at most [`RANGE_SAMPLES`] evenly spaced pixels.
//! - `rgb`: plane `3k + c` is basis term `k` of channel `c`; for PTM the six
//!   terms above, for HSH the nine of Gautron et al. in the order of
//!   [`wedgelight_processing::hsh::basis`] (identical in both, apart from OpenLIME's π =
//!   3.1415 and its lowest light at 8.6° elevation, Relight's and ours at
//!   about 0.6° and 0.06°).
//! - The light is `[x, y, z]` with +x right and +y toward the image's top
//!   (OpenLIME's `Controller2D` maps the canvas top to y = +1 and hands it to
//!   `setLight` unchanged; Relight's sphere finder inverts the image's y for
//!   its lights); JPEG rows run top to bottom. Both match our frame, so rows
//!   and y are copied as they are.
//!
//! Ours to theirs: PTM coefficients `a0..a5` of `u², v², uv, u, v, 1` in
//! 0..255 are taken in the order `a5, a3, a4, a0, a2, a1`. An LRGB pixel
//! (0..255 colour `C`, rendering as `C × L / 255`) is split at `N`, its
//! luminance `L` averaged over the capture's lights with Relight's weights:
//! base `C × N / 255²` (the mean colour over the lights, 0..1) and
//! coefficients `a / N` (relative, constant term near 1). The product is
//! `C × L / 255²` whatever `N` is, so the split changes only the alpha; `N`
//! is kept at least [`MIN_MEAN_LUMINANCE`] (a black pixel) and at most what
//! keeps the base within 1. RGB PTM coefficients are taken over 255; HSH
//! coefficients (already 0..1, same terms, same order) are copied.

use std::path::{Path, PathBuf};

use image::RgbImage;
use rayon::prelude::*;

use wedgelight_processing::hsh::{self, HshFit};
use wedgelight_processing::ptm::{PtmFit, PtmFormat};

/// Relight's default JPEG quality for planes.
pub const DEFAULT_JPEG_QUALITY: u8 = 95;

/// Our PTM coefficient index for each of Relight's terms `1, x, y, x², xy, y²`.
const PTM_ORDER: [usize; 6] = [5, 3, 4, 0, 2, 1];

/// JPEG's largest side.
const MAX_SIDE: usize = 65_535;

/// Relight's `rangeQuantile`: each plane spans the central 99.5 % of its
/// values.
pub const RANGE_QUANTILE: f64 = 0.995;

/// Pixels sampled for the ranges (Relight samples too): 28 MB of values
/// for 27 planes, whatever the image's size.
pub const RANGE_SAMPLES: usize = 1 << 18;

/// The least mean luminance an LRGB pixel is split at, in 0..255 levels: a
/// black pixel's relative luminance would be noise over zero.
pub const MIN_MEAN_LUMINANCE: f32 = 1.0;

/// The light basis (`type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Basis {
    Ptm,
    Hsh,
}

impl Basis {
    /// Its name in `info.json`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Basis::Ptm => "ptm",
            Basis::Hsh => "hsh",
        }
    }
}

/// How planes make a colour (`colorspace`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Colorspace {
    /// Base colour times one luminance polynomial.
    Lrgb,
    /// One set of coefficients per channel.
    Rgb,
}

impl Colorspace {
    /// Its name in `info.json`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Colorspace::Lrgb => "lrgb",
            Colorspace::Rgb => "rgb",
        }
    }
}

/// What `info.json` says.
#[derive(Debug, Clone, PartialEq)]
pub struct RelightInfo {
    pub width: usize,
    pub height: usize,
    pub basis: Basis,
    pub colorspace: Colorspace,
    /// JPEG quality of the planes, 1..=100.
    pub quality: u8,
    /// Per plane: a byte `b` means `(b / 255 - bias) * scale`.
    pub scale: Vec<f32>,
    pub bias: Vec<f32>,
    /// Written as `pixelSizeInMM` when known (OpenLIME's scale bar uses it).
    pub pixel_size_mm: Option<f64>,
    /// The capture's light directions (`lights`), in frame order; empty
    /// when unknown (the key is then left out).
    pub lights: Vec<[f32; 3]>,
    /// `colorprofile`: `"sRGB"` when the planes hold sRGB codes; left out
    /// when `None`.
    pub color_profile: Option<String>,
}

impl RelightInfo {
    /// Coefficient planes (`nplanes`).
    #[must_use]
    pub fn plane_count(&self) -> usize {
        self.scale.len()
    }

    /// JPEG files, three planes each.
    #[must_use]
    pub fn image_count(&self) -> usize {
        self.plane_count().div_ceil(3)
    }

    /// The `info.json` text.
    #[must_use]
    pub fn to_json(&self) -> String {
        let mut obj = serde_json::json!({
            "width": self.width,
            "height": self.height,
            "format": "jpg",
            "type": self.basis.name(),
            "colorspace": self.colorspace.name(),
            "nplanes": self.plane_count(),
            "quality": self.quality,
            "materials": [{ "scale": self.scale, "bias": self.bias }],
        });
        if let Some(map) = obj.as_object_mut() {
            if let Some(mm) = self.pixel_size_mm.filter(|mm| mm.is_finite() && *mm > 0.0) {
                map.insert("pixelSizeInMM".into(), serde_json::json!(mm));
            }
            if !self.lights.is_empty() {
                // Flat, 3 decimals, as Relight's saveJSON writes them.
                let flat: Vec<f64> = self
                    .lights
                    .iter()
                    .flatten()
                    .map(|&v| (f64::from(v) * 1000.0).round() / 1000.0)
                    .map(|v| if v.is_finite() { v } else { 0.0 })
                    .collect();
                map.insert("lights".into(), serde_json::json!(flat));
            }
            if let Some(profile) = &self.color_profile {
                map.insert("colorprofile".into(), serde_json::json!(profile));
            }
        }
        let mut text = serde_json::to_string_pretty(&obj).unwrap_or_default();
        text.push('\n');
        text
    }
}

#[derive(Debug, thiserror::Error)]
pub enum RelightWebError {
    #[error("the {kind} fit is {width}x{height} but holds {got} {what}, not {want}")]
    Shape {
        kind: &'static str,
        width: usize,
        height: usize,
        what: &'static str,
        got: usize,
        want: usize,
    },
    #[error("a {width}x{height} image cannot be stored as JPEG planes (each side 1 to {MAX_SIDE} pixels)")]
    Size { width: usize, height: usize },
    #[error("JPEG quality {0} is outside 1..=100")]
    Quality(u8),
    #[error("could not create the folder {}: {source}", path.display())]
    CreateDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("could not encode {}: {source}", path.display())]
    Encode {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("could not write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

#[derive(Debug, Clone, Copy)]
enum Source<'a> {
    /// With the weighted mean of each PTM basis term over the lights (our
    /// order), which gives an LRGB pixel's mean luminance in one dot product.
    Ptm(&'a PtmFit, [f32; 6]),
    Hsh(&'a HshFit),
}

/// A fit laid out in Relight's web format: `info.json` at once, the plane
/// images one at a time (a 24 MP fit's nine images would be 650 MB at once).
#[derive(Debug, Clone)]
pub struct RelightWeb<'a> {
    source: Source<'a>,
    info: RelightInfo,
}

impl<'a> RelightWeb<'a> {
    /// A PTM: LRGB as `lrgb` with 9 planes, RGB as `rgb` with 18.
    /// `lights` are the capture's directions: written as `lights`, and what
    /// an LRGB pixel's mean colour is taken over (when empty, a hemisphere
    /// of lights stands in and `lights` is left out).
    pub fn from_ptm(
        fit: &'a PtmFit,
        lights: &[[f32; 3]],
        quality: u8,
    ) -> Result<Self, RelightWebError> {
        check_common(fit.width, fit.height, quality)?;
        let pixels = fit.width * fit.height;
        let shape = |what, got, want| RelightWebError::Shape {
            kind: "PTM",
            width: fit.width,
            height: fit.height,
            what,
            got,
            want,
        };
        let (colorspace, per_pixel) = match fit.format {
            PtmFormat::Lrgb => {
                if fit.rgb.len() != pixels {
                    return Err(shape("colours", fit.rgb.len(), pixels));
                }
                (Colorspace::Lrgb, 6)
            }
            PtmFormat::Rgb => (Colorspace::Rgb, 18),
        };
        if fit.coefficients.len() != per_pixel * pixels {
            return Err(shape(
                "coefficients",
                fit.coefficients.len(),
                per_pixel * pixels,
            ));
        }
        Ok(Self::planned(
            Source::Ptm(fit, mean_ptm_basis(lights)),
            Basis::Ptm,
            colorspace,
            quality,
        )
        .with_lights(lights))
    }

    /// An HSH RTI as `rgb` with 27 planes; `lights` as for [`Self::from_ptm`]
    /// (only written: an `rgb` pixel needs no split).
    pub fn from_hsh(
        fit: &'a HshFit,
        lights: &[[f32; 3]],
        quality: u8,
    ) -> Result<Self, RelightWebError> {
        check_common(fit.width, fit.height, quality)?;
        let want = fit.width * fit.height * 3 * hsh::TERMS;
        if fit.coefficients.len() != want {
            return Err(RelightWebError::Shape {
                kind: "HSH",
                width: fit.width,
                height: fit.height,
                what: "coefficients",
                got: fit.coefficients.len(),
                want,
            });
        }
        Ok(
            Self::planned(Source::Hsh(fit), Basis::Hsh, Colorspace::Rgb, quality)
                .with_lights(lights),
        )
    }

    fn with_lights(mut self, lights: &[[f32; 3]]) -> Self {
        self.info.lights = lights.to_vec();
        self
    }

    /// Records `colorprofile` for `info.json` (`"sRGB"` for a fit on sRGB
    /// codes).
    #[must_use]
    pub fn with_color_profile(mut self, profile: &str) -> Self {
        self.info.color_profile = Some(profile.to_owned());
        self
    }

    /// Records the pixel size for `info.json`.
    #[must_use]
    pub fn with_pixel_size_mm(mut self, mm: f64) -> Self {
        self.info.pixel_size_mm = Some(mm);
        self
    }

    /// What `info.json` will say.
    #[must_use]
    pub fn info(&self) -> &RelightInfo {
        &self.info
    }

    /// The `info.json` text.
    #[must_use]
    pub fn info_json(&self) -> String {
        self.info.to_json()
    }

    /// Plane image `index` (`plane_{index}.jpg` before compression), or
    /// `None` past the last.
    #[must_use]
    pub fn plane_image(&self, index: usize) -> Option<RgbImage> {
        if index >= self.info.image_count() {
            return None;
        }
        let (w, h) = (self.info.width, self.info.height);
        let mut raw = vec![0u8; w * h * 3];
        raw.par_chunks_mut(w * 3)
            .enumerate()
            .for_each(|(row, out)| {
                for x in 0..w {
                    let p = row * w + x;
                    for c in 0..3 {
                        let q = 3 * index + c;
                        out[3 * x + c] = if q < self.info.plane_count() {
                            quantise(
                                value(self.source, p, q),
                                self.info.scale[q],
                                self.info.bias[q],
                            )
                        } else {
                            0
                        };
                    }
                }
            });
        // Sides were checked against u32 when planned.
        RgbImage::from_raw(w as u32, h as u32, raw)
    }

    fn planned(source: Source<'a>, basis: Basis, colorspace: Colorspace, quality: u8) -> Self {
        let (width, height, planes) = match source {
            Source::Ptm(f, _) => (
                f.width,
                f.height,
                if f.format == PtmFormat::Lrgb { 9 } else { 18 },
            ),
            Source::Hsh(f) => (f.width, f.height, 3 * hsh::TERMS),
        };
        let (lo, hi) = ranges(source, width * height, planes);
        let mut scale = vec![1.0f32; planes];
        let mut bias = vec![0.0f32; planes];
        for q in 0..planes {
            // Relight stores the LRGB base colour as it is (its own renderer
            // ignores that plane's scale and bias).
            if colorspace == Colorspace::Lrgb && q < 3 {
                continue;
            }
            let (lo, hi) = if lo[q] <= hi[q] {
                (lo[q], hi[q])
            } else {
                (0.0, 0.0)
            };
            // A flat plane still needs a nonzero scale for the bias.
            let span = (hi - lo).max(1e-6);
            scale[q] = span;
            bias[q] = -lo / span;
        }
        RelightWeb {
            source,
            info: RelightInfo {
                width,
                height,
                basis,
                colorspace,
                quality,
                scale,
                bias,
                pixel_size_mm: None,
                lights: Vec::new(),
                color_profile: None,
            },
        }
    }
}

fn check_common(width: usize, height: usize, quality: u8) -> Result<(), RelightWebError> {
    if !(1..=100).contains(&quality) {
        return Err(RelightWebError::Quality(quality));
    }
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(RelightWebError::Size { width, height });
    }
    Ok(())
}

/// Plane `q`'s value at pixel `p`, in the shader's units (1 = full scale;
/// an LRGB luminance relative to the pixel's mean).
fn value(source: Source<'_>, p: usize, q: usize) -> f32 {
    let (k, c) = (q / 3, q % 3);
    match source {
        Source::Ptm(f, mean_basis) => match f.format {
            PtmFormat::Lrgb if k == 0 => {
                f.rgb[p][c] * lrgb_mean_luminance(f, p, &mean_basis) / (255.0 * 255.0)
            }
            PtmFormat::Lrgb => {
                f.coefficients[6 * p + PTM_ORDER[q - 3]] / lrgb_mean_luminance(f, p, &mean_basis)
            }
            PtmFormat::Rgb => f.coefficients[18 * p + 6 * c + PTM_ORDER[k]] / 255.0,
        },
        Source::Hsh(f) => f.coefficients[(p * 3 + c) * hsh::TERMS + k],
    }
}

/// Where an LRGB pixel is split (0..255 levels): its luminance's weighted
/// mean over the lights, at least [`MIN_MEAN_LUMINANCE`], and at most what
/// keeps `colour × N / 255²` within 1.
fn lrgb_mean_luminance(fit: &PtmFit, p: usize, mean_basis: &[f32; 6]) -> f32 {
    let a = &fit.coefficients[6 * p..6 * p + 6];
    let mean: f32 = a.iter().zip(mean_basis).map(|(a, b)| a * b).sum();
    // f32::max keeps the floor for a NaN mean (an unfitted pixel).
    let n = mean.max(MIN_MEAN_LUMINANCE);
    let top = fit.rgb[p].iter().copied().fold(0.0f32, f32::max);
    if top * n > 255.0 * 255.0 {
        255.0 * 255.0 / top
    } else {
        n
    }
}

/// Relight's weight of a light in an LRGB pixel's mean colour
/// (`toPrincipal`): `0.25 - (asin(z) / (π/2) - 0.5)²`, zero at the zenith
/// and at the horizon.
#[must_use]
pub fn mean_colour_weight(light: [f32; 3]) -> f64 {
    let (x, y, z) = (
        f64::from(light[0]),
        f64::from(light[1]),
        f64::from(light[2]),
    );
    let norm = (x * x + y * y + z * z).sqrt();
    if !(norm > 0.0) || !norm.is_finite() {
        return 0.0;
    }
    let elevation = (z / norm).clamp(-1.0, 1.0).asin() / std::f64::consts::FRAC_PI_2;
    (0.25 - (elevation - 0.5).powi(2)).max(0.0)
}

/// The weighted mean of each PTM basis term (our order) over `lights`; with
/// no usable lights, over a hemisphere that stands in for a dome.
fn mean_ptm_basis(lights: &[[f32; 3]]) -> [f32; 6] {
    let weigh = |lights: &mut dyn Iterator<Item = [f32; 3]>| {
        let (mut sum, mut total) = ([0f64; 6], 0f64);
        for l in lights {
            let w = mean_colour_weight(l);
            if w > 0.0 {
                let b = wedgelight_processing::ptm::basis(l[0], l[1]);
                for (s, b) in sum.iter_mut().zip(b) {
                    *s += w * f64::from(b);
                }
                total += w;
            }
        }
        (total > 0.0).then(|| sum.map(|s| (s / total) as f32))
    };
    weigh(&mut lights.iter().copied()).unwrap_or_else(|| {
        let dome = wedgelight_processing::geometry::fibonacci_hemisphere(64, 10.0);
        weigh(&mut dome.iter().map(|d| [d.x, d.y, d.z])).unwrap_or([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    })
}

/// Per plane, the [`RANGE_QUANTILE`] range of its finite values over at
/// most [`RANGE_SAMPLES`] evenly spaced pixels, as Relight's
/// `minmaxMaterial` takes it (lo > hi when no value is finite).
fn ranges(source: Source<'_>, pixels: usize, planes: usize) -> (Vec<f32>, Vec<f32>) {
    let step = pixels.div_ceil(RANGE_SAMPLES).max(1);
    (0..planes)
        .into_par_iter()
        .map(|q| {
            let mut values: Vec<f32> = (0..pixels)
                .step_by(step)
                .map(|p| value(source, p, q))
                .filter(|v| v.is_finite())
                .collect();
            let n = values.len();
            if n == 0 {
                return (f32::INFINITY, f32::NEG_INFINITY);
            }
            let at = |f: f64| ((f * n as f64) as usize).min(n - 1);
            let (low, high) = (
                at((1.0 - RANGE_QUANTILE) / 2.0),
                at((1.0 + RANGE_QUANTILE) / 2.0),
            );
            let lo = *values.select_nth_unstable_by(low, f32::total_cmp).1;
            let hi = *values.select_nth_unstable_by(high, f32::total_cmp).1;
            (lo, hi)
        })
        .unzip()
}

/// The byte whose `(b / 255 - bias) * scale` is nearest `v`; a value that is
/// not a number (an unfitted pixel) becomes 0 as near as the plane allows.
fn quantise(v: f32, scale: f32, bias: f32) -> u8 {
    let v = if v.is_finite() { v } else { 0.0 };
    (255.0 * (v / scale + bias)).round().clamp(0.0, 255.0) as u8
}

/// Writes `web` into `dir` (created if needed): the planes first, then
/// `info.json`, so a folder with `info.json` is complete. Returns the files
/// written, `info.json` last.
pub fn write(dir: &Path, web: &RelightWeb<'_>) -> Result<Vec<PathBuf>, RelightWebError> {
    std::fs::create_dir_all(dir).map_err(|source| RelightWebError::CreateDir {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut written = Vec::with_capacity(web.info.image_count() + 1);
    for index in 0..web.info.image_count() {
        let path = dir.join(format!("plane_{index}.jpg"));
        let Some(image) = web.plane_image(index) else {
            break;
        };
        let mut bytes = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, web.info.quality)
            .encode_image(&image)
            .map_err(|source| RelightWebError::Encode {
                path: path.clone(),
                source,
            })?;
        drop(image);
        wedgelight_processing::capture::write_atomic(&path, &bytes).map_err(|source| {
            RelightWebError::Write {
                path: path.clone(),
                source,
            }
        })?;
        written.push(path);
    }
    let path = dir.join("info.json");
    wedgelight_processing::capture::write_atomic(&path, web.info_json().as_bytes()).map_err(
        |source| RelightWebError::Write {
            path: path.clone(),
            source,
        },
    )?;
    written.push(path);
    Ok(written)
}

/// [`write`] of a PTM fit.
pub fn write_ptm(
    dir: &Path,
    fit: &PtmFit,
    lights: &[[f32; 3]],
    quality: u8,
) -> Result<Vec<PathBuf>, RelightWebError> {
    write(dir, &RelightWeb::from_ptm(fit, lights, quality)?)
}

/// [`write`] of an HSH fit.
pub fn write_hsh(
    dir: &Path,
    fit: &HshFit,
    lights: &[[f32; 3]],
    quality: u8,
) -> Result<Vec<PathBuf>, RelightWebError> {
    write(dir, &RelightWeb::from_hsh(fit, lights, quality)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{DynamicImage, ImageBuffer, Rgb};
    use wedgelight_processing::geometry::{fibonacci_hemisphere, Vec3};
    use wedgelight_processing::stack::ImageStack;

    const W: usize = 72;
    const H: usize = 56;

    /// A clay-like surface in our frame (row 0 on top, +y up): a dome in
    /// the middle, wedge-like ripples, a coloured albedo; Lambert images
    /// under 40 lights. Returns the stack, its lights and the normals.
    fn scene() -> (ImageStack, Vec<Vec3>, Vec<[f32; 3]>) {
        let height = |x: f32, y_up: f32| -> f32 {
            let (cx, cy) = (W as f32 / 2.0, H as f32 / 2.0);
            let r2 = ((x - cx) / 14.0).powi(2) + ((y_up - cy) / 12.0).powi(2);
            12.0 * (-r2).exp() + 0.8 * (x * 0.55).sin() * (y_up * 0.31).cos()
        };
        let normals: Vec<[f32; 3]> = (0..W * H)
            .map(|p| {
                let (x, row) = ((p % W) as f32, (p / W) as f32);
                let y_up = (H - 1) as f32 - row;
                let dx = (height(x + 0.5, y_up) - height(x - 0.5, y_up)) * 0.5;
                let dy = (height(x, y_up + 0.5) - height(x, y_up - 0.5)) * 0.5;
                let n = Vec3::new(-dx, -dy, 1.0)
                    .normalized()
                    .unwrap_or(Vec3::new(0.0, 0.0, 1.0));
                n.to_array()
            })
            .collect();
        let albedo = |p: usize| -> [f32; 3] {
            let (x, row) = ((p % W) as f32 / W as f32, (p / W) as f32 / H as f32);
            [0.75 - 0.2 * x, 0.55 + 0.1 * row, 0.35 + 0.15 * x * row]
        };
        let lights = fibonacci_hemisphere(40, 15.0);
        let images = lights
            .iter()
            .map(|l| {
                DynamicImage::ImageRgb32F(ImageBuffer::from_fn(W as u32, H as u32, |x, y| {
                    let p = y as usize * W + x as usize;
                    let n = normals[p];
                    let shade = (n[0] * l.x + n[1] * l.y + n[2] * l.z).max(0.0);
                    Rgb(albedo(p).map(|a| (a * shade).min(1.0)))
                }))
            })
            .collect();
        let stack = ImageStack::from_images(images, &[]).expect("stack");
        (stack, lights, normals)
    }

    /// The scene's capture lights, as `info.json` takes them.
    fn lights() -> Vec<[f32; 3]> {
        fibonacci_hemisphere(40, 15.0)
            .iter()
            .map(|l| [l.x, l.y, l.z])
            .collect()
    }

    /// Lights to compare under, all above OpenLIME's lowest HSH light.
    fn test_lights() -> Vec<[f32; 3]> {
        [
            (0.0, 0.0),
            (0.5, 0.3),
            (-0.6, 0.4),
            (0.7, -0.2),
            (-0.3, -0.7),
            (0.2, 0.8),
            (-0.8, -0.1),
        ]
        .iter()
        .map(|&(x, y): &(f32, f32)| [x, y, (1.0 - x * x - y * y).max(0.0).sqrt()])
        .collect()
    }

    /// What a site gets: `info.json` and the decoded JPEG planes.
    struct Served {
        info: serde_json::Value,
        planes: Vec<RgbImage>,
    }

    fn serve(dir: &Path) -> Served {
        let text = std::fs::read_to_string(dir.join("info.json")).expect("info.json");
        let info: serde_json::Value = serde_json::from_str(&text).expect("json");
        let nplanes = info["nplanes"].as_u64().expect("nplanes") as usize;
        let planes = (0..nplanes.div_ceil(3))
            .map(|j| {
                image::open(dir.join(format!("plane_{j}.jpg")))
                    .expect("plane")
                    .to_rgb8()
            })
            .collect();
        Served { info, planes }
    }

    /// OpenLIME's `PTM.lightWeights` (src/ShaderRTI.js).
    fn openlime_ptm_weights(v: [f32; 3]) -> Vec<f32> {
        vec![1.0, v[0], v[1], v[0] * v[0], v[0] * v[1], v[1] * v[1]]
    }

    /// OpenLIME's `HSH.lightWeights` (src/ShaderRTI.js), with its
    /// `PI = 3.1415` and `minElevation = 0.15`.
    #[allow(clippy::approx_constant)] // OpenLIME's own π, on purpose.
    fn openlime_hsh_weights(v: [f32; 3]) -> Vec<f32> {
        let pi = 3.1415f64;
        let (x, y, z) = (f64::from(v[0]), f64::from(v[1]), f64::from(v[2]));
        let mut phi = y.atan2(x);
        if phi < 0.0 {
            phi += 2.0 * pi;
        }
        let theta = z.acos().min(pi / 2.0 - 0.15);
        let (cos_p, cos_t) = (phi.cos(), theta.cos());
        let cos_t2 = cos_t * cos_t;
        let root = (cos_t - cos_t2).sqrt();
        [
            1.0 / (2.0 * pi).sqrt(),
            (6.0 / pi).sqrt() * (cos_p * root),
            (3.0 / (2.0 * pi)).sqrt() * (-1.0 + 2.0 * cos_t),
            (6.0 / pi).sqrt() * (root * phi.sin()),
            (30.0 / pi).sqrt() * ((2.0 * phi).cos() * (-cos_t + cos_t2)),
            (30.0 / pi).sqrt() * (cos_p * (-1.0 + 2.0 * cos_t) * root),
            (5.0 / (2.0 * pi)).sqrt() * (1.0 - 6.0 * cos_t + 6.0 * cos_t2),
            (30.0 / pi).sqrt() * ((-1.0 + 2.0 * cos_t) * root * phi.sin()),
            (30.0 / pi).sqrt() * ((-cos_t + cos_t2) * (2.0 * phi).sin()),
        ]
        .map(|w| w as f32)
        .to_vec()
    }

    /// OpenLIME's fragment shader for `lrgb` and `rgb` (`LRGB.render`,
    /// `RGB.render` in src/ShaderRTI.js) at pixel `p`, in 8-bit levels as
    /// the canvas clamps them.
    fn openlime_render(served: &Served, p: usize, light: [f32; 3]) -> [f32; 3] {
        let info = &served.info;
        let num = |key: &str, q: usize| info["materials"][0][key][q].as_f64().expect(key) as f32;
        let weights = match info["type"].as_str() {
            Some("ptm") => openlime_ptm_weights(light),
            Some("hsh") => openlime_hsh_weights(light),
            other => panic!("type {other:?}"),
        };
        let (x, y) = ((p % W) as u32, (p / W) as u32);
        // texture(plane_j) then (c - bias) * scale, per channel.
        let texel = |j: usize, c: usize| -> f32 {
            let byte = served.planes[j].get_pixel(x, y).0[c];
            (f32::from(byte) / 255.0 - num("bias", 3 * j + c)) * num("scale", 3 * j + c)
        };
        let njpegs = served.planes.len();
        let colour: [f32; 3] = match info["colorspace"].as_str() {
            Some("lrgb") => {
                let mut l = 0.0;
                for (j, k) in (1..njpegs).zip((0..).step_by(3)) {
                    for c in 0..3 {
                        l += weights[k + c] * texel(j, c);
                    }
                }
                std::array::from_fn(|c| l * texel(0, c))
            }
            Some("rgb") => {
                std::array::from_fn(|c| (0..njpegs).map(|j| weights[j] * texel(j, c)).sum::<f32>())
            }
            other => panic!("colorspace {other:?}"),
        };
        colour.map(|v| (v * 255.0).clamp(0.0, 255.0))
    }

    /// Mean and max difference in 8-bit levels between OpenLIME's rendering
    /// of the served folder and ours, over every pixel, channel and light.
    fn errors(served: &Served, ours: &dyn Fn(usize, [f32; 3]) -> [f32; 3]) -> (f32, f32) {
        let (mut sum, mut max, mut n) = (0.0f64, 0.0f32, 0usize);
        for light in test_lights() {
            for p in 0..W * H {
                let a = openlime_render(served, p, light);
                let b = ours(p, light).map(|v| v.clamp(0.0, 255.0));
                for c in 0..3 {
                    let d = (a[c] - b[c]).abs();
                    sum += f64::from(d);
                    max = max.max(d);
                    n += 1;
                }
            }
        }
        ((sum / n as f64) as f32, max)
    }

    /// OpenLIME's `LRGB.render` at pixel `p`, before it is clamped: the
    /// base colour (0..1) and `l`, which is also the fragment's alpha.
    fn openlime_lrgb(served: &Served, p: usize, light: [f32; 3]) -> ([f32; 3], f32) {
        let info = &served.info;
        assert_eq!(info["colorspace"], "lrgb");
        let num = |key: &str, q: usize| info["materials"][0][key][q].as_f64().expect(key) as f32;
        let weights = openlime_ptm_weights(light);
        let (x, y) = ((p % W) as u32, (p / W) as u32);
        let texel = |j: usize, c: usize| -> f32 {
            let byte = served.planes[j].get_pixel(x, y).0[c];
            (f32::from(byte) / 255.0 - num("bias", 3 * j + c)) * num("scale", 3 * j + c)
        };
        let mut l = 0.0;
        for (j, k) in (1..served.planes.len()).zip((0..).step_by(3)) {
            for c in 0..3 {
                l += weights[k + c] * texel(j, c);
            }
        }
        (std::array::from_fn(|c| texel(0, c)), l)
    }

    /// What the canvas shows of an `lrgb` fragment (8-bit levels): OpenLIME
    /// blends `SRC_ALPHA, ONE_MINUS_SRC_ALPHA` onto a cleared canvas, so
    /// the clamped colour is multiplied by the clamped alpha `l`.
    fn openlime_lrgb_shown(served: &Served, p: usize, light: [f32; 3]) -> [f32; 3] {
        let (base, l) = openlime_lrgb(served, p, light);
        base.map(|b| 255.0 * (l * b).clamp(0.0, 1.0) * l.clamp(0.0, 1.0))
    }

    fn ptm_fit(format: PtmFormat) -> PtmFit {
        let (stack, lights, _) = scene();
        wedgelight_processing::ptm::fit(
            stack.view(),
            &lights,
            format,
            &wedgelight_processing::Progress::none(),
        )
        .expect("ptm")
    }

    fn hsh_fit() -> HshFit {
        let (stack, lights, _) = scene();
        hsh::fit(stack.view(), &lights).expect("hsh")
    }

    #[test]
    fn lrgb_ptm_renders_in_openlime_as_the_fit_does() {
        let fit = ptm_fit(PtmFormat::Lrgb);
        let dir = tempfile::tempdir().expect("tempdir");
        let files = write_ptm(dir.path(), &fit, &lights(), DEFAULT_JPEG_QUALITY).expect("write");
        let names: Vec<_> = files
            .iter()
            .map(|f| f.file_name().expect("name").to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            ["plane_0.jpg", "plane_1.jpg", "plane_2.jpg", "info.json"]
        );
        let served = serve(dir.path());
        let info = &served.info;
        assert_eq!(
            (info["width"].as_u64(), info["height"].as_u64()),
            (Some(W as u64), Some(H as u64))
        );
        assert_eq!(info["type"], "ptm");
        assert_eq!(info["colorspace"], "lrgb");
        assert_eq!(info["format"], "jpg");
        assert_eq!(info["nplanes"], 9);
        assert_eq!(info["quality"], 95);
        assert_eq!(
            info["materials"][0]["scale"].as_array().map(Vec::len),
            Some(9)
        );
        let (mean, max) = errors(&served, &|p, l| fit.render_pixel(p, l[0], l[1]));
        eprintln!(
            "lrgb ptm via OpenLIME vs PtmFit::render_pixel: mean {mean:.3}, max {max:.2} levels"
        );
        assert!(mean < 2.0 && max < 16.0, "mean {mean}, max {max}");
    }

    #[test]
    fn rgb_ptm_renders_in_openlime_as_the_fit_does() {
        let fit = ptm_fit(PtmFormat::Rgb);
        let dir = tempfile::tempdir().expect("tempdir");
        write_ptm(dir.path(), &fit, &lights(), DEFAULT_JPEG_QUALITY).expect("write");
        let served = serve(dir.path());
        assert_eq!(served.info["colorspace"], "rgb");
        assert_eq!(served.info["nplanes"], 18);
        let (mean, max) = errors(&served, &|p, l| fit.render_pixel(p, l[0], l[1]));
        eprintln!(
            "rgb ptm via OpenLIME vs PtmFit::render_pixel: mean {mean:.3}, max {max:.2} levels"
        );
        assert!(mean < 2.0 && max < 16.0, "mean {mean}, max {max}");
    }

    #[test]
    fn hsh_renders_in_openlime_as_the_fit_does() {
        let fit = hsh_fit();
        let dir = tempfile::tempdir().expect("tempdir");
        let files = write_hsh(dir.path(), &fit, &lights(), DEFAULT_JPEG_QUALITY).expect("write");
        assert_eq!(files.len(), 10);
        let served = serve(dir.path());
        assert_eq!(served.info["type"], "hsh");
        assert_eq!(served.info["colorspace"], "rgb");
        assert_eq!(served.info["nplanes"], 27);
        let (mean, max) = errors(&served, &|p, l| fit.render_pixel(p, l).map(|v| v * 255.0));
        eprintln!("hsh via OpenLIME vs HshFit::render_pixel: mean {mean:.3}, max {max:.2} levels");
        assert!(mean < 2.0 && max < 16.0, "mean {mean}, max {max}");
    }

    #[test]
    fn a_light_from_the_upper_left_brightens_the_same_pixels_in_both() {
        let (_, _, normals) = scene();
        let ptm = ptm_fit(PtmFormat::Lrgb);
        let hsh = hsh_fit();
        let dir = tempfile::tempdir().expect("tempdir");
        write_ptm(
            &dir.path().join("ptm"),
            &ptm,
            &lights(),
            DEFAULT_JPEG_QUALITY,
        )
        .expect("ptm");
        write_hsh(
            &dir.path().join("hsh"),
            &hsh,
            &lights(),
            DEFAULT_JPEG_QUALITY,
        )
        .expect("hsh");
        let served_ptm = serve(&dir.path().join("ptm"));
        let served_hsh = serve(&dir.path().join("hsh"));
        let s = 0.6f32;
        let z = (1.0 - 2.0 * s * s).sqrt();
        let (upper_left, lower_right) = ([-s, s, z], [s, -s, z]);
        let grey = |c: [f32; 3]| (c[0] + c[1] + c[2]) / 3.0;
        // Pixels whose surface faces up-left, with some margin.
        let faces_upper_left: Vec<usize> = (0..W * H)
            .filter(|&p| -normals[p][0] + normals[p][1] > 0.3)
            .collect();
        let faces_lower_right: Vec<usize> = (0..W * H)
            .filter(|&p| normals[p][0] - normals[p][1] > 0.3)
            .collect();
        assert!(faces_upper_left.len() > 100 && faces_lower_right.len() > 100);
        // The dome's upper-left flank is in the top-left of the image.
        let top_left = faces_upper_left
            .iter()
            .filter(|&&p| p % W < W / 2 && p / W < H / 2)
            .count();
        assert!(top_left * 2 > faces_upper_left.len());
        type Render<'r> = Box<dyn Fn(usize, [f32; 3]) -> f32 + 'r>;
        let renderers: [(&str, Render<'_>); 4] = [
            (
                "PtmFit",
                Box::new(|p, l| grey(ptm.render_pixel(p, l[0], l[1]))),
            ),
            (
                "OpenLIME ptm",
                Box::new(|p, l| grey(openlime_render(&served_ptm, p, l))),
            ),
            (
                "HshFit",
                Box::new(|p, l| 255.0 * grey(hsh.render_pixel(p, l))),
            ),
            (
                "OpenLIME hsh",
                Box::new(|p, l| grey(openlime_render(&served_hsh, p, l))),
            ),
        ];
        for (name, render) in &renderers {
            let brighter = |set: &[usize]| {
                set.iter()
                    .filter(|&&p| render(p, upper_left) > render(p, lower_right) + 5.0)
                    .count() as f32
                    / set.len() as f32
            };
            let (up, down) = (brighter(&faces_upper_left), brighter(&faces_lower_right));
            eprintln!("{name}: upper-left light brightens {up:.3} of up-left facets, {down:.3} of down-right ones");
            assert!(up > 0.95 && down < 0.05, "{name}: {up}, {down}");
        }
    }

    #[test]
    fn an_lrgb_ptm_is_split_at_its_mean_colour_as_relight_splits_it() {
        let fit = ptm_fit(PtmFormat::Lrgb);
        let lights = lights();
        let dir = tempfile::tempdir().expect("tempdir");
        write_ptm(dir.path(), &fit, &lights, DEFAULT_JPEG_QUALITY).expect("write");
        let served = serve(dir.path());
        let weights: Vec<f64> = lights.iter().map(|&l| mean_colour_weight(l)).collect();
        let total: f64 = weights.iter().sum();
        let (mut l_off, mut base_off, mut shown, mut fitted, mut n) = (0.0, 0.0, 0.0, 0.0, 0);
        for p in 0..W * H {
            // The fit's own mean colour over the capture, Relight's weights.
            let mut mean = [0f64; 3];
            let mut mean_l = 0f64;
            for (l, w) in lights.iter().zip(&weights) {
                let colour = fit.render_pixel(p, l[0], l[1]);
                for c in 0..3 {
                    mean[c] += w * f64::from(colour[c]) / total;
                }
                mean_l += w * f64::from(openlime_lrgb(&served, p, *l).1) / total;
            }
            let (base, _) = openlime_lrgb(&served, p, lights[0]);
            l_off += (mean_l - 1.0).abs();
            base_off += (0..3)
                .map(|c| (f64::from(base[c]) * 255.0 - mean[c]).abs())
                .sum::<f64>()
                / 3.0;
            for light in test_lights() {
                let grey = |c: [f32; 3]| f64::from(c[0] + c[1] + c[2]) / 3.0;
                shown += grey(openlime_lrgb_shown(&served, p, light));
                fitted += grey(
                    fit.render_pixel(p, light[0], light[1])
                        .map(|v| v.clamp(0.0, 255.0)),
                );
            }
            n += 1;
        }
        let (l_off, base_off) = (l_off / f64::from(n), base_off / f64::from(n));
        eprintln!(
            "lrgb split: |mean l - 1| {l_off:.4}, base vs mean colour {base_off:.3} levels, \
             shown / fitted brightness {:.3}",
            shown / fitted
        );
        // The luminance is relative to the base (its weighted mean is 1, up
        // to JPEG and quantisation), and the base is the mean colour.
        assert!(l_off < 0.02, "{l_off}");
        assert!(base_off < 1.5, "{base_off}");
        // So the picture keeps its brightness through OpenLIME's alpha.
        assert!(shown / fitted > 0.8, "{shown} vs {fitted}");
        // info.json carries the capture's lights, at Relight's 3 decimals.
        let written: Vec<f64> = served.info["lights"]
            .as_array()
            .expect("lights")
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect();
        assert_eq!(written.len(), 3 * lights.len());
        for (w, l) in written.iter().zip(lights.iter().flatten()) {
            assert!((w - f64::from(*l)).abs() <= 5e-4 + 1e-6, "{w} vs {l}");
        }
        assert!(served.info.get("colorprofile").is_none());
    }

    #[test]
    fn the_split_renders_exactly_the_fit_even_for_black_and_saturated_pixels() {
        let mut fit = ptm_fit(PtmFormat::Lrgb);
        // A black pixel, a saturated one and an unfitted one.
        fit.coefficients[..6].fill(0.0);
        fit.coefficients[6..12].copy_from_slice(&[0.0, 0.0, 0.0, 0.0, 0.0, 900.0]);
        fit.rgb[1] = [255.0, 40.0, 10.0];
        fit.coefficients[12..18].fill(f32::NAN);
        let web = RelightWeb::from_ptm(&fit, &lights(), 95).expect("plan");
        for p in 0..W * H {
            for light in test_lights() {
                let w = openlime_ptm_weights(light);
                let l: f32 = (0..6).map(|k| w[k] * value(web.source, p, 3 + k)).sum();
                let base: [f32; 3] = std::array::from_fn(|c| value(web.source, p, c));
                assert!(
                    base.iter().all(|b| (0.0..=1.0).contains(b)) || p == 2,
                    "{p}: {base:?}"
                );
                if p == 2 {
                    continue;
                }
                let want = fit.render_pixel(p, light[0], light[1]);
                for c in 0..3 {
                    let got = 255.0 * base[c] * l;
                    assert!(
                        (got - want[c]).abs() < 1e-3 * want[c].abs().max(1.0),
                        "{p}: {got} vs {}",
                        want[c]
                    );
                }
            }
        }
        // The unfitted pixel is written, not a panic.
        assert!(web.plane_image(1).is_some());
    }

    #[test]
    fn a_light_weighs_in_the_mean_colour_as_in_relight() {
        let at = |deg: f32| {
            let e = deg.to_radians();
            mean_colour_weight([e.cos(), 0.0, e.sin()])
        };
        assert!(at(90.0).abs() < 1e-6 && at(0.0).abs() < 1e-6);
        assert!((at(45.0) - 0.25).abs() < 1e-6);
        assert!((at(30.0) - at(60.0)).abs() < 1e-6 && at(30.0) < at(45.0));
        assert_eq!(mean_colour_weight([0.0, 0.0, 0.0]), 0.0);
        assert_eq!(mean_colour_weight([0.0, 0.0, -1.0]), 0.0);
        // Without lights, a hemisphere stands in, and `lights` is left out.
        let fit = ptm_fit(PtmFormat::Lrgb);
        let web = RelightWeb::from_ptm(&fit, &[], 95).expect("plan");
        assert!(!web.info_json().contains("\"lights\""));
        let (Source::Ptm(_, mean), Source::Ptm(_, with)) = (
            web.source,
            RelightWeb::from_ptm(&fit, &lights(), 95)
                .expect("plan")
                .source,
        ) else {
            panic!("a PTM source");
        };
        assert!((mean[5] - 1.0).abs() < 1e-6 && (with[5] - 1.0).abs() < 1e-6);
        assert!(mean[0] > 0.0 && with[0] > 0.0);
    }

    #[test]
    fn scale_and_bias_span_each_plane_and_the_planes_use_the_full_range() {
        let fit = hsh_fit();
        let web = RelightWeb::from_hsh(&fit, &lights(), 90).expect("plan");
        let info = web.info();
        assert_eq!((info.plane_count(), info.image_count()), (27, 9));
        for j in 0..info.image_count() {
            let image = web.plane_image(j).expect("plane");
            for c in 0..3 {
                let (lo, hi) = image
                    .pixels()
                    .map(|px| px.0[c])
                    .fold((255u8, 0u8), |(lo, hi), b| (lo.min(b), hi.max(b)));
                assert_eq!((lo, hi), (0, 255), "plane {}", 3 * j + c);
                // Relight's quantile range: about 0.25 % of the pixels at
                // each end are clamped, not one pixel alone.
                let clamped = image
                    .pixels()
                    .filter(|px| px.0[c] == 0 || px.0[c] == 255)
                    .count();
                let share = clamped as f64 / (W * H) as f64;
                assert!(
                    share > 0.002 && share < 0.02,
                    "plane {}: {share}",
                    3 * j + c
                );
            }
        }
        assert!(web.plane_image(9).is_none());
        // The constant term of red at the middle pixel survives quantisation.
        let p = (H / 2) * W + W / 2;
        let b = web
            .plane_image(0)
            .expect("plane")
            .get_pixel((p % W) as u32, (p / W) as u32)
            .0[0];
        let back = (f32::from(b) / 255.0 - info.bias[0]) * info.scale[0];
        let coefficient = fit.coefficients[p * 3 * hsh::TERMS];
        assert!(
            (back - coefficient).abs() <= info.scale[0] / 255.0,
            "{back} vs {coefficient}"
        );
        let json: serde_json::Value = serde_json::from_str(
            &web.with_pixel_size_mm(0.02)
                .with_color_profile("sRGB")
                .info_json(),
        )
        .expect("json");
        assert_eq!(json["pixelSizeInMM"], 0.02);
        assert_eq!(json["colorprofile"], "sRGB");
        assert_eq!(json["lights"].as_array().map(Vec::len), Some(3 * 40));
    }

    #[test]
    fn inconsistent_fits_and_bad_folders_are_errors_not_panics() {
        let mut fit = ptm_fit(PtmFormat::Lrgb);
        assert!(matches!(
            RelightWeb::from_ptm(&fit, &lights(), 0),
            Err(RelightWebError::Quality(0))
        ));
        fit.rgb.pop();
        let e = RelightWeb::from_ptm(&fit, &lights(), 95).expect_err("short colours");
        assert!(e.to_string().contains("colours"), "{e}");
        let empty = HshFit {
            width: 0,
            height: 3,
            coefficients: Vec::new(),
        };
        assert!(matches!(
            RelightWeb::from_hsh(&empty, &[], 95),
            Err(RelightWebError::Size { .. })
        ));
        let short = HshFit {
            width: 2,
            height: 2,
            coefficients: vec![0.0; 5],
        };
        assert!(RelightWeb::from_hsh(&short, &[], 95).is_err());
        // A NaN coefficient is written, not a panic.
        let nan = HshFit {
            width: 2,
            height: 2,
            coefficients: vec![f32::NAN; 4 * 3 * hsh::TERMS],
        };
        let dir = tempfile::tempdir().expect("tempdir");
        write_hsh(&dir.path().join("nan"), &nan, &[], 95).expect("nan fit");
        let blocker = dir.path().join("file");
        std::fs::write(&blocker, b"x").expect("file");
        let e = write_hsh(&blocker, &nan, &[], 95).expect_err("a file is no folder");
        assert!(
            e.to_string().contains(&blocker.display().to_string()),
            "{e}"
        );
    }
}
