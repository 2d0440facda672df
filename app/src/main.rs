//! The `wedgelight` binary: all of it lives in the library so tests can drive it.

fn main() -> std::process::ExitCode {
    wedgelight::main_entry()
}
