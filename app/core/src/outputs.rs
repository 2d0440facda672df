//! Writing results so that nothing half-written ever looks complete, and
//! so that nothing Wedgelight did not write is ever replaced or removed.
//!
//! Each output is written to a temporary of this run's own
//! (`.wedgelight-PID.NAME.tmp`, made anew, so never written through a
//! link); only when every output of a run is complete are they renamed
//! into place, `report.json` last. A failed run removes its temporaries
//! and leaves earlier results as they were; a run stopped part-way (even
//! by SIGKILL) leaves the folder without a `report.json`, so it never
//! looks complete.
//!
//! The one rule of ownership, kept here and nowhere else: a file in an
//! output folder is replaced or removed only when Wedgelight wrote it.
//! `report.json` records, under `provenance`, each output's size, time
//! and SHA-256. A file is ours when it is a plain file of a known output
//! name ([`OUTPUT_NAMES`]) whose size and time (or, where the time changed,
//! whose checksum) match a record; a report without that record (a
//! foreign or hand-made one, or one from before it was kept) vouches for
//! nothing. An input of the run is never replaced nor removed, even with
//! `--force`. A file of an output's name that is not ours is refused
//! unless `--force`, which replaces it (a link itself, never its target).
//! Outputs of an earlier run that this one does not write are removed
//! only when they are still ours. While the files are renamed,
//! `.wedgelight-commit.json` lists them, so that a run killed part-way
//! still knows them as its own the next time.

use std::fs::{self, Metadata, OpenOptions};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use wedgelight_processing::capture::{replace_atomic, sha256_file};

use crate::{Error, Sentence, Setting};

/// The report, which goes in last: its presence means a complete set.
pub const REPORT_NAME: &str = "report.json";

/// Every name Wedgelight writes in an output folder. Nothing of another
/// name is ever written, replaced or removed there.
pub const OUTPUT_NAMES: &[&str] = &[
    "normals.exr",
    "normals.png",
    "albedo.exr",
    "albedo.png",
    "mask.png",
    "calibration.json",
    "depth.exr",
    "mesh.ply",
    "mesh.obj",
    "tablet.rti",
    "tablet.ptm",
    "normals_ptm.exr",
    REPORT_NAME,
];

/// Lists the files of a commit while they are renamed; removed after.
const JOURNAL_NAME: &str = ".wedgelight-commit.json";
/// The temporary that shows the folder can be written.
const PROBE_NAME: &str = "write-test";
/// The mark of our own writing in a provenance record.
const WRITER: &str = "wedgelight";
/// A report or journal larger than this is none of ours (ours are kilobytes).
const RECORD_MAX_BYTES: u64 = 16 << 20;

/// What `report.json` records of the files a run wrote: the mark that
/// Wedgelight wrote them, and each one's size, time and checksum.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    /// Always `wedgelight`.
    pub writer: String,
    /// Names the run (time in ns and process id).
    pub run_id: String,
    /// Every output but `report.json` itself.
    pub files: Vec<FileRecord>,
}

/// One output as it was written.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileRecord {
    pub name: String,
    pub bytes: u64,
    /// Modification time, ns since the Unix epoch.
    pub modified_unix_ns: u64,
    pub sha256: String,
}

/// A file the run reads: never replaced or removed by its outputs.
#[derive(Debug, Clone)]
pub struct InputFile {
    pub path: PathBuf,
    /// What it is, for the sentence that refuses (the mask setting, `a frame`).
    pub what: Sentence,
}

/// What a run of outputs must respect.
#[derive(Debug, Clone, Default)]
pub struct Guard {
    /// The outputs the run means to write: checked before the long part.
    pub names: Vec<String>,
    pub inputs: Vec<InputFile>,
    /// `--force`: files of an output's name that Wedgelight did not write
    /// are replaced (inputs never are).
    pub force: bool,
}

/// A set of outputs staged in one folder.
#[derive(Debug)]
pub struct Staged {
    dir: PathBuf,
    /// `dir` with its links resolved, to compare with the inputs.
    canonical_dir: PathBuf,
    files: Vec<Staging>,
    committed: bool,
    /// This run made the folder: a failed run takes it away again if it is
    /// still empty, so that a bad input leaves nothing behind.
    created: bool,
    guard: Guard,
    input_ids: Vec<InputId>,
    run_id: String,
}

/// An input's place (its folder resolved) and identity (device, inode).
type InputId = (Option<PathBuf>, Option<(u64, u64)>);

#[derive(Debug)]
struct Staging {
    name: String,
    tmp: PathBuf,
    fin: PathBuf,
}

/// How a file of an output's name stands.
enum Standing {
    Absent,
    Ours,
    /// Not ours; why, when more than "not written by Wedgelight".
    Foreign(&'static str),
}

impl Staged {
    /// Creates `dir` if needed, checks that it can be written and that the
    /// outputs `guard` names may go there, before any long computation
    /// starts.
    pub fn new(dir: &Path, guard: Guard) -> Result<Self, Error> {
        let created = fs::symlink_metadata(dir).is_err();
        fs::create_dir_all(dir).map_err(|e| {
            Error::new(format!(
                "output folder {} cannot be created: {e}",
                dir.display()
            ))
        })?;
        let probe = dir.join(tmp_name(PROBE_NAME));
        let _ = fs::remove_file(&probe);
        OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&probe)
            .map_err(|e| {
                Error::new(format!(
                    "output folder {} cannot be written: {e}",
                    dir.display()
                ))
            })?;
        let _ = fs::remove_file(&probe);
        let canonical_dir = fs::canonicalize(dir).map_err(|e| {
            Error::new(format!(
                "output folder {} cannot be found: {e}",
                dir.display()
            ))
        })?;
        remove_stale_temporaries(dir);
        let input_ids = guard
            .inputs
            .iter()
            .map(|f| {
                (
                    place(&f.path),
                    fs::metadata(&f.path).ok().map(|m| identity(&m)),
                )
            })
            .collect();
        let run_id = format!(
            "{}-{}",
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos()),
            std::process::id()
        );
        let staged = Self {
            dir: dir.to_path_buf(),
            canonical_dir,
            files: Vec::new(),
            committed: false,
            created,
            guard,
            input_ids,
            run_id,
        };
        staged.check(&staged.guard.names)?;
        Ok(staged)
    }

    /// Writes one output through `write(temporary_path)`.
    pub fn stage<E: std::fmt::Display>(
        &mut self,
        name: &str,
        write: impl FnOnce(&Path) -> Result<(), E>,
    ) -> Result<(), Error> {
        if name == REPORT_NAME {
            return Err(Error::new(format!(
                "{} is written by the commit, not staged; this is a bug, please report it",
                self.dir.join(name).display()
            )));
        }
        self.stage_any(name, write)
    }

    /// Stages a text file.
    pub fn stage_text(&mut self, name: &str, text: &str) -> Result<(), Error> {
        self.stage(name, |p| fs::write(p, text))
    }

    fn stage_any<E: std::fmt::Display>(
        &mut self,
        name: &str,
        write: impl FnOnce(&Path) -> Result<(), E>,
    ) -> Result<(), Error> {
        let final_path = self.dir.join(name);
        if !OUTPUT_NAMES.contains(&name) || self.files.iter().any(|f| f.name == name) {
            return Err(Error::new(format!(
                "{} is not an output Wedgelight writes once per run; this is a bug, please report it",
                final_path.display()
            )));
        }
        if !self.guard.names.iter().any(|n| n == name) {
            // Not announced at the start: checked now instead.
            self.check(&[name.to_owned()])?;
        }
        let tmp = self.dir.join(tmp_name(name));
        // Made anew by us, so the writer never writes through a link.
        let _ = fs::remove_file(&tmp);
        let made = OpenOptions::new().write(true).create_new(true).open(&tmp);
        if let Err(e) = made
            .map(drop)
            .map_err(|e| e.to_string())
            .and_then(|()| write(&tmp).map_err(|e| e.to_string()))
        {
            let _ = fs::remove_file(&tmp);
            // Writers name the temporary path: say the final one, once.
            let prefix = format!("{} cannot be written: ", final_path.display());
            let inner = e.replace(
                &tmp.display().to_string(),
                &final_path.display().to_string(),
            );
            let inner = inner.strip_prefix(&prefix).unwrap_or(&inner).to_owned();
            return Err(Error::new(format!("{prefix}{inner}")));
        }
        self.files.push(Staging {
            name: name.to_owned(),
            tmp,
            fin: final_path,
        });
        Ok(())
    }

    /// Completes the set: records every staged output's size, time and
    /// checksum, has `report` make `report.json`'s text from that record,
    /// and renames everything into place, the report last.
    pub fn commit_with_report(
        mut self,
        report: impl FnOnce(Provenance) -> Result<String, Error>,
    ) -> Result<Vec<PathBuf>, Error> {
        let files = self
            .files
            .par_iter()
            .map(|f| record(&f.tmp, &f.name, &f.fin))
            .collect::<Result<Vec<_>, _>>()?;
        let text = report(Provenance {
            writer: WRITER.to_owned(),
            run_id: self.run_id.clone(),
            files: files.clone(),
        })?;
        self.stage_any(REPORT_NAME, |p| fs::write(p, &text))?;
        self.commit(files)
    }

    /// Renames every staged file into place, in staging order.
    ///
    /// Checked once more first (the folder may have changed during the
    /// run). The earlier `report.json` is removed before any output is
    /// replaced, and the new one goes in last; just before it, the
    /// outputs of the earlier run that this one does not write are removed
    /// when they are still ours and no input of this run.
    fn commit(mut self, new: Vec<FileRecord>) -> Result<Vec<PathBuf>, Error> {
        let names: Vec<String> = self.files.iter().map(|f| f.name.clone()).collect();
        let owned = self.check(&names)?;
        let mut journal = new;
        let mut stale = Vec::new();
        for name in OUTPUT_NAMES.iter().filter(|n| **n != REPORT_NAME) {
            let Some(r) = owned.record_of(&self.dir, name) else {
                continue;
            };
            journal.push(r.clone());
            let path = self.dir.join(name);
            if !names.iter().any(|n| n == name) && self.input_at(&path).is_none() {
                stale.push(path);
            }
        }
        self.write_journal(journal)?;
        let report = self.dir.join(REPORT_NAME);
        if fs::symlink_metadata(&report).is_ok() {
            fs::remove_file(&report)
                .map_err(|e| Error::new(format!("{} cannot be replaced: {e}", report.display())))?;
        }
        let mut done = Vec::new();
        for f in &self.files {
            if f.name == REPORT_NAME {
                remove_stale(&stale)?;
            }
            // Synced, renamed, the folder synced: a capture kit loses power.
            replace_atomic(&f.tmp, &f.fin)
                .map_err(|e| Error::new(format!("{} cannot be written: {e}", f.fin.display())))?;
            done.push(f.fin.clone());
        }
        self.committed = true;
        // Complete: the report now vouches for every file.
        let _ = fs::remove_file(self.dir.join(JOURNAL_NAME));
        Ok(done)
    }

    /// Writes the journal of a commit: the files it puts in place and
    /// those of ours already there.
    fn write_journal(&self, files: Vec<FileRecord>) -> Result<(), Error> {
        let path = self.dir.join(JOURNAL_NAME);
        let text = serde_json::json!({ "provenance": Provenance {
            writer: WRITER.to_owned(),
            run_id: self.run_id.clone(),
            files,
        }})
        .to_string();
        let tmp = self.dir.join(tmp_name(JOURNAL_NAME));
        let _ = fs::remove_file(&tmp);
        let written = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .and_then(|mut f| std::io::Write::write_all(&mut f, text.as_bytes()))
            .and_then(|()| replace_atomic(&tmp, &path));
        written.map_err(|e| {
            let _ = fs::remove_file(&tmp);
            Error::new(format!("{} cannot be written: {e}", path.display()))
        })
    }

    /// Refuses, in one sentence, outputs `names` that would replace an
    /// input of this run or a folder, or (without `--force`) files that
    /// Wedgelight did not write; returns what the folder holds of ours.
    fn check(&self, names: &[String]) -> Result<Owned, Error> {
        let owned = Owned::read(&self.dir);
        let mut foreign = Vec::new();
        for name in names {
            match self.standing(&owned, name)? {
                Standing::Absent | Standing::Ours => {}
                Standing::Foreign(why) => foreign.push(format!("{name}{why}")),
            }
        }
        if foreign.is_empty() || self.guard.force {
            return Ok(owned);
        }
        let (them, were) = if foreign.len() == 1 {
            ("it", "was")
        } else {
            ("them", "were")
        };
        Err(Error::new(crate::sentence!(
            format!(
                "output folder {} already holds {}, which Wedgelight did not write (or which {were} changed since); move {them} away, choose another ",
                self.dir.display(),
                join_and(&foreign)
            ),
            Setting::Out,
            " folder, or give ",
            Setting::Force,
            format!(" to replace {them}"),
        )))
    }

    fn standing(&self, owned: &Owned, name: &str) -> Result<Standing, Error> {
        let path = self.dir.join(name);
        if let Some(input) = self.input_at(&path) {
            return Err(Error::new(crate::sentence!(
                format!("{} is read by this run (", input.path.display()),
                input.what.clone(),
                format!(") and the output {name} would replace it; choose another "),
                Setting::Out,
                " folder",
            )));
        }
        let Ok(meta) = fs::symlink_metadata(&path) else {
            return Ok(Standing::Absent);
        };
        if meta.is_dir() {
            return Err(Error::new(format!(
                "{} cannot be written: a folder of that name is in the way",
                path.display()
            )));
        }
        if meta.file_type().is_symlink() {
            return Ok(Standing::Foreign(" (a link)"));
        }
        if !meta.is_file() {
            return Ok(Standing::Foreign(" (not a plain file)"));
        }
        let ours = if name == REPORT_NAME {
            owned.report_is_ours
        } else {
            owned.record_of(&self.dir, name).is_some()
        };
        Ok(if ours {
            Standing::Ours
        } else {
            Standing::Foreign("")
        })
    }

    /// The input of this run that `path` is: the same place, or the same
    /// file (a hard link, or a link to it).
    fn input_at(&self, path: &Path) -> Option<&InputFile> {
        let here = path.file_name().map(|n| self.canonical_dir.join(n));
        let ids: Vec<(u64, u64)> = [fs::symlink_metadata(path), fs::metadata(path)]
            .into_iter()
            .flatten()
            .map(|m| identity(&m))
            .collect();
        self.input_ids
            .iter()
            .position(|(at, id)| {
                (at.is_some() && *at == here) || id.is_some_and(|id| ids.contains(&id))
            })
            .map(|i| &self.guard.inputs[i])
    }
}

/// What an output folder holds of ours, as its report and a commit's
/// journal record it.
#[derive(Debug, Default)]
struct Owned {
    report_is_ours: bool,
    records: Vec<FileRecord>,
}

impl Owned {
    fn read(dir: &Path) -> Self {
        let mut owned = Self::default();
        if let Some(p) = read_provenance(&dir.join(REPORT_NAME)) {
            owned.report_is_ours = true;
            owned.records.extend(p.files);
        }
        if let Some(p) = read_provenance(&dir.join(JOURNAL_NAME)) {
            owned.records.extend(p.files);
        }
        owned.records.retain(|r| {
            r.name != REPORT_NAME
                && OUTPUT_NAMES.contains(&r.name.as_str())
                && r.sha256.len() == 64
                && r.sha256.bytes().all(|b| b.is_ascii_hexdigit())
        });
        owned
    }

    /// The record `dir/name` matches: a plain file of the recorded size,
    /// and time (or, when the time changed, as a copy's does, checksum).
    fn record_of(&self, dir: &Path, name: &str) -> Option<&FileRecord> {
        let path = dir.join(name);
        let meta = fs::symlink_metadata(&path).ok()?;
        if !meta.is_file() {
            return None;
        }
        let mut sized = self
            .records
            .iter()
            .filter(|r| r.name == name && r.bytes == meta.len())
            .peekable();
        sized.peek()?;
        let time = modified_ns(&meta);
        let sized: Vec<&FileRecord> = sized.collect();
        if let Some(r) = sized.iter().find(|r| r.modified_unix_ns == time) {
            return Some(r);
        }
        let (_, sum) = sha256_file(&path).ok()?;
        sized
            .into_iter()
            .find(|r| r.sha256.eq_ignore_ascii_case(&sum))
    }
}

/// The provenance record of one of our reports or journals; `None` for
/// anything else (missing, a link, too large, not JSON, not marked ours).
fn read_provenance(path: &Path) -> Option<Provenance> {
    let meta = fs::symlink_metadata(path).ok()?;
    if !meta.is_file() || meta.len() > RECORD_MAX_BYTES {
        return None;
    }
    let value: serde_json::Value = serde_json::from_slice(&fs::read(path).ok()?).ok()?;
    let p: Provenance = serde_json::from_value(value.get("provenance")?.clone()).ok()?;
    (p.writer == WRITER).then_some(p)
}

/// The record of a staged temporary, under its final name.
fn record(tmp: &Path, name: &str, fin: &Path) -> Result<FileRecord, Error> {
    let failed =
        |e: std::io::Error| Error::new(format!("{} cannot be written: {e}", fin.display()));
    let meta = fs::metadata(tmp).map_err(failed)?;
    let (bytes, sha256) = sha256_file(tmp).map_err(failed)?;
    Ok(FileRecord {
        name: name.to_owned(),
        bytes,
        modified_unix_ns: modified_ns(&meta),
        sha256,
    })
}

/// Removes earlier outputs (checked as ours just before); one already gone is fine.
fn remove_stale(paths: &[PathBuf]) -> Result<(), Error> {
    for path in paths {
        match fs::remove_file(path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(Error::new(format!(
                    "{} is left from an earlier run and cannot be removed: {e}",
                    path.display()
                )))
            }
        }
    }
    Ok(())
}

/// This process's temporary for `name`: hidden, its own, and ending in
/// `NAME.tmp` (image writers take the format from the name before `.tmp`).
fn tmp_name(name: &str) -> String {
    format!(".wedgelight-{}.{name}.tmp", std::process::id())
}

/// Removes the temporaries of runs that are no longer running (killed
/// part-way): only names of ours, only of processes gone.
fn remove_stale_temporaries(dir: &Path) {
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    for e in entries.filter_map(Result::ok) {
        let file_name = e.file_name();
        let Some(rest) = file_name
            .to_str()
            .and_then(|n| n.strip_prefix(".wedgelight-"))
            .and_then(|n| n.strip_suffix(".tmp"))
        else {
            continue;
        };
        let Some((pid, name)) = rest.split_once('.') else {
            continue;
        };
        let ours = OUTPUT_NAMES.contains(&name) || name == JOURNAL_NAME || name == PROBE_NAME;
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        let gone = pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists();
        if ours && gone {
            let _ = fs::remove_file(e.path());
        }
    }
}

/// `path` with its folder's links resolved (the name itself kept).
fn place(path: &Path) -> Option<PathBuf> {
    let name = path.file_name()?;
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    Some(fs::canonicalize(parent).ok()?.join(name))
}

fn identity(m: &Metadata) -> (u64, u64) {
    (m.dev(), m.ino())
}

fn modified_ns(m: &Metadata) -> u64 {
    u64::try_from(m.mtime()).unwrap_or(0) * 1_000_000_000
        + u64::try_from(m.mtime_nsec()).unwrap_or(0)
}

/// `a`, `a and b`, `a, b and c`.
fn join_and(items: &[String]) -> String {
    match items {
        [] => String::new(),
        [one] => one.clone(),
        [rest @ .., last] => format!("{} and {last}", rest.join(", ")),
    }
}

/// Refuses, in one sentence, to write the one file the user named
/// (`--out FILE`, a sidecar beside it) at `path` when it is a folder, an
/// input of this run (the same place, or the same file through a link or
/// a hard link), or an output of a `process` result folder that its report
/// vouches for (replacing it would leave the set unlike its report). Any
/// other file there the user asked for by name, and may be replaced.
pub fn check_named(path: &Path, inputs: &[InputFile]) -> Result<(), Error> {
    if fs::symlink_metadata(path).is_ok_and(|m| m.is_dir()) {
        return Err(Error::options(crate::sentence!(
            Setting::Out,
            format!(" {} is a folder; give the file to write", path.display()),
        )));
    }
    let here = place(path);
    let ids: Vec<(u64, u64)> = [fs::symlink_metadata(path), fs::metadata(path)]
        .into_iter()
        .flatten()
        .map(|m| identity(&m))
        .collect();
    for input in inputs {
        let same_place = here.is_some() && place(&input.path) == here;
        let same_file = [fs::symlink_metadata(&input.path), fs::metadata(&input.path)]
            .into_iter()
            .flatten()
            .any(|m| ids.contains(&identity(&m)));
        if same_place || same_file {
            return Err(Error::options(crate::sentence!(
                format!("{} is read by this run (", path.display()),
                input.what.clone(),
                ") and would be replaced by its output; choose another ",
                Setting::Out,
            )));
        }
    }
    let (Some(name), Some(dir)) = (path.file_name().and_then(|n| n.to_str()), path.parent()) else {
        return Ok(());
    };
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    // Case-folded: on a case-insensitive disk `Albedo.PNG` is `albedo.png`.
    let Some(output) = OUTPUT_NAMES.iter().find(|n| n.eq_ignore_ascii_case(name)) else {
        return Ok(());
    };
    // Another spelling is that output only where the disk folds case.
    let same = *output == name
        || fs::symlink_metadata(dir.join(output)).is_ok_and(|m| ids.contains(&identity(&m)));
    if !same {
        return Ok(());
    }
    let owned = Owned::read(dir);
    let ours = if *output == REPORT_NAME {
        owned.report_is_ours
    } else {
        owned.record_of(dir, output).is_some()
    };
    if ours {
        return Err(Error::options(crate::sentence!(
            format!(
                "{} is a result of `wedgelight process` listed in the report.json beside it, and replacing it would leave that result unlike its report; choose another ",
                path.display()
            ),
            Setting::Out,
        )));
    }
    Ok(())
}

/// Writes the one file the user named, checked by [`check_named`], through
/// `write(temporary)`: a temporary of this run's own beside it, renamed over
/// `path` only when complete, so a link there is replaced, never written
/// through, and a failed write leaves what was there.
pub fn write_named<E: std::fmt::Display>(
    path: &Path,
    inputs: &[InputFile],
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), Error> {
    check_named(path, inputs)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(tmp_name(&name));
    let _ = fs::remove_file(&tmp);
    let written = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&tmp)
        .map(drop)
        .map_err(|e| e.to_string())
        .and_then(|()| write(&tmp).map_err(|e| e.to_string()))
        .and_then(|()| replace_atomic(&tmp, path).map_err(|e| e.to_string()));
    written.map_err(|e| {
        let _ = fs::remove_file(&tmp);
        let prefix = format!("{} cannot be written: ", path.display());
        let inner = e.replace(&tmp.display().to_string(), &path.display().to_string());
        let inner = inner.strip_prefix(&prefix).unwrap_or(&inner).to_owned();
        Error::new(format!("{prefix}{inner}"))
    })
}

/// Refuses a sidecar (`IMAGE.json`, written beside the image the user
/// named but not named itself) where a file is that Wedgelight did not
/// write: ours is a plain JSON file whose `format` is `format`.
pub fn check_sidecar(path: &Path, format: &str, inputs: &[InputFile]) -> Result<(), Error> {
    check_named(path, inputs)?;
    let Ok(meta) = fs::symlink_metadata(path) else {
        return Ok(());
    };
    let ours = meta.is_file()
        && meta.len() <= RECORD_MAX_BYTES
        && fs::read(path)
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .is_some_and(|v| v.get("format").and_then(serde_json::Value::as_str) == Some(format));
    if ours {
        return Ok(());
    }
    Err(Error::options(crate::sentence!(
        format!("{} is where the sidecar of this ", path.display()),
        Setting::Out,
        " goes, and Wedgelight did not write it; move it away or choose another ",
        Setting::Out,
    )))
}

/// The list a folder of many outputs (a web site) keeps of its own files.
pub const TREE_LIST_NAME: &str = ".wedgelight-files.json";
const TREE_FORMAT: &str = "wedgelight-files";

/// Every plain file under `dir` but the list, as `a/b.png` and its size;
/// links and other things as themselves, with no size.
fn tree_files(dir: &Path) -> std::io::Result<Vec<(String, Option<u64>)>> {
    let mut out = Vec::new();
    let mut todo = vec![(dir.to_path_buf(), String::new())];
    while let Some((at, rel)) = todo.pop() {
        for e in fs::read_dir(&at)? {
            let e = e?;
            let name = format!("{rel}{}", e.file_name().to_string_lossy());
            let meta = fs::symlink_metadata(e.path())?;
            if meta.is_dir() {
                todo.push((e.path(), format!("{name}/")));
            } else if name != TREE_LIST_NAME {
                out.push((name, meta.is_file().then_some(meta.len())));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Records in `dir` the files it holds now (all written by this run), so
/// that a later run that replaces the whole folder knows them as ours.
pub fn record_tree(dir: &Path) -> Result<(), Error> {
    let files = tree_files(dir)
        .map_err(|e| Error::new(format!("{} cannot be listed: {e}", dir.display())))?;
    write_tree_list(dir, files)
}

/// Records in `dir` which of `names` (paths under it) this run wrote.
pub fn record_files(dir: &Path, names: &[String]) -> Result<(), Error> {
    let files = names
        .iter()
        .filter_map(|n| {
            let meta = fs::symlink_metadata(dir.join(n)).ok()?;
            meta.is_file().then(|| (n.clone(), Some(meta.len())))
        })
        .collect();
    write_tree_list(dir, files)
}

fn write_tree_list(dir: &Path, files: Vec<(String, Option<u64>)>) -> Result<(), Error> {
    let path = dir.join(TREE_LIST_NAME);
    let files: Vec<serde_json::Value> = files
        .into_iter()
        .map(|(name, bytes)| serde_json::json!({ "name": name, "bytes": bytes }))
        .collect();
    let text = serde_json::json!({ "format": TREE_FORMAT, "writer": WRITER, "files": files });
    wedgelight_processing::capture::write_atomic(&path, text.to_string().as_bytes())
        .map_err(|e| Error::new(format!("{} cannot be written: {e}", path.display())))
}

/// The files `dir`'s list records as ours, with their sizes; `None`
/// without a list (made before lists were kept).
fn tree_list(dir: &Path) -> Option<std::collections::HashMap<String, Option<u64>>> {
    let path = dir.join(TREE_LIST_NAME);
    let meta = fs::symlink_metadata(&path).ok()?;
    let list: serde_json::Value = (meta.is_file() && meta.len() <= RECORD_MAX_BYTES)
        .then(|| fs::read(&path).ok())
        .flatten()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    let ours = list
        .get("files")
        .and_then(serde_json::Value::as_array)
        .filter(|_| list.get("format").and_then(serde_json::Value::as_str) == Some(TREE_FORMAT))
        .map(|files| {
            files
                .iter()
                .filter_map(|f| {
                    Some((
                        f.get("name")?.as_str()?.to_owned(),
                        f.get("bytes")?.as_u64(),
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    Some(ours)
}

/// Whether `dir/name` is, as `ours` records, a file Wedgelight wrote: a
/// plain file of the recorded size.
fn listed(
    ours: &std::collections::HashMap<String, Option<u64>>,
    name: &str,
    bytes: Option<u64>,
) -> bool {
    bytes.is_some() && ours.get(name) == Some(&bytes)
}

/// What in `dir` Wedgelight did not write (or changed since), as
/// [`record_tree`] recorded it: `None` when it keeps no such list (made
/// before lists were kept), else the names not ours, at most a few.
#[must_use]
pub fn foreign_in_tree(dir: &Path) -> Option<Vec<String>> {
    let ours = tree_list(dir)?;
    let Ok(files) = tree_files(dir) else {
        return Some(vec![dir.display().to_string()]);
    };
    Some(
        files
            .into_iter()
            .filter(|(name, bytes)| !listed(&ours, name, *bytes))
            .map(|(name, _)| name)
            .take(3)
            .collect(),
    )
}

/// Which of `names` (paths under `dir`) are there and not recorded as
/// ours by [`record_files`]: files a run that writes them would replace
/// unasked.
#[must_use]
pub fn foreign_among(dir: &Path, names: &[String]) -> Vec<String> {
    let ours = tree_list(dir).unwrap_or_default();
    names
        .iter()
        .filter(|n| {
            fs::symlink_metadata(dir.join(n))
                .is_ok_and(|m| !listed(&ours, n, m.is_file().then_some(m.len())))
        })
        .cloned()
        .collect()
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.committed {
            for f in &self.files {
                let _ = fs::remove_file(&f.tmp);
            }
            if self.created {
                // Fails, as it should, when anything else is in it.
                let _ = fs::remove_dir(&self.dir);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn guard(names: &[&str]) -> Guard {
        Guard {
            names: names.iter().map(|n| (*n).to_owned()).collect(),
            ..Guard::default()
        }
    }

    /// One run writing `names` (their own names as contents) into `dir`.
    fn run(dir: &Path, names: &[&str], guard: Guard) -> Result<Vec<PathBuf>, Error> {
        let mut staged = Staged::new(dir, guard)?;
        for name in names {
            staged.stage_text(name, name)?;
        }
        staged.commit_with_report(|p| {
            Ok(serde_json::json!({ "outputs": names, "provenance": p }).to_string())
        })
    }

    fn commit(dir: &Path, names: &[&str]) {
        run(dir, names, guard(names)).unwrap();
    }

    fn read(p: &Path) -> String {
        fs::read_to_string(p).unwrap()
    }

    #[test]
    fn a_rerun_with_fewer_outputs_removes_the_old_ones_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        commit(&out, &["albedo.png", "tablet.ptm"]);
        assert!(out.join("tablet.ptm").is_file());
        fs::write(out.join("notes.txt"), "the user's").unwrap();
        commit(&out, &["albedo.png"]);
        assert!(out.join("albedo.png").is_file());
        assert!(!out.join("tablet.ptm").exists(), "a stale output stays");
        assert!(out.join("notes.txt").is_file(), "an unlisted file went");
        assert!(out.join("report.json").is_file());
        assert!(!out.join(JOURNAL_NAME).exists());
        let left: Vec<String> = fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(left.iter().all(|n| !n.ends_with(".tmp")), "{left:?}");
    }

    #[test]
    fn a_foreign_report_vouches_for_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        for f in ["thesis.docx", "tablet.ptm", "mesh.obj"] {
            fs::write(out.join(f), "the user's").unwrap();
        }
        // Old style (no provenance), and a hand-made provenance whose
        // records do not match the files, and one naming any file.
        let lying = serde_json::json!({
            "outputs": ["thesis.docx", "tablet.ptm", "../x", "mesh.obj"],
            "provenance": { "writer": "wedgelight", "run_id": "1", "files": [
                { "name": "thesis.docx", "bytes": 10, "modified_unix_ns": 0, "sha256": "0".repeat(64) },
                { "name": "tablet.ptm", "bytes": 3, "modified_unix_ns": 0, "sha256": "0".repeat(64) },
            ]}
        });
        let old_style = serde_json::json!({ "outputs": ["thesis.docx", "tablet.ptm"] }).to_string();
        fs::write(out.join("report.json"), &old_style).unwrap();
        let err = run(out, &["albedo.png"], guard(&["albedo.png", "report.json"])).unwrap_err();
        let e = err.to_string();
        assert!(
            e.contains("report.json, which Wedgelight did not write"),
            "{e}"
        );
        assert!(err.settings().contains(&crate::Setting::Force), "{e}");
        assert_eq!(read(&out.join("report.json")), old_style);
        // Forced: the report is replaced, and still nothing else goes.
        run(
            out,
            &["albedo.png"],
            Guard {
                force: true,
                ..guard(&["albedo.png"])
            },
        )
        .unwrap();
        // Marked as ours, but its records match none of the files.
        fs::remove_file(out.join("albedo.png")).unwrap();
        fs::write(out.join("report.json"), lying.to_string()).unwrap();
        run(out, &["albedo.png"], guard(&["albedo.png"])).unwrap();
        for f in ["thesis.docx", "tablet.ptm", "mesh.obj"] {
            assert_eq!(read(&out.join(f)), "the user's", "{f}");
        }
    }

    #[test]
    fn a_changed_output_is_no_longer_ours() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        commit(out, &["albedo.png", "tablet.ptm"]);
        // The user edits both; one keeps its size.
        fs::write(out.join("albedo.png"), "my own edit").unwrap();
        fs::write(out.join("tablet.ptm"), "tablet.ptX").unwrap();
        let e = run(out, &["albedo.png"], guard(&["albedo.png"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("holds albedo.png, which"), "{e}");
        assert_eq!(read(&out.join("albedo.png")), "my own edit");
        // Forced, albedo.png is replaced; the edited tablet.ptm is not removed.
        run(
            out,
            &["albedo.png"],
            Guard {
                force: true,
                ..guard(&["albedo.png"])
            },
        )
        .unwrap();
        assert_eq!(read(&out.join("albedo.png")), "albedo.png");
        assert_eq!(read(&out.join("tablet.ptm")), "tablet.ptX");
    }

    #[test]
    fn a_copied_result_is_still_ours_by_its_checksum() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        commit(out, &["albedo.png", "tablet.ptm"]);
        // A copy without times (cp, rsync without -t) changes every mtime.
        let old = std::time::SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_000_000);
        for f in ["albedo.png", "tablet.ptm", "report.json"] {
            fs::File::options()
                .write(true)
                .open(out.join(f))
                .unwrap()
                .set_modified(old)
                .unwrap();
        }
        commit(out, &["albedo.png"]);
        assert!(!out.join("tablet.ptm").exists());
    }

    #[test]
    fn links_are_never_written_through_nor_followed_to_remove() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let precious = dir.path().join("precious.png");
        fs::write(&precious, "precious").unwrap();
        fs::create_dir(&out).unwrap();
        std::os::unix::fs::symlink(&precious, out.join("albedo.png")).unwrap();
        // A link where this process's temporary goes, too.
        std::os::unix::fs::symlink(&precious, out.join(tmp_name("mask.png"))).unwrap();
        let e = run(&out, &["albedo.png"], guard(&["albedo.png"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("albedo.png (a link)"), "{e}");
        run(
            &out,
            &["albedo.png", "mask.png"],
            Guard {
                force: true,
                ..guard(&["albedo.png"])
            },
        )
        .unwrap();
        assert_eq!(read(&precious), "precious");
        assert!(!out.join("albedo.png").is_symlink());
        // Our output replaced by a link to the user's file: not removed as stale.
        fs::remove_file(out.join("mask.png")).unwrap();
        std::os::unix::fs::symlink(&precious, out.join("mask.png")).unwrap();
        commit(&out, &["albedo.png"]);
        assert!(out.join("mask.png").is_symlink());
        assert_eq!(read(&precious), "precious");
    }

    #[test]
    fn an_input_is_never_replaced_nor_removed() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        commit(&out, &["mask.png", "calibration.json"]);
        let input = |p: PathBuf, what: &str| InputFile {
            path: p,
            what: what.into(),
        };
        // The earlier output is now this run's input, spelt another way.
        let mask = dir.path().join("out/../out/./mask.png");
        let g = Guard {
            names: vec!["mask.png".into()],
            inputs: vec![input(mask, "--mask")],
            force: true,
        };
        let e = run(&out, &["mask.png"], g).unwrap_err().to_string();
        assert!(e.contains("mask.png is read by this run (--mask)"), "{e}");
        // A hard link to an input is the input.
        fs::hard_link(out.join("calibration.json"), dir.path().join("cal.json")).unwrap();
        let g = Guard {
            names: vec!["calibration.json".into()],
            inputs: vec![input(dir.path().join("cal.json"), "--calibration")],
            force: true,
        };
        assert!(run(&out, &["calibration.json"], g).is_err());
        // Stale but read by this run: kept.
        let g = Guard {
            names: vec!["albedo.png".into()],
            inputs: vec![input(out.join("calibration.json"), "--calibration")],
            force: false,
        };
        run(&out, &["albedo.png"], g).unwrap();
        assert_eq!(read(&out.join("calibration.json")), "calibration.json");
        assert!(!out.join("mask.png").exists());
    }

    #[test]
    fn a_journal_left_by_a_killed_commit_still_vouches_for_its_files() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        commit(out, &["albedo.png"]);
        // As a kill after the journal and the renames, before the report.
        let report = read(&out.join("report.json"));
        let value: serde_json::Value = serde_json::from_str(&report).unwrap();
        fs::write(
            out.join(JOURNAL_NAME),
            serde_json::json!({ "provenance": value["provenance"] }).to_string(),
        )
        .unwrap();
        fs::remove_file(out.join("report.json")).unwrap();
        commit(out, &["albedo.png"]);
        assert!(!out.join(JOURNAL_NAME).exists());
        // Without either, the same file is the user's.
        fs::remove_file(out.join("report.json")).unwrap();
        assert!(run(out, &["albedo.png"], guard(&["albedo.png"])).is_err());
    }

    #[test]
    fn a_killed_runs_temporaries_are_removed_and_others_kept() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        // pid 0 is never a process of ours; 1 is always running.
        for n in [
            ".wedgelight-0.albedo.png.tmp",
            ".wedgelight-1.albedo.png.tmp",
            ".wedgelight-0.thesis.tmp",
        ] {
            fs::write(out.join(n), "x").unwrap();
        }
        commit(out, &["albedo.png"]);
        assert!(!out.join(".wedgelight-0.albedo.png.tmp").exists());
        assert!(out.join(".wedgelight-1.albedo.png.tmp").exists());
        assert!(out.join(".wedgelight-0.thesis.tmp").exists());
    }

    #[test]
    fn a_folder_in_the_way_and_unknown_names_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        fs::create_dir(out.join("albedo.png")).unwrap();
        let e = Staged::new(
            out,
            Guard {
                force: true,
                ..guard(&["albedo.png"])
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("a folder of that name"), "{e}");
        let mut staged = Staged::new(out, guard(&[])).unwrap();
        assert!(staged.stage_text("thesis.docx", "x").is_err());
        assert!(staged.stage_text("report.json", "x").is_err());
        assert!(!out.join("thesis.docx").exists());
    }

    #[test]
    fn a_named_file_is_never_an_input_nor_a_vouched_result() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        commit(&out, &["albedo.png"]);
        let none: &[InputFile] = &[];
        let e = check_named(&out.join("albedo.png"), none).unwrap_err();
        assert!(e.to_string().contains("listed in the report.json"), "{e}");
        // Another spelling on a disk that keeps case is another file.
        check_named(&out.join("Albedo.png"), none).unwrap();
        // A report listing itself vouches for nothing more than the report.
        check_named(&out.join("mask.png"), none).unwrap();
        assert!(check_named(&out.join("report.json"), none).is_err());
        let input = InputFile {
            path: dir.path().join("frame.png"),
            what: "a frame".into(),
        };
        fs::write(&input.path, "frame").unwrap();
        fs::hard_link(&input.path, dir.path().join("hard.png")).unwrap();
        let e = check_named(&dir.path().join("hard.png"), std::slice::from_ref(&input));
        assert!(e.unwrap_err().to_string().contains("(a frame)"));
        // Written through a temporary: a link there is replaced, not followed.
        std::os::unix::fs::symlink(&input.path, dir.path().join("view.png")).unwrap();
        write_named(&dir.path().join("view.png"), &[], |p| fs::write(p, "view")).unwrap();
        assert_eq!(read(&input.path), "frame");
        assert_eq!(read(&dir.path().join("view.png")), "view");
    }

    #[test]
    fn a_listed_tree_knows_what_was_added_or_changed_since() {
        let dir = tempfile::tempdir().unwrap();
        let site = dir.path();
        assert_eq!(foreign_in_tree(site), None);
        fs::create_dir(site.join("a")).unwrap();
        fs::write(site.join("a/tile.png"), "tile").unwrap();
        record_tree(site).unwrap();
        assert_eq!(foreign_in_tree(site), Some(vec![]));
        fs::write(site.join("a/tile.png"), "edited").unwrap();
        fs::write(site.join("notes.txt"), "mine").unwrap();
        assert_eq!(
            foreign_in_tree(site),
            Some(vec!["a/tile.png".to_owned(), "notes.txt".to_owned()])
        );
        // A list made unreadable vouches for nothing.
        fs::write(site.join(TREE_LIST_NAME), "{").unwrap();
        assert_eq!(foreign_in_tree(site).map(|f| f.len()), Some(2));
        let names = ["notes.txt".to_owned(), "gone.txt".to_owned()];
        assert_eq!(foreign_among(site, &names), vec!["notes.txt".to_owned()]);
        record_files(site, &names).unwrap();
        assert!(foreign_among(site, &names).is_empty());
    }
}
