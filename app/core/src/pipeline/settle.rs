//! Near lights: the reduced passes that settle the surface's heights before
//! the one full-resolution pass.

use super::*;

/// What the report says of heights brought by the caller.
pub(super) const HEIGHTS_GIVEN: &str =
    "integrated from the online solve's normals during the capture";

/// Under near lights, what the reduced passes found: the heights for the
/// full-resolution pass, the model so far, and the last reduced normals.
pub(super) struct Settled {
    pub(super) heights_mm: Vec<f32>,
    pub(super) model: LightModel,
    /// The grid's normals of the last reduced pass (empty: no reduced pass).
    pub(super) normals: Vec<[f32; 3]>,
    pub(super) grid: near::Grid,
}

impl Settled {
    /// Heights the caller brought ([`HeadStart::heights_mm`]): no reduced pass.
    pub(super) fn given(heights_mm: Vec<f32>, geometry: &NearGeometry, from: &str) -> Self {
        Self {
            heights_mm,
            model: LightModel {
                model: "near".to_owned(),
                source: Some(from.to_owned()),
                image_width_mm: Some(geometry.image_width_mm),
                passes: 0,
                reduced_passes: 0,
                reduced_stride: 0,
                normal_change_deg: Vec::new(),
                heights_from: Some(HEIGHTS_GIVEN.to_owned()),
            },
            normals: Vec::new(),
            grid: near::Grid::new(1, 1),
        }
    }

    /// The model once the full-resolution pass has solved `result`: one
    /// pass more, and how far it moved the grid's normals.
    pub(super) fn finish(mut self, result: &PsResult) -> LightModel {
        self.model.passes += 1;
        if !self.normals.is_empty() {
            let on_grid = self.grid.sample(&result.normals, [f32::NAN; 3]);
            let change = near::mean_change_deg(&self.normals, &on_grid);
            self.model.normal_change_deg.push(change);
        }
        self.model
    }
}

/// Under near lights: reduced passes (the pixels of a [`near::Grid`],
/// copied out of the stack in one read) on the object plane, then at the
/// heights each integrates, until a pass moves the normals by less than
/// [`NEAR_SETTLED_DEG`] or [`NEAR_MAX_PASSES`] are done; the heights of
/// the last one, upsampled.
pub(super) fn settle_near(
    pass: &solve::Pass<'_>,
    geometry: &NearGeometry,
    from: &str,
    progress: &Progress<'_>,
) -> Result<Settled, Error> {
    use wedgelight_processing::ps;
    const STAGE: &str = "near-light heights";
    let info = pass.source.info();
    let grid = near::Grid::for_stack(info.width, info.height, pass.source.stack_bytes());
    progress.start(STAGE, NEAR_MAX_PASSES + 1);
    let stack = near::GridStack::gather(pass.source, grid)?;
    progress.advance(STAGE, 1, NEAR_MAX_PASSES + 1);
    let view = stack.view()?;
    let mask = pass.mask.map(|m| grid.sample(m, false));
    let on_grid = grid.geometry(geometry);
    let mut model = LightModel {
        model: "near".to_owned(),
        source: Some(from.to_owned()),
        image_width_mm: Some(geometry.image_width_mm),
        passes: 0,
        reduced_passes: 0,
        reduced_stride: grid.stride,
        normal_change_deg: Vec::new(),
        heights_from: None,
    };
    let mm = geometry.mm_per_px(info.width);
    let (mut heights, mut last): (Option<Vec<f32>>, Option<Vec<[f32; 3]>>) = (None, None);
    for k in 0..NEAR_MAX_PASSES {
        let input = ps::PsInput {
            stack: view,
            directions: pass.directions,
            calibration: pass.calibration,
            mask: mask.as_deref(),
            near: Some(ps::NearField {
                geometry: &on_grid,
                image_width: view.width(),
                image_height: view.height(),
                row0: 0,
                heights_mm: heights.as_deref(),
            }),
            // The grid's cells are not the filter's photosites: their
            // normals (for the heights alone) from all three colours.
            cfa: None,
        };
        let next = ps::solve(&input, pass.options, &Progress::none())?;
        heights = Some(grid.cell_heights_mm(&next.normals, mm)?);
        model.passes += 1;
        model.reduced_passes += 1;
        progress.advance(STAGE, 1, NEAR_MAX_PASSES + 1);
        let settled = last.as_ref().is_some_and(|prev| {
            let change = near::mean_change_deg(prev, &next.normals);
            model.normal_change_deg.push(change);
            change < NEAR_SETTLED_DEG
        });
        last = Some(next.normals);
        if settled || progress.is_cancelled() {
            progress.advance(STAGE, NEAR_MAX_PASSES - 1 - k, NEAR_MAX_PASSES + 1);
            break;
        }
    }
    Ok(Settled {
        heights_mm: grid.upsample(&heights.unwrap_or_default()),
        model,
        normals: last.unwrap_or_default(),
        grid,
    })
}
