//! The app's side of the plugin host: one host per process, shared by
//! every front end (the CLI's commands, bench, the kiosk's jobs and its
//! annotation thread), and the calls into plugins with `processing`'s
//! types, converted by `wedgelight_plugin_bridge`.
//!
//! Loading happens once: the first [`PluginDirs::host`] of a process scans
//! the folders and loads the libraries (each `init` runs then); later calls
//! get the same [`Arc<PluginHost>`]. A call naming other `--plugins`
//! folders (which a one-shot command never makes, but a test or a library
//! user may) gets its own host for that search path, scanned once too; it
//! loads only libraries no host of this process has loaded, since
//! `PluginHost` keeps one registry of opened libraries per process. Looking
//! again is explicit: [`PluginDirs::reload`] (the kiosk's "Reload plugins").

use std::path::PathBuf;
use std::sync::{Arc, Mutex, PoisonError};

use wedgelight_plugin_api::{Kind, LoadedPlugin, PluginHost, SolveRequest};
use wedgelight_plugin_bridge::maps::{self as bridge_maps, SolveMaps};
use wedgelight_plugin_bridge::options::{PtmOptions, SolveAnswer, SolverOptions};
use wedgelight_plugin_bridge::{call_failed, lights, progress as bridge_progress, stack};
use wedgelight_processing::calibration::LightCalibration;
use wedgelight_processing::ps::{PsResult, RobustOptions, SolverId};
use wedgelight_processing::stack::StackView;
use wedgelight_processing::{Progress, Vec3};

use crate::Error;

/// The folders searched for plugins before `$WEDGELIGHT_PLUGINS` and the
/// executable's folder (the CLI's `--plugins DIR`, repeatable). Every
/// shared library in them is tried, whatever its name; the host lists each
/// one it refused.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PluginDirs {
    pub plugin_dirs: Vec<PathBuf>,
}

/// The hosts of this process, by the `--plugins` folders they were asked
/// for (in practice one: a process has one set of flags).
static HOSTS: Mutex<Vec<(Vec<PathBuf>, Arc<PluginHost>)>> = Mutex::new(Vec::new());

impl PluginDirs {
    /// This process's plugin host for these folders (then
    /// `$WEDGELIGHT_PLUGINS` and the executable's folder): loaded by the
    /// first call, shared by every later one. Cheap after the first.
    #[must_use]
    pub fn host(&self) -> Arc<PluginHost> {
        // Held while loading, so two threads asking at once load once.
        let mut hosts = HOSTS.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some((_, host)) = hosts.iter().find(|(dirs, _)| *dirs == self.plugin_dirs) {
            return Arc::clone(host);
        }
        let host = Arc::new(PluginHost::discover(&self.plugin_dirs));
        hosts.push((self.plugin_dirs.clone(), Arc::clone(&host)));
        host
    }

    /// Looks in the same folders again and makes the result this process's
    /// host for them: libraries added since load (their `init` runs once),
    /// removed ones are no longer offered, and a library already loaded
    /// keeps its plugins without a second `init` (a changed file is reported,
    /// and takes a restart). Calls already running keep the host they have.
    #[must_use]
    pub fn reload(&self) -> Reloaded {
        let before = self.host();
        let host = Arc::new(before.reload());
        let mut hosts = HOSTS.lock().unwrap_or_else(PoisonError::into_inner);
        match hosts.iter_mut().find(|(dirs, _)| *dirs == self.plugin_dirs) {
            Some((_, shared)) => *shared = Arc::clone(&host),
            None => hosts.push((self.plugin_dirs.clone(), Arc::clone(&host))),
        }
        Reloaded::between(&before, host)
    }
}

/// What a reload changed.
#[derive(Debug, Clone)]
pub struct Reloaded {
    /// The host now shared.
    pub host: Arc<PluginHost>,
    /// Ids offered now and not before.
    pub added: Vec<String>,
    /// Ids offered before and not now.
    pub removed: Vec<String>,
}

impl Reloaded {
    fn between(before: &PluginHost, host: Arc<PluginHost>) -> Self {
        let ids =
            |h: &PluginHost| -> Vec<String> { h.plugins.iter().map(|p| p.id.clone()).collect() };
        let (old, new) = (ids(before), ids(&host));
        Self {
            added: new.iter().filter(|i| !old.contains(i)).cloned().collect(),
            removed: old.iter().filter(|i| !new.contains(i)).cloned().collect(),
            host,
        }
    }

    /// One sentence for people: how many plugins, what changed, what was
    /// refused or needs a restart.
    #[must_use]
    pub fn summary(&self) -> String {
        let h = &self.host;
        let mut parts = vec![format!(
            "{} plugin{} loaded",
            h.plugins.len(),
            if h.plugins.len() == 1 { "" } else { "s" }
        )];
        if self.added.is_empty() && self.removed.is_empty() {
            parts.push("nothing new".into());
        }
        if !self.added.is_empty() {
            parts.push(format!("new: {}", self.added.join(", ")));
        }
        if !self.removed.is_empty() {
            parts.push(format!("gone: {}", self.removed.join(", ")));
        }
        if !h.refused.is_empty() {
            parts.push(format!(
                "{} file{} refused ({})",
                h.refused.len(),
                if h.refused.len() == 1 { "" } else { "s" },
                h.refused
                    .iter()
                    .map(|r| format!("{}: {}", r.path.display(), r.reason))
                    .collect::<Vec<_>>()
                    .join("; ")
            ));
        }
        if !h.changed_on_disk.is_empty() {
            parts.push(format!(
                "changed on disk, the loaded version kept until a restart: {}",
                h.changed_on_disk
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        format!("Plugins reloaded: {}.", parts.join("; "))
    }
}

/// What a solver plugin is asked: the inputs of `ps::solve`.
#[derive(Debug, Clone, Copy)]
pub struct SolveCall<'a> {
    /// The solver the plugin stands for, recorded in the result.
    pub solver: SolverId,
    pub view: StackView<'a>,
    pub directions: &'a [Vec3],
    pub calibration: Option<&'a LightCalibration>,
    pub mask: Option<&'a [bool]>,
    pub robust: &'a RobustOptions,
}

/// Solves through a solver plugin; the same answer as `ps::solve`.
pub fn solve_with(
    plugin: &LoadedPlugin,
    call: &SolveCall<'_>,
    progress: &Progress<'_>,
) -> Result<PsResult, Error> {
    let view = call.view;
    let dirs = lights::flat_directions(call.directions);
    let mask_bytes = lights::mask_bytes(call.mask);
    let calibration_json = lights::calibration_json(call.calibration);
    let options_json = SolverOptions::json(call.robust);
    let request = SolveRequest {
        stack: stack::stack_ref(&view),
        directions: &dirs,
        mask: mask_bytes.as_deref(),
        calibration_json: calibration_json.as_deref(),
        options_json: &options_json,
    };
    let mut maps = SolveMaps::new(view.width() * view.height());
    let json = bridge_progress::with_host_progress(progress, |on_progress, cancelled| {
        plugin.solve(
            &request,
            &mut maps.buffers(),
            Some(on_progress),
            Some(cancelled),
        )
    })
    .map_err(|e| Error::new(call_failed("solver", plugin, &e)))?;
    let answer: SolveAnswer = serde_json::from_str(&json).map_err(|e| {
        Error::new(format!(
            "solver plugin {} ({}) returned statistics that are not valid: {e}",
            plugin.id,
            plugin.path.display()
        ))
    })?;
    if answer.version != wedgelight_plugin_api::JSON_VERSION {
        return Err(Error::new(format!(
            "solver plugin {} ({}) answers in JSON version {}, not {}",
            plugin.id,
            plugin.path.display(),
            answer.version,
            wedgelight_plugin_api::JSON_VERSION
        )));
    }
    let SolveMaps {
        normals,
        albedo,
        inliers,
        residual,
    } = maps;
    Ok(PsResult {
        width: view.width(),
        height: view.height(),
        solver: call.solver,
        normals,
        albedo,
        inliers,
        residual,
        stats: answer.stats,
    })
}

/// The solver plugins available, for messages.
#[must_use]
pub fn solver_ids(host: &PluginHost) -> Vec<&str> {
    host.ids(Kind::Solver)
}

/// Fits a PTM through a fitter plugin; the same answer as `ptm::fit`.
pub fn fit_ptm(
    plugin: &LoadedPlugin,
    view: StackView<'_>,
    directions: &[Vec3],
    format: wedgelight_processing::ptm::PtmFormat,
    progress: &Progress<'_>,
) -> Result<wedgelight_processing::ptm::PtmFit, Error> {
    use wedgelight_processing::ptm::PtmFormat;
    let pixels = view.width() * view.height();
    let dirs = lights::flat_directions(directions);
    let options_json = PtmOptions::json(format);
    let request = wedgelight_plugin_api::FitRequest {
        stack: stack::stack_ref(&view),
        directions: &dirs,
        options_json: &options_json,
    };
    let per_pixel = if format == PtmFormat::Lrgb { 6 } else { 18 };
    let mut coefficients = vec![0f32; per_pixel * pixels];
    let mut rgb = vec![[0f32; 3]; if format == PtmFormat::Lrgb { pixels } else { 0 }];
    bridge_progress::with_host_progress(progress, |on_progress, _| {
        plugin.fit(
            &request,
            &mut coefficients,
            rgb.as_flattened_mut(),
            Some(on_progress),
        )
    })
    .map_err(|e| Error::new(call_failed("PTM fitter", plugin, &e)))?;
    Ok(wedgelight_processing::ptm::PtmFit {
        width: view.width(),
        height: view.height(),
        format,
        coefficients,
        rgb,
    })
}

/// Runs a filter plugin on normal and albedo maps; linear RGB out.
pub fn filter(
    plugin: &LoadedPlugin,
    normals: &[[f32; 3]],
    albedo: &[[f32; 3]],
    width: usize,
    height: usize,
    params_json: &str,
) -> Result<Vec<[f32; 3]>, Error> {
    let mut rgb = vec![[0f32; 3]; width * height];
    let request = bridge_maps::filter_request(normals, albedo, width, height, params_json);
    plugin
        .filter(&request, rgb.as_flattened_mut())
        .map_err(|e| Error::new(call_failed("filter", plugin, &e)))?;
    Ok(rgb)
}

/// Fits the HSH RTI through its fitter plugin (`hsh`).
pub fn fit_hsh(
    plugin: &LoadedPlugin,
    view: StackView<'_>,
    directions: &[Vec3],
) -> Result<wedgelight_processing::hsh::HshFit, Error> {
    let pixels = view.width() * view.height();
    let dirs = lights::flat_directions(directions);
    let options_json =
        serde_json::json!({ "version": wedgelight_plugin_api::JSON_VERSION }).to_string();
    let request = wedgelight_plugin_api::FitRequest {
        stack: stack::stack_ref(&view),
        directions: &dirs,
        options_json: &options_json,
    };
    let mut coefficients = vec![0f32; pixels * 3 * wedgelight_processing::hsh::TERMS];
    plugin
        .fit(&request, &mut coefficients, &mut [], None)
        .map_err(|e| Error::new(call_failed("RTI fitter", plugin, &e)))?;
    Ok(wedgelight_processing::hsh::HshFit {
        width: view.width(),
        height: view.height(),
        coefficients,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_host_per_folder_list_and_a_reload_replaces_it() {
        let dir =
            std::env::temp_dir().join(format!("wedgelight-shared-host-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("folder");
        let args = PluginDirs {
            plugin_dirs: vec![dir.clone()],
        };
        let first = args.host();
        assert!(
            Arc::ptr_eq(&first, &args.host()),
            "loaded once, then shared"
        );
        assert!(Arc::ptr_eq(&first, &args.clone().host()), "by its folders");
        let reloaded = args.reload();
        assert!(!Arc::ptr_eq(&first, &reloaded.host), "a reload looks again");
        assert!(
            Arc::ptr_eq(&reloaded.host, &args.host()),
            "and is shared after"
        );
        assert!(reloaded.added.is_empty() && reloaded.removed.is_empty());
        assert!(
            reloaded.summary().starts_with("Plugins reloaded: ")
                && reloaded.summary().contains("nothing new"),
            "{}",
            reloaded.summary()
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
