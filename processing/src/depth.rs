//! Normal integration: a height map from a normal map (orthographic camera).
//!
//! Both solvers find the least-squares height whose differences between
//! 4-neighbours match the slopes the normals give, p = -nx/nz along +x and
//! q = -ny/nz along +y (up), averaged over the two pixels of each edge:
//!
//! - [`integrate_poisson`]: the whole rectangle, Neumann boundary, solved
//!   exactly by the discrete cosine transform (the DCT diagonalises the
//!   grid's Laplacian): fast, but it integrates across every edge, so a
//!   tablet's cliff onto the background bends the tablet.
//! - [`integrate_masked`]: only the edges inside a mask (the tablet's own
//!   outline, any shape, any holes), by preconditioned conjugate gradients
//!   started from the Poisson solution.
//!
//! Heights are in pixels along +z (toward the camera); multiply by the
//! pixel size for millimetres. Pixels outside the mask, or with undefined
//! normals, are NaN in the masked result.

use rayon::prelude::*;
use rustdct::DctPlanner;

/// Steepest slope used: normals within ~5° of the image plane are clamped.
const MAX_SLOPE: f64 = 12.0;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DepthError {
    #[error("the normal map has {found} pixels, the image {expected}")]
    SizeMismatch { found: usize, expected: usize },
    #[error("no pixel of the mask has a defined normal")]
    EmptyMask,
}

/// Slopes (p along +x, q along +y up) of each pixel; `None` where undefined.
fn slopes(normals: &[[f32; 3]]) -> Vec<Option<(f64, f64)>> {
    normals
        .par_iter()
        .map(|n| {
            let (x, y, z) = (f64::from(n[0]), f64::from(n[1]), f64::from(n[2]));
            if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                return None;
            }
            let z = z.max(1e-3);
            Some((
                (-x / z).clamp(-MAX_SLOPE, MAX_SLOPE),
                (-y / z).clamp(-MAX_SLOPE, MAX_SLOPE),
            ))
        })
        .collect()
}

/// Target height differences along the edges: `right[p]` is z(p+1) - z(p)
/// (columns), `down[p]` is z(p + w) - z(p) (rows run down, y up).
fn edge_targets(s: &[Option<(f64, f64)>], w: usize, h: usize) -> (Vec<f64>, Vec<f64>) {
    let g = |p: usize| s[p].unwrap_or((0.0, 0.0));
    let right = (0..w * h)
        .into_par_iter()
        .map(|p| {
            if p % w + 1 < w {
                0.5 * (g(p).0 + g(p + 1).0)
            } else {
                0.0
            }
        })
        .collect();
    let down = (0..w * h)
        .into_par_iter()
        .map(|p| {
            if p / w + 1 < h {
                -0.5 * (g(p).1 + g(p + w).1)
            } else {
                0.0
            }
        })
        .collect();
    (right, down)
}

/// 2-D DCT-II (or III with `inverse`) in place, rows then columns.
fn dct2d(data: &mut [f64], w: usize, h: usize, inverse: bool) {
    let mut planner = DctPlanner::<f64>::new();
    let (row_plan, col_plan) = if inverse {
        (planner.plan_dct3(w), planner.plan_dct3(h))
    } else {
        (planner.plan_dct2(w), planner.plan_dct2(h))
    };
    data.par_chunks_mut(w).for_each(|row| {
        if inverse {
            row_plan.process_dct3(row);
        } else {
            row_plan.process_dct2(row);
        }
    });
    let mut t = vec![0.0; w * h];
    t.par_chunks_mut(h).enumerate().for_each(|(x, col)| {
        for (y, v) in col.iter_mut().enumerate() {
            *v = data[y * w + x];
        }
        if inverse {
            col_plan.process_dct3(col);
        } else {
            col_plan.process_dct2(col);
        }
    });
    data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, v) in row.iter_mut().enumerate() {
            *v = t[x * h + y];
        }
    });
}

/// Divergence of the edge targets: the right-hand side `L z = b` of the
/// full grid's Neumann Laplacian (L = degree - adjacency).
fn divergence(
    right: &[f64],
    down: &[f64],
    w: usize,
    h: usize,
    inside: impl Fn(usize) -> bool + Sync,
) -> Vec<f64> {
    (0..w * h)
        .into_par_iter()
        .map(|p| {
            if !inside(p) {
                return 0.0;
            }
            let (x, y) = (p % w, p / w);
            let mut b = 0.0;
            // Each edge (p, q) with target d = z(q) - z(p) contributes -d to p and +d to q.
            if x + 1 < w && inside(p + 1) {
                b -= right[p];
            }
            if x > 0 && inside(p - 1) {
                b += right[p - 1];
            }
            if y + 1 < h && inside(p + w) {
                b -= down[p];
            }
            if y > 0 && inside(p - w) {
                b += down[p - w];
            }
            b
        })
        .collect()
}

fn check(normals: &[[f32; 3]], w: usize, h: usize) -> Result<(), DepthError> {
    if normals.len() != w * h || w == 0 || h == 0 {
        return Err(DepthError::SizeMismatch {
            found: normals.len(),
            expected: w * h,
        });
    }
    Ok(())
}

fn poisson_f64(s: &[Option<(f64, f64)>], w: usize, h: usize) -> Vec<f64> {
    let (right, down) = edge_targets(s, w, h);
    let mut b = divergence(&right, &down, w, h, |_| true);
    dct2d(&mut b, w, h, false);
    let (cw, ch) = (
        std::f64::consts::PI / w as f64,
        std::f64::consts::PI / h as f64,
    );
    b.par_chunks_mut(w).enumerate().for_each(|(l, row)| {
        for (k, v) in row.iter_mut().enumerate() {
            // Eigenvalues of L: 4 - 2 cos(pi k / w) - 2 cos(pi l / h).
            let lambda = 4.0 - 2.0 * (cw * k as f64).cos() - 2.0 * (ch * l as f64).cos();
            *v = if k == 0 && l == 0 { 0.0 } else { *v / lambda };
        }
    });
    dct2d(&mut b, w, h, true);
    // rustdct's DCT-III inverts its DCT-II up to 2/N per dimension.
    let norm = 4.0 / (w as f64 * h as f64);
    b.par_iter_mut().for_each(|v| *v *= norm);
    b
}

/// Heights over the whole rectangle (pixels), mean zero; undefined normals
/// count as flat.
pub fn integrate_poisson(
    normals: &[[f32; 3]],
    width: usize,
    height: usize,
) -> Result<Vec<f32>, DepthError> {
    check(normals, width, height)?;
    let s = slopes(normals);
    Ok(poisson_f64(&s, width, height)
        .iter()
        .map(|&v| v as f32)
        .collect())
}

/// Options of the masked solver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaskedOptions {
    /// Stop when the residual falls below this fraction of the right-hand side.
    pub tolerance: f64,
    pub max_iterations: usize,
}

impl Default for MaskedOptions {
    fn default() -> Self {
        Self {
            tolerance: 1e-4,
            max_iterations: 3000,
        }
    }
}

/// Heights (pixels) inside `mask` (and where normals are defined), NaN
/// elsewhere; each connected region has mean zero.
pub fn integrate_masked(
    normals: &[[f32; 3]],
    mask: &[bool],
    width: usize,
    height: usize,
    options: &MaskedOptions,
) -> Result<Vec<f32>, DepthError> {
    check(normals, width, height)?;
    if mask.len() != width * height {
        return Err(DepthError::SizeMismatch {
            found: mask.len(),
            expected: width * height,
        });
    }
    let (w, h) = (width, height);
    let s = slopes(normals);
    let inside: Vec<bool> = (0..w * h).map(|p| mask[p] && s[p].is_some()).collect();
    if !inside.iter().any(|&b| b) {
        return Err(DepthError::EmptyMask);
    }
    let z = cascade(&s, &inside, w, h, options);
    // Mean zero over each connected region (the system fixes heights up to a constant each).
    let labels = components(&inside, w, h);
    let regions = labels.iter().copied().max().map_or(0, |m| m + 1);
    let mut sums = vec![(0.0f64, 0usize); regions];
    for p in 0..w * h {
        if inside[p] {
            let e = &mut sums[labels[p]];
            e.0 += z[p];
            e.1 += 1;
        }
    }
    Ok((0..w * h)
        .map(|p| {
            if inside[p] {
                let (sum, n) = sums[labels[p]];
                (z[p] - sum / n as f64) as f32
            } else {
                f32::NAN
            }
        })
        .collect())
}

/// Preconditioned (Jacobi) conjugate gradients on the masked Laplacian, from `init`.
fn pcg(
    s: &[Option<(f64, f64)>],
    inside: &[bool],
    w: usize,
    h: usize,
    init: Vec<f64>,
    options: &MaskedOptions,
) -> Vec<f64> {
    let (right, down) = edge_targets(s, w, h);
    let b_full = divergence(&right, &down, w, h, |p| inside[p]);
    // Work on the pixels inside only, with their neighbours precomputed:
    // vectors shrink to the tablet and the operator is a plain gather.
    const NONE: u32 = u32::MAX;
    let pixels: Vec<usize> = (0..w * h).filter(|&p| inside[p]).collect();
    let mut index = vec![NONE; w * h];
    for (i, &p) in pixels.iter().enumerate() {
        index[p] = i as u32;
    }
    let neighbours: Vec<[u32; 4]> = pixels
        .par_iter()
        .map(|&p| {
            let (x, y) = (p % w, p / w);
            [
                if x + 1 < w { index[p + 1] } else { NONE },
                if x > 0 { index[p - 1] } else { NONE },
                if y + 1 < h { index[p + w] } else { NONE },
                if y > 0 { index[p - w] } else { NONE },
            ]
        })
        .collect();
    let degree: Vec<f64> = neighbours
        .par_iter()
        .map(|nb| nb.iter().filter(|&&j| j != NONE).count() as f64)
        .collect();
    let b: Vec<f64> = pixels.par_iter().map(|&p| b_full[p]).collect();
    let apply = |z: &[f64], out: &mut [f64]| {
        out.par_iter_mut().enumerate().for_each(|(i, o)| {
            let mut acc = degree[i] * z[i];
            for &j in &neighbours[i] {
                if j != NONE {
                    acc -= z[j as usize];
                }
            }
            *o = acc;
        });
    };
    let dot = |a: &[f64], c: &[f64]| a.par_iter().zip(c).map(|(x, y)| x * y).sum::<f64>();
    let precond = |r: &[f64], out: &mut [f64]| {
        out.par_iter_mut().enumerate().for_each(|(i, o)| {
            *o = if degree[i] > 0.0 {
                r[i] / degree[i]
            } else {
                0.0
            };
        });
    };
    let n = pixels.len();
    let mut z: Vec<f64> = pixels.par_iter().map(|&p| init[p]).collect();
    let mut az = vec![0.0; n];
    apply(&z, &mut az);
    let mut r: Vec<f64> = b.iter().zip(&az).map(|(b, a)| b - a).collect();
    let mut zr = vec![0.0; n];
    precond(&r, &mut zr);
    let mut d = zr.clone();
    let mut rz = dot(&r, &zr);
    let b_norm = dot(&b, &b).sqrt().max(1e-30);
    let mut ad = vec![0.0; n];
    for _ in 0..options.max_iterations {
        if dot(&r, &r).sqrt() <= options.tolerance * b_norm {
            break;
        }
        apply(&d, &mut ad);
        let dad = dot(&d, &ad);
        if !(dad > 0.0) {
            break;
        }
        let alpha = rz / dad;
        z.par_iter_mut().zip(&d).for_each(|(z, d)| *z += alpha * d);
        r.par_iter_mut().zip(&ad).for_each(|(r, a)| *r -= alpha * a);
        precond(&r, &mut zr);
        let rz_new = dot(&r, &zr);
        let beta = rz_new / rz;
        rz = rz_new;
        d.par_iter_mut()
            .zip(&zr)
            .for_each(|(d, z)| *d = z + beta * *d);
    }
    let mut full = vec![0.0; w * h];
    for (i, &p) in pixels.iter().enumerate() {
        full[p] = z[i];
    }
    full
}

/// Coarse-to-fine ("cascadic") solve: the half-size problem's answer,
/// doubled and spread to the fine grid, starts the fine solve, so the
/// conjugate gradients only refine detail.
fn cascade(
    s: &[Option<(f64, f64)>],
    inside: &[bool],
    w: usize,
    h: usize,
    options: &MaskedOptions,
) -> Vec<f64> {
    let init = if w >= 32 && h >= 32 {
        let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
        let mut cs = vec![None; cw * ch];
        let mut cin = vec![false; cw * ch];
        for cy in 0..ch {
            for cx in 0..cw {
                let mut acc = (0.0, 0.0, 0usize);
                let mut all = true;
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let (x, y) = ((2 * cx + dx).min(w - 1), (2 * cy + dy).min(h - 1));
                    let p = y * w + x;
                    all &= inside[p];
                    if let Some((px, qy)) = s[p] {
                        acc = (acc.0 + px, acc.1 + qy, acc.2 + 1);
                    }
                }
                let c = cy * cw + cx;
                cin[c] = all;
                if acc.2 > 0 {
                    cs[c] = Some((acc.0 / acc.2 as f64, acc.1 / acc.2 as f64));
                }
            }
        }
        let coarse = if cin.iter().any(|&b| b) {
            cascade(&cs, &cin, cw, ch, options)
        } else {
            vec![0.0; cw * ch]
        };
        // Bilinear, from the coarse samples inside the mask (heights double:
        // a coarse pixel is two fine ones).
        (0..w * h)
            .into_par_iter()
            .map(|p| {
                if !inside[p] {
                    return 0.0;
                }
                let fx = ((p % w) as f64 + 0.5) / 2.0 - 0.5;
                let fy = ((p / w) as f64 + 0.5) / 2.0 - 0.5;
                let (x0, y0) = (fx.floor(), fy.floor());
                let (tx, ty) = (fx - x0, fy - y0);
                let (mut acc, mut wsum) = (0.0, 0.0);
                for (dx, dy, wt) in [
                    (0, 0, (1.0 - tx) * (1.0 - ty)),
                    (1, 0, tx * (1.0 - ty)),
                    (0, 1, (1.0 - tx) * ty),
                    (1, 1, tx * ty),
                ] {
                    let (cx, cy) = (x0 as i64 + dx, y0 as i64 + dy);
                    if cx < 0 || cy < 0 || cx >= cw as i64 || cy >= ch as i64 {
                        continue;
                    }
                    let c = cy as usize * cw + cx as usize;
                    if cin[c] && wt > 0.0 {
                        acc += wt * coarse[c];
                        wsum += wt;
                    }
                }
                if wsum > 0.0 {
                    2.0 * acc / wsum
                } else {
                    0.0
                }
            })
            .collect()
    } else {
        let start = poisson_f64(s, w, h);
        (0..w * h)
            .map(|p| if inside[p] { start[p] } else { 0.0 })
            .collect()
    };
    pcg(s, inside, w, h, init, options)
}

/// 4-connected component labels of `inside` (others get 0, unused).
fn components(inside: &[bool], w: usize, h: usize) -> Vec<usize> {
    let mut label = vec![usize::MAX; w * h];
    let mut next = 0;
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !inside[start] || label[start] != usize::MAX {
            continue;
        }
        label[start] = next;
        stack.push(start);
        while let Some(p) = stack.pop() {
            let (x, y) = (p % w, p / w);
            let mut visit = |q: usize| {
                if inside[q] && label[q] == usize::MAX {
                    label[q] = next;
                    stack.push(q);
                }
            };
            if x + 1 < w {
                visit(p + 1);
            }
            if x > 0 {
                visit(p - 1);
            }
            if y + 1 < h {
                visit(p + w);
            }
            if y > 0 {
                visit(p - w);
            }
        }
        next += 1;
    }
    label
        .iter()
        .map(|&l| if l == usize::MAX { 0 } else { l })
        .collect()
}

/// RMSE of `z` against `truth` over `mask` after the best constant offset.
#[must_use]
pub fn rmse_after_offset(z: &[f32], truth: &[f32], mask: &[bool]) -> f64 {
    let pairs: Vec<(f64, f64)> = z
        .iter()
        .zip(truth)
        .zip(mask)
        .filter(|((a, _), &m)| m && a.is_finite())
        .map(|((a, b), _)| (f64::from(*a), f64::from(*b)))
        .collect();
    if pairs.is_empty() {
        return f64::NAN;
    }
    let offset = pairs.iter().map(|(a, b)| b - a).sum::<f64>() / pairs.len() as f64;
    (pairs
        .iter()
        .map(|(a, b)| (a + offset - b).powi(2))
        .sum::<f64>()
        / pairs.len() as f64)
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{normals_from_height, TabletSpec, VirtualTablet};

    fn normals_of(height: &[f32], w: usize, h: usize) -> Vec<[f32; 3]> {
        normals_from_height(height, w, h)
            .iter()
            .map(|n| n.to_array())
            .collect()
    }

    #[test]
    fn a_smooth_bump_is_recovered_by_both_solvers() {
        let (w, h) = (48usize, 36usize);
        let truth: Vec<f32> = (0..w * h)
            .map(|p| {
                let (x, y) = ((p % w) as f32 - 24.0, (p / w) as f32 - 18.0);
                6.0 * (-(x * x + y * y) / 120.0).exp()
            })
            .collect();
        let n = normals_of(&truth, w, h);
        let all = vec![true; w * h];
        let z = integrate_poisson(&n, w, h).expect("poisson");
        let e = rmse_after_offset(&z, &truth, &all);
        assert!(e < 0.01 * 6.0, "poisson {e}");
        let z = integrate_masked(&n, &all, w, h, &MaskedOptions::default()).expect("masked");
        let e2 = rmse_after_offset(&z, &truth, &all);
        assert!(e2 < 0.01 * 6.0, "masked {e2}");
        // A plane tilted up to the right and to the top: z grows with x and with y (up).
        let plane: Vec<f32> = (0..w * h)
            .map(|p| 0.5 * (p % w) as f32 - 0.25 * (p / w) as f32)
            .collect();
        let zp = integrate_poisson(&normals_of(&plane, w, h), w, h).expect("plane");
        assert!(zp[w - 1] > zp[0], "rises to the right");
        assert!(zp[0] > zp[(h - 1) * w], "rises toward the top row");
    }

    #[test]
    fn the_masked_solver_beats_the_rectangle_where_the_tablet_meets_the_card() {
        // The virtual tablet, 12 px thick on its card (a cliff at its outline),
        // on a dark cloth whose normals are unreliable noise.
        let t = VirtualTablet::generate(&TabletSpec {
            width: 160,
            height: 120,
            seed: 3,
            lines: 3,
        });
        let (w, h) = (t.width, t.height);
        let inside = &t.tablet_mask;
        let truth: Vec<f32> = t
            .height_px
            .iter()
            .zip(inside)
            .map(|(z, &m)| z + if m { 12.0 } else { 0.0 })
            .collect();
        let mut n = normals_of(&truth, w, h);
        for (p, v) in n.iter_mut().enumerate() {
            if !inside[p] {
                let a = (p as f32 * 12.9898).sin() * 43758.547;
                let b = (p as f32 * 78.233).sin() * 12345.678;
                let (tx, ty) = (0.5 * (a - a.floor() - 0.5), 0.5 * (b - b.floor() - 0.5));
                let l = (tx * tx + ty * ty + 1.0).sqrt();
                *v = [tx / l, ty / l, 1.0 / l];
            }
        }
        // The tablet's top surface alone: where it meets the card the normals are the cliff's.
        let top: Vec<bool> = (0..w * h)
            .map(|p| {
                let (x, y) = (p % w, p / w);
                inside[p]
                    && x > 0
                    && y > 0
                    && x + 1 < w
                    && y + 1 < h
                    && inside[p - 1]
                    && inside[p + 1]
                    && inside[p - w]
                    && inside[p + w]
            })
            .collect();
        let range = {
            let v: Vec<f32> = truth
                .iter()
                .zip(&top)
                .filter(|(_, &m)| m)
                .map(|(v, _)| *v)
                .collect();
            v.iter().copied().fold(f32::MIN, f32::max) - v.iter().copied().fold(f32::MAX, f32::min)
        };
        let rect = integrate_poisson(&n, w, h).expect("poisson");
        let masked = integrate_masked(&n, &top, w, h, &MaskedOptions::default()).expect("masked");
        let (er, em) = (
            rmse_after_offset(&rect, &truth, &top),
            rmse_after_offset(&masked, &truth, &top),
        );
        println!(
            "tablet height range {range:.2} px: rectangle RMSE {er:.3} px ({:.2} %), masked {em:.3} px ({:.2} %)",
            100.0 * er / f64::from(range),
            100.0 * em / f64::from(range)
        );
        assert!(em < 0.01 * f64::from(range), "masked {em} of {range}");
        assert!(em < 0.5 * er, "masked {em} vs rectangle {er}");
        assert!(
            masked.iter().zip(&top).all(|(z, &m)| z.is_nan() != m),
            "NaN outside the mask only"
        );
    }

    #[test]
    fn sizes_are_checked_and_an_empty_mask_refused() {
        assert!(integrate_poisson(&[[0.0, 0.0, 1.0]; 5], 2, 3).is_err());
        assert_eq!(
            integrate_masked(
                &[[0.0, 0.0, 1.0]; 6],
                &[false; 6],
                2,
                3,
                &MaskedOptions::default()
            ),
            Err(DepthError::EmptyMask)
        );
    }
}
