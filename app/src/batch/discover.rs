//! Finding the units of work under the roots: every capture folder (its
//! `manifest.json`) and every `.lp` light file, each with the place of its
//! result under the results folder.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use wedgelight_processing::capture::MANIFEST_NAME;

use crate::CliError;

/// What a unit's input is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UnitKind {
    /// A capture folder, through its manifest.
    Capture,
    /// A `.lp` light file and the images it names.
    Lp,
}

/// One unit found: its input and where its result goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Found {
    /// Absolute: the capture folder, or the `.lp` file.
    pub input: PathBuf,
    pub kind: UnitKind,
    /// Relative to the results folder.
    pub result: PathBuf,
}

/// A folder that looks like a unit and is not one, and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ignored {
    pub path: PathBuf,
    pub reason: String,
}

/// Every unit under `roots`, in a stable order (roots as given, then names
/// sorted), never descending into the results folder, hidden folders, a
/// capture folder or a link to a folder (which could loop).
///
/// A capture folder is one unit whatever else it holds. Elsewhere a folder
/// with one `.lp` is one unit, its result at the folder's path; a folder with
/// several gives one unit per `.lp`, at the folder's path and the file's stem.
/// White-sheet captures are calibrations, not tablets: they are listed as
/// ignored. A root that is itself a unit has its result at its own name.
pub fn find(roots: &[PathBuf], results: &Path) -> Result<(Vec<Found>, Vec<Ignored>), CliError> {
    let results_real = std::fs::canonicalize(results).ok();
    let mut found = Vec::new();
    let mut ignored = Vec::new();
    for root in roots {
        let root = absolute(root)?;
        if !root.is_dir() {
            return Err(CliError::new(format!(
                "batch root {} is not a folder",
                root.display()
            )));
        }
        // A root that is a unit names its result by its own name.
        let base = match root.parent() {
            Some(parent) if is_unit_folder(&root) => parent.to_path_buf(),
            _ => root.clone(),
        };
        let mut stack = vec![root.clone()];
        while let Some(dir) = stack.pop() {
            if results_real.is_some() && std::fs::canonicalize(&dir).ok() == results_real {
                continue;
            }
            let rel = dir.strip_prefix(&base).unwrap_or(&dir).to_path_buf();
            let mut entries = read_sorted(&dir)?;
            if entries
                .iter()
                .any(|(n, is_dir)| !is_dir && n == MANIFEST_NAME)
            {
                match white_sheet(&dir) {
                    true => ignored.push(Ignored {
                        path: dir.clone(),
                        reason: "a white-sheet capture (a calibration, not a tablet)".to_owned(),
                    }),
                    false => found.push(Found {
                        input: dir.clone(),
                        kind: UnitKind::Capture,
                        result: rel,
                    }),
                }
                continue;
            }
            let lps: Vec<&String> = entries
                .iter()
                .filter(|(n, is_dir)| !is_dir && is_lp(n))
                .map(|(n, _)| n)
                .collect();
            for name in &lps {
                let result = if lps.len() == 1 {
                    rel.clone()
                } else {
                    rel.join(Path::new(name.as_str()).file_stem().unwrap_or_default())
                };
                found.push(Found {
                    input: dir.join(name.as_str()),
                    kind: UnitKind::Lp,
                    result,
                });
            }
            // Depth first, in name order: push in reverse.
            entries.retain(|(n, is_dir)| *is_dir && !n.starts_with('.'));
            stack.extend(entries.into_iter().rev().map(|(n, _)| dir.join(n)));
        }
    }
    check_distinct(&found)?;
    Ok((found, ignored))
}

fn absolute(path: &Path) -> Result<PathBuf, CliError> {
    std::path::absolute(path).map_err(|e| {
        CliError::new(format!(
            "batch root {} cannot be found: {e}",
            path.display()
        ))
    })
}

fn is_lp(name: &str) -> bool {
    Path::new(name)
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("lp"))
}

fn is_unit_folder(dir: &Path) -> bool {
    dir.join(MANIFEST_NAME).is_file()
        || read_sorted(dir).is_ok_and(|e| e.iter().any(|(n, d)| !d && is_lp(n)))
}

/// Names in `dir`, sorted, each with whether it is a real folder (links
/// are not followed: a link to a folder counts as neither).
fn read_sorted(dir: &Path) -> Result<Vec<(String, bool)>, CliError> {
    let cannot =
        |e: std::io::Error| CliError::new(format!("folder {} cannot be read: {e}", dir.display()));
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(cannot)? {
        let entry = entry.map_err(cannot)?;
        let Ok(kind) = entry.file_type() else {
            continue;
        };
        if kind.is_symlink() && entry.path().is_dir() {
            continue;
        }
        let name = entry.file_name().to_string_lossy().into_owned();
        out.push((name, kind.is_dir()));
    }
    out.sort();
    Ok(out)
}

/// Whether the manifest in `dir` is of a white sheet. Read without the
/// rest of the manifest: a broken manifest is the unit's failure, later.
fn white_sheet(dir: &Path) -> bool {
    #[derive(Deserialize)]
    struct Subject {
        subject: Option<String>,
    }
    std::fs::read(dir.join(MANIFEST_NAME))
        .ok()
        .and_then(|b| serde_json::from_slice::<Subject>(&b).ok())
        .and_then(|s| s.subject)
        .is_some_and(|s| s == "white-sheet")
}

/// Two roots may hold the same path; their results would collide.
fn check_distinct(found: &[Found]) -> Result<(), CliError> {
    let mut by_result: Vec<(&Path, &Path)> = found
        .iter()
        .map(|f| (f.result.as_path(), f.input.as_path()))
        .collect();
    by_result.sort();
    for pair in by_result.windows(2) {
        if pair[0].0 == pair[1].0 {
            return Err(CliError::new(format!(
                "{} and {} would both write their result to {}: give roots whose paths below them differ",
                pair[0].1.display(),
                pair[1].1.display(),
                pair[0].0.display()
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(path: &Path, text: &str) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }

    #[test]
    fn captures_and_light_files_become_units_below_the_root() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("archive");
        touch(
            &root.join("BM 1/obverse/manifest.json"),
            r#"{"subject":"tablet"}"#,
        );
        touch(&root.join("BM 1/obverse/sub/x.lp"), "1\na.png 0 0 1\n");
        touch(
            &root.join("BM 1/white/manifest.json"),
            r#"{"subject":"white-sheet"}"#,
        );
        touch(&root.join("lp/one/t.lp"), "");
        touch(&root.join("lp/two/a.LP"), "");
        touch(&root.join("lp/two/b.lp"), "");
        touch(&root.join(".hidden/c.lp"), "");
        let results = root.join("results");
        touch(&results.join("old/d.lp"), "");
        let (found, ignored) = find(std::slice::from_ref(&root), &results).unwrap();
        let got: Vec<(String, UnitKind)> = found
            .iter()
            .map(|f| (f.result.display().to_string(), f.kind))
            .collect();
        assert_eq!(
            got,
            [
                ("BM 1/obverse".to_owned(), UnitKind::Capture),
                ("lp/one".to_owned(), UnitKind::Lp),
                ("lp/two/a".to_owned(), UnitKind::Lp),
                ("lp/two/b".to_owned(), UnitKind::Lp),
            ]
        );
        assert_eq!(found[1].input, root.join("lp/one/t.lp"));
        assert_eq!(ignored.len(), 1);
        assert!(ignored[0].path.ends_with("BM 1/white"));
    }

    #[test]
    fn a_root_that_is_a_unit_keeps_its_name_and_colliding_roots_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        touch(&dir.path().join("a/side/t.lp"), "");
        touch(&dir.path().join("b/side/t.lp"), "");
        let out = dir.path().join("out");
        let (found, _) = find(&[dir.path().join("a/side")], &out).unwrap();
        assert_eq!(found[0].result, Path::new("side"));
        let e = find(&[dir.path().join("a"), dir.path().join("b")], &out).unwrap_err();
        assert!(e.to_string().contains("would both write"), "{e}");
    }
}
