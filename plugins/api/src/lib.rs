//! The Wedgelight plugin ABI (a versioned C ABI, the loader and the safe
//! trait for plugin authors) arrives with the plugin issue. Until then the
//! CLI calls `wedgelight-processing` directly; the ids it accepts for
//! `--solver` are the ones the solver plugins will register.

/// Version of the plugin ABI this host speaks; bumped on any layout change.
pub const ABI_VERSION: u32 = 1;

/// Plugin ids of the built-in photometric-stereo solvers.
pub const BUILTIN_SOLVERS: [&str; 2] = ["ps-robust", "ps-l2"];
