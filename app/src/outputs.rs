//! Writing results so that nothing half-written ever looks complete.
//!
//! Each output is written to `NAME.tmp` in the output folder; only when every
//! output of a run is complete are they renamed into place, `report.json`
//! last. A failed run removes its temporaries and leaves earlier results as
//! they were; should a rename itself fail part-way, the folder is left
//! without a `report.json`, so it never looks complete.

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
        if report.exists() && self.files.iter().any(|(_, f)| *f == report) {
            std::fs::remove_file(&report).map_err(|e| {
                CliError::new(format!("{} cannot be replaced: {e}", report.display()))
            })?;
        }
        let mut done = Vec::new();
        for (tmp, fin) in &self.files {
            // Synced, renamed, the folder synced: a capture kit loses power.
            wedgelight_processing::capture::replace_atomic(tmp, fin)
                .map_err(|e| CliError::new(format!("{} cannot be written: {e}", fin.display())))?;
            done.push(fin.clone());
        }
        self.committed = true;
        Ok(done)
    }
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
