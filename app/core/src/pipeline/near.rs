//! The near-light model: where its geometry comes from (`--dome-geometry`
//! or the capture manifest's record, each checked against the lights), the
//! surface's heights from the normals, and how far a pass moved them.

use std::path::Path;

use wedgelight_processing::bands::Source;
use wedgelight_processing::calibration::{CalibrationMethod, LightCalibration};
use wedgelight_processing::capture::Manifest;
use wedgelight_processing::dome::{DomeError, DomeFile, DomeGeometry, NearGeometry};
use wedgelight_processing::stack::{Samples, StackView, TILE_PIXELS};
use wedgelight_processing::transfer::CodeTable;
use wedgelight_processing::Vec3;

use super::input::CaptureInput;
use crate::Error;

/// The near-light geometry and where it came from, with notes for the
/// report's warnings.
pub(crate) struct LightModel {
    pub(crate) near: Option<(NearGeometry, String)>,
    pub(crate) notes: Vec<String>,
}

/// The light model: near point sources from `--dome-geometry` or the
/// capture's record, else distant lights. `lights` are the light file's
/// directions (`light_file` names it): a dome file must list the same LEDs
/// in the same order, and one that does not is refused.
pub(crate) fn light_model(
    dome_file: Option<&Path>,
    lights: &[Vec3],
    light_file: &Path,
    capture: Option<&CaptureInput>,
) -> Result<LightModel, Error> {
    let Some(path) = dome_file else {
        return Ok(LightModel {
            near: capture.and_then(|c| {
                c.geometry
                    .clone()
                    .map(|g| (g, "the capture manifest's dome geometry".to_owned()))
            }),
            notes: Vec::new(),
        });
    };
    let dome = DomeFile::read(path)?;
    // A capture's dome file lists every LED of the dome; use those captured.
    dome.check_count(path, capture.map_or(lights.len(), |c| c.dome_leds))?;
    let dome = match capture {
        Some(c) => dome.subset(&c.leds).ok_or_else(|| {
            Error::new(format!(
                "dome file {} has fewer LEDs than the capture uses",
                path.display()
            ))
        })?,
        None => dome,
    };
    if let Some(mismatch) = dome.check_order(lights) {
        return Err(DomeError::Order {
            path: path.to_path_buf(),
            light_file: light_file.to_path_buf(),
            mismatch,
        }
        .into());
    }
    let mut notes = Vec::new();
    for (key, given) in [
        ("ledAdjust", !dome.led_adjust.is_empty()),
        ("lightsCalibration", !dome.lights_calibration.is_empty()),
    ] {
        if given {
            notes.push(format!(
                "dome file {} gives a per-LED calibration ({key}) that is not applied; calibrate the LEDs with a white sheet or a light-intensities file",
                path.display()
            ));
        }
    }
    Ok(LightModel {
        near: match dome.geometry {
            DomeGeometry::Directional => None,
            DomeGeometry::Near(g) => Some((g, format!("the dome file {}", path.display()))),
        },
        notes,
    })
}

/// A capture manifest's record of its dome's geometry, for the LEDs used
/// (in the light file's order), checked as a `.dome` file is: every LED of
/// the dome placed above the object plane, over a field of positive width,
/// and each in the direction the manifest records for its frame.
pub(crate) fn manifest_geometry(
    manifest: &Manifest,
    dir: &Path,
) -> Result<Option<NearGeometry>, Error> {
    let Some(g) = &manifest.dome.geometry else {
        return Ok(None);
    };
    let path = dir.join(wedgelight_processing::capture::MANIFEST_NAME);
    let refuse = |why: String| {
        Error::new(format!(
            "capture manifest {} records a dome geometry that {why}; remove its dome.geometry to process with distant lights",
            path.display()
        ))
    };
    if let Some(why) = g.problem(manifest.dome.led_count) {
        return Err(refuse(why));
    }
    let leds = manifest.usable_leds();
    let used = g.subset(&leds).ok_or_else(|| {
        refuse(format!(
            "lacks LEDs the capture used (it places {})",
            g.leds_mm.len()
        ))
    })?;
    let lights = manifest.light_file(dir).directions();
    if let Some(m) = used.check_order(&lights) {
        return Err(refuse(format!(
            "places LED {} {:.1} degrees from the direction its frame records (within {:.1} they would pair), {:.1} from LED {}",
            leds.get(m.light).copied().unwrap_or(m.light),
            m.angle_deg,
            m.tolerance_deg,
            m.nearest_deg,
            leds.get(m.nearest_led).copied().unwrap_or(m.nearest_led)
        )));
    }
    Ok(Some(used))
}

/// Heights above the object plane in mm: the normals integrated over the
/// whole image (undefined ones count as flat), then shifted so that the
/// lowest 2 % of the image lies on the plane. A tablet on its support shows
/// the support around it; one that fills the frame is placed a little low.
/// (The passes use [`Grid::heights_mm`]; this full-resolution one is what
/// the tests hold it to.)
#[cfg(test)]
pub(crate) fn surface_heights_mm(
    result: &wedgelight_processing::ps::PsResult,
    mm_per_px: f64,
) -> Result<Vec<f32>, Error> {
    heights_mm(&result.normals, result.width, result.height, mm_per_px)
}

/// [`surface_heights_mm`] of a normal map `width` x `height` whose pixels
/// are `mm_per_px` wide.
fn heights_mm(
    normals: &[[f32; 3]],
    width: usize,
    height: usize,
    mm_per_px: f64,
) -> Result<Vec<f32>, Error> {
    let z =
        wedgelight_processing::depth::integrate_poisson(normals, width, height).map_err(|e| {
            Error::new(format!(
                "the normals cannot be integrated for the near-light model: {e}"
            ))
        })?;
    let mut sorted: Vec<f32> = z.iter().copied().filter(|v| v.is_finite()).collect();
    if sorted.is_empty() {
        return Ok(vec![0.0; z.len()]);
    }
    let k = sorted.len() / 50;
    let (_, floor, _) = sorted.select_nth_unstable_by(k, f32::total_cmp);
    let floor = *floor;
    let mm = mm_per_px as f32;
    Ok(z.iter()
        .map(|&v| {
            if v.is_finite() {
                ((v - floor) * mm).max(0.0)
            } else {
                0.0
            }
        })
        .collect())
}

/// The pixels of the reduced passes under near lights: one in `stride` x
/// `stride`, the centre of each cell (the last row and column clamped to
/// the image). The heights only change the LEDs' directions and distances
/// smoothly, so they are found on this grid and upsampled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub(crate) stride: usize,
    width: usize,
    height: usize,
    cols: usize,
    rows: usize,
}

impl Grid {
    /// The grid of an image: [`REDUCED_STRIDE`], less where the short side
    /// would keep under [`REDUCED_MIN_SIDE`] cells.
    pub fn new(width: usize, height: usize) -> Self {
        Self::for_stack(width, height, 0)
    }

    /// The grid of an image whose stack holds `stack_bytes`: as [`Grid::new`],
    /// with a larger stride where its pixels' samples would pass [`GRID_STACK_BYTES`].
    pub(crate) fn for_stack(width: usize, height: usize, stack_bytes: u64) -> Self {
        let by_bytes = ((stack_bytes as f64 / GRID_STACK_BYTES as f64).sqrt().ceil()) as usize;
        let stride = by_bytes
            .max(REDUCED_STRIDE)
            .min((width.min(height) / REDUCED_MIN_SIDE).max(1));
        Self {
            stride,
            width,
            height,
            cols: width.div_ceil(stride),
            rows: height.div_ceil(stride),
        }
    }

    fn at(&self, i: usize, side: usize) -> usize {
        (i * self.stride + self.stride / 2).min(side.saturating_sub(1))
    }

    fn xs(&self) -> Vec<usize> {
        (0..self.cols).map(|i| self.at(i, self.width)).collect()
    }

    fn ys(&self) -> Vec<usize> {
        (0..self.rows).map(|k| self.at(k, self.height)).collect()
    }

    /// The grid's cells of a whole-image map, row-major.
    pub(crate) fn sample<T: Copy>(&self, map: &[T], outside: T) -> Vec<T> {
        let xs = self.xs();
        self.ys()
            .iter()
            .flat_map(|&y| xs.iter().map(move |&x| y * self.width + x))
            .map(|p| map.get(p).copied().unwrap_or(outside))
            .collect()
    }

    /// The near geometry seen on the grid: the same LEDs over the same
    /// field, in cells `stride` pixels wide (each cell's point is its
    /// centre to within half a pixel).
    pub(crate) fn geometry(&self, g: &NearGeometry) -> NearGeometry {
        NearGeometry {
            leds_mm: g.leds_mm.clone(),
            image_width_mm: g.mm_per_px(self.width) * (self.stride * self.cols) as f64,
        }
    }

    /// The heights in mm of a whole-image normal map, found on the grid:
    /// its cells' normals integrated, upsampled to the image.
    pub fn heights_mm(&self, normals: &[[f32; 3]], mm_per_px: f64) -> Result<Vec<f32>, Error> {
        let cells = self.sample(normals, [f32::NAN; 3]);
        Ok(self.upsample(&self.cell_heights_mm(&cells, mm_per_px)?))
    }

    /// Heights in mm of the grid's normals (as `surface_heights_mm`, on
    /// cells `stride` pixels of `mm_per_px` wide).
    pub(crate) fn cell_heights_mm(
        &self,
        normals: &[[f32; 3]],
        mm_per_px: f64,
    ) -> Result<Vec<f32>, Error> {
        heights_mm(
            normals,
            self.cols,
            self.rows,
            mm_per_px * self.stride as f64,
        )
    }

    /// The grid's heights bilinearly upsampled to the whole image.
    pub(crate) fn upsample(&self, z: &[f32]) -> Vec<f32> {
        let (xs, ys) = (self.xs(), self.ys());
        // Per column and row: the two grid cells around it and the weight of the second.
        let spans = |at: &[usize], side: usize| -> Vec<(usize, usize, f32)> {
            let mut i = 0;
            (0..side)
                .map(|x| {
                    while i + 1 < at.len() && at[i + 1] <= x {
                        i += 1;
                    }
                    let j = (i + 1).min(at.len() - 1);
                    let t = if at[j] > at[i] {
                        ((x as f32 - at[i] as f32) / (at[j] - at[i]) as f32).clamp(0.0, 1.0)
                    } else {
                        0.0
                    };
                    (i, j, t)
                })
                .collect()
        };
        let (cx, cy) = (spans(&xs, self.width), spans(&ys, self.height));
        let mut out = Vec::with_capacity(self.width * self.height);
        for &(k0, k1, ty) in &cy {
            let (r0, r1) = (
                &z[k0 * self.cols..][..self.cols],
                &z[k1 * self.cols..][..self.cols],
            );
            out.extend(cx.iter().map(|&(i0, i1, tx)| {
                let top = r0[i0] + (r0[i1] - r0[i0]) * tx;
                let bottom = r1[i0] + (r1[i1] - r1[i0]) * tx;
                top + (bottom - top) * ty
            }));
        }
        out
    }
}

/// One pixel in this many along each side takes part in a reduced pass (a
/// sixteenth of the pixels), at least.
pub(crate) const REDUCED_STRIDE: usize = 4;
/// The least cells along the grid's short side.
const REDUCED_MIN_SIDE: usize = 32;
/// The most bytes of samples the grid's stack holds (a 256-frame 24 MP
/// 16-bit RGB stack takes 1 pixel in 12 x 12).
const GRID_STACK_BYTES: u64 = 256 << 20;

/// The samples of a grid's pixels, copied out of every band of a stack in
/// one read: the reduced passes solve this small stack in memory.
pub(crate) struct GridStack {
    grid: Grid,
    samples: GridSamples,
    channels: usize,
    count: usize,
    saturation_level: f32,
    table: Option<CodeTable>,
}

enum GridSamples {
    U8(Vec<u8>),
    U16(Vec<u16>),
    F32(Vec<f32>),
}

impl GridStack {
    pub(crate) fn gather(source: &Source, grid: Grid) -> Result<Self, Error> {
        let (channels, count) = (source.info().channels, source.len());
        let per = channels * count;
        let len = (grid.cols * grid.rows).div_ceil(TILE_PIXELS) * TILE_PIXELS * per;
        let (xs, ys) = (grid.xs(), grid.ys());
        let mut out: Option<Self> = None;
        // Only the grid's rows are read from a band store.
        source.for_each_band_rows(&ys, |held, band| -> Result<(), Error> {
            let view = band.view();
            let st = out.get_or_insert_with(|| Self {
                grid,
                samples: match view.samples() {
                    Samples::U8(_) => GridSamples::U8(vec![0; len]),
                    Samples::U16(_) => GridSamples::U16(vec![0; len]),
                    Samples::F32(_) => GridSamples::F32(vec![0.0; len]),
                },
                channels,
                count,
                saturation_level: view.saturation_level(),
                table: view.table().cloned(),
            });
            for (k, &y) in ys.iter().enumerate() {
                // Where the band holds image row `y`, if it does.
                let Ok(r) = held.binary_search(&y) else {
                    continue;
                };
                for (i, &x) in xs.iter().enumerate() {
                    let src = (r * grid.width + x) * per..;
                    let dst = (k * grid.cols + i) * per..;
                    match (view.samples(), &mut st.samples) {
                        (Samples::U8(s), GridSamples::U8(d)) => {
                            d[dst][..per].copy_from_slice(&s[src][..per]);
                        }
                        (Samples::U16(s), GridSamples::U16(d)) => {
                            d[dst][..per].copy_from_slice(&s[src][..per]);
                        }
                        (Samples::F32(s), GridSamples::F32(d)) => {
                            d[dst][..per].copy_from_slice(&s[src][..per]);
                        }
                        _ => return Err(Error::new("the bands of the stack differ in depth")),
                    }
                }
            }
            Ok(())
        })?;
        out.ok_or_else(|| Error::new("the stack has no bands"))
    }

    pub(crate) fn view(&self) -> Result<StackView<'_>, Error> {
        let g = &self.grid;
        let samples = match &self.samples {
            GridSamples::U8(v) => Samples::U8(v),
            GridSamples::U16(v) => Samples::U16(v),
            GridSamples::F32(v) => Samples::F32(v),
        };
        let view = StackView::new(
            g.cols,
            g.rows,
            self.channels,
            self.count,
            samples,
            self.saturation_level,
        );
        let view = match &self.table {
            Some(t) => view.and_then(|v| v.with_table(t)),
            None => view,
        };
        view.ok_or_else(|| Error::new("the reduced stack of the near-light passes does not add up"))
    }
}

/// The light model a calibration allows: a white sheet calibrated for
/// distant lights has the near lights' fall-off in its field already, so
/// the near model would count it twice; one calibrated under near lights
/// brings its geometry along.
pub(crate) fn reconcile(
    near: Option<(NearGeometry, String)>,
    calibration: Option<&LightCalibration>,
    flagged: bool,
    warnings: &mut Vec<String>,
) -> Option<(NearGeometry, String)> {
    let Some(cal) = calibration else {
        return near;
    };
    match (near, cal.near_geometry()) {
        (None, Some(g)) => Some((g, format!("the light calibration {}", cal.source))),
        (Some(n), None)
            if cal.method == CalibrationMethod::WhiteSheet
                && cal.lights.iter().any(|l| l.falloff.is_some()) =>
        {
            if flagged {
                warnings.push(format!(
                    "the light calibration ({}) was made for distant lights, so its fall-off field already holds part of what the near-light model of {} explains; calibrate the white sheet with the same geometry",
                    cal.source, n.1
                ));
                Some(n)
            } else {
                warnings.push(format!(
                    "the light calibration ({}) was made for distant lights: the near-light model of {} is not used",
                    cal.source, n.1
                ));
                None
            }
        }
        (near, _) => near,
    }
}

/// Mean angle in degrees between two normal maps, over pixels defined in both.
pub fn mean_change_deg(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (p, q) in a.iter().zip(b) {
        if p[0].is_nan() || q[0].is_nan() {
            continue;
        }
        let dot = f64::from(p[0] * q[0] + p[1] * q[1] + p[2] * q[2]).clamp(-1.0, 1.0);
        sum += dot.acos().to_degrees();
        n += 1;
    }
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wedgelight_processing::ps::PsResult;

    #[test]
    fn change_is_the_mean_angle_over_defined_pixels() {
        let up = [0.0, 0.0, 1.0];
        let tilted = [0.0, 1.0f32.to_radians().sin(), 1.0f32.to_radians().cos()];
        let nan = [f32::NAN; 3];
        let c = mean_change_deg(&[up, up, nan], &[tilted, up, up]);
        assert!((c - 0.5).abs() < 1e-4, "{c}");
    }

    #[test]
    fn the_grid_samples_cell_centres() {
        let g = Grid::new(160, 121);
        assert_eq!(g.stride, 3);
        let index: Vec<usize> = (0..160 * 121).collect();
        let cells = g.sample(&index, usize::MAX);
        assert_eq!(cells.len(), 54 * 41);
        assert_eq!((cells[0], cells[1], cells[53]), (161, 164, 319));
        assert_eq!(cells.last(), Some(&(121 * 160 - 1)));
        assert_eq!(Grid::for_stack(1600, 1200, 3 << 30).stride, REDUCED_STRIDE);
        // 24 MP x 256 x RGB x 16 bits: the grid's samples stay within bounds.
        assert_eq!(Grid::for_stack(6000, 4000, 36_864_000_000).stride, 12);
    }

    #[test]
    fn grid_heights_of_a_ramp_are_the_full_resolution_ones() {
        // A slope of 0.1 along x: 0.1 px of height a pixel.
        let (w, h) = (203, 150);
        let n = {
            let v = [-0.1f32, 0.0, 1.0];
            let l = (v[0] * v[0] + 1.0).sqrt();
            [v[0] / l, 0.0, 1.0 / l]
        };
        let result = PsResult {
            width: w,
            height: h,
            solver: wedgelight_processing::ps::SolverId::L2,
            normals: vec![n; w * h],
            albedo: vec![[1.0; 3]; w * h],
            inliers: vec![3; w * h],
            residual: vec![0.0; w * h],
            stats: Default::default(),
        };
        let full = surface_heights_mm(&result, 0.5).unwrap();
        let reduced = Grid::new(w, h).heights_mm(&result.normals, 0.5).unwrap();
        // Rising 0.05 mm a pixel: the same slope to a hundredth of a mm.
        // The lowest 2 % (the floor) falls on another column of the grid,
        // which offsets the ramp by at most a cell's rise; the grid's
        // first and last half cells, and what lies below the floor, are flat.
        for y in 0..h {
            let offset = full[y * w + 10] - reduced[y * w + 10];
            assert!(offset.abs() <= 0.05 * 4.0 + 1e-3, "offset {offset}");
            for x in 10..w - 4 {
                let (a, b) = (full[y * w + x], reduced[y * w + x]);
                assert!((a - b - offset).abs() < 0.01, "({x}, {y}): {a} vs {b}");
            }
        }
    }
}
