//! Test plugin: a working filter (the albedo, unshaded) whose `init`
//! appends one line, this process's id, to the file named by
//! `$WEDGELIGHT_TEST_INIT_LOG`, so that a test counts how many times a
//! process loaded it. Without the variable, `init` does nothing.

use std::io::Write;

use wedgelight_plugin_api::{export_plugins, Context, Filter, FilterRequest, PluginError};

/// The variable naming the log file.
pub const INIT_LOG_VAR: &str = "WEDGELIGHT_TEST_INIT_LOG";

struct Albedo;

impl Filter for Albedo {
    fn apply(
        &self,
        req: &FilterRequest<'_>,
        _: &Context<'_>,
        rgb: &mut [f32],
    ) -> Result<String, PluginError> {
        if rgb.len() != req.albedo.len() {
            return Err(PluginError::bad_input(
                "the colour buffer does not match the albedo",
            ));
        }
        rgb.copy_from_slice(req.albedo);
        Ok(String::new())
    }
}

fn init() -> Result<(), String> {
    let Some(path) = std::env::var_os(INIT_LOG_VAR) else {
        return Ok(());
    };
    // One write of a whole line in append mode: lines of concurrent
    // processes do not interleave.
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .and_then(|mut f| f.write_all(format!("{}\n", std::process::id()).as_bytes()))
        .map_err(|e| format!("cannot append to {}: {e}", path.to_string_lossy()))
}

export_plugins! {
    init = init;
    filter "test-count-init", "the albedo, unshaded; init logs the process id" => Albedo,
}
