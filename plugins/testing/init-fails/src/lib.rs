//! Test plugin: its init reports failure.

use wedgelight_plugin_api::{export_plugins, Context, Filter, FilterRequest, PluginError};

struct Nothing;

impl Filter for Nothing {
    fn apply(
        &self,
        _: &FilterRequest<'_>,
        _: &Context<'_>,
        _: &mut [f32],
    ) -> Result<String, PluginError> {
        Ok(String::new())
    }
}

fn init() -> Result<(), String> {
    Err("the licence file is missing".into())
}

export_plugins! { init = init; filter "test-init-fails", "never loads" => Nothing }
