//! Writing results so that nothing half-written ever looks complete.
//!
//! Each output is written to `NAME.tmp` in the output folder; only when every
//! output of a run is complete are they renamed into place, `report.json`
//! last. A failed run removes its temporaries and leaves earlier results as
//! they were; should a rename itself fail part-way, the folder is left
//! without a `report.json`, so it never looks complete.
//!
//! A complete set replaces the one before it: outputs the earlier
//! `report.json` lists and this run does not write are removed, so that a
//! rerun with fewer outputs leaves none of the old ones behind.

use std::path::{Path, PathBuf};

use crate::CliError;

/// A set of outputs staged in one folder.
#[derive(Debug)]
pub struct Staged {
    dir: PathBuf,
    /// (temporary, final) paths, in commit order.
    files: Vec<(PathBuf, PathBuf)>,
    committed: bool,
    /// This run made the folder: a failed run takes it away again if it is
    /// still empty, so that a bad input leaves nothing behind.
    created: bool,
}

impl Staged {
    /// Creates `dir` if needed and checks that it can be written, before any
    /// long computation starts.
    pub fn new(dir: &Path) -> Result<Self, CliError> {
        let created = !dir.exists();
        std::fs::create_dir_all(dir).map_err(|e| {
            CliError::new(format!(
                "output folder {} cannot be created: {e}",
                dir.display()
            ))
        })?;
        let probe = dir.join(".wedgelight-write-test.tmp");
        std::fs::write(&probe, b"").map_err(|e| {
            CliError::new(format!(
                "output folder {} cannot be written: {e}",
                dir.display()
            ))
        })?;
        let _ = std::fs::remove_file(&probe);
        Ok(Self {
            dir: dir.to_path_buf(),
            files: Vec::new(),
            committed: false,
            created,
        })
    }

    /// Writes one output through `write(temporary_path)`.
    pub fn stage<E: std::fmt::Display>(
        &mut self,
        name: &str,
        write: impl FnOnce(&Path) -> Result<(), E>,
    ) -> Result<(), CliError> {
        let final_path = self.dir.join(name);
        let tmp = self.dir.join(format!("{name}.tmp"));
        if let Err(e) = write(&tmp) {
            let _ = std::fs::remove_file(&tmp);
            // Writers name the temporary path: say the final one, once.
            let prefix = format!("{} cannot be written: ", final_path.display());
            let inner = e.to_string().replace(
                &tmp.display().to_string(),
                &final_path.display().to_string(),
            );
            let inner = inner.strip_prefix(&prefix).unwrap_or(&inner).to_owned();
            return Err(CliError::new(format!("{prefix}{inner}")));
        }
        self.files.push((tmp, final_path));
        Ok(())
    }

    /// Stages a text file.
    pub fn stage_text(&mut self, name: &str, text: &str) -> Result<(), CliError> {
        self.stage(name, |p| std::fs::write(p, text))
    }

    /// Renames every staged file into place, in staging order.
    ///
    /// `report.json` marks a complete set: an earlier one is removed before
    /// any output is replaced, and the new one (staged last) goes in last.
    /// Just before it goes in, the outputs the earlier one listed that this
    /// run does not write are removed: a failure there leaves the folder
    /// without a `report.json`, so a stale output never looks current.
    pub fn commit(mut self) -> Result<Vec<PathBuf>, CliError> {
        for (_, fin) in &self.files {
            if fin.is_dir() {
                return Err(CliError::new(format!(
                    "{} cannot be written: a folder of that name is in the way",
                    fin.display()
                )));
            }
        }
        let report = self.dir.join("report.json");
        let replaces_report = self.files.iter().any(|(_, f)| *f == report);
        // Read before it is removed: afterwards nothing says what it wrote.
        let earlier = if replaces_report {
            earlier_outputs(&report)
        } else {
            Vec::new()
        };
        if report.exists() && replaces_report {
            std::fs::remove_file(&report).map_err(|e| {
                CliError::new(format!("{} cannot be replaced: {e}", report.display()))
            })?;
        }
        let mut done = Vec::new();
        for (tmp, fin) in &self.files {
            if *fin == report {
                self.remove_stale(&earlier)?;
            }
            // Synced, renamed, the folder synced: a capture kit loses power.
            wedgelight_processing::capture::replace_atomic(tmp, fin)
                .map_err(|e| CliError::new(format!("{} cannot be written: {e}", fin.display())))?;
            done.push(fin.clone());
        }
        self.committed = true;
        Ok(done)
    }

    /// Removes each of `earlier` (plain names in the folder) that this run
    /// does not write; one already gone, or a folder, is left be.
    fn remove_stale(&self, earlier: &[String]) -> Result<(), CliError> {
        for name in earlier {
            let path = self.dir.join(name);
            // Outputs are files: a folder of that name is someone else's.
            let folder = path.symlink_metadata().is_ok_and(|m| m.is_dir());
            if folder || self.files.iter().any(|(_, f)| *f == path) {
                continue;
            }
            match std::fs::remove_file(&path) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => {
                    return Err(CliError::new(format!(
                        "{} is left from an earlier run and cannot be removed: {e}",
                        path.display()
                    )))
                }
            }
        }
        Ok(())
    }
}

/// The outputs an earlier `report.json` lists, those that are plain names
/// in its own folder (never `report.json` itself, never a path that leads
/// elsewhere); none when it is missing or cannot be read, since then
/// nothing says which files are ours.
fn earlier_outputs(report: &Path) -> Vec<String> {
    let Some(outputs) = std::fs::read(report)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v.get("outputs").and_then(|o| o.as_array()).cloned())
    else {
        return Vec::new();
    };
    outputs
        .iter()
        .filter_map(serde_json::Value::as_str)
        .filter(|name| is_plain_name(name) && *name != "report.json")
        .map(str::to_owned)
        .collect()
}

/// One ordinary name directly in a folder: no separator, no `.` or `..`.
fn is_plain_name(name: &str) -> bool {
    let mut parts = Path::new(name).components();
    !name.contains(['/', '\\'])
        && matches!(parts.next(), Some(std::path::Component::Normal(n)) if n == name)
        && parts.next().is_none()
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.committed {
            for (tmp, _) in &self.files {
                let _ = std::fs::remove_file(tmp);
            }
            if self.created {
                // Fails, as it should, when anything else is in it.
                let _ = std::fs::remove_dir(&self.dir);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn commit(dir: &Path, names: &[&str]) {
        let mut staged = Staged::new(dir).unwrap();
        for name in names {
            staged.stage_text(name, name).unwrap();
        }
        let mut listed: Vec<&str> = names.to_vec();
        listed.push("report.json");
        let report = serde_json::json!({ "outputs": listed }).to_string();
        staged.stage_text("report.json", &report).unwrap();
        staged.commit().unwrap();
    }

    #[test]
    fn a_rerun_with_fewer_outputs_removes_the_old_ones_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        commit(&out, &["a.bin", "b.bin"]);
        assert!(out.join("b.bin").is_file());
        std::fs::write(out.join("notes.txt"), "the user's").unwrap();
        commit(&out, &["a.bin"]);
        assert!(out.join("a.bin").is_file());
        assert!(!out.join("b.bin").exists(), "a stale output stays");
        assert!(out.join("notes.txt").is_file(), "an unlisted file went");
        assert!(out.join("report.json").is_file());
    }

    #[test]
    fn only_plain_names_listed_in_the_earlier_report_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        std::fs::create_dir_all(out.join("sub")).unwrap();
        for f in ["outside.bin", "out/sub/x.bin", "out/gone.bin"] {
            std::fs::write(dir.path().join(f), "x").unwrap();
        }
        let listed = [
            "../outside.bin",
            "sub/x.bin",
            "/etc/hostname",
            ".",
            "..",
            "gone.bin",
            "missing.bin",
            "report.json",
        ];
        std::fs::write(
            out.join("report.json"),
            serde_json::json!({ "outputs": listed }).to_string(),
        )
        .unwrap();
        std::fs::create_dir(out.join("missing.bin")).unwrap();
        commit(&out, &["a.bin"]);
        assert!(out.join("missing.bin").is_dir());
        assert!(dir.path().join("outside.bin").is_file());
        assert!(out.join("sub/x.bin").is_file());
        assert!(!out.join("gone.bin").exists());
        assert!(out.join("report.json").is_file());
        // A damaged earlier report removes nothing.
        std::fs::write(out.join("keep.bin"), "x").unwrap();
        std::fs::write(out.join("report.json"), "{\"outputs\": [\"keep.bin\"").unwrap();
        commit(&out, &["a.bin"]);
        assert!(out.join("keep.bin").is_file());
    }
}
