//! The plan, `RESULTS/batch.json`: every unit with the fingerprint of its
//! inputs and whether it is up to date, and the options they are processed
//! with. A Slurm task reads it to find its slice; a rerun compares with it.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::discover::{Found, Ignored, UnitKind};
use super::fingerprint::{self, Fingerprint};
use wedgelight_core::pipeline::{CalibrationSource, ProcessOptions};
use wedgelight_core::Error;

pub const PLAN_NAME: &str = "batch.json";
pub const FORMAT: &str = "wedgelight-batch-plan";
/// 2: `process` holds the core's `ProcessOptions`; a plan of version 1
/// (the flags of `process`) is read too ([`super::plan_v1`]).
pub const VERSION: u32 = 2;
/// This build's version, which a result must have been made by to be up to date.
pub const WEDGELIGHT_VERSION: &str = env!("CARGO_PKG_VERSION");

/// `RESULTS/batch.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Plan {
    pub format: String,
    pub version: u32,
    /// Names this run: task records of other runs are not counted.
    pub run_id: String,
    pub created: String,
    pub wedgelight_version: String,
    pub roots: Vec<PathBuf>,
    /// Absolute.
    pub results: PathBuf,
    /// What each unit is processed with (paths absolute).
    pub process: ProcessOptions,
    /// SHA-256 over the flags that change results and the files they name.
    pub options_digest: String,
    /// Each unit's share of the memory budget (`process --memory-limit`).
    pub memory_limit_bytes: u64,
    /// Each unit's share of the cores.
    pub threads: usize,
    /// How many slices the units to do are dealt into (Slurm array tasks; 1 locally).
    pub tasks: usize,
    /// Refresh the web editions of the tablets whose units are done.
    pub publish: bool,
    /// Planned for Slurm: without a job record the plan was not submitted.
    #[serde(default)]
    pub slurm: bool,
    /// `--redo`: every unit is processed, up to date or not.
    #[serde(default)]
    pub redo: bool,
    pub units: Vec<PlanUnit>,
    pub ignored: Vec<Ignored>,
}

/// What every version of a plan starts with.
#[derive(Deserialize)]
struct PlanHead {
    #[serde(default)]
    format: String,
    #[serde(default)]
    version: u32,
}

/// One unit of the plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanUnit {
    pub input: PathBuf,
    pub kind: UnitKind,
    /// Relative to the results folder.
    pub result: PathBuf,
    pub files: usize,
    pub bytes: u64,
    pub fingerprint: String,
    /// Whether it needs processing (else it is up to date and skipped).
    pub todo: bool,
    /// Why it is to do, or `up to date`.
    pub why: String,
    /// A failure that shows already; the unit is still tried.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub problem: Option<String>,
}

/// Whether a result folder holds a result of these inputs and options.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Standing {
    UpToDate,
    /// To do, and why (one phrase).
    ToDo(String),
}

/// Reads what a result folder's `report.json` records, against the
/// fingerprint of the inputs now and the options digest.
#[must_use]
pub fn standing(result_dir: &Path, fingerprint: &str, options_digest: &str) -> Standing {
    let Ok(text) = std::fs::read(result_dir.join("report.json")) else {
        return Standing::ToDo("no result yet".to_owned());
    };
    let Ok(report) = serde_json::from_slice::<Value>(&text) else {
        return Standing::ToDo("its report.json cannot be read".to_owned());
    };
    let version = report.get("wedgelight_version").and_then(Value::as_str);
    if version != Some(WEDGELIGHT_VERSION) {
        return Standing::ToDo(format!(
            "made by Wedgelight {}",
            version.unwrap_or("of unknown version")
        ));
    }
    let stamp = report.get("batch");
    let field = |name: &str| stamp.and_then(|b| b.get(name)).and_then(Value::as_str);
    if stamp.is_none() {
        return Standing::ToDo("made outside a batch, with options not recorded".to_owned());
    }
    if field("input_fingerprint") != Some(fingerprint) {
        return Standing::ToDo("its inputs changed".to_owned());
    }
    if field("options_digest") != Some(options_digest) {
        return Standing::ToDo("the options changed".to_owned());
    }
    Standing::UpToDate
}

/// The options as a plan records them: paths absolute (tasks may start in
/// another folder).
pub fn normalised(options: &ProcessOptions) -> Result<ProcessOptions, Error> {
    let abs = |p: &Path| -> Result<PathBuf, Error> {
        std::path::absolute(p)
            .map_err(|e| Error::new(format!("{} cannot be found: {e}", p.display())))
    };
    let opt = |p: &Option<PathBuf>| p.as_deref().map(abs).transpose();
    let mut o = options.clone();
    o.calibration = options
        .calibration
        .as_ref()
        .map(|c| abs(c.path()).map(|p| c.with_path(p)))
        .transpose()?;
    o.mask = opt(&options.mask)?;
    o.dome_geometry = opt(&options.dome_geometry)?;
    // `$TMPDIR` and the like are expanded by each task, on its node.
    if !options
        .scratch_dir
        .as_ref()
        .is_some_and(|d| d.to_string_lossy().starts_with('$'))
    {
        o.scratch_dir = opt(&options.scratch_dir)?;
    }
    o.plugins.plugin_dirs = options
        .plugins
        .plugin_dirs
        .iter()
        .map(|d| abs(d))
        .collect::<Result<_, _>>()?;
    Ok(o)
}

/// SHA-256 over what changes results: the options but for the memory
/// limit, the scratch folder and `force`, the stats of the files they name
/// (a white-sheet folder as a light file and its images), and the plugins
/// this process loads (id, version, file size and time).
#[must_use]
pub fn options_digest(
    options: &ProcessOptions,
    host: &wedgelight_plugin_api::PluginHost,
) -> String {
    // The files the options name count by what they hold, not by how their
    // paths are spelled: the same white sheet given as `../white/` or from
    // another mount redoes nothing.
    let mut o = options.clone();
    o.memory_limit_bytes = None;
    o.scratch_dir = None;
    // Says what may be replaced, not what a result holds.
    o.force = false;
    let mut named = vec![
        ("mask", o.mask.take()),
        ("dome-geometry", o.dome_geometry.take()),
    ];
    let mut white = None;
    if let Some(c) = &o.calibration {
        match c {
            CalibrationSource::WhiteSheet { folder, .. } => white = Some(folder.clone()),
            CalibrationSource::File(p) => named.push(("calibration", Some(p.clone()))),
            CalibrationSource::Intensities(p) => named.push(("light-intensities", Some(p.clone()))),
        }
        o.calibration = Some(c.with_path(PathBuf::new()));
    }
    o.plugins.plugin_dirs.clear();
    let mut text = serde_json::to_string(&o).unwrap_or_default();
    text.push('\n');
    text.push_str(WEDGELIGHT_VERSION);
    text.push('\n');
    for (what, path) in named {
        if let Some(p) = path {
            text.push_str(&format!("{what} {:?}\n", fingerprint::stat(&p)));
        }
    }
    if let Some(white) = white {
        let lp = wedgelight_core::pipeline::resolve_lp(&white, "white-sheet folder");
        let fp = lp.map(|lp| fingerprint::of_light_file(&lp).digest);
        text.push_str(&format!("white {:?}\n", fp.ok()));
    }
    for p in &host.plugins {
        text.push_str(&format!(
            "plugin {} {} {:?}\n",
            p.id,
            p.version,
            fingerprint::stat(&p.path)
        ));
    }
    wedgelight_processing::capture::sha256_hex(text.as_bytes())
}

/// The units as they stand: fingerprints and standings, in parallel (a
/// stat per input file and a read of each manifest, `.lp` and report).
#[must_use]
pub fn assess(found: Vec<Found>, results: &Path, options_digest: &str) -> Vec<PlanUnit> {
    found
        .into_par_iter()
        .map(|f| {
            let fp = fingerprint::of_unit(&f.input, f.kind);
            let (todo, why) = match standing(&results.join(&f.result), &fp.digest, options_digest) {
                Standing::UpToDate => (false, "up to date".to_owned()),
                Standing::ToDo(why) => (true, why),
            };
            let Fingerprint {
                digest,
                files,
                bytes,
                problem,
            } = fp;
            PlanUnit {
                input: f.input,
                kind: f.kind,
                result: f.result,
                files,
                bytes,
                fingerprint: digest,
                todo,
                why,
                problem,
            }
        })
        .collect()
}

impl Plan {
    #[must_use]
    pub fn path(results: &Path) -> PathBuf {
        results.join(PLAN_NAME)
    }

    /// Indices (into `units`) of the units to do.
    #[must_use]
    pub fn todo(&self) -> Vec<usize> {
        (0..self.units.len())
            .filter(|&i| self.units[i].todo)
            .collect()
    }

    /// The units that task `task` of `tasks` takes: every `tasks`-th unit to
    /// do, starting at its own number, so that a run of large tablets is
    /// spread over the tasks.
    #[must_use]
    pub fn slice(&self, task: usize) -> Vec<usize> {
        if task >= self.tasks.max(1) {
            return Vec::new();
        }
        self.todo()
            .into_iter()
            .skip(task)
            .step_by(self.tasks.max(1))
            .collect()
    }

    /// Writes the plan atomically.
    pub fn write(&self) -> Result<PathBuf, Error> {
        let path = Self::path(&self.results);
        // Replaces only a plan (of any version): a `batch.json` of the
        // user's in a results folder they already had is kept.
        if let Ok(meta) = std::fs::symlink_metadata(&path) {
            let ours = meta.is_file()
                && meta.len() <= 1 << 30
                && std::fs::read(&path)
                    .ok()
                    .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
                    .is_some_and(|v| {
                        v.get("format").and_then(serde_json::Value::as_str) == Some(FORMAT)
                    });
            if !ours {
                return Err(Error::options(format!(
                    "{} is not a batch plan Wedgelight wrote; move it away or choose another --out",
                    path.display()
                )));
            }
        }
        let json = serde_json::to_vec_pretty(self)
            .map_err(|e| Error::new(format!("the batch plan cannot be encoded: {e}")))?;
        wedgelight_processing::capture::write_atomic(&path, &json)
            .map_err(|e| Error::new(format!("{} cannot be written: {e}", path.display())))?;
        Ok(path)
    }

    /// Reads a plan, refusing one of another format, version or build.
    pub fn read(path: &Path) -> Result<Self, Error> {
        let bytes = std::fs::read(path).map_err(|e| {
            Error::new(format!("batch plan {} cannot be read: {e}", path.display()))
        })?;
        let plan = Self::parse(&bytes, path)?;
        plan.check_places(path)?;
        Ok(plan)
    }

    /// The plan in `bytes` (read from `path`, for the sentences), checked
    /// for its format and version; a pure function: the places it names
    /// are checked by [`Plan::read`].
    pub fn parse(bytes: &[u8], path: &Path) -> Result<Self, Error> {
        let invalid = |e: &dyn std::fmt::Display| {
            Error::new(format!("batch plan {} is not valid: {e}", path.display()))
        };
        let head: PlanHead = serde_json::from_slice(bytes).map_err(|e| invalid(&e))?;
        let plan: Self = if head.format == FORMAT && head.version == 1 {
            super::plan_v1::parse(bytes, path)?
        } else {
            serde_json::from_slice(bytes).map_err(|e| invalid(&e))?
        };
        if plan.format != FORMAT || plan.version != VERSION {
            return Err(Error::new(format!(
                "{} is not a batch plan of this version ({} {}, want {FORMAT} {VERSION})",
                path.display(),
                plan.format,
                plan.version
            )));
        }
        if plan.wedgelight_version != WEDGELIGHT_VERSION {
            return Err(Error::new(format!(
                "batch plan {} was made by Wedgelight {}, and this is {WEDGELIGHT_VERSION}: plan the batch again with this build",
                path.display(),
                plan.wedgelight_version
            )));
        }
        Ok(plan)
    }

    /// Refuses a plan that would put results outside its own folder: its
    /// `results` is not the folder the plan is in, or a unit's result is
    /// not a relative path below it (absolute, `..`).
    fn check_places(&self, path: &Path) -> Result<(), Error> {
        let folder = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let same = std::fs::canonicalize(folder)
            .ok()
            .is_some_and(|f| std::fs::canonicalize(&self.results).is_ok_and(|r| r == f));
        if !same {
            return Err(Error::new(format!(
                "batch plan {} gives its results folder as {}, which is not the folder it is in; plan the batch again",
                path.display(),
                self.results.display()
            )));
        }
        for u in &self.units {
            if !is_below(&u.result) {
                return Err(Error::new(format!(
                    "batch plan {} puts a unit's result at {}, which is not a folder inside {}; plan the batch again",
                    path.display(),
                    u.result.display(),
                    self.results.display()
                )));
            }
        }
        Ok(())
    }

    /// Where unit `index`'s result goes: inside the results folder, and
    /// reached through no link (which could lead anywhere).
    pub fn unit_dir(&self, index: usize) -> Result<PathBuf, String> {
        let unit = &self.units[index];
        if !is_below(&unit.result) {
            return Err(format!(
                "its result {} is not a folder inside {}",
                unit.result.display(),
                self.results.display()
            ));
        }
        let mut dir = self.results.clone();
        for part in unit.result.components() {
            dir.push(part);
            match std::fs::symlink_metadata(&dir) {
                Ok(m) if m.file_type().is_symlink() => {
                    return Err(format!(
                        "{} is a link, and a unit's result is written only inside {}",
                        dir.display(),
                        self.results.display()
                    ));
                }
                Ok(_) => {}
                // Not made yet: nothing below it can be a link.
                Err(_) => break,
            }
        }
        Ok(self.results.join(&unit.result))
    }
}

/// A relative path of plain names only: no root, no `.` or `..`.
fn is_below(result: &Path) -> bool {
    result.components().next().is_some()
        && result
            .components()
            .all(|c| matches!(c, std::path::Component::Normal(_)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_seed_plans_of_both_versions_are_read() {
        let v1 = include_str!("../../../tests/fuzz-corpus/batch_plan/local.json");
        let v2 = include_str!("../../../tests/fuzz-corpus/batch_plan/local_v2.json");
        let old = Plan::parse(v1.as_bytes(), Path::new("v1.json")).expect("version 1");
        assert_eq!(old.version, VERSION);
        assert_eq!(old.process, ProcessOptions::default());
        let new = Plan::parse(v2.as_bytes(), Path::new("v2.json")).expect("version 2");
        assert_eq!(new.process.white(), Some(Path::new("/archive/white")));
        assert_eq!(
            new.process.ptm,
            Some(wedgelight_core::pipeline::PtmRequest::JpegLrgb {
                quality: 90,
                references: true
            })
        );
        assert_eq!(new.units, old.units);
        let v3 = v2.replace("\"version\": 2", "\"version\": 3");
        let e = Plan::parse(v3.as_bytes(), Path::new("v3.json")).expect_err("version 3");
        assert!(
            e.to_string().contains("not a batch plan of this version"),
            "{e}"
        );
    }

    #[test]
    fn a_result_is_up_to_date_only_with_the_same_version_inputs_and_options() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        assert_eq!(
            standing(d, "f", "o"),
            Standing::ToDo("no result yet".into())
        );
        let write = |v: &str, batch: &str| {
            std::fs::write(
                d.join("report.json"),
                format!(r#"{{"wedgelight_version":"{v}"{batch}}}"#),
            )
            .unwrap();
        };
        write(
            WEDGELIGHT_VERSION,
            r#","batch":{"input_fingerprint":"f","options_digest":"o"}"#,
        );
        assert_eq!(standing(d, "f", "o"), Standing::UpToDate);
        assert_eq!(
            standing(d, "g", "o"),
            Standing::ToDo("its inputs changed".into())
        );
        assert_eq!(
            standing(d, "f", "p"),
            Standing::ToDo("the options changed".into())
        );
        write(
            "0.0.1",
            r#","batch":{"input_fingerprint":"f","options_digest":"o"}"#,
        );
        assert_eq!(
            standing(d, "f", "o"),
            Standing::ToDo("made by Wedgelight 0.0.1".into())
        );
        write(WEDGELIGHT_VERSION, "");
        assert!(matches!(standing(d, "f", "o"), Standing::ToDo(w) if w.contains("outside")));
        std::fs::write(d.join("report.json"), "{").unwrap();
        assert!(matches!(standing(d, "f", "o"), Standing::ToDo(w) if w.contains("cannot be read")));
    }

    fn unit(todo: bool) -> PlanUnit {
        PlanUnit {
            input: PathBuf::from("/archive/BM 1/obverse"),
            kind: UnitKind::Capture,
            result: PathBuf::from("BM 1/obverse"),
            files: 3,
            bytes: 1234,
            fingerprint: "ab".repeat(32),
            todo,
            why: "no result yet".into(),
            problem: None,
        }
    }

    fn sample_plan(units: Vec<PlanUnit>, tasks: usize) -> Plan {
        Plan {
            format: FORMAT.into(),
            version: VERSION,
            run_id: "20261220T101500Z-42".into(),
            created: String::new(),
            wedgelight_version: WEDGELIGHT_VERSION.into(),
            roots: vec![PathBuf::from("/archive")],
            results: PathBuf::from("/results"),
            process: ProcessOptions::default(),
            options_digest: "cd".repeat(32),
            memory_limit_bytes: 1 << 30,
            threads: 4,
            tasks,
            publish: false,
            slurm: false,
            redo: false,
            units,
            ignored: vec![],
        }
    }

    proptest::proptest! {
        /// A plan cut short or with a byte changed is read or refused in
        /// one sentence naming the file, never a panic.
        #[test]
        fn damaged_plans_are_refused_in_one_sentence(cut in 0usize..4000, at in 0usize..4000, byte in 0u8..=255) {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join(PLAN_NAME);
            let mut plan = sample_plan(vec![unit(true), unit(false)], 2);
            plan.results = dir.path().to_path_buf();
            let mut bytes = serde_json::to_vec_pretty(&plan).unwrap();
            if at < bytes.len() {
                bytes[at] = byte;
            }
            bytes.truncate(cut.min(bytes.len()));
            std::fs::write(&path, &bytes).unwrap();
            match Plan::read(&path) {
                Ok(plan) => proptest::prop_assert_eq!(plan.units.len(), 2),
                Err(e) => {
                    let text = e.to_string();
                    proptest::prop_assert!(text.contains(&path.display().to_string()), "{}", text);
                    proptest::prop_assert!(!text.contains('\n'), "{}", text);
                }
            }
        }
    }

    #[test]
    fn a_plan_that_puts_results_outside_its_folder_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let results = dir.path().join("results");
        std::fs::create_dir(&results).unwrap();
        let path = results.join(PLAN_NAME);
        let write = |plan: &Plan| std::fs::write(&path, serde_json::to_vec(plan).unwrap()).unwrap();
        let mut plan = sample_plan(vec![unit(true)], 1);
        plan.results.clone_from(&results);
        write(&plan);
        assert!(Plan::read(&path).is_ok());
        for bad in ["/home/user", "../outside", "BM 1/../../outside", ""] {
            plan.units[0].result = PathBuf::from(bad);
            write(&plan);
            let e = Plan::read(&path).unwrap_err().to_string();
            assert!(e.contains("not a folder inside"), "{bad}: {e}");
        }
        plan.units[0].result = PathBuf::from("BM 1/obverse");
        plan.results = dir.path().to_path_buf();
        write(&plan);
        let e = Plan::read(&path).unwrap_err().to_string();
        assert!(e.contains("not the folder it is in"), "{e}");
        // A link inside the results folder leads elsewhere.
        plan.results.clone_from(&results);
        std::os::unix::fs::symlink(dir.path(), results.join("BM 1")).unwrap();
        let e = plan.unit_dir(0).unwrap_err();
        assert!(e.contains("is a link"), "{e}");
        std::fs::remove_file(results.join("BM 1")).unwrap();
        assert_eq!(plan.unit_dir(0).unwrap(), results.join("BM 1/obverse"));
    }

    #[test]
    fn slices_deal_the_units_to_do_round_the_tasks() {
        let plan = sample_plan(
            [true, false, true, true, true, false, true]
                .into_iter()
                .map(unit)
                .collect(),
            2,
        );
        assert_eq!(plan.slice(0), [0, 3, 6]);
        assert_eq!(plan.slice(1), [2, 4]);
        assert!(plan.slice(2).is_empty());
    }
}
