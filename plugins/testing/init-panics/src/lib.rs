//! Test plugin: its init panics.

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
    panic!("deliberately, in init");
}

export_plugins! { init = init; filter "test-init-panics", "never loads" => Nothing }
