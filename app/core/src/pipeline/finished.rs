//! A finished run's record: the contents of `report.json`.

use super::*;

/// Everything the report is made of, once the outputs are staged.
pub(super) struct Finished<'p> {
    pub(super) input: Inputs,
    pub(super) plugins: &'p Plugins<'p>,
    pub(super) lit: Lit,
    pub(super) decoded: DecodedInfo,
    pub(super) light_model: LightModel,
    pub(super) memory: MemorySummary,
    pub(super) timings: Timings,
    pub(super) stack_bytes: u64,
    pub(super) light_count: usize,
    pub(super) mm: Option<f64>,
    pub(super) ptm: Option<report::PtmSummary>,
    pub(super) depth: Option<report::DepthSummary>,
    pub(super) warnings: Vec<String>,
    pub(super) written: write::Written,
    pub(super) batch: Option<report::BatchStamp>,
}

impl Finished<'_> {
    /// The contents of `report.json`.
    pub(super) fn report(self, result: &PsResult) -> Report {
        let stats = result.stats.clone();
        let calibration = self.lit.calibration.as_ref();
        Report {
            wedgelight_version: env!("CARGO_PKG_VERSION"),
            created: wedgelight_processing::time::now_rfc3339(),
            input: self.input.lp_path.display().to_string(),
            solver: self.plugins.solver_id.clone(),
            solver_plugin: self.plugins.solver.map(|p| p.path.display().to_string()),
            lights: self.light_count,
            light_directions: self.lit.directions.iter().map(|d| d.to_array()).collect(),
            width: result.width,
            height: result.height,
            mm_per_pixel: self.mm,
            channels: self.decoded.info.channels,
            bit_depth: self.decoded.source_info.depth.bits(),
            lights_model: self.light_model,
            input_transfer: InputTransfer {
                frames: self.decoded.transfer,
                white_sheet: self.lit.white_transfer.clone(),
            },
            calibration: calibration.map(|c| CalibrationSummary {
                method: c.method,
                source: c.source.clone(),
                dome: c.dome.clone(),
                created: c.created.clone(),
                falloff: c.lights.iter().any(|l| l.falloff.is_some()),
            }),
            memory: self.memory,
            solve_s: self.timings.solve_s,
            total_s: self.timings.total_s,
            timings: self.timings,
            inlier_fraction_mean: stats.inliers_mean / self.light_count as f64,
            pixels: stats,
            albedo_png_scale: self.written.albedo_png_scale,
            stack_bytes: self.stack_bytes as usize,
            peak_memory_bytes: peak_memory_bytes(),
            excluded_leds: self
                .input
                .capture
                .map(|c| c.excluded)
                .unwrap_or_default()
                .into_iter()
                .chain(self.lit.excluded)
                .collect(),
            ptm: self.ptm,
            depth: self.depth,
            warnings: self.warnings,
            outputs: self.written.names,
            batch: self.batch,
            provenance: None,
        }
    }
}
