//! `sdr-gain-load`: the project's load generator for the sdr-gain service.
//!
//! Open loop at a fixed rate (latency from each request's scheduled send time, so a stall in
//! the server or in the generator shows as latency) or closed loop over N connections, over
//! HTTP/JSON, unary gRPC or the gRPC stream; real poses, pre-encoded; HdrHistogram
//! percentiles, errors by kind, server memory from /proc, soak windows. See `--help`.
//!
//! One behaviour per module: [`cli`] (flags), [`poses`] (the pose file), [`encode`] (bodies),
//! [`schedule`] (timeline, open-loop schedule), [`timer`] (precise sleeps), [`unary`] and [`stream`] (the drivers),
//! [`http_client`] and [`grpc_client`] (the wire), [`record`] (histograms, windows),
//! [`failure`] (error kinds), [`rss`] (memory), [`report`] (JSON and table), [`run`].

mod cli;
mod encode;
mod failure;
mod grpc_client;
mod http_client;
mod poses;
mod record;
mod report;
mod rss;
mod run;
mod schedule;
mod stream;
mod timer;
mod unary;

use std::{io::Write, process::ExitCode};

use clap::Parser;

/// The same allocator as the server: the generator shares the machine's cores with it, so the
/// cheaper its own encoding and decoding, the more of the machine the server gets.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Exit status for unusable arguments or inputs.
const BAD_INPUT: u8 = 2;

fn main() -> ExitCode {
    let settings = match cli::Settings::from_args(cli::Args::parse()) {
        Ok(s) => s,
        Err(e) => return fail(BAD_INPUT, &e),
    };
    let poses = match poses::load(&settings.poses, "--poses") {
        Ok(p) => p,
        Err(e) => return fail(BAD_INPUT, &e),
    };
    let bodies = match encode::encode(
        &poses,
        settings.poses_per_request,
        settings.protocol,
        settings.refused,
    ) {
        Ok(b) => b,
        Err(e) => return fail(BAD_INPUT, &e),
    };
    if let Some(pid) = settings.pid
        && let Err(e) = rss::read_kib(pid)
    {
        return fail(BAD_INPUT, &format!("--pid {pid}: {e}"));
    }
    let runtime = if settings.threads == 1 {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
    } else {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(settings.threads)
            .enable_all()
            .build()
    };
    let runtime = match runtime {
        Ok(r) => r,
        Err(e) => return fail(1, &format!("cannot start the async runtime: {e}")),
    };
    // Spawned, so that with several threads the run itself is on a worker too (block_on's
    // own future would run on this thread, one more than --threads).
    let run = runtime.spawn(run::run(settings.clone(), run::Inputs { poses, bodies }));
    let report = match runtime.block_on(run) {
        Ok(Ok(r)) => r,
        Ok(Err(e)) => return fail(1, &e),
        Err(e) => return fail(1, &format!("the run failed: {e}")),
    };
    print!("{}", report::table(&report));
    let _ = std::io::stdout().flush();
    if let Some(path) = &settings.json {
        let written = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map_or(Ok(()), std::fs::create_dir_all)
            .and_then(|()| {
                let text = serde_json::to_string_pretty(&report).map_err(std::io::Error::other)?;
                std::fs::write(path, text + "\n")
            });
        if let Err(e) = written {
            return fail(
                1,
                &format!("--json {}: cannot write it: {e}", path.display()),
            );
        }
    }
    // The runtime may hold connection tasks; do not wait for them.
    runtime.shutdown_background();
    ExitCode::SUCCESS
}

fn fail(code: u8, message: &str) -> ExitCode {
    eprintln!("sdr-gain-load: {message}");
    ExitCode::from(code)
}
