//! What happened to each unit: one record file per writer (a Slurm array
//! task, or the local run) under `RESULTS/batch-state/RUN/`, a JSON line
//! per unit, appended and synced as each unit ends. Writers never share a
//! file, so no locking is needed on a cluster's shared filesystem; a line
//! torn by a kill is ignored when read.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::plan::Plan;
use wedgelight_core::Error;

pub const STATE_DIR: &str = "batch-state";

/// How a unit ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    Done,
    Skipped,
    Failed,
}

/// One line of a record file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub run: String,
    /// Index into the plan's units.
    pub unit: usize,
    pub outcome: Outcome,
    /// Why it failed, or why it was skipped (one sentence).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub seconds: f64,
    /// Warnings in the unit's report.json (a done unit).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub warnings: usize,
    /// Which writer: `local` or the array task's number.
    pub task: String,
}

#[allow(clippy::trivially_copy_pass_by_ref)] // serde's skip_serializing_if passes a reference
fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// The folder of this run's record files.
#[must_use]
pub fn run_dir(results: &Path, run_id: &str) -> PathBuf {
    results.join(STATE_DIR).join(run_id)
}

/// Whether `dir` is an earlier run's record folder: a folder (not a link)
/// of nothing but the files a run records. Anything else there is kept.
fn is_run_record(dir: &Path) -> bool {
    let ours = |name: &str| {
        let name = name
            .strip_prefix('.')
            .and_then(|n| n.strip_suffix(".tmp"))
            .unwrap_or(name);
        name == super::publish::OUTCOME_NAME
            || name
                .strip_prefix("task-")
                .and_then(|n| n.strip_suffix(".jsonl"))
                .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
    };
    std::fs::symlink_metadata(dir).is_ok_and(|m| m.is_dir())
        && std::fs::read_dir(dir).is_ok_and(|entries| {
            entries.flatten().all(|e| {
                e.file_type().is_ok_and(|t| t.is_file()) && ours(&e.file_name().to_string_lossy())
            })
        })
}

/// Makes this run's record folder, removing those of earlier runs (their
/// results stand in the result folders' reports, not here).
pub fn start_run(results: &Path, run_id: &str) -> Result<PathBuf, Error> {
    let root = results.join(STATE_DIR);
    if let Ok(entries) = std::fs::read_dir(&root) {
        for e in entries.flatten() {
            if e.file_name() != run_id && is_run_record(&e.path()) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    let dir = run_dir(results, run_id);
    std::fs::create_dir_all(&dir)
        .map_err(|e| Error::new(format!("{} cannot be created: {e}", dir.display())))?;
    Ok(dir)
}

/// Appends records to one writer's file.
#[derive(Debug)]
pub struct Writer {
    file: std::fs::File,
    path: PathBuf,
    run: String,
    task: String,
}

impl Writer {
    pub fn open(plan: &Plan, task: &str) -> Result<Self, Error> {
        let dir = run_dir(&plan.results, &plan.run_id);
        std::fs::create_dir_all(&dir)
            .map_err(|e| Error::new(format!("{} cannot be created: {e}", dir.display())))?;
        let path = dir.join(format!("task-{task}.jsonl"));
        let file = std::fs::File::options()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| Error::new(format!("{} cannot be opened: {e}", path.display())))?;
        Ok(Self {
            file,
            path,
            run: plan.run_id.clone(),
            task: task.to_owned(),
        })
    }

    /// Appends one record as one write, synced.
    pub fn record(
        &mut self,
        unit: usize,
        outcome: Outcome,
        reason: Option<String>,
        seconds: f64,
        warnings: usize,
    ) -> Result<(), Error> {
        let record = Record {
            run: self.run.clone(),
            unit,
            outcome,
            reason,
            seconds,
            warnings,
            task: self.task.clone(),
        };
        let mut line = serde_json::to_vec(&record)
            .map_err(|e| Error::new(format!("a batch record cannot be encoded: {e}")))?;
        line.push(b'\n');
        self.file
            .write_all(&line)
            .and_then(|()| self.file.sync_data())
            .map_err(|e| Error::new(format!("{} cannot be written: {e}", self.path.display())))
    }
}

/// The records of one record file, in order: each line that is a whole
/// record; a torn or foreign line (a kill mid-write, bytes that are not
/// UTF-8) is skipped by itself.
pub fn parse_records(bytes: &[u8]) -> impl Iterator<Item = Record> + '_ {
    bytes
        .split(|&b| b == b'\n')
        .filter_map(|line| serde_json::from_slice::<Record>(line).ok())
}

/// Every record of this run, from every writer's file; the last record of
/// a unit wins.
#[must_use]
pub fn read_records(plan: &Plan) -> Vec<Option<Record>> {
    let mut by_unit: Vec<Option<Record>> = vec![None; plan.units.len()];
    let dir = run_dir(&plan.results, &plan.run_id);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return by_unit;
    };
    let mut files: Vec<PathBuf> = entries.flatten().map(|e| e.path()).collect();
    files.sort();
    for path in files {
        // Bytes, not text: a line torn inside a multi-byte character must
        // cost that line alone, not the file.
        let Ok(bytes) = std::fs::read(&path) else {
            continue;
        };
        for r in parse_records(&bytes) {
            if r.run == plan.run_id && r.unit < by_unit.len() {
                let slot = r.unit;
                // A task run again (Slurm requeues after a node failure)
                // finds its units up to date: they were still done in
                // this run, and their web editions still need refreshing.
                let redone = r.outcome == Outcome::Skipped
                    && by_unit[slot]
                        .as_ref()
                        .is_some_and(|o| o.outcome == Outcome::Done);
                if !redone {
                    by_unit[slot] = Some(r);
                }
            }
        }
    }
    by_unit
}

/// Where a batch stands.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    pub units: usize,
    pub done: usize,
    /// Up to date at planning, or found so by a task.
    pub skipped: usize,
    pub failed: Vec<(PathBuf, String)>,
    /// To do and not recorded yet.
    pub pending: Vec<PathBuf>,
    /// The same units, as indices into the plan's units.
    pub pending_units: Vec<usize>,
    /// Seconds of the units done, summed.
    pub done_s: f64,
    /// Units done whose report.json holds warnings.
    pub with_warnings: usize,
}

impl Summary {
    #[must_use]
    pub fn of(plan: &Plan) -> Self {
        let records = read_records(plan);
        let mut s = Self {
            units: plan.units.len(),
            ..Self::default()
        };
        for (index, (unit, record)) in plan.units.iter().zip(records).enumerate() {
            match record {
                Some(r) => match r.outcome {
                    Outcome::Done => {
                        s.done += 1;
                        s.done_s += r.seconds;
                        s.with_warnings += usize::from(r.warnings > 0);
                    }
                    Outcome::Skipped => s.skipped += 1,
                    Outcome::Failed => s.failed.push((
                        unit.result.clone(),
                        r.reason.unwrap_or_else(|| "no reason recorded".to_owned()),
                    )),
                },
                None if !unit.todo => s.skipped += 1,
                None => {
                    s.pending.push(unit.result.clone());
                    s.pending_units.push(index);
                }
            }
        }
        s
    }

    /// Units that ended (done, skipped or failed).
    #[must_use]
    pub fn ended(&self) -> usize {
        self.done + self.skipped + self.failed.len()
    }

    /// The summary as a person reads it. `not_run` when nothing more will
    /// run: why the units still to do were not (they are then listed).
    #[must_use]
    pub fn text(&self, results: &Path, not_run: Option<&str>) -> String {
        let mut out = format!(
            "{} units in {}: {} done, {} skipped (up to date), {} failed, {} {}.\n",
            self.units,
            results.display(),
            self.done,
            self.skipped,
            self.failed.len(),
            self.pending.len(),
            if not_run.is_some() {
                "not run"
            } else {
                "pending"
            }
        );
        if self.done > 0 {
            out.push_str(&format!(
                "The units done took {:.1} s each on average.\n",
                self.done_s / self.done as f64
            ));
        }
        if self.with_warnings > 0 {
            out.push_str(&format!(
                "{} of the units done have warnings; each report.json lists its own.\n",
                self.with_warnings
            ));
        }
        if !self.failed.is_empty() {
            out.push_str("Failed:\n");
            for (path, reason) in &self.failed {
                out.push_str(&format!("  {}: {reason}\n", path.display()));
            }
        }
        if let Some(why) = not_run.filter(|_| !self.pending.is_empty()) {
            out.push_str(&format!("Not run ({why}):\n"));
            for path in self.pending.iter().take(20) {
                out.push_str(&format!("  {}\n", path.display()));
            }
            if self.pending.len() > 20 {
                out.push_str(&format!("  and {} more\n", self.pending.len() - 20));
            }
        }
        out
    }

    /// An error when a unit failed, or did not run and nothing more will.
    pub fn verdict(&self, results: &Path, stopped: bool) -> Result<(), Error> {
        let not_run = if stopped { self.pending.len() } else { 0 };
        if self.failed.is_empty() && not_run == 0 {
            return Ok(());
        }
        Err(Error::new(format!(
            "{} of {} units of the batch in {} failed or did not run; the summary above names them",
            self.failed.len() + not_run,
            self.units,
            results.display()
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::discover::UnitKind;

    fn plan(dir: &Path) -> Plan {
        let unit = |name: &str, todo| crate::plan::PlanUnit {
            input: dir.join(name),
            kind: UnitKind::Lp,
            result: PathBuf::from(name),
            files: 1,
            bytes: 1,
            fingerprint: String::new(),
            todo,
            why: String::new(),
            problem: None,
        };
        Plan {
            format: crate::plan::FORMAT.into(),
            version: crate::plan::VERSION,
            run_id: "run-1".into(),
            created: String::new(),
            wedgelight_version: crate::plan::WEDGELIGHT_VERSION.into(),
            roots: vec![],
            results: dir.to_path_buf(),
            process: wedgelight_core::pipeline::ProcessOptions::default(),
            options_digest: String::new(),
            memory_limit_bytes: 1 << 30,
            threads: 1,
            tasks: 2,
            publish: false,
            slurm: false,
            redo: false,
            units: vec![
                unit("a", true),
                unit("b", true),
                unit("c", false),
                unit("d", true),
            ],
            ignored: vec![],
        }
    }

    #[test]
    fn records_of_every_writer_make_the_summary_and_a_torn_line_is_ignored() {
        let dir = tempfile::tempdir().unwrap();
        let plan = plan(dir.path());
        start_run(dir.path(), &plan.run_id).unwrap();
        let mut t0 = Writer::open(&plan, "0").unwrap();
        let mut t1 = Writer::open(&plan, "1").unwrap();
        t0.record(0, Outcome::Done, None, 2.0, 1).unwrap();
        t1.record(
            1,
            Outcome::Failed,
            Some("frame x.png is cut short".into()),
            0.5,
            0,
        )
        .unwrap();
        // A kill in the middle of a write, and a record of an older run.
        let path = run_dir(dir.path(), &plan.run_id).join("task-1.jsonl");
        let mut f = std::fs::File::options().append(true).open(&path).unwrap();
        f.write_all(br#"{"run":"run-0","unit":3,"outcome":"done","seconds":1,"task":"1"}"#)
            .unwrap();
        f.write_all(b"\n{\"run\":\"run-1\",\"unit\":3,\"outc")
            .unwrap();
        let s = Summary::of(&plan);
        assert_eq!(
            (s.done, s.skipped, s.failed.len(), s.pending.len()),
            (1, 1, 1, 1)
        );
        assert_eq!(s.failed[0].0, Path::new("b"));
        let text = s.text(dir.path(), Some("its task ended"));
        assert!(
            text.contains("1 done, 1 skipped (up to date), 1 failed, 1 not run."),
            "{text}"
        );
        assert!(text.contains("  b: frame x.png is cut short"), "{text}");
        assert!(text.contains("Not run (its task ended):\n  d\n"), "{text}");
        assert!(s.verdict(dir.path(), true).is_err());
        assert!(text.contains("1 of the units done have warnings"), "{text}");
        // A new run forgets the old records.
        start_run(dir.path(), "run-2").unwrap();
        assert!(!run_dir(dir.path(), &plan.run_id).exists());
    }

    #[test]
    fn a_line_torn_inside_a_character_costs_that_line_alone() {
        let dir = tempfile::tempdir().unwrap();
        let plan = plan(dir.path());
        start_run(dir.path(), &plan.run_id).unwrap();
        let mut w = Writer::open(&plan, "0").unwrap();
        w.record(0, Outcome::Done, None, 1.0, 0).unwrap();
        w.record(
            1,
            Outcome::Failed,
            Some("tablette é.png is cut short".into()),
            1.0,
            0,
        )
        .unwrap();
        // The next record killed after the first byte of "é" (0xC3 0xA9).
        let path = run_dir(dir.path(), &plan.run_id).join("task-0.jsonl");
        let torn = br#"{"run":"run-1","unit":3,"outcome":"failed","reason":"tablette "#;
        let mut f = std::fs::File::options().append(true).open(&path).unwrap();
        f.write_all(torn).unwrap();
        f.write_all(&[0xC3]).unwrap();
        let s = Summary::of(&plan);
        assert_eq!(
            (s.done, s.skipped, s.failed.len(), s.pending.len()),
            (1, 1, 1, 1)
        );
        assert_eq!(s.failed[0].1, "tablette é.png is cut short");
        // Invalid bytes inside a line, and a line of bytes alone.
        let mut bytes = std::fs::read(&path).unwrap();
        bytes.extend_from_slice(b"\n\xff\xfe\n");
        bytes.extend_from_slice(
            br#"{"run":"run-1","unit":3,"outcome":"done","seconds":1,"task":"0"}"#,
        );
        let units: Vec<usize> = parse_records(&bytes).map(|r| r.unit).collect();
        assert_eq!(units, [0, 1, 3]);
    }
}
