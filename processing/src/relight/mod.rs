//! The CPU reference renderer: a tablet relit from its normal and albedo
//! maps under up to four lights, in the photorealistic and
//! non-photorealistic styles of the Portable Light Dome's viewer.
//!
//! Output is linear RGB (1 = the brightness of a white Lambertian surface
//! facing a light of intensity 1). Camera: orthographic, looking down -z, so
//! the view direction is +z.
//!
//! Styles (combine with `+`, e.g. `exaggerated:4+curvature`):
//! - `dry`: diffuse, Σ colour·intensity·albedo·max(0, n·l) + ambient·albedo;
//! - `wet`: dry plus Torrance-Sparrow specular (Beckmann facets, Schlick
//!   Fresnel, Cook-Torrance masking), `roughness` and `strength`;
//! - `shaded`: uniform albedo ([`StyleOptions::shaded_albedo`]);
//! - `exaggerated:S`: n* = normalize(nx, ny, nz / S), S >= 1, on shading
//!   with uniform albedo;
//! - `curvature`: mean curvature of the normal field on a diverging map
//!   (blue concave, white flat, red convex); alone, or multiplying shading;
//! - `normals`: (n + 1) / 2;
//! - `specular-enhancement`: RTIViewer's kd·albedo·(n·l) + ks·(n·h)^exponent;
//! - `unsharp`: unsharp masking of the normals before shading.

use std::borrow::Cow;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::maps::MapsRef;

mod filters;
mod presets;
mod shading;

use filters::*;
pub use filters::{band_options, curvature_map, diverging, mean_curvature};
use presets::*;
pub use presets::{builtin_presets, Preset, PRESET_FORMAT};
use shading::*;
pub use shading::{torrance_sparrow, SRGB_TABLE_SIZE};

/// Most lights a setup may hold.
pub const MAX_LIGHTS: usize = 4;

/// One virtual light.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Light {
    /// Toward the light, image frame; normalised on use.
    pub direction: [f32; 3],
    #[serde(default = "white")]
    pub colour: [f32; 3],
    #[serde(default = "one")]
    pub intensity: f32,
}

fn white() -> [f32; 3] {
    [1.0; 3]
}

fn one() -> f32 {
    1.0
}

/// Lights and ambient: what a view is lit by.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LightSetup {
    pub lights: Vec<Light>,
    #[serde(default)]
    pub ambient: [f32; 3],
}

impl Default for LightSetup {
    /// The classic: one white light from the upper left, 45° up.
    fn default() -> Self {
        Self {
            lights: vec![light_at(135.0, 45.0)],
            ambient: [0.0; 3],
        }
    }
}

/// Tunables of the styles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StyleOptions {
    /// Beckmann RMS slope of `wet`.
    pub roughness: f32,
    /// Multiplies the specular term of `wet`.
    pub strength: f32,
    /// The albedo of `shaded` and `exaggerated`.
    pub shaded_albedo: f32,
    /// |mean curvature| (1/pixel) that reaches the ends of the colour map;
    /// 0 = the 98th percentile of the image's own.
    pub curvature_scale: f32,
    pub enhancement_kd: f32,
    pub enhancement_ks: f32,
    pub enhancement_exponent: f32,
    /// Box radius (pixels) of the unsharp mask, and its amount.
    pub unsharp_radius: usize,
    pub unsharp_amount: f32,
}

impl Default for StyleOptions {
    fn default() -> Self {
        Self {
            roughness: 0.3,
            strength: 1.0,
            shaded_albedo: 0.8,
            curvature_scale: 0.0,
            enhancement_kd: 0.4,
            enhancement_ks: 0.7,
            enhancement_exponent: 60.0,
            unsharp_radius: 4,
            unsharp_amount: 2.0,
        }
    }
}

/// A parsed style.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Style {
    pub uniform_albedo: bool,
    /// 1 = none.
    pub exaggeration: f32,
    pub specular: bool,
    pub curvature: bool,
    pub normals: bool,
    pub enhancement: bool,
    pub unsharp: bool,
    /// Whether anything is lit (curvature or normals alone are not).
    pub shading: bool,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RelightError {
    #[error("style {0:?} is not known; the styles are dry, wet, shaded, exaggerated:S, curvature, normals, specular-enhancement, unsharp, and combinations with +")]
    UnknownStyle(String),
    #[error("exaggeration {0:?} is not a number of at least 1 (as in exaggerated:4)")]
    BadExaggeration(String),
    #[error("{0} lights were given; at most {MAX_LIGHTS} are allowed")]
    TooManyLights(usize),
    #[error("light {0} has no direction (a zero or non-finite vector)")]
    BadLight(usize),
    #[error("the normal map has {normals} pixels, the albedo {albedo}, and the image {expected}")]
    SizeMismatch {
        normals: usize,
        albedo: usize,
        expected: usize,
    },
}

impl Style {
    /// Parses `dry`, `wet`, ..., and `+` combinations.
    pub fn parse(name: &str) -> Result<Self, RelightError> {
        let mut s = Self {
            uniform_albedo: false,
            exaggeration: 1.0,
            specular: false,
            curvature: false,
            normals: false,
            enhancement: false,
            unsharp: false,
            shading: false,
        };
        let mut lit = false;
        for part in name.split('+').map(str::trim) {
            let (head, arg) = part
                .split_once(':')
                .map_or((part, None), |(h, a)| (h, Some(a)));
            match (head.to_ascii_lowercase().as_str(), arg) {
                ("dry", None) => lit = true,
                ("wet", None) => {
                    lit = true;
                    s.specular = true;
                }
                ("shaded", None) => {
                    lit = true;
                    s.uniform_albedo = true;
                }
                ("exaggerated", a) => {
                    let text = a.unwrap_or("4");
                    let v: f32 = text
                        .parse()
                        .map_err(|_| RelightError::BadExaggeration(text.into()))?;
                    if !(v >= 1.0) || !v.is_finite() {
                        return Err(RelightError::BadExaggeration(text.into()));
                    }
                    lit = true;
                    s.uniform_albedo = true;
                    s.exaggeration = v;
                }
                ("curvature", None) => s.curvature = true,
                ("normals", None) => s.normals = true,
                ("specular-enhancement", None) => {
                    lit = true;
                    s.enhancement = true;
                }
                ("unsharp", None) => s.unsharp = true,
                _ => return Err(RelightError::UnknownStyle(name.into())),
            }
        }
        // `unsharp` alone sharpens a dry view.
        s.shading = lit || (!s.curvature && !s.normals);
        Ok(s)
    }
}

/// Renders the view into `out` (`width * height`, linear RGB). Undefined
/// pixels (NaN normals) come out black.
pub fn render_into(
    maps: MapsRef<'_>,
    setup: &LightSetup,
    style: &Style,
    options: &StyleOptions,
    out: &mut [[f32; 3]],
) -> Result<(), RelightError> {
    let frame = Frame::new(maps, setup, style, options, out.len())?;
    out.par_chunks_mut(BLOCK * BLOCKS_PER_TASK)
        .enumerate()
        .for_each(|(c, chunk)| {
            for (b, block) in chunk.chunks_mut(BLOCK).enumerate() {
                frame.shade_block((c * BLOCKS_PER_TASK + b) * BLOCK, block);
            }
        });
    Ok(())
}

/// Renders the view straight to 8-bit sRGB RGBA (alpha 255), `4 * width *
/// height` bytes: what a screen texture or a PNG wants, in one pass and
/// without a linear frame in memory. The encoding is a table of
/// [`SRGB_TABLE_SIZE`] entries, within one level of [`crate::maps::srgb8`].
pub fn render_rgba8_into(
    maps: MapsRef<'_>,
    setup: &LightSetup,
    style: &Style,
    options: &StyleOptions,
    out: &mut [u8],
) -> Result<(), RelightError> {
    if !out.len().is_multiple_of(4) {
        return Err(RelightError::SizeMismatch {
            normals: maps.normals.len(),
            albedo: maps.albedo.len(),
            expected: maps.width * maps.height,
        });
    }
    let frame = Frame::new(maps, setup, style, options, out.len() / 4)?;
    let table = srgb_table();
    out.par_chunks_mut(4 * BLOCK * BLOCKS_PER_TASK)
        .enumerate()
        .for_each(|(c, chunk)| {
            let mut linear = [[0f32; 3]; BLOCK];
            for (b, bytes) in chunk.chunks_mut(4 * BLOCK).enumerate() {
                let block = &mut linear[..bytes.len() / 4];
                frame.shade_block((c * BLOCKS_PER_TASK + b) * BLOCK, block);
                for (px, rgb) in bytes.chunks_exact_mut(4).zip(block.iter()) {
                    for k in 0..3 {
                        // `as usize` saturates and maps NaN to 0.
                        let i =
                            (rgb[k].clamp(0.0, 1.0) * (SRGB_TABLE_SIZE - 1) as f32 + 0.5) as usize;
                        px[k] = table[i.min(SRGB_TABLE_SIZE - 1)];
                    }
                    px[3] = 255;
                }
            }
        });
    Ok(())
}

/// Renders the view (see [`render_into`]).
pub fn render(
    maps: MapsRef<'_>,
    setup: &LightSetup,
    style: &Style,
    options: &StyleOptions,
) -> Result<Vec<[f32; 3]>, RelightError> {
    let mut out = vec![[0.0; 3]; maps.width * maps.height];
    render_into(maps, setup, style, options, &mut out)?;
    Ok(out)
}

#[cfg(test)]
mod band_tests {
    use super::*;

    #[test]
    fn every_style_rendered_in_bands_equals_the_whole_view() {
        let (w, h) = (37, 29);
        let normals: Vec<[f32; 3]> = (0..w * h)
            .map(|p| {
                let (x, y) = ((p % w) as f32 - 18.0, (p / w) as f32 - 14.0);
                normalize([0.03 * x + 0.2 * (0.4 * y).sin(), 0.04 * y, 1.0])
                    .unwrap_or([0.0, 0.0, 1.0])
            })
            .collect();
        let albedo: Vec<[f32; 3]> = (0..w * h)
            .map(|p| [0.3 + (p % 7) as f32 * 0.05, 0.5, 0.6])
            .collect();
        let setup = LightSetup {
            lights: vec![Light {
                direction: [0.5, 0.3, 0.8],
                colour: [1.0, 0.9, 0.8],
                intensity: 1.5,
            }],
            ambient: [0.05; 3],
        };
        let options = StyleOptions::default();
        for name in [
            "dry",
            "wet",
            "shaded",
            "exaggerated:4",
            "curvature",
            "exaggerated:3+curvature",
            "normals",
            "specular-enhancement",
            "unsharp",
            "unsharp+curvature",
        ] {
            let style = Style::parse(name).unwrap();
            let whole = render(
                MapsRef::new(&normals, &albedo, w, h),
                &setup,
                &style,
                &options,
            )
            .unwrap();
            let (fixed, halo) = band_options(&normals, w, h, &style, &options);
            for rows in [1, 4, 10] {
                let mut y = 0;
                while y < h {
                    let end = (y + rows).min(h);
                    let (r0, r1) = (y.saturating_sub(halo), (end + halo).min(h));
                    let band = render(
                        MapsRef::new(
                            &normals[r0 * w..r1 * w],
                            &albedo[r0 * w..r1 * w],
                            w,
                            r1 - r0,
                        ),
                        &setup,
                        &style,
                        &fixed,
                    )
                    .unwrap();
                    for yy in y..end {
                        for x in 0..w {
                            let a = whole[yy * w + x];
                            let b = band[(yy - r0) * w + x];
                            for c in 0..3 {
                                assert!(
                                    (a[c] - b[c]).abs() <= 1e-6 * a[c].abs().max(1.0),
                                    "{name}, bands of {rows}: pixel ({x}, {yy}) {a:?} vs {b:?}"
                                );
                            }
                        }
                    }
                    y = end;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_light(d: [f32; 3]) -> LightSetup {
        LightSetup {
            lights: vec![Light {
                direction: d,
                colour: [1.0, 0.5, 0.25],
                intensity: 2.0,
            }],
            ambient: [0.0; 3],
        }
    }

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    const N: [[f32; 3]; 2] = [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]];
    const A: [[f32; 3]; 2] = [[0.5, 0.5, 0.5], [0.2, 0.4, 0.8]];

    #[test]
    fn dry_is_colour_intensity_albedo_cosine_plus_ambient() {
        let mut setup = one_light([0.6, 0.0, 0.8]);
        setup.ambient = [0.1, 0.1, 0.1];
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &setup,
            &Style::parse("dry").expect("style"),
            &StyleOptions::default(),
        )
        .expect("render");
        // pixel 0: n.l = 0.8; pixel 1: n.l = 0.36 + 0.64 = 1.
        assert!(
            close(
                out[0],
                [
                    2.0 * 0.5 * 0.8 + 0.05,
                    1.0 * 0.5 * 0.8 + 0.05,
                    0.5 * 0.5 * 0.8 + 0.05
                ]
            ),
            "{:?}",
            out[0]
        );
        assert!(
            close(
                out[1],
                [2.0 * 0.2 + 0.02, 1.0 * 0.4 + 0.04, 0.5 * 0.8 + 0.08]
            ),
            "{:?}",
            out[1]
        );
    }

    #[test]
    fn light_behind_the_surface_gives_only_ambient() {
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &one_light([-0.6, 0.0, -0.8]),
            &Style::parse("dry").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        assert_eq!(out, vec![[0.0; 3]; 2]);
    }

    #[test]
    fn shaded_uses_uniform_albedo() {
        let setup = LightSetup {
            lights: vec![Light {
                direction: [0.0, 0.0, 1.0],
                colour: [1.0; 3],
                intensity: 1.0,
            }],
            ambient: [0.0; 3],
        };
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &setup,
            &Style::parse("shaded").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        assert!(
            close(out[0], [0.8; 3]) && close(out[1], [0.8 * 0.8; 3]),
            "{out:?}"
        );
    }

    #[test]
    fn exaggeration_divides_nz() {
        let setup = LightSetup {
            lights: vec![Light {
                direction: [1.0, 0.0, 0.0],
                colour: [1.0; 3],
                intensity: 1.0,
            }],
            ambient: [0.0; 3],
        };
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &setup,
            &Style::parse("exaggerated:4").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        // n* = normalize(0.6, 0, 0.2): x = 0.6 / sqrt(0.4) = 0.9487.
        let x = 0.6 / (0.36f32 + 0.04).sqrt();
        assert!(close(out[1], [0.8 * x; 3]), "{:?}", out[1]);
        assert!(close(out[0], [0.0; 3]), "a flat pixel stays flat");
        assert!(Style::parse("exaggerated:0.5").is_err());
    }

    #[test]
    fn the_fast_exponential_matches_the_library_one() {
        // Near 0, where the Beckmann term matters, to 1e-6; further out the
        // rounding of x·log2(e) itself costs a few 1e-6.
        let (mut near, mut far) = (0f32, 0f32);
        for k in 0..=200_000 {
            let x = -90.0 * k as f32 / 200_000.0;
            let (fast, exact) = (exp_nonpositive(x), x.exp());
            if exact > 1e-30 {
                let e = (fast - exact).abs() / exact;
                if x > -10.0 {
                    near = near.max(e);
                } else {
                    far = far.max(e);
                }
            } else {
                assert!(fast < 1e-29, "{x}: {fast}");
            }
        }
        assert!(
            near < 1e-6 && far < 1e-5,
            "worst relative errors {near}, {far}"
        );
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    /// The block kernel against the per-pixel formula written out with
    /// [`torrance_sparrow`], on an image whose size is not a multiple of
    /// the block, with undefined pixels and normals facing away.
    #[test]
    fn the_block_kernel_matches_the_formula_on_every_pixel() {
        let (w, h) = (67, 3);
        let mut normals = Vec::new();
        let mut albedo = Vec::new();
        for p in 0..w * h {
            let t = p as f32 * 0.37;
            let n = [
                0.9 * t.sin(),
                0.9 * (1.3 * t).cos(),
                0.2 + (0.7 * t).cos().abs(),
            ];
            normals.push(match p % 29 {
                5 => [f32::NAN; 3],
                11 => [0.0; 3],
                17 => [0.3, 0.2, -0.5],
                _ => n,
            });
            albedo.push([
                0.2 + 0.5 * (p % 7) as f32 / 7.0,
                0.6,
                0.3 + 0.1 * (p % 3) as f32,
            ]);
        }
        let setup = LightSetup {
            lights: vec![
                Light {
                    direction: [-0.6, 0.5, 0.62],
                    colour: [1.0, 0.9, 0.8],
                    intensity: 0.7,
                },
                Light {
                    direction: [0.6, 0.5, 0.62],
                    colour: [0.8, 0.9, 1.0],
                    intensity: 0.5,
                },
                Light {
                    direction: [0.1, -0.9, 0.2],
                    colour: [1.0, 0.8, 0.7],
                    intensity: 1.5,
                },
                Light {
                    direction: [0.0, 0.0, 1.0],
                    colour: [1.0; 3],
                    intensity: 0.3,
                },
            ],
            ambient: [0.05, 0.04, 0.03],
        };
        let opts = StyleOptions {
            roughness: 0.25,
            strength: 1.7,
            ..StyleOptions::default()
        };
        for name in ["wet", "dry", "exaggerated:3", "shaded+wet"] {
            let style = Style::parse(name).expect("style");
            let out = render(MapsRef::new(&normals, &albedo, w, h), &setup, &style, &opts)
                .expect("render");
            for p in 0..w * h {
                let expected = match normalize(normals[p]) {
                    None => [0.0; 3],
                    Some(n) => {
                        let n = normalize([n[0], n[1], n[2] / style.exaggeration]).expect("n");
                        let a = if style.uniform_albedo {
                            [opts.shaded_albedo; 3]
                        } else {
                            albedo[p]
                        };
                        let mut c = [0.0; 3];
                        for k in 0..3 {
                            c[k] = setup.ambient[k] * a[k];
                        }
                        for l in &setup.lights {
                            let d = normalize(l.direction).expect("l");
                            let nl = dot(n, d).max(0.0);
                            let spec = if style.specular {
                                opts.strength * torrance_sparrow(n, d, opts.roughness)
                            } else {
                                0.0
                            };
                            for k in 0..3 {
                                c[k] += l.colour[k] * l.intensity * (a[k] * nl + spec);
                            }
                        }
                        c
                    }
                };
                for k in 0..3 {
                    let tol = 1e-5 * (1.0 + expected[k].abs());
                    assert!(
                        (out[p][k] - expected[k]).abs() <= tol,
                        "{name}, pixel {p}, channel {k}: {} vs {}",
                        out[p][k],
                        expected[k]
                    );
                }
            }
            // The 8-bit path is the same frame, encoded within one level.
            let mut rgba = vec![0u8; 4 * w * h];
            render_rgba8_into(
                MapsRef::new(&normals, &albedo, w, h),
                &setup,
                &style,
                &opts,
                &mut rgba,
            )
            .expect("rgba");
            for p in 0..w * h {
                for k in 0..3 {
                    let exact = crate::maps::srgb8(out[p][k]);
                    assert!(
                        rgba[4 * p + k].abs_diff(exact) <= 1,
                        "{name}, pixel {p}: {} vs {exact}",
                        rgba[4 * p + k]
                    );
                }
                assert_eq!(rgba[4 * p + 3], 255);
            }
        }
    }

    #[test]
    fn the_8_bit_path_checks_its_buffer() {
        let style = Style::parse("normals").expect("style");
        let mut short = vec![0u8; 7];
        assert!(render_rgba8_into(
            MapsRef::new(&N, &A, 2, 1),
            &LightSetup::default(),
            &style,
            &StyleOptions::default(),
            &mut short
        )
        .is_err());
        let mut rgba = vec![0u8; 8];
        render_rgba8_into(
            MapsRef::new(&N, &A, 2, 1),
            &LightSetup::default(),
            &style,
            &StyleOptions::default(),
            &mut rgba,
        )
        .expect("normals");
        // (n + 1) / 2 of +z is (0.5, 0.5, 1): sRGB 188, 188, 255.
        assert_eq!(&rgba[..4], &[188, 188, 255, 255]);
    }

    #[test]
    fn wet_adds_the_torrance_sparrow_term() {
        let setup = LightSetup {
            lights: vec![Light {
                direction: [0.0, 0.0, 1.0],
                colour: [1.0; 3],
                intensity: 1.0,
            }],
            ambient: [0.0; 3],
        };
        let opts = StyleOptions {
            roughness: 0.3,
            strength: 1.0,
            ..StyleOptions::default()
        };
        let out = render(
            MapsRef::new(&N[..1], &A[..1], 1, 1),
            &setup,
            &Style::parse("wet").expect("s"),
            &opts,
        )
        .expect("r");
        // Mirror geometry: h = n = v = l; D = 1/(pi m^2), G = 1, F = 0.04; / (4 n.v).
        let spec = 0.04 / (std::f32::consts::PI * 0.09) / 4.0;
        assert!(
            close(out[0], [0.5 + spec; 3]),
            "{:?} vs {}",
            out[0],
            0.5 + spec
        );
    }

    #[test]
    fn normals_style_maps_to_half_plus_half() {
        let out = render(
            MapsRef::new(&N, &A, 2, 1),
            &LightSetup::default(),
            &Style::parse("normals").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        assert!(
            close(out[0], [0.5, 0.5, 1.0]) && close(out[1], [0.8, 0.5, 0.9]),
            "{out:?}"
        );
    }

    #[test]
    fn curvature_is_red_on_a_dome_and_blue_in_a_pit() {
        let (w, h) = (21usize, 21usize);
        let sphere = |sign: f32| -> Vec<[f32; 3]> {
            (0..w * h)
                .map(|p| {
                    let (x, y) = ((p % w) as f32 - 10.0, 10.0 - (p / w) as f32);
                    let r = 30.0f32;
                    let z = (r * r - x * x - y * y).sqrt();
                    [sign * x / r, sign * y / r, z / r]
                })
                .collect()
        };
        let albedo = vec![[1.0; 3]; w * h];
        let style = Style::parse("curvature").expect("s");
        let dome = render(
            MapsRef::new(&sphere(1.0), &albedo, w, h),
            &LightSetup::default(),
            &style,
            &StyleOptions {
                curvature_scale: 1.0 / 30.0,
                ..StyleOptions::default()
            },
        )
        .expect("r");
        let pit = render(
            MapsRef::new(&sphere(-1.0), &albedo, w, h),
            &LightSetup::default(),
            &style,
            &StyleOptions {
                curvature_scale: 1.0 / 30.0,
                ..StyleOptions::default()
            },
        )
        .expect("r");
        let c = 10 * w + 10;
        // Mean curvature of a sphere of radius 30 is 1/30: the end of the map.
        assert!(close(dome[c], diverging(1.0)), "{:?}", dome[c]);
        assert!(close(pit[c], diverging(-1.0)), "{:?}", pit[c]);
    }

    #[test]
    fn combinations_multiply() {
        let style = Style::parse("exaggerated:2+curvature").expect("s");
        assert!(style.curvature && style.shading && style.exaggeration == 2.0);
        assert!(Style::parse("dry+glitter").is_err());
        assert!(Style::parse("").is_err());
    }

    #[test]
    fn undefined_pixels_are_black_and_sizes_are_checked() {
        let n = [[f32::NAN; 3]];
        let out = render(
            MapsRef::new(&n, &A[..1], 1, 1),
            &LightSetup::default(),
            &Style::parse("dry").expect("s"),
            &StyleOptions::default(),
        )
        .expect("r");
        assert_eq!(out[0], [0.0; 3]);
        assert!(render(
            MapsRef::new(&N, &A[..1], 2, 1),
            &LightSetup::default(),
            &Style::parse("dry").expect("s"),
            &StyleOptions::default()
        )
        .is_err());
        let five = LightSetup {
            lights: vec![LightSetup::default().lights[0]; 5],
            ambient: [0.0; 3],
        };
        assert_eq!(
            render(
                MapsRef::new(&N, &A, 2, 1),
                &five,
                &Style::parse("dry").expect("s"),
                &StyleOptions::default()
            ),
            Err(RelightError::TooManyLights(5))
        );
    }
}
