//! Filters of the normal field: mean curvature and its colour map, unsharp
//! masking of the normals, and what rendering in bands of rows needs.

use super::*;

/// Mean curvature (1/pixel) of the surface whose normals these are: half
/// the divergence of the normals' (x, y) components, y up. Positive convex.
#[must_use]
pub fn mean_curvature(normals: &[[f32; 3]], width: usize, height: usize) -> Vec<f32> {
    let at = |x: usize, y: usize| normals[y * width + x];
    (0..width * height)
        .into_par_iter()
        .map(|p| {
            let (x, y) = (p % width, p / width);
            let (x0, x1) = (x.saturating_sub(1), (x + 1).min(width - 1));
            let (y0, y1) = (y.saturating_sub(1), (y + 1).min(height - 1));
            let dx = (at(x1, y)[0] - at(x0, y)[0]) / (x1 - x0).max(1) as f32;
            // Rows run down, y runs up.
            let dy = (at(x, y0)[1] - at(x, y1)[1]) / (y1 - y0).max(1) as f32;
            let h = 0.5 * (dx + dy);
            if h.is_finite() {
                h
            } else {
                0.0
            }
        })
        .collect()
}

/// The mean curvature and the magnitude that reaches the colour map's ends
/// ([`StyleOptions::curvature_scale`], or the 98th percentile of |H|).
#[must_use]
pub fn curvature_map(
    normals: &[[f32; 3]],
    width: usize,
    height: usize,
    options: &StyleOptions,
) -> (Vec<f32>, f32) {
    let h = mean_curvature(normals, width, height);
    let scale = if options.curvature_scale > 0.0 {
        options.curvature_scale
    } else {
        let mut mags: Vec<f32> = h.iter().map(|v| v.abs()).filter(|v| *v > 0.0).collect();
        mags.sort_by(f32::total_cmp);
        mags.get(mags.len() * 98 / 100)
            .copied()
            .unwrap_or(1.0)
            .max(1e-6)
    };
    (h, scale)
}

/// The normals as the style shades them: unsharp-masked when it asks.
pub(super) fn sharpened<'a>(
    normals: &'a [[f32; 3]],
    width: usize,
    height: usize,
    style: &Style,
    options: &StyleOptions,
) -> Cow<'a, [[f32; 3]]> {
    if style.unsharp && options.unsharp_radius > 0 {
        let blurred = box_blur_normals(normals, width, height, options.unsharp_radius);
        let k = options.unsharp_amount;
        Cow::Owned(
            normals
                .par_iter()
                .zip(&blurred)
                .map(|(n, b)| {
                    normalize([
                        n[0] + k * (n[0] - b[0]),
                        n[1] + k * (n[1] - b[1]),
                        n[2] + k * (n[2] - b[2]),
                    ])
                    .unwrap_or(*n)
                })
                .collect::<Vec<_>>(),
        )
    } else {
        Cow::Borrowed(normals)
    }
}

/// How to render a view in bands of rows and get the whole view's pixels:
/// the options with every whole-image statistic fixed (the curvature
/// colour scale), and the rows of neighbours a band needs on each side.
#[must_use]
pub fn band_options(
    normals: &[[f32; 3]],
    width: usize,
    height: usize,
    style: &Style,
    options: &StyleOptions,
) -> (StyleOptions, usize) {
    let mut fixed = *options;
    if style.curvature && !(options.curvature_scale > 0.0) {
        let n = sharpened(normals, width, height, style, options);
        fixed.curvature_scale = curvature_map(&n, width, height, options).1;
    }
    // Curvature reads one neighbour; the unsharp mask its box radius.
    let halo = 1 + if style.unsharp {
        options.unsharp_radius
    } else {
        0
    };
    (fixed, halo)
}

/// Diverging colour map: -1 blue, 0 white, +1 red.
#[must_use]
pub fn diverging(t: f32) -> [f32; 3] {
    let t = t.clamp(-1.0, 1.0);
    if t >= 0.0 {
        [1.0, 1.0 - 0.85 * t, 1.0 - 0.85 * t]
    } else {
        [1.0 + 0.85 * t, 1.0 + 0.55 * t, 1.0]
    }
}

pub(super) fn box_blur_normals(
    normals: &[[f32; 3]],
    width: usize,
    height: usize,
    r: usize,
) -> Vec<[f32; 3]> {
    let r = r as isize;
    (0..width * height)
        .into_par_iter()
        .map(|p| {
            let (x, y) = ((p % width) as isize, (p / width) as isize);
            let mut acc = [0.0f32; 3];
            let mut k = 0.0f32;
            for yy in (y - r).max(0)..=(y + r).min(height as isize - 1) {
                for xx in (x - r).max(0)..=(x + r).min(width as isize - 1) {
                    let n = normals[yy as usize * width + xx as usize];
                    if n[0].is_finite() {
                        acc = [acc[0] + n[0], acc[1] + n[1], acc[2] + n[2]];
                        k += 1.0;
                    }
                }
            }
            if k > 0.0 {
                acc.map(|c| c / k)
            } else {
                normals[p]
            }
        })
        .collect()
}
