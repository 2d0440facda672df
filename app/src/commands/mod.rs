//! One module per command.

pub mod bench;
pub mod capture;
pub mod db;
pub mod demo;
pub mod plugins;
pub mod process;
pub mod ptm;
pub mod relight;
