//! One module per command.

pub mod batch;
pub mod bench;
pub mod capture;
pub mod db;
pub mod demo;
pub mod fatcross;
pub mod plugins;
pub mod process;
pub mod ptm;
pub mod publish;
pub mod relight;
pub mod serve;
