//! Plans of version 1, whose `process` held the flags of `process` as they
//! were spelled then: read into this version's plan, so that a batch
//! planned by an earlier build goes on. A combination that the flags let
//! through then and that means nothing (`--obj` without `--mesh`, say) is
//! run as the earlier build ran it, the extra flag doing nothing; one that
//! the earlier build refused at every unit (a JPEG PTM without `--ptm`) is
//! refused here, in one sentence.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;
use wedgelight_core::pipeline::{
    CalibrationSource, DepthSolver, MeshRequest, ProcessOptions, PtmRequest, Solver,
};
use wedgelight_core::plugins::PluginDirs;
use wedgelight_processing::ptm::PtmFormat;

use super::plan::{Plan, VERSION};
use wedgelight_core::Error;

/// The `process` of a version-1 plan.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FlagsV1 {
    white: Option<PathBuf>,
    calibration: Option<PathBuf>,
    light_intensities: Option<PathBuf>,
    mask: Option<PathBuf>,
    solver: Option<String>,
    dome_model: Option<String>,
    no_falloff: bool,
    precise: bool,
    ptm: bool,
    ptm_format: PtmFormat,
    ptm_jpeg: Option<u8>,
    ptm_references: bool,
    rti: bool,
    depth: bool,
    depth_solver: String,
    mm_per_pixel: Option<f64>,
    mesh: bool,
    obj: bool,
    mesh_step: Option<u32>,
    memory_limit: Option<u64>,
    input_transfer: String,
    raw_half: bool,
    dome_geometry: Option<PathBuf>,
    scratch_dir: Option<PathBuf>,
    #[serde(default)]
    scratch_limit: Option<u64>,
    #[allow(dead_code)] // the bar of the run that planned it
    quiet: bool,
    #[serde(default)]
    force: bool,
    plugins: PluginDirs,
}

impl FlagsV1 {
    /// This version's options, or why the flags cannot be run.
    fn options(self) -> Result<ProcessOptions, String> {
        let mut sources = [
            self.white.map(|folder| CalibrationSource::WhiteSheet {
                folder,
                falloff: !self.no_falloff,
                dome_model: self.dome_model,
            }),
            self.calibration.map(CalibrationSource::File),
            self.light_intensities.map(CalibrationSource::Intensities),
        ]
        .into_iter()
        .flatten();
        let calibration = sources.next();
        if sources.next().is_some() {
            return Err("it gives more than one source of the light calibration".into());
        }
        if self.ptm_jpeg.is_some() && !self.ptm {
            return Err("it asks for a JPEG PTM without a PTM".into());
        }
        if self.ptm_references && self.ptm_jpeg.is_none() {
            return Err("it asks for reference planes without a JPEG PTM".into());
        }
        let ptm = match (self.ptm, self.ptm_format, self.ptm_jpeg) {
            (false, _, _) => None,
            (true, PtmFormat::Lrgb, Some(quality)) => Some(PtmRequest::JpegLrgb {
                quality,
                references: self.ptm_references,
            }),
            (true, PtmFormat::Rgb, Some(_)) => {
                return Err("it asks for a JPEG PTM in the rgb format".into())
            }
            (true, PtmFormat::Lrgb, None) => Some(PtmRequest::Lrgb),
            (true, PtmFormat::Rgb, None) => Some(PtmRequest::Rgb),
        };
        let depth_solver = match self.depth_solver.as_str() {
            "auto" | "" => DepthSolver::Auto,
            "poisson" => DepthSolver::Poisson,
            "masked" => DepthSolver::Masked,
            other => return Err(format!("its depth solver {other:?} is not known")),
        };
        let input_transfer = self
            .input_transfer
            .parse()
            .map_err(|e| format!("its input transfer: {e}"))?;
        Ok(ProcessOptions {
            calibration,
            mask: self.mask,
            solver: self.solver.map(Solver::from).unwrap_or_default(),
            precise: self.precise,
            ptm,
            rti: self.rti,
            depth: self.depth,
            depth_solver,
            mesh: self.mesh.then_some(MeshRequest {
                obj: self.obj,
                step: self.mesh_step,
            }),
            mm_per_pixel: self.mm_per_pixel,
            memory_limit_bytes: self.memory_limit,
            scratch_dir: self.scratch_dir,
            scratch_limit_bytes: self.scratch_limit,
            input_transfer,
            dome_geometry: self.dome_geometry,
            raw_half: self.raw_half,
            plugins: self.plugins,
            force: self.force,
        })
    }
}

/// A version-1 plan in `bytes` (read from `path`) as a plan of this version.
pub(super) fn parse(bytes: &[u8], path: &Path) -> Result<Plan, Error> {
    let refuse = |why: &dyn std::fmt::Display| {
        Error::new(format!(
            "batch plan {} (version 1) cannot be read: {why}; plan the batch again with this build",
            path.display()
        ))
    };
    let mut plan: Value = serde_json::from_slice(bytes).map_err(|e| refuse(&e))?;
    let flags = plan.get("process").cloned().unwrap_or(Value::Null);
    let flags: FlagsV1 = serde_json::from_value(flags).map_err(|e| refuse(&e))?;
    let options = flags.options().map_err(|e| refuse(&e))?;
    if let Some(obj) = plan.as_object_mut() {
        obj.insert(
            "process".into(),
            serde_json::to_value(options).map_err(|e| refuse(&e))?,
        );
        obj.insert("version".into(), VERSION.into());
    }
    serde_json::from_value(plan).map_err(|e| refuse(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The `process` of a plan written by the build before this one.
    fn flags_v1(extra: &str) -> String {
        format!(
            r#"{{"white":"/w","calibration":null,"light_intensities":null,"mask":null,"solver":"ps-l2","dome_model":null,"no_falloff":true,"precise":false,"ptm":true,"ptm_format":"lrgb","ptm_jpeg":90,"ptm_references":true,"rti":false,"depth":true,"depth_solver":"masked","mm_per_pixel":0.05,"mesh":false,"obj":true,"mesh_step":null,"memory_limit":null,"input_transfer":"gamma:2.2","raw_half":false,"dome_geometry":null,"scratch_dir":null,"scratch_limit":null,"quiet":true,"force":false,"plugins":{{"plugin_dirs":[]}}{extra}}}"#
        )
    }

    #[test]
    fn the_flags_of_a_version_1_plan_become_the_same_options() {
        let flags: FlagsV1 = serde_json::from_str(&flags_v1("")).expect("v1 flags");
        let o = flags.options().expect("options");
        assert_eq!(
            o.calibration,
            Some(CalibrationSource::WhiteSheet {
                folder: "/w".into(),
                falloff: false,
                dome_model: None
            })
        );
        assert_eq!(o.solver, Solver::L2);
        assert_eq!(
            o.ptm,
            Some(PtmRequest::JpegLrgb {
                quality: 90,
                references: true
            })
        );
        assert_eq!(o.depth_solver, DepthSolver::Masked);
        // `--obj` without `--mesh` wrote nothing then, and nothing now.
        assert_eq!(o.mesh, None);
        assert_eq!(o.input_transfer.to_string(), "gamma:2.2");
    }

    #[test]
    fn a_version_1_plan_that_cannot_be_run_is_refused_in_one_sentence() {
        let bad = flags_v1("").replace(r#""calibration":null"#, r#""calibration":"/c.json""#);
        let plan = format!(r#"{{"format":"wedgelight-batch-plan","version":1,"process":{bad}}}"#);
        let e = parse(plan.as_bytes(), Path::new("/r/batch.json"))
            .expect_err("two calibrations")
            .to_string();
        assert!(
            e.starts_with("batch plan /r/batch.json (version 1) cannot be read: it gives more than one source")
                && e.ends_with("plan the batch again with this build."),
            "{e}"
        );
        let unknown = flags_v1(r#","sharpen":true"#);
        let plan =
            format!(r#"{{"format":"wedgelight-batch-plan","version":1,"process":{unknown}}}"#);
        let e = parse(plan.as_bytes(), Path::new("b.json")).expect_err("unknown flag");
        assert!(e.to_string().contains("sharpen"), "{e}");
    }
}
