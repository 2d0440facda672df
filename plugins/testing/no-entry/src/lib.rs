//! Test plugin: a shared library without `wedgelight_plugin_entry`.

/// Something to export, so the library is not empty.
pub fn unrelated() -> u32 {
    42
}
