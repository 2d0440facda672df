//! The versioned JSON documents that cross the boundary, and the one
//! parser every plugin uses for its options: empty means the defaults, an
//! unknown field or version is refused in one sentence.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use wedgelight_plugin_api::{PluginError, JSON_VERSION};
use wedgelight_processing::ps::{PsStats, RobustOptions};
use wedgelight_processing::ptm::PtmFormat;

/// A document that carries `"version"`.
pub trait Versioned {
    /// The document's `"version"`.
    fn version(&self) -> u32;
}

/// How a plugin names its document in its refusals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wording {
    /// "the solver options", as the subject of the sentence.
    pub name: &'static str,
    /// What joins the document's version to the one read: "not", or "and
    /// this plugin reads version".
    pub versus: &'static str,
}

/// The ps plugin's words for its options.
pub const SOLVER_OPTIONS: Wording = Wording {
    name: "the solver options",
    versus: "and this plugin reads version",
};
/// The ptm plugin's words for its options.
pub const PTM_OPTIONS: Wording = Wording {
    name: "the PTM options",
    versus: "not",
};
/// The npr plugin's words for its parameters.
pub const FILTER_PARAMETERS: Wording = Wording {
    name: "the filter parameters",
    versus: "not",
};

/// Parses a versioned document: empty (or blank) is `T::default()`;
/// otherwise JSON of `T` (whose `deny_unknown_fields` refuses a field it
/// does not know), at [`JSON_VERSION`]. Refusals are bad input, one sentence.
pub fn parse_versioned<T>(json: &str, wording: Wording) -> Result<T, PluginError>
where
    T: DeserializeOwned + Default + Versioned,
{
    if json.trim().is_empty() {
        return Ok(T::default());
    }
    let doc: T = serde_json::from_str(json)
        .map_err(|e| PluginError::bad_input(format!("{} are not valid: {e}", wording.name)))?;
    if doc.version() != JSON_VERSION {
        return Err(PluginError::bad_input(format!(
            "{} are version {}, {} {JSON_VERSION}",
            wording.name,
            doc.version(),
            wording.versus
        )));
    }
    Ok(doc)
}

/// A solver's options: `{"version": 1, "robust": {...}}`, every field optional.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverOptions {
    pub version: u32,
    pub robust: RobustOptions,
}

impl Default for SolverOptions {
    fn default() -> Self {
        Self {
            version: JSON_VERSION,
            robust: RobustOptions::default(),
        }
    }
}

impl Versioned for SolverOptions {
    fn version(&self) -> u32 {
        self.version
    }
}

impl SolverOptions {
    /// Host side: the options of a call with these robust settings.
    #[must_use]
    pub fn json(robust: &RobustOptions) -> String {
        serde_json::json!({ "version": JSON_VERSION, "robust": robust }).to_string()
    }
}

/// A PTM fitter's options: `{"version": 1, "format": "lrgb" | "rgb"}`
/// (default LRGB).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PtmOptions {
    pub version: u32,
    pub format: PtmFormat,
}

impl Default for PtmOptions {
    fn default() -> Self {
        Self {
            version: JSON_VERSION,
            format: PtmFormat::Lrgb,
        }
    }
}

impl Versioned for PtmOptions {
    fn version(&self) -> u32 {
        self.version
    }
}

impl PtmOptions {
    /// Host side: the options of a fit in `format`.
    #[must_use]
    pub fn json(format: PtmFormat) -> String {
        serde_json::json!({ "version": JSON_VERSION, "format": format }).to_string()
    }
}

/// A solver's answer: `{"version": 1, "stats": {...}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SolveAnswer {
    pub version: u32,
    pub stats: PsStats,
}

impl SolveAnswer {
    /// Plugin side: the answer carrying `stats`.
    pub fn json(stats: &PsStats) -> Result<String, PluginError> {
        serde_json::to_string(&serde_json::json!({
            "version": JSON_VERSION,
            "stats": stats,
        }))
        .map_err(|e| PluginError::failed(format!("the statistics cannot be encoded: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wedgelight_plugin_api::Status;

    #[test]
    fn empty_is_the_default_and_the_host_s_json_reads_back() {
        let d: SolverOptions = parse_versioned("  ", SOLVER_OPTIONS).expect("empty");
        assert_eq!(d, SolverOptions::default());
        let robust = RobustOptions::default();
        let o: SolverOptions =
            parse_versioned(&SolverOptions::json(&robust), SOLVER_OPTIONS).expect("host's");
        assert_eq!(o.robust, robust);
        let p: PtmOptions =
            parse_versioned(&PtmOptions::json(PtmFormat::Rgb), PTM_OPTIONS).expect("host's");
        assert_eq!(p.format, PtmFormat::Rgb);
    }

    #[test]
    fn unknown_fields_and_versions_are_one_sentence_of_bad_input() {
        let e = parse_versioned::<PtmOptions>(r#"{"version":1,"colour":"rgb"}"#, PTM_OPTIONS)
            .expect_err("unknown field");
        assert_eq!(e.status, Status::BadInput);
        assert!(
            e.message
                .starts_with("the PTM options are not valid: unknown field `colour`"),
            "{e}"
        );
        let e = parse_versioned::<SolverOptions>(r#"{"version":2}"#, SOLVER_OPTIONS)
            .expect_err("version");
        assert_eq!(
            e.message,
            "the solver options are version 2, and this plugin reads version 1"
        );
        let e = parse_versioned::<PtmOptions>(r#"{"version":3}"#, PTM_OPTIONS).expect_err("v");
        assert_eq!(e.message, "the PTM options are version 3, not 1");
    }

    #[test]
    fn stats_go_there_and_back_bit_for_bit() {
        let stats = PsStats {
            pixels: 12,
            solved: 10,
            inliers_mean: 0.1 + 0.2,
            residual_median: std::f64::consts::PI / 7.0,
            inlier_fraction_histogram: [0.1; 10],
            ..PsStats::default()
        };
        let back: SolveAnswer =
            serde_json::from_str(&SolveAnswer::json(&stats).expect("json")).expect("parse");
        assert_eq!(back.version, JSON_VERSION);
        assert_eq!(
            back.stats.inliers_mean.to_bits(),
            stats.inliers_mean.to_bits()
        );
        assert_eq!(back.stats, stats);
    }
}
