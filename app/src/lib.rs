//! The `wedgelight` command line (and, with its own issue, the kiosk).
//!
//! Every command is a library call so that tests, and later the kiosk, use
//! exactly what the CLI uses. Errors a user can cause end in one plain
//! sentence on stderr and a non-zero status; never a panic or a backtrace.

pub mod cli;
pub mod commands;
pub mod error;
pub mod term;

use std::process::ExitCode;

pub use error::CliError;

/// Parses the process arguments, runs the command, prints any error.
#[must_use]
pub fn main_entry() -> ExitCode {
    install_panic_hook();
    let args: Vec<std::ffi::OsString> = std::env::args_os().collect();
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("wedgelight: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}

pub(crate) use wedgelight_core::panic_text;

/// A bug must still end in one sentence, not a backtrace.
fn install_panic_hook() {
    std::panic::set_hook(Box::new(|info| {
        // rawler catches its own panics and returns an error, which
        // becomes the sentence naming the RAW file: nothing to say here.
        if wedgelight_processing::raw::panic_is_the_decoders(
            info.location().map_or("", |l| l.file()),
        ) {
            return;
        }
        let what = panic_text(info.payload());
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        eprintln!("wedgelight: internal error ({what}{at}); outputs without a report.json are incomplete; please report this.");
    }));
}
