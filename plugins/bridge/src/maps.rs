//! Per-pixel maps across the boundary: the host keeps `[f32; 3]` per pixel
//! (normals, albedo, colour), a call carries them as flat `f32` runs of
//! `3 * pixels`. Both views share memory: nothing is copied.

use wedgelight_plugin_api::{FilterRequest, SolveBuffers};
use wedgelight_processing::ps::PsOutputs;

/// Host side: the maps a solver writes, allocated by the host as undefined
/// (NaN, no inliers) so that a pixel the plugin skips stays undefined.
#[derive(Debug, Clone, PartialEq)]
pub struct SolveMaps {
    pub normals: Vec<[f32; 3]>,
    pub albedo: Vec<[f32; 3]>,
    pub inliers: Vec<u16>,
    pub residual: Vec<f32>,
}

impl SolveMaps {
    /// Maps for `pixels` pixels, every one undefined.
    #[must_use]
    pub fn new(pixels: usize) -> Self {
        Self {
            normals: vec![[f32::NAN; 3]; pixels],
            albedo: vec![[f32::NAN; 3]; pixels],
            inliers: vec![0; pixels],
            residual: vec![f32::NAN; pixels],
        }
    }

    /// The buffers a solver call writes into: these maps, flat.
    pub fn buffers(&mut self) -> SolveBuffers<'_> {
        SolveBuffers {
            normals: self.normals.as_flattened_mut(),
            albedo: self.albedo.as_flattened_mut(),
            inliers: &mut self.inliers,
            residual: &mut self.residual,
        }
    }
}

/// Plugin side: the host's solve buffers as `processing`'s outputs, so the
/// solver writes straight into host memory. A flat buffer whose length is
/// not a multiple of 3 loses its tail, which `processing` then refuses by size.
pub fn ps_outputs<'a>(out: &'a mut SolveBuffers<'_>) -> PsOutputs<'a> {
    let (normals, _) = out.normals.as_chunks_mut::<3>();
    let (albedo, _) = out.albedo.as_chunks_mut::<3>();
    PsOutputs {
        normals,
        albedo,
        inliers: out.inliers,
        residual: out.residual,
    }
}

/// Host side: a filter request over these maps.
#[must_use]
pub fn filter_request<'a>(
    normals: &'a [[f32; 3]],
    albedo: &'a [[f32; 3]],
    width: usize,
    height: usize,
    params_json: &'a str,
) -> FilterRequest<'a> {
    FilterRequest {
        width,
        height,
        normals: normals.as_flattened(),
        albedo: albedo.as_flattened(),
        params_json,
    }
}

/// Plugin side: a filter request's normal and albedo maps, per pixel.
#[must_use]
pub fn filter_maps<'a>(req: &FilterRequest<'a>) -> (&'a [[f32; 3]], &'a [[f32; 3]]) {
    (
        req.normals.as_chunks::<3>().0,
        req.albedo.as_chunks::<3>().0,
    )
}

/// Plugin side: a flat colour buffer, per pixel.
pub fn rgb_mut(rgb: &mut [f32]) -> &mut [[f32; 3]] {
    rgb.as_chunks_mut::<3>().0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_and_per_pixel_views_are_the_same_memory() {
        let mut maps = SolveMaps::new(2);
        assert!(maps.normals.iter().flatten().all(|v| v.is_nan()));
        {
            let mut b = maps.buffers();
            let out = ps_outputs(&mut b);
            out.normals[1] = [0.0, 0.6, 0.8];
            out.albedo[0] = [0.5, 0.25, 1.0];
            out.inliers[1] = 7;
            out.residual[0] = 0.125;
        }
        assert_eq!(maps.normals[1], [0.0, 0.6, 0.8]);
        assert_eq!(maps.albedo[0], [0.5, 0.25, 1.0]);
        assert_eq!((maps.inliers[1], maps.residual[0]), (7, 0.125));

        let req = filter_request(&maps.normals, &maps.albedo, 2, 1, "");
        assert_eq!(req.normals.len(), 6);
        let (n, a) = filter_maps(&req);
        assert!(std::ptr::eq(n, maps.normals.as_slice()));
        assert!(std::ptr::eq(a, maps.albedo.as_slice()));
        let mut rgb = [0f32; 6];
        rgb_mut(&mut rgb)[1] = [1.0, 2.0, 3.0];
        assert_eq!(rgb, [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]);
    }
}
