//! The depth and mesh stage: normal integration, then a mesh decimated to a vertex budget.

use wedgelight_formats::mesh::Mesh;
use wedgelight_processing::maps;
use wedgelight_processing::ps::PsResult;

use super::report::DepthSummary;
use super::{Options, MESH_VERTEX_BUDGET};
use crate::Error;

pub(crate) struct Surface {
    pub(crate) heights: Vec<f32>,
    pub(crate) mesh: Option<Mesh>,
    pub(crate) summary: DepthSummary,
}

/// The mesh step: the one given, else the smallest that keeps the mesh
/// within [`MESH_VERTEX_BUDGET`] vertices.
#[must_use]
pub fn mesh_step(given: Option<u32>, width: usize, height: usize) -> usize {
    if let Some(s) = given {
        return s.max(1) as usize;
    }
    let mut step = 1;
    while width.div_ceil(step) * height.div_ceil(step) > MESH_VERTEX_BUDGET {
        step += 1;
    }
    step
}

pub(crate) fn run(
    opts: &Options,
    result: &PsResult,
    mask: Option<&[bool]>,
    mm: Option<f64>,
    lp_name: &str,
) -> Result<Option<Surface>, Error> {
    if !opts.process.integrates() {
        return Ok(None);
    }
    let t_depth = std::time::Instant::now();
    let (w, h) = (result.width, result.height);
    let defined = result.defined_mask();
    // `auto` is masked when a mask was given (`DepthSolver::is_masked`).
    let solver = if opts.process.depth_solver.is_masked(mask.is_some()) {
        "masked"
    } else {
        "poisson"
    };
    let mut z = match solver {
        "poisson" => wedgelight_processing::depth::integrate_poisson(&result.normals, w, h),
        _ => {
            let region: Vec<bool> = match mask {
                Some(m) => m.iter().zip(&defined).map(|(a, b)| *a && *b).collect(),
                None => defined.clone(),
            };
            wedgelight_processing::depth::integrate_masked(
                &result.normals,
                &region,
                w,
                h,
                &Default::default(),
            )
        }
    }
    .map_err(|e| {
        Error::new(format!(
            "the normals of {lp_name} cannot be integrated: {e}"
        ))
    })?;
    let scale = mm.unwrap_or(1.0) as f32;
    for (v, &d) in z.iter_mut().zip(&defined) {
        *v = if d { *v * scale } else { f32::NAN };
    }
    let range = z
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold([f32::INFINITY, f32::NEG_INFINITY], |r, v| {
            [r[0].min(v), r[1].max(v)]
        });
    let unit = if mm.is_some() { "mm" } else { "pixels" };
    let step = mesh_step(opts.process.mesh.and_then(|m| m.step), w, h);
    let mesh = opts.process.mesh.is_some().then(|| {
        wedgelight_formats::mesh::from_depth(
            &z,
            result.maps(),
            &wedgelight_formats::mesh::MeshOptions {
                step,
                units_per_pixel: scale,
                albedo_scale: maps::albedo_display_scale(&result.albedo),
                unit,
            },
        )
    });
    let summary = DepthSummary {
        solver: solver.to_owned(),
        unit: unit.into(),
        mm_per_pixel: mm,
        integrate_s: t_depth.elapsed().as_secs_f64(),
        range,
        mesh_vertices: mesh.as_ref().map(|m| m.positions.len()),
        mesh_triangles: mesh.as_ref().map(|m| m.triangles.len()),
        mesh_step: mesh.as_ref().map(|_| step),
    };
    Ok(Some(Surface {
        heights: z,
        mesh,
        summary,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meshes_are_decimated_to_the_vertex_budget_unless_a_step_is_given() {
        assert_eq!(mesh_step(None, 1600, 1200), 1);
        let step = mesh_step(None, 6000, 4000);
        assert!(6000usize.div_ceil(step) * 4000usize.div_ceil(step) <= MESH_VERTEX_BUDGET);
        assert!(6000usize.div_ceil(step - 1) * 4000usize.div_ceil(step - 1) > MESH_VERTEX_BUDGET);
        assert_eq!(
            mesh_step(Some(1), 6000, 4000),
            1,
            "an explicit step is kept"
        );
    }
}
