//! What a run of `process` is asked to do, once for every front end: the
//! CLI's flags convert into it, `batch` records it in its plan
//! (`batch.json`), and the kiosk and the benchmarks build it directly.
//!
//! Every choice is an enum, and what makes no sense together cannot be
//! written: one source of the light calibration, the fall-off and dome
//! model only with a white sheet, the JPEG encoding only for an LRGB PTM,
//! reference planes only with JPEG, the OBJ and the mesh step only with a
//! mesh. [`ProcessOptions::default`] is the one set of defaults.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use wedgelight_processing::ps::SolverId;
use wedgelight_processing::ptm::PtmFormat;
use wedgelight_processing::transfer::TransferRequest;

use crate::plugins::PluginDirs;

/// Everything of a `process` run but where it reads and writes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProcessOptions {
    /// Where the lights' intensities come from; `None`: all equally bright.
    pub calibration: Option<CalibrationSource>,
    /// A mask image, non-zero inside: only those pixels are solved.
    pub mask: Option<PathBuf>,
    pub solver: Solver,
    /// Iterate the robust solver to a tight convergence.
    pub precise: bool,
    /// A Polynomial Texture Map fitted in the same pass.
    pub ptm: Option<PtmRequest>,
    /// A hemispherical-harmonics RTI fitted in the same pass.
    pub rti: bool,
    /// `depth.exr`, the normals integrated.
    pub depth: bool,
    /// How the normals are integrated (for `depth` and `mesh`).
    pub depth_solver: DepthSolver,
    /// A mesh of the surface.
    pub mesh: Option<MeshRequest>,
    /// The pixel size on the tablet; `None`: the capture's, else pixels.
    pub mm_per_pixel: Option<f64>,
    /// The most memory to plan for; `None`: [`super::default_memory_limit`].
    pub memory_limit_bytes: Option<u64>,
    /// Where the band store goes; `None`: the output folder.
    pub scratch_dir: Option<PathBuf>,
    /// A band store larger than this is avoided by reading PNG frames a band
    /// at a time; `None`: [`super::stream::DEFAULT_SCRATCH_LIMIT_BYTES`].
    pub scratch_limit_bytes: Option<u64>,
    /// How samples relate to light (frames and white sheet).
    #[serde(with = "transfer_text")]
    pub input_transfer: TransferRequest,
    /// A `.dome` file placing the LEDs (near lights).
    pub dome_geometry: Option<PathBuf>,
    /// Camera RAW frames binned 2x2 instead of demosaiced.
    pub raw_half: bool,
    /// Where the solver, fitter and filter plugins are looked for.
    pub plugins: PluginDirs,
    /// Files in the output folder of an output's name that Wedgelight did
    /// not write are replaced (never an input).
    pub force: bool,
}

/// The one source of the light calibration.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum CalibrationSource {
    /// A white-sheet folder (same lights, its own `.lp`), calibrated now.
    WhiteSheet {
        folder: PathBuf,
        /// The spatial fall-off field besides each light's intensity.
        #[serde(default = "yes")]
        falloff: bool,
        /// The dome model recorded in the calibration.
        #[serde(default)]
        dome_model: Option<String>,
    },
    /// A `calibration.json` of an earlier run.
    File(PathBuf),
    /// N lines `r g b`, in the order of the lights.
    Intensities(PathBuf),
}

fn yes() -> bool {
    true
}

impl CalibrationSource {
    /// The file or folder it names.
    #[must_use]
    pub fn path(&self) -> &Path {
        match self {
            Self::WhiteSheet { folder, .. } => folder,
            Self::File(p) | Self::Intensities(p) => p,
        }
    }

    /// The same source at another path (made absolute, say).
    #[must_use]
    pub fn with_path(&self, path: PathBuf) -> Self {
        match self {
            Self::WhiteSheet {
                falloff,
                dome_model,
                ..
            } => Self::WhiteSheet {
                folder: path,
                falloff: *falloff,
                dome_model: dome_model.clone(),
            },
            Self::File(_) => Self::File(path),
            Self::Intensities(_) => Self::Intensities(path),
        }
    }
}

/// The photometric-stereo solver: a built-in id, or a plugin's.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "String", into = "String")]
pub enum Solver {
    /// `ps-robust`: the default.
    #[default]
    Robust,
    /// `ps-l2`: least squares over every light.
    L2,
    /// Any other id, which a solver plugin must provide.
    Plugin(String),
}

impl Solver {
    /// The id the plugin host knows it by.
    #[must_use]
    pub fn id(&self) -> &str {
        match self {
            Self::Robust => SolverId::Robust.id(),
            Self::L2 => SolverId::L2.id(),
            Self::Plugin(id) => id,
        }
    }
}

impl From<String> for Solver {
    fn from(id: String) -> Self {
        match SolverId::from_id(&id) {
            Some(SolverId::Robust) => Self::Robust,
            Some(SolverId::L2) => Self::L2,
            None => Self::Plugin(id),
        }
    }
}

impl From<Solver> for String {
    fn from(s: Solver) -> Self {
        s.id().to_owned()
    }
}

/// The PTM to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum PtmRequest {
    /// `PTM_FORMAT_LRGB`: one luminance polynomial and the colour.
    Lrgb,
    /// `PTM_FORMAT_RGB`: a polynomial per channel.
    Rgb,
    /// `PTM_FORMAT_JPEG_LRGB` at this quality (1 to 100), and in HP
    /// PTMfitter's full form with reference planes when `references`.
    JpegLrgb {
        quality: u8,
        #[serde(default)]
        references: bool,
    },
}

impl PtmRequest {
    /// The coefficients' layout.
    #[must_use]
    pub fn format(self) -> PtmFormat {
        match self {
            Self::Rgb => PtmFormat::Rgb,
            Self::Lrgb | Self::JpegLrgb { .. } => PtmFormat::Lrgb,
        }
    }

    /// The JPEG quality, for a JPEG PTM.
    #[must_use]
    pub fn jpeg_quality(self) -> Option<u8> {
        match self {
            Self::JpegLrgb { quality, .. } => Some(quality),
            Self::Lrgb | Self::Rgb => None,
        }
    }

    /// HP's reference planes, for a JPEG PTM.
    #[must_use]
    pub fn references(self) -> bool {
        matches!(
            self,
            Self::JpegLrgb {
                references: true,
                ..
            }
        )
    }
}

/// How the normals are integrated to heights.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthSolver {
    /// Masked when a mask is given, else Poisson.
    #[default]
    Auto,
    /// The whole rectangle, by DCT.
    Poisson,
    /// Only the masked pixels, by conjugate gradients.
    Masked,
}

impl DepthSolver {
    /// Whether the masked solver runs, given whether a mask is: the one
    /// place that resolves `Auto`.
    #[must_use]
    pub fn is_masked(self, has_mask: bool) -> bool {
        match self {
            Self::Auto => has_mask,
            Self::Poisson => false,
            Self::Masked => true,
        }
    }

    /// Its name, as the report and the CLI spell it.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Poisson => "poisson",
            Self::Masked => "masked",
        }
    }
}

/// The mesh to write (`mesh.ply`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MeshRequest {
    /// `mesh.obj` too.
    pub obj: bool,
    /// One vertex every N pixels; `None` picks 1, or more above
    /// [`super::MESH_VERTEX_BUDGET`].
    pub step: Option<u32>,
}

impl ProcessOptions {
    /// The white-sheet folder, when the calibration is made from one.
    #[must_use]
    pub fn white(&self) -> Option<&Path> {
        match &self.calibration {
            Some(CalibrationSource::WhiteSheet { folder, .. }) => Some(folder),
            _ => None,
        }
    }

    /// A calibration file of an earlier run, when given.
    #[must_use]
    pub fn calibration_file(&self) -> Option<&Path> {
        match &self.calibration {
            Some(CalibrationSource::File(p)) => Some(p),
            _ => None,
        }
    }

    /// A light-intensities file, when given.
    #[must_use]
    pub fn light_intensities(&self) -> Option<&Path> {
        match &self.calibration {
            Some(CalibrationSource::Intensities(p)) => Some(p),
            _ => None,
        }
    }

    /// Whether depth is integrated (for `depth.exr` or the mesh).
    #[must_use]
    pub fn integrates(&self) -> bool {
        self.depth || self.mesh.is_some()
    }

    /// Whether the masked depth solver runs.
    #[must_use]
    pub fn masked_depth(&self) -> bool {
        self.depth_solver.is_masked(self.mask.is_some())
    }
}

/// `input_transfer` as the text the CLI takes (`gamma:2.2`).
mod transfer_text {
    use serde::{Deserialize, Deserializer, Serializer};
    use wedgelight_processing::transfer::{TransferError, TransferRequest};

    #[allow(clippy::trivially_copy_pass_by_ref)] // serde's `with` passes a reference
    pub fn serialize<S: Serializer>(t: &TransferRequest, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(t)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<TransferRequest, D::Error> {
        let text = String::deserialize(d)?;
        text.parse()
            .map_err(|e: TransferError| serde::de::Error::custom(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_go_through_json_unchanged_and_the_defaults_are_written_nowhere_else() {
        let o = ProcessOptions {
            calibration: Some(CalibrationSource::WhiteSheet {
                folder: "/w".into(),
                falloff: false,
                dome_model: Some("PLD".into()),
            }),
            solver: Solver::Plugin("my-solver".into()),
            ptm: Some(PtmRequest::JpegLrgb {
                quality: 90,
                references: true,
            }),
            depth_solver: DepthSolver::Masked,
            mesh: Some(MeshRequest {
                obj: true,
                step: Some(2),
            }),
            input_transfer: "gamma:2.2".parse().expect("transfer"),
            ..ProcessOptions::default()
        };
        let text = serde_json::to_string(&o).expect("json");
        assert!(text.contains(r#""solver":"my-solver""#), "{text}");
        assert!(text.contains(r#""input_transfer":"gamma:2.2""#), "{text}");
        let back: ProcessOptions = serde_json::from_str(&text).expect("parse");
        assert_eq!(back, o);
        let empty: ProcessOptions = serde_json::from_str("{}").expect("defaults");
        assert_eq!(empty, ProcessOptions::default());
        assert_eq!(empty.solver.id(), "ps-robust");
    }

    #[test]
    fn a_white_sheet_falls_off_unless_told_and_built_in_solvers_are_known_by_id() {
        let o: ProcessOptions = serde_json::from_str(
            r#"{"calibration":{"white_sheet":{"folder":"/w"}},"solver":"ps-l2"}"#,
        )
        .expect("parse");
        assert_eq!(o.white(), Some(Path::new("/w")));
        assert!(matches!(
            o.calibration,
            Some(CalibrationSource::WhiteSheet { falloff: true, .. })
        ));
        assert_eq!(o.solver, Solver::L2);
        for bad in [
            r#"{"ptm":"jpeg"}"#,
            r#"{"white":"/w"}"#,
            r#"{"depth_solver":"fast"}"#,
            r#"{"calibration":{"file":"/a","intensities":"/b"}}"#,
        ] {
            assert!(
                serde_json::from_str::<ProcessOptions>(bad).is_err(),
                "{bad}"
            );
        }
    }

    #[test]
    fn auto_depth_is_masked_exactly_when_a_mask_is_given() {
        assert!(DepthSolver::Auto.is_masked(true) && !DepthSolver::Auto.is_masked(false));
        assert!(DepthSolver::Masked.is_masked(false) && !DepthSolver::Poisson.is_masked(true));
    }
}
