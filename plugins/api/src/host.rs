//! The host's loader: where plugins are looked for, which are refused and
//! why, and safe calls into the ones that loaded.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};
use std::time::SystemTime;

use crate::abi::{self, CallError, CancelFn, DeclaredPlugin, OpenedLibrary, ProgressFn};
use crate::{FilterRequest, FitRequest, Kind, SolveBuffers, SolveRequest};

/// Where a plugin folder came from, in search order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// `--plugins DIR`: every shared library in it is tried, whatever its name.
    Flag,
    /// `$WEDGELIGHT_PLUGINS`.
    Environment,
    /// Beside the executable (its folder, and its `plugins/` subfolder).
    BesideExecutable,
}

impl Origin {
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Flag => "--plugins",
            Self::Environment => "$WEDGELIGHT_PLUGINS",
            Self::BesideExecutable => "beside the executable",
        }
    }
}

/// A file that was not loaded, and why (one sentence).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub path: PathBuf,
    pub reason: String,
}

/// A plugin that loaded. Its library stays loaded for the life of the process.
#[derive(Debug, Clone)]
pub struct LoadedPlugin {
    pub kind: Kind,
    pub id: String,
    pub version: String,
    pub description: String,
    pub path: PathBuf,
    pub origin: Origin,
    pub abi_version: u32,
    decl: DeclaredPlugin,
}

fn wrong_kind(p: &LoadedPlugin, want: Kind) -> CallError {
    CallError {
        status: crate::Status::BadInput,
        message: format!(
            "plugin {} is a {}, not a {}",
            p.id,
            p.kind.name(),
            want.name()
        ),
    }
}

impl LoadedPlugin {
    /// Runs a solver. `progress` and `cancelled` may be called from any thread.
    pub fn solve(
        &self,
        req: &SolveRequest<'_>,
        out: &mut SolveBuffers<'_>,
        progress: Option<ProgressFn<'_>>,
        cancelled: Option<CancelFn<'_>>,
    ) -> Result<String, CallError> {
        let f = self
            .decl
            .solve
            .ok_or_else(|| wrong_kind(self, Kind::Solver))?;
        abi::call_solve(f, self.decl.index, req, out, progress, cancelled)
    }

    /// Runs a PTM fitter into host buffers.
    pub fn fit(
        &self,
        req: &FitRequest<'_>,
        coefficients: &mut [f32],
        rgb: &mut [f32],
        progress: Option<ProgressFn<'_>>,
    ) -> Result<String, CallError> {
        let f = self
            .decl
            .fit
            .ok_or_else(|| wrong_kind(self, Kind::PtmFitter))?;
        abi::call_fit(f, self.decl.index, req, coefficients, rgb, progress)
    }

    /// Runs a filter into `rgb` (`3 * pixels`, linear).
    pub fn filter(&self, req: &FilterRequest<'_>, rgb: &mut [f32]) -> Result<String, CallError> {
        let f = self
            .decl
            .filter
            .ok_or_else(|| wrong_kind(self, Kind::Filter))?;
        abi::call_filter(f, self.decl.index, req, rgb)
    }

    /// Sends a JSON request to an annotation store; returns its JSON answer.
    pub fn request(&self, request_json: &str) -> Result<String, CallError> {
        let f = self
            .decl
            .store
            .ok_or_else(|| wrong_kind(self, Kind::AnnotationStore))?;
        abi::call_store(f, self.decl.index, request_json)
    }
}

/// Every plugin found, and every file refused.
#[derive(Debug, Clone, Default)]
pub struct PluginHost {
    pub plugins: Vec<LoadedPlugin>,
    pub refused: Vec<Refusal>,
    /// The folders searched, in order.
    pub searched: Vec<(PathBuf, Origin)>,
    /// Libraries whose file changed on disk after this process loaded them:
    /// the version loaded first stays in use (a library is loaded, and its
    /// `init` run, once per process), until the process is restarted.
    pub changed_on_disk: Vec<PathBuf>,
}

/// A library this process has opened, by its canonical path.
#[derive(Debug)]
struct OpenedFile {
    canonical: PathBuf,
    /// Size and modification time of the file when it was opened.
    stamp: Option<(u64, SystemTime)>,
    library: OpenedLibrary,
}

/// Every library opened by this process, whichever `PluginHost` opened it:
/// a second load of the same file reads its declarations from here instead
/// of loading it and running its `init` again. Entries are never removed
/// (libraries are never unloaded).
static OPENED: Mutex<Vec<OpenedFile>> = Mutex::new(Vec::new());

fn stamp(path: &Path) -> Option<(u64, SystemTime)> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()?))
}

/// Whether a file is one to try loading from a folder of this origin: a
/// shared library of this platform and, on the default search path, named
/// `*wedgelight_plugin*`, so that a library folder (the executable's, or one
/// in `$WEDGELIGHT_PLUGINS`) is not loaded wholesale. A `--plugins` folder is
/// the user's own: every library in it is tried, and each refusal reported.
fn is_candidate(path: &Path, origin: Origin) -> bool {
    let ext_ok = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case(std::env::consts::DLL_EXTENSION));
    let name_ok = origin == Origin::Flag
        || path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().contains("wedgelight_plugin"));
    ext_ok && name_ok && path.is_file()
}

impl PluginHost {
    /// The folders to search: each `flag_dirs` entry, then every folder of
    /// `$WEDGELIGHT_PLUGINS`, then the executable's folder and its `plugins/`.
    #[must_use]
    pub fn search_path(flag_dirs: &[PathBuf]) -> Vec<(PathBuf, Origin)> {
        let mut dirs: Vec<(PathBuf, Origin)> = flag_dirs
            .iter()
            .map(|d| (d.clone(), Origin::Flag))
            .collect();
        if let Some(env) = std::env::var_os("WEDGELIGHT_PLUGINS") {
            dirs.extend(
                std::env::split_paths(&env)
                    .filter(|p| !p.as_os_str().is_empty())
                    .map(|p| (p, Origin::Environment)),
            );
        }
        if let Some(exe_dir) = std::env::current_exe()
            .ok()
            .and_then(|e| e.parent().map(Path::to_path_buf))
        {
            dirs.push((exe_dir.join("plugins"), Origin::BesideExecutable));
            dirs.push((exe_dir, Origin::BesideExecutable));
        }
        dirs
    }

    /// Loads every plugin in `dirs`, in order: every shared library of a
    /// `--plugins` folder, and elsewhere those named `*wedgelight_plugin*`.
    /// A file that fails is refused with its reason and the
    /// rest still load; of two plugins with one id, the first wins and the
    /// other is refused.
    #[must_use]
    pub fn load(dirs: &[(PathBuf, Origin)]) -> Self {
        let mut host = Self {
            searched: dirs.to_vec(),
            ..Self::default()
        };
        let mut seen_files: Vec<PathBuf> = Vec::new();
        for (dir, origin) in dirs {
            let Ok(entries) = std::fs::read_dir(dir) else {
                if *origin == Origin::Flag {
                    host.refused.push(Refusal {
                        path: dir.clone(),
                        reason: "the plugin folder does not exist or cannot be read".into(),
                    });
                }
                continue;
            };
            let mut files: Vec<PathBuf> = entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| is_candidate(p, *origin))
                .collect();
            files.sort();
            for path in files {
                // The same file reached twice (a folder listed twice) loads once.
                let canonical = path.canonicalize().unwrap_or_else(|_| path.clone());
                if seen_files.contains(&canonical) {
                    continue;
                }
                seen_files.push(canonical);
                host.load_file(&path, *origin);
            }
        }
        host
    }

    /// Searches the default path with `--plugins` folders first.
    #[must_use]
    pub fn discover(flag_dirs: &[PathBuf]) -> Self {
        Self::load(&Self::search_path(flag_dirs))
    }

    /// Looks in the same folders again: a library added since is loaded
    /// (its `init` runs), one removed is no longer listed, and one already
    /// loaded by this process keeps its plugins without being loaded again
    /// (if its file changed, it is named in `changed_on_disk`). A file that
    /// was no loadable library is tried again.
    #[must_use]
    pub fn reload(&self) -> Self {
        Self::load(&self.searched)
    }

    fn load_file(&mut self, path: &Path, origin: Origin) {
        let canonical = path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
        // Held while opening, so that two threads loading the same file
        // cannot both run its `init`.
        let mut opened = OPENED.lock().unwrap_or_else(PoisonError::into_inner);
        let index = match opened.iter().position(|r| r.canonical == canonical) {
            Some(i) => {
                if opened[i].stamp != stamp(&canonical) {
                    self.changed_on_disk.push(path.to_path_buf());
                }
                i
            }
            None => match abi::open_library(path) {
                // Nothing stayed loaded: a later load may try the file again.
                Err(reason) => {
                    self.refused.push(Refusal {
                        path: path.to_path_buf(),
                        reason,
                    });
                    return;
                }
                Ok(library) => {
                    opened.push(OpenedFile {
                        stamp: stamp(&canonical),
                        canonical,
                        library,
                    });
                    opened.len() - 1
                }
            },
        };
        match &opened[index].library.outcome {
            Err(reason) => self.refused.push(Refusal {
                path: path.to_path_buf(),
                reason: reason.clone(),
            }),
            Ok(decls) => {
                for d in decls {
                    match d {
                        Err(reason) => self.refused.push(Refusal {
                            path: path.to_path_buf(),
                            reason: reason.clone(),
                        }),
                        Ok(decl) => {
                            if let Some(first) = self.plugins.iter().find(|p| p.id == decl.id) {
                                self.refused.push(Refusal {
                                    path: path.to_path_buf(),
                                    reason: format!(
                                        "its plugin id {} is already taken by {}, which was found first",
                                        decl.id,
                                        first.path.display()
                                    ),
                                });
                                continue;
                            }
                            self.plugins.push(LoadedPlugin {
                                kind: decl.kind,
                                id: decl.id.clone(),
                                version: decl.version.clone(),
                                description: decl.description.clone(),
                                path: path.to_path_buf(),
                                origin,
                                abi_version: crate::ABI_VERSION,
                                decl: decl.clone(),
                            });
                        }
                    }
                }
            }
        }
    }

    /// The plugin of this kind and id.
    #[must_use]
    pub fn find(&self, kind: Kind, id: &str) -> Option<&LoadedPlugin> {
        self.plugins.iter().find(|p| p.kind == kind && p.id == id)
    }

    /// Ids of the plugins of a kind, in load order.
    #[must_use]
    pub fn ids(&self, kind: Kind) -> Vec<&str> {
        self.plugins
            .iter()
            .filter(|p| p.kind == kind)
            .map(|p| p.id.as_str())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh folder under the system's temporary folder, removed on drop.
    struct Folder(PathBuf);
    impl Drop for Folder {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn library_name(stem: &str) -> String {
        format!(
            "{}{stem}{}",
            std::env::consts::DLL_PREFIX,
            std::env::consts::DLL_SUFFIX
        )
    }

    #[test]
    fn a_plugins_folder_tries_every_library_and_the_search_path_only_plugins() {
        let dir = Folder(
            std::env::temp_dir().join(format!("wedgelight-host-test-{}", std::process::id())),
        );
        std::fs::create_dir_all(&dir.0).expect("folder");
        let foreign = dir.0.join(library_name("foo"));
        let named = dir.0.join(library_name("wedgelight_plugin_fake"));
        let notes = dir.0.join("notes.txt");
        for f in [&foreign, &named, &notes] {
            std::fs::write(f, b"not a library\n").expect("write");
        }
        assert!(is_candidate(&foreign, Origin::Flag));
        assert!(is_candidate(&named, Origin::Flag));
        assert!(!is_candidate(&notes, Origin::Flag), "not a shared library");
        for origin in [Origin::Environment, Origin::BesideExecutable] {
            assert!(!is_candidate(&foreign, origin), "{origin:?}");
            assert!(is_candidate(&named, origin), "{origin:?}");
        }
        let refused = |origin| -> Vec<PathBuf> {
            PluginHost::load(&[(dir.0.clone(), origin)])
                .refused
                .into_iter()
                .map(|r| r.path)
                .collect()
        };
        assert_eq!(refused(Origin::Flag), vec![foreign, named.clone()]);
        assert_eq!(refused(Origin::Environment), vec![named]);
    }
}
