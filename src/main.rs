//! The `sdr-gain` binary: `serve` (default), `complete` (offline) and `health`, in
//! [`sdr_gain::commands`].

use std::process::ExitCode;

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> ExitCode {
    sdr_gain::commands::main()
}
