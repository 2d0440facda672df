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
//!   `1, x, y, x², xy, y²`; colour = base colour × Σ weight × coefficient.
//! - `rgb`: plane `3k + c` is basis term `k` of channel `c`; for PTM the six
//!   terms above, for HSH the nine of Gautron et al. in the order of
//!   [`crate::hsh::basis`] (identical in both, apart from OpenLIME's π =
//!   3.1415 and its lowest light at 8.6° elevation, Relight's and ours at
//!   about 0.6° and 0.06°).
//! - The light is `[x, y, z]` with +x right and +y toward the image's top
//!   (OpenLIME's `Controller2D` maps the canvas top to y = +1 and hands it to
//!   `setLight` unchanged; Relight's sphere finder inverts the image's y for
//!   its lights); JPEG rows run top to bottom. Both match our frame, so rows
//!   and y are copied as they are.
//!
//! Ours to theirs: PTM coefficients `a0..a5` of `u², v², uv, u, v, 1` in
//! 0..255 become `a5, a3, a4, a0, a2, a1` over 255; the LRGB colour (0..255,
//! rendering as `colour × L / 255`) becomes the base colour over 255. HSH
//! coefficients (already 0..1, same terms, same order) are copied.

use std::path::{Path, PathBuf};

use image::RgbImage;
use rayon::prelude::*;

use crate::hsh::{self, HshFit};
use crate::ptm::{PtmFit, PtmFormat};

/// Relight's default JPEG quality for planes.
pub const DEFAULT_JPEG_QUALITY: u8 = 95;

/// Our PTM coefficient index for each of Relight's terms `1, x, y, x², xy, y²`.
const PTM_ORDER: [usize; 6] = [5, 3, 4, 0, 2, 1];

/// JPEG's largest side.
const MAX_SIDE: usize = 65_535;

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
        if let (Some(mm), Some(map)) = (self.pixel_size_mm, obj.as_object_mut()) {
            if mm.is_finite() && mm > 0.0 {
                map.insert("pixelSizeInMM".into(), serde_json::json!(mm));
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
    Ptm(&'a PtmFit),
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
    pub fn from_ptm(fit: &'a PtmFit, quality: u8) -> Result<Self, RelightWebError> {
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
            Source::Ptm(fit),
            Basis::Ptm,
            colorspace,
            quality,
        ))
    }

    /// An HSH RTI as `rgb` with 27 planes.
    pub fn from_hsh(fit: &'a HshFit, quality: u8) -> Result<Self, RelightWebError> {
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
        Ok(Self::planned(
            Source::Hsh(fit),
            Basis::Hsh,
            Colorspace::Rgb,
            quality,
        ))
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
            Source::Ptm(f) => (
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

/// Plane `q`'s value at pixel `p`, in the shader's units (1 = full scale).
fn value(source: Source<'_>, p: usize, q: usize) -> f32 {
    let (k, c) = (q / 3, q % 3);
    match source {
        Source::Ptm(f) => match f.format {
            PtmFormat::Lrgb if k == 0 => f.rgb[p][c] / 255.0,
            PtmFormat::Lrgb => f.coefficients[6 * p + PTM_ORDER[q - 3]] / 255.0,
            PtmFormat::Rgb => f.coefficients[18 * p + 6 * c + PTM_ORDER[k]] / 255.0,
        },
        Source::Hsh(f) => f.coefficients[(p * 3 + c) * hsh::TERMS + k],
    }
}

/// Per plane, the least and greatest finite value (lo > hi when none is).
fn ranges(source: Source<'_>, pixels: usize, planes: usize) -> (Vec<f32>, Vec<f32>) {
    let empty = || (vec![f32::INFINITY; planes], vec![f32::NEG_INFINITY; planes]);
    (0..pixels)
        .into_par_iter()
        .fold(empty, |(mut lo, mut hi), p| {
            for q in 0..planes {
                let v = value(source, p, q);
                if v.is_finite() {
                    lo[q] = lo[q].min(v);
                    hi[q] = hi[q].max(v);
                }
            }
            (lo, hi)
        })
        .reduce(empty, |(mut lo, mut hi), (l2, h2)| {
            for q in 0..planes {
                lo[q] = lo[q].min(l2[q]);
                hi[q] = hi[q].max(h2[q]);
            }
            (lo, hi)
        })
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
        crate::capture::write_atomic(&path, &bytes).map_err(|source| RelightWebError::Write {
            path: path.clone(),
            source,
        })?;
        written.push(path);
    }
    let path = dir.join("info.json");
    crate::capture::write_atomic(&path, web.info_json().as_bytes()).map_err(|source| {
        RelightWebError::Write {
            path: path.clone(),
            source,
        }
    })?;
    written.push(path);
    Ok(written)
}

/// [`write`] of a PTM fit.
pub fn write_ptm(dir: &Path, fit: &PtmFit, quality: u8) -> Result<Vec<PathBuf>, RelightWebError> {
    write(dir, &RelightWeb::from_ptm(fit, quality)?)
}

/// [`write`] of an HSH fit.
pub fn write_hsh(dir: &Path, fit: &HshFit, quality: u8) -> Result<Vec<PathBuf>, RelightWebError> {
    write(dir, &RelightWeb::from_hsh(fit, quality)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{fibonacci_hemisphere, Vec3};
    use crate::stack::ImageStack;
    use image::{DynamicImage, ImageBuffer, Rgb};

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

    fn ptm_fit(format: PtmFormat) -> PtmFit {
        let (stack, lights, _) = scene();
        crate::ptm::fit(stack.view(), &lights, format, &crate::Progress::none()).expect("ptm")
    }

    fn hsh_fit() -> HshFit {
        let (stack, lights, _) = scene();
        hsh::fit(stack.view(), &lights).expect("hsh")
    }

    #[test]
    fn lrgb_ptm_renders_in_openlime_as_the_fit_does() {
        let fit = ptm_fit(PtmFormat::Lrgb);
        let dir = tempfile::tempdir().expect("tempdir");
        let files = write_ptm(dir.path(), &fit, DEFAULT_JPEG_QUALITY).expect("write");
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
        write_ptm(dir.path(), &fit, DEFAULT_JPEG_QUALITY).expect("write");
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
        let files = write_hsh(dir.path(), &fit, DEFAULT_JPEG_QUALITY).expect("write");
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
        write_ptm(&dir.path().join("ptm"), &ptm, DEFAULT_JPEG_QUALITY).expect("ptm");
        write_hsh(&dir.path().join("hsh"), &hsh, DEFAULT_JPEG_QUALITY).expect("hsh");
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
    fn scale_and_bias_span_each_plane_and_the_planes_use_the_full_range() {
        let fit = hsh_fit();
        let web = RelightWeb::from_hsh(&fit, 90).expect("plan");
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
            }
        }
        assert!(web.plane_image(9).is_none());
        // The constant term of red, pixel 0, survives quantisation.
        let b = web.plane_image(0).expect("plane").get_pixel(0, 0).0[0];
        let back = (f32::from(b) / 255.0 - info.bias[0]) * info.scale[0];
        assert!((back - fit.coefficients[0]).abs() <= info.scale[0] / 255.0);
        let json: serde_json::Value =
            serde_json::from_str(&web.with_pixel_size_mm(0.02).info_json()).expect("json");
        assert_eq!(json["pixelSizeInMM"], 0.02);
    }

    #[test]
    fn inconsistent_fits_and_bad_folders_are_errors_not_panics() {
        let mut fit = ptm_fit(PtmFormat::Lrgb);
        assert!(matches!(
            RelightWeb::from_ptm(&fit, 0),
            Err(RelightWebError::Quality(0))
        ));
        fit.rgb.pop();
        let e = RelightWeb::from_ptm(&fit, 95).expect_err("short colours");
        assert!(e.to_string().contains("colours"), "{e}");
        let empty = HshFit {
            width: 0,
            height: 3,
            coefficients: Vec::new(),
        };
        assert!(matches!(
            RelightWeb::from_hsh(&empty, 95),
            Err(RelightWebError::Size { .. })
        ));
        let short = HshFit {
            width: 2,
            height: 2,
            coefficients: vec![0.0; 5],
        };
        assert!(RelightWeb::from_hsh(&short, 95).is_err());
        // A NaN coefficient is written, not a panic.
        let nan = HshFit {
            width: 2,
            height: 2,
            coefficients: vec![f32::NAN; 4 * 3 * hsh::TERMS],
        };
        let dir = tempfile::tempdir().expect("tempdir");
        write_hsh(&dir.path().join("nan"), &nan, 95).expect("nan fit");
        let blocker = dir.path().join("file");
        std::fs::write(&blocker, b"x").expect("file");
        let e = write_hsh(&blocker, &nan, 95).expect_err("a file is no folder");
        assert!(
            e.to_string().contains(&blocker.display().to_string()),
            "{e}"
        );
    }
}
