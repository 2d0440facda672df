//! A light's fall-off field across the image: the quadratic
//! `c0 + c1 u + c2 v + c3 u² + c4 uv + c5 v²` in normalised image
//! coordinates (u right, v up, both in [-1, 1] across the image).
//!
//! The calibration fits it to a white sheet and the solver divides by it;
//! it lives here so that neither has to reach into the other.

use std::ops::Range;

use nalgebra::{DMatrix, DVector};

/// The coefficients `c0 .. c5` of a fall-off polynomial.
pub type Coefficients = [f32; 6];

/// Normalised image coordinates of pixel `p` for the fall-off polynomial:
/// u right, v up, both in [-1, 1] across the image.
#[must_use]
#[inline(always)]
pub fn coords(p: usize, width: usize, height: usize) -> (f32, f32) {
    let (x, y) = (p % width, p / width);
    let u = (x as f32 + 0.5) / width as f32 * 2.0 - 1.0;
    let v = 1.0 - (y as f32 + 0.5) / height as f32 * 2.0;
    (u, v)
}

/// Evaluates a fall-off polynomial `c0 + c1 u + c2 v + c3 u^2 + c4 uv + c5 v^2`.
#[must_use]
pub fn eval(c: &[f32], u: f32, v: f32) -> f32 {
    c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v
}

/// Least-squares quadratic in (u, v) through the kept blocks, each
/// `(u, v, mean rgb)`; `value` picks what is fitted from the mean. `None`
/// with fewer than six blocks or a non-finite fit.
#[must_use]
pub fn fit(
    blocks: &[(f32, f32, [f64; 3])],
    keep: &[bool],
    value: impl Fn(&[f64; 3]) -> f64,
) -> Option<Coefficients> {
    let rows: Vec<_> = blocks
        .iter()
        .zip(keep)
        .filter(|(_, k)| **k)
        .map(|(b, _)| b)
        .collect();
    if rows.len() < 6 {
        return None;
    }
    let a = DMatrix::from_fn(rows.len(), 6, |r, c| {
        let (u, v) = (f64::from(rows[r].0), f64::from(rows[r].1));
        [1.0, u, v, u * u, u * v, v * v][c]
    });
    let b = DVector::from_iterator(rows.len(), rows.iter().map(|r| value(&r.2)));
    let x = a.svd(true, true).solve(&b, 1e-12).ok()?;
    let out = [x[0], x[1], x[2], x[3], x[4], x[5]].map(|v| v as f32);
    out.iter().all(|v| v.is_finite()).then_some(out)
}

/// The polynomial re-expressed for rows `rows` of an image `height` rows
/// tall, processed as an image of their own (a band): it takes the same
/// values there, to float rounding.
#[must_use]
pub fn for_rows(c: &Coefficients, rows: Range<usize>, height: usize) -> Coefficients {
    // Whole-image v = a * band v + b (both run 1 at the top edge to -1 at the bottom).
    let h = height.max(1) as f64;
    let hb = rows.len() as f64;
    let a = hb / h;
    let b = 1.0 - (2.0 * rows.start as f64 + hb) / h;
    let [c0, c1, c2, c3, c4, c5] = c.map(f64::from);
    [
        c0 + c2 * b + c5 * b * b,
        c1 + c4 * b,
        c2 * a + 2.0 * c5 * a * b,
        c3,
        c4 * a,
        c5 * a * a,
    ]
    .map(|x| x as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_band_takes_the_whole_images_values() {
        let c = [1.0, 0.1, -0.2, 0.05, 0.03, -0.07];
        let (width, height) = (5, 40);
        let rows = 13..29;
        let band = for_rows(&c, rows.clone(), height);
        for k in 0..rows.len() {
            for x in 0..width {
                let (u, v) = coords((rows.start + k) * width + x, width, height);
                let (ub, vb) = coords(k * width + x, width, rows.len());
                assert!((u - ub).abs() < 1e-6);
                let (whole, there) = (eval(&c, u, v), eval(&band, ub, vb));
                assert!((whole - there).abs() < 1e-5, "row {k}: {whole} vs {there}");
            }
        }
    }

    #[test]
    fn a_fit_recovers_a_quadratic_and_refuses_too_few_blocks() {
        let c = [0.9, 0.05, -0.1, -0.02, 0.01, -0.04];
        let blocks: Vec<(f32, f32, [f64; 3])> = (0..25)
            .map(|i| {
                let (u, v) = ((i % 5) as f32 / 2.0 - 1.0, (i / 5) as f32 / 2.0 - 1.0);
                (u, v, [f64::from(eval(&c, u, v)); 3])
            })
            .collect();
        let fitted = fit(&blocks, &[true; 25], |m| m[0]).expect("fit");
        for (a, b) in fitted.iter().zip(c) {
            assert!((a - b).abs() < 1e-5, "{fitted:?} vs {c:?}");
        }
        let five: Vec<bool> = (0..25).map(|i| i < 5).collect();
        assert!(
            fit(&blocks, &five, |m| m[0]).is_none(),
            "five blocks fix no quadratic"
        );
    }
}
