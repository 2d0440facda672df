//! What `report.json` holds, and the numbers it is made from.

use serde::{Deserialize, Serialize};
use wedgelight_processing::calibration::{self, DomeIdentity};
use wedgelight_processing::ps::PsStats;
use wedgelight_processing::transfer::TransferSummary;

/// The depth part of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DepthSummary {
    pub solver: String,
    pub unit: String,
    pub mm_per_pixel: Option<f64>,
    pub integrate_s: f64,
    /// Lowest and highest height, in `unit`.
    pub range: [f32; 2],
    pub mesh_vertices: Option<usize>,
    pub mesh_triangles: Option<usize>,
    /// One vertex every this many pixels (decimated above the vertex budget).
    pub mesh_step: Option<usize>,
}

/// The PTM part of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct PtmSummary {
    pub file: String,
    pub format: String,
    pub fitter_plugin: Option<String>,
    pub fit_s: f64,
    /// Angle between the PTM-derived normals (Malzbender) and the
    /// photometric-stereo normals, over pixels where both are defined.
    pub normals_vs_ps_mean_deg: f64,
    pub normals_vs_ps_median_deg: f64,
    pub pixels_compared: usize,
}

/// Mean and median angle (degrees) between two normal maps where both are defined.
#[must_use]
pub fn compare_normals(a: &[[f32; 3]], b: &[[f32; 3]]) -> (f64, f64, usize) {
    let mut angles: Vec<f64> = a
        .iter()
        .zip(b)
        .filter(|(x, y)| x[0].is_finite() && y[0].is_finite())
        .map(|(x, y)| {
            let d = f64::from(x[0] * y[0] + x[1] * y[1] + x[2] * y[2]);
            d.clamp(-1.0, 1.0).acos().to_degrees()
        })
        .collect();
    if angles.is_empty() {
        return (f64::NAN, f64::NAN, 0);
    }
    let mean = angles.iter().sum::<f64>() / angles.len() as f64;
    let median = wedgelight_processing::stats::median_in_place(&mut angles).unwrap_or(f64::NAN);
    (mean, median, angles.len())
}

#[derive(Debug, Clone, Serialize)]
pub struct Timings {
    pub read_lights_s: f64,
    pub calibrate_s: f64,
    pub decode_s: f64,
    pub solve_s: f64,
    /// With `--ptm`: the fit (which runs within the solve pass, so
    /// `solve_s` includes it too) and the file's encoding.
    pub ptm_s: Option<f64>,
    pub write_s: f64,
    pub total_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct CalibrationSummary {
    pub method: calibration::CalibrationMethod,
    pub source: String,
    pub dome: DomeIdentity,
    pub created: String,
    pub falloff: bool,
}

/// The contents of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub wedgelight_version: &'static str,
    pub created: String,
    pub input: String,
    pub solver: String,
    /// The plugin library that solved; `None` when the built-in solver stood in.
    pub solver_plugin: Option<String>,
    pub lights: usize,
    /// The directions the frames were solved and fitted under, in frame
    /// order (unit, image frame); `publish` writes them into Relight's
    /// `info.json` and takes an LRGB PTM's mean colour over them.
    pub light_directions: Vec<[f32; 3]>,
    pub width: usize,
    pub height: usize,
    /// The scale of the images (`--mm-per-pixel`, else the capture
    /// manifest's `mm-per-pixel`), whether or not depth ran; `fatcross` reads it.
    pub mm_per_pixel: Option<f64>,
    pub channels: usize,
    /// Bits per sample of the frames as stored on disk.
    pub bit_depth: u32,
    /// Distant lights, or near point sources and how the solve iterated.
    pub lights_model: LightModel,
    /// How the frames' (and the white sheet's) samples were made linear.
    pub input_transfer: InputTransfer,
    pub calibration: Option<CalibrationSummary>,
    /// How the stack was held: in memory or in bands, and what that cost.
    pub memory: MemorySummary,
    /// Stage timings in seconds.
    pub timings: Timings,
    /// The solve stage alone, repeated at the top level for scripts.
    pub solve_s: f64,
    pub total_s: f64,
    /// Pixel counts and per-pixel inlier statistics.
    pub pixels: PsStats,
    /// Inlier count as a share of the lights, averaged over solved pixels.
    pub inlier_fraction_mean: f64,
    /// Multiplier applied to the linear albedo before sRGB encoding in `albedo.png`.
    pub albedo_png_scale: f32,
    pub stack_bytes: usize,
    /// Peak resident memory of this process (Linux).
    pub peak_memory_bytes: Option<u64>,
    /// LEDs of a capture folder left out, with the reason (dead or faulty LEDs).
    pub excluded_leds: Vec<ExcludedLed>,
    /// With `--ptm`.
    pub ptm: Option<PtmSummary>,
    /// With `--depth` or `--mesh`.
    pub depth: Option<DepthSummary>,
    pub warnings: Vec<String>,
    pub outputs: Vec<String>,
    /// Written by `wedgelight batch`: what it processed, so that a later
    /// batch skips the unit while these still hold.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub batch: Option<BatchStamp>,
    /// Each output's size, time and checksum, marked as Wedgelight's: what
    /// a later run into this folder may replace or remove (`outputs.rs`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub provenance: Option<crate::outputs::Provenance>,
}

/// A batch unit's inputs and options as they were when it was processed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BatchStamp {
    /// SHA-256 over the unit's input files' names, sizes and modification
    /// times, and the manifest's or `.lp`'s own bytes (which hold the frames' checksums).
    pub input_fingerprint: String,
    /// SHA-256 over the processing options and the files they name.
    pub options_digest: String,
}

/// The light-model part of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct LightModel {
    /// `directional` or `near`.
    pub model: String,
    /// Where the geometry came from (`the dome file FILE` when one was given, or the capture manifest).
    pub source: Option<String>,
    pub image_width_mm: Option<f64>,
    /// Solve passes (near lights: each at the heights the previous one
    /// integrated), the reduced ones included.
    pub passes: usize,
    /// Near lights: the first passes solve one pixel in `reduced_stride` x
    /// `reduced_stride` and integrate the heights at that resolution; the
    /// last pass is the full-resolution one. 0 and 1 for distant lights.
    pub reduced_passes: usize,
    pub reduced_stride: usize,
    /// Mean change of the normals made by each pass after the first,
    /// degrees, over the reduced passes' pixels.
    pub normal_change_deg: Vec<f64>,
    /// Near lights: where the full-resolution pass's heights came from when
    /// no reduced pass found them (the kiosk's online solve).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heights_from: Option<String>,
}

impl LightModel {
    #[must_use]
    pub fn directional() -> Self {
        Self {
            model: "directional".to_owned(),
            source: None,
            image_width_mm: None,
            passes: 1,
            reduced_passes: 0,
            reduced_stride: 1,
            normal_change_deg: Vec::new(),
            heights_from: None,
        }
    }
}

/// The transfer part of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct InputTransfer {
    pub frames: TransferSummary,
    pub white_sheet: Option<TransferSummary>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ExcludedLed {
    pub led: usize,
    pub reason: String,
}

/// The memory part of `report.json`.
#[derive(Debug, Clone, Serialize)]
pub struct MemorySummary {
    /// The budget the run planned within (`--memory-limit`).
    pub limit_bytes: u64,
    /// `in-memory`, `banded`, or `streamed` (PNG frames read a band at a time, no scratch).
    pub layout: String,
    pub bands: usize,
    pub rows_per_band: usize,
    /// Samples of the largest band.
    pub band_bytes: u64,
    /// Size of the scratch store (removed at the end); 0 in memory.
    pub scratch_bytes: u64,
    pub scratch_dir: Option<String>,
    /// `streamed`: reads of the frames, over every solve pass (one each,
    /// and one more where bands were solved again at the final saturation level).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub passes: Option<usize>,
    /// The frames came decoded from the capture (the kiosk), not from disk.
    pub frames_preloaded: bool,
}

/// `, peak memory N MB` for a closing line, or nothing where it is unknown.
#[must_use]
pub fn peak_memory_note() -> String {
    peak_memory_bytes()
        .map(|b| format!(", peak memory {} MB", b / 1_000_000))
        .unwrap_or_default()
}

/// Peak resident set size of this process, from `/proc/self/status`.
#[must_use]
pub fn peak_memory_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

pub(crate) fn solution_warnings(stats: &PsStats, lights: usize) -> Vec<String> {
    let mut out = Vec::new();
    let attempted = stats.pixels - stats.masked_out;
    if attempted > 0 && stats.undefined * 100 > attempted {
        out.push(format!(
            "{} of {attempted} pixels ({:.1} %) had fewer than three usable lights and are left undefined",
            stats.undefined,
            100.0 * stats.undefined as f64 / attempted as f64
        ));
    }
    if stats.solved > 0 {
        let sat = stats.saturated_samples as f64 / (stats.solved as f64 * lights as f64);
        if sat > 0.02 {
            out.push(format!(
                "{:.1} % of measurements are saturated: a shorter exposure would keep more of the highlights",
                100.0 * sat
            ));
        }
        if stats.inliers_mean < 0.5 * lights as f64 {
            out.push(format!(
                "on average only {:.0} of {lights} lights fit the model at a pixel: check the light directions and the calibration",
                stats.inliers_mean
            ));
        }
    }
    if lights < 6 {
        out.push(format!("only {lights} lights: the robust solver needs several more than three to reject shadows and highlights"));
    }
    out
}
