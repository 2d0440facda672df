//! One module per command.

pub mod bench;
pub mod demo;
pub mod process;
