//! Test plugin: declares ABI version 999, which no host speaks.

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

export_plugins! { @abi 999; filter "test-bad-abi", "never loads" => Nothing }
