//! Finding the units of work under the roots: every capture folder (its
//! `manifest.json`) and every `.lp` light file, each with the place of its
//! result under the results folder.

use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};
use wedgelight_processing::capture::MANIFEST_NAME;

use wedgelight_core::Error;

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
/// A root that is itself a unit has its result at its own name.
///
/// Listed as ignored, with the reason, and passed over: white-sheet and
/// incomplete captures, links to folders, names that are not UTF-8 (the
/// plan is JSON), hidden files (macOS's `._NAME` among them) and folders
/// that cannot be read. A root that cannot be read is an error.
pub fn find(roots: &[PathBuf], results: &Path) -> Result<(Vec<Found>, Vec<Ignored>), Error> {
    let results_real = std::fs::canonicalize(results).ok();
    let results_abs = results_real
        .clone()
        .unwrap_or_else(|| results.to_path_buf());
    let mut walk = Walk {
        found: Vec::new(),
        ignored: Vec::new(),
        results_real,
    };
    for root in roots {
        // Real paths: `..` and links in a root would otherwise put results
        // outside RESULTS.
        let root = std::fs::canonicalize(root).map_err(|e| {
            Error::new(format!(
                "batch root {} cannot be found: {e}",
                root.display()
            ))
        })?;
        if !root.is_dir() {
            return Err(Error::new(format!(
                "batch root {} is not a folder",
                root.display()
            )));
        }
        let listing = walk.list(&root)?;
        // A root that is a unit names its result by its own name.
        let base = match root.parent() {
            Some(parent) if listing.is_unit() => parent.to_path_buf(),
            _ => root.clone(),
        };
        walk.tree(&root, listing, &base);
    }
    let Walk { found, ignored, .. } = walk;
    check_distinct(&found)?;
    for f in &found {
        let own = match f.kind {
            UnitKind::Capture => f.input.as_path(),
            UnitKind::Lp => f.input.parent().unwrap_or(&f.input),
        };
        if results_abs.join(&f.result).starts_with(own) {
            return Err(Error::new(format!(
                "the result of {} would be written into its own input folder {}; choose an --out outside the units",
                f.input.display(),
                own.display()
            )));
        }
    }
    Ok((found, ignored))
}

/// What one folder holds, by kind.
#[derive(Debug, Default)]
struct Listing {
    files: Vec<String>,
    dirs: Vec<String>,
}

impl Listing {
    fn is_unit(&self) -> bool {
        self.files.iter().any(|n| n == MANIFEST_NAME) || self.files.iter().any(|n| is_lp(n))
    }
}

struct Walk {
    found: Vec<Found>,
    ignored: Vec<Ignored>,
    results_real: Option<PathBuf>,
}

impl Walk {
    fn ignore(&mut self, path: PathBuf, reason: impl Into<String>) {
        self.ignored.push(Ignored {
            path,
            reason: reason.into(),
        });
    }

    /// The folder's names, sorted; what cannot be used is ignored here.
    fn list(&mut self, dir: &Path) -> Result<Listing, Error> {
        let cannot =
            |e: std::io::Error| Error::new(format!("folder {} cannot be read: {e}", dir.display()));
        let mut listing = Listing::default();
        for entry in std::fs::read_dir(dir).map_err(cannot)? {
            let entry = entry.map_err(cannot)?;
            let Ok(kind) = entry.file_type() else {
                continue;
            };
            let path = entry.path();
            let Some(name) = entry.file_name().to_str().map(str::to_owned) else {
                if kind.is_dir()
                    || Path::new(&entry.file_name())
                        .extension()
                        .is_some_and(|e| e.eq_ignore_ascii_case("lp"))
                {
                    // Shown as the plan can hold it.
                    let shown = PathBuf::from(path.to_string_lossy().into_owned());
                    self.ignore(
                        shown,
                        "a name that is not UTF-8, which the plan (JSON) cannot hold; rename it",
                    );
                }
                continue;
            };
            if name.starts_with('.') {
                continue;
            }
            if kind.is_symlink() && path.is_dir() {
                self.ignore(
                    path,
                    "a link to a folder, not followed (give its target as a root)",
                );
            } else if kind.is_dir() {
                listing.dirs.push(name);
            } else {
                listing.files.push(name);
            }
        }
        listing.files.sort();
        listing.dirs.sort();
        Ok(listing)
    }

    /// The units of `root` and below, depth first in name order.
    fn tree(&mut self, root: &Path, listing: Listing, base: &Path) {
        let mut stack = vec![(root.to_path_buf(), Some(listing))];
        while let Some((dir, listing)) = stack.pop() {
            if self.results_real.as_deref() == Some(dir.as_path()) {
                continue;
            }
            let listing = match listing {
                Some(l) => l,
                None => match self.list(&dir) {
                    Ok(l) => l,
                    Err(e) => {
                        // One restricted folder must not stop an archive.
                        self.ignore(dir.clone(), e.to_string());
                        continue;
                    }
                },
            };
            let rel = dir.strip_prefix(base).unwrap_or(&dir).to_path_buf();
            if listing.files.iter().any(|n| n == MANIFEST_NAME) {
                match capture_standing(&dir) {
                    Some(reason) => self.ignore(dir.clone(), reason),
                    None => self.found.push(Found {
                        input: dir.clone(),
                        kind: UnitKind::Capture,
                        result: rel,
                    }),
                }
                continue;
            }
            let lps: Vec<&String> = listing.files.iter().filter(|n| is_lp(n)).collect();
            for name in &lps {
                let stem = Path::new(name.as_str()).file_stem().unwrap_or_default();
                let result = if lps.len() == 1 {
                    rel.clone()
                } else {
                    rel.join(stem)
                };
                if !result
                    .components()
                    .all(|c| matches!(c, Component::Normal(_)))
                {
                    self.ignore(
                        dir.join(name.as_str()),
                        "a name that would put its result outside RESULTS",
                    );
                    continue;
                }
                self.found.push(Found {
                    input: dir.join(name.as_str()),
                    kind: UnitKind::Lp,
                    result,
                });
            }
            stack.extend(listing.dirs.into_iter().rev().map(|n| (dir.join(n), None)));
        }
    }
}

fn is_lp(name: &str) -> bool {
    Path::new(name)
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("lp"))
}

/// Why the capture in `dir` is not a unit: a white sheet, or not complete.
/// Read without the rest of the manifest: a broken manifest is the unit's
/// failure, later, in `process`'s words.
fn capture_standing(dir: &Path) -> Option<String> {
    #[derive(Deserialize)]
    struct Head {
        subject: Option<String>,
        state: Option<String>,
    }
    let head = std::fs::read(dir.join(MANIFEST_NAME))
        .ok()
        .and_then(|b| serde_json::from_slice::<Head>(&b).ok())?;
    if head.subject.as_deref() == Some("white-sheet") {
        return Some("a white-sheet capture (a calibration, not a tablet)".to_owned());
    }
    match head.state.as_deref() {
        Some("in-progress") => Some(
            "an incomplete capture (resume it with `wedgelight capture --resume`); planned once complete"
                .to_owned(),
        ),
        _ => None,
    }
}

/// Two roots may hold the same path, or overlap; their results would
/// collide, or one input would be processed twice.
fn check_distinct(found: &[Found]) -> Result<(), Error> {
    if let Some((input, a, b)) = repeated(found, |f| (&f.input, &f.result)) {
        return Err(Error::new(format!(
            "{} is under two of the roots (as {} and {}): give roots that do not overlap",
            input.display(),
            a.display(),
            b.display()
        )));
    }
    if let Some((result, a, b)) = repeated(found, |f| (&f.result, &f.input)) {
        return Err(Error::new(format!(
            "{} and {} would both write their result to {}: give roots whose paths below them differ",
            a.display(),
            b.display(),
            result.display()
        )));
    }
    Ok(())
}

/// The first key that two units share (by `key_of`: key and what goes
/// with it), with both their companions.
fn repeated<'a>(
    found: &'a [Found],
    key_of: impl Fn(&'a Found) -> (&'a PathBuf, &'a PathBuf),
) -> Option<(&'a Path, &'a Path, &'a Path)> {
    let mut pairs: Vec<(&PathBuf, &PathBuf)> = found.iter().map(key_of).collect();
    pairs.sort();
    pairs
        .windows(2)
        .find(|w| w[0].0 == w[1].0)
        .map(|w| (w[0].0.as_path(), w[0].1.as_path(), w[1].1.as_path()))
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
        touch(&root.join("lp/one/._t.lp"), "\0\u{5}");
        touch(
            &root.join("BM 2/manifest.json"),
            r#"{"subject":"tablet","state":"in-progress"}"#,
        );
        // Hidden: not a second light file beside x.lp.
        touch(&root.join("lp/dots/...lp"), "");
        touch(&root.join("lp/dots/x.lp"), "");
        std::os::unix::fs::symlink(root.join("lp/one"), root.join("lp/link")).unwrap();
        let latin1 =
            root.join(<std::ffi::OsStr as std::os::unix::ffi::OsStrExt>::from_bytes(b"caf\xe9"));
        touch(&latin1.join("t.lp"), "");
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
                ("lp/dots".to_owned(), UnitKind::Lp),
                ("lp/one".to_owned(), UnitKind::Lp),
                ("lp/two/a".to_owned(), UnitKind::Lp),
                ("lp/two/b".to_owned(), UnitKind::Lp),
            ]
        );
        let root = std::fs::canonicalize(&root).unwrap();
        assert_eq!(found[2].input, root.join("lp/one/t.lp"));
        let mut why: Vec<(String, &str)> = ignored
            .iter()
            .map(|i| {
                let rel = i
                    .path
                    .strip_prefix(&root)
                    .unwrap()
                    .to_string_lossy()
                    .into_owned();
                (rel, i.reason.split(' ').nth(1).unwrap_or(""))
            })
            .collect();
        why.sort();
        assert_eq!(
            why,
            [
                ("BM 1/white".to_owned(), "white-sheet"),
                ("BM 2".to_owned(), "incomplete"),
                ("caf\u{fffd}".to_owned(), "name"),
                ("lp/link".to_owned(), "link"),
            ]
        );
    }

    #[test]
    fn overlapping_roots_and_results_inside_a_unit_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        touch(&dir.path().join("a/side/t.lp"), "");
        let e = find(
            &[dir.path().join("a"), dir.path().join("a/side")],
            &dir.path().join("out"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("under two of the roots"), "{e}");
        // `batch a/side --out a`: the result would land in the unit itself.
        let e = find(&[dir.path().join("a/side")], &dir.path().join("a")).unwrap_err();
        assert!(e.to_string().contains("its own input folder"), "{e}");
        let e = find(&[dir.path().join("nowhere")], &dir.path().join("out")).unwrap_err();
        assert!(e.to_string().contains("nowhere cannot be found"), "{e}");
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
