//! The `sdr-gain` binary's commands: `serve` (default), `complete` (offline) and `health`.
//! Here rather than in `src/main.rs` so that their code (the whole serving stack, which the
//! commands' futures contain) is compiled once, in this library: async code polled from
//! another crate is compiled again there, and the binary's build waited on that copy.

use std::{
    io::{IsTerminal, Read, Write},
    net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, TcpStream},
    process::ExitCode,
    time::Duration,
};

use crate::{
    CompleteRequest, Core, Metrics, Model, StartupError,
    config::{Cli, Command, CompleteArgs, HealthArgs, LogFormat, ModelArgs, ServeArgs},
    json::parse_json,
    server::{self, Listeners},
    telemetry::Telemetry,
};
use clap::Parser;
use tracing_subscriber::{Layer, filter::Targets, layer::SubscriberExt, util::SubscriberInitExt};

/// Runs the command line's command.
pub fn main() -> ExitCode {
    match Cli::parse().into_command() {
        Command::Serve(args) => report(serve(*args)),
        Command::Complete(args) => {
            report(init_logging(&args.model, None).and_then(|()| complete(args)))
        }
        Command::Health(args) => health(&args),
    }
}

/// Logs to stderr (stdout is the `complete` command's output). A bad filter is refused, not
/// silently replaced, so a typo cannot hide the logs someone asked for. With `telemetry`, the
/// spans also go to the trace exporter, which has a filter of its own (so the log filter
/// applies to the log lines only).
fn init_logging(args: &ModelArgs, telemetry: Option<&Telemetry>) -> Result<(), StartupError> {
    let filter: Targets = args
        .log
        .parse()
        .map_err(|e| StartupError::Config(format!("--log / SDR_GAIN_LOG {:?}: {e}", args.log)))?;
    let fmt = tracing_subscriber::fmt::layer()
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    let fmt = match args.log_format {
        LogFormat::Text => fmt.with_filter(filter).boxed(),
        LogFormat::Json => fmt.json().flatten_event(true).with_filter(filter).boxed(),
    };
    tracing_subscriber::registry()
        .with(fmt)
        .with(telemetry.map(Telemetry::layer))
        .try_init()
        .map_err(|e| StartupError::Config(format!("cannot start logging: {e}")))
}

fn report(result: Result<(), StartupError>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %e, "cannot continue");
            eprintln!("sdr-gain: {e}");
            ExitCode::FAILURE
        }
    }
}

fn runtime() -> Result<tokio::runtime::Runtime, StartupError> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|source| StartupError::Io {
            context: "cannot start the async runtime".into(),
            source,
        })
}

fn load(args: &ModelArgs, metrics: Metrics) -> Result<Core, StartupError> {
    let model = Model::load(&args.model_options())?;
    tracing::info!(
        model = %model.manifest.model_id(),
        provider = %model.provider,
        ort_library = %model.ort_library.display(),
        ort_build = %model.ort_build_info,
        "model validated"
    );
    Core::new(model, args.core_config(), metrics)
}

fn serve(args: ServeArgs) -> Result<(), StartupError> {
    let rt = runtime()?;
    // the exporter's gRPC channel runs on the runtime, so it is made inside it
    let telemetry = {
        let _in_runtime = rt.enter();
        Telemetry::start(&args.telemetry_options())?
    };
    init_logging(&args.model, telemetry.as_ref())?;
    // a bad option (e.g. an unreadable tokens file) stops the start before anything binds
    let options = args.server_options()?;
    if let Some(endpoint) = &args.otlp_endpoint {
        tracing::info!(endpoint, service_name = %args.otlp_service_name, sample_ratio = args.otlp_sample_ratio, "exporting traces");
    }
    let result = rt.block_on(async {
        let listeners = Listeners::bind(args.http_addr, args.grpc_addr, args.metrics_addr)
            .await?
            .with_unix(args.http_uds.as_deref(), args.grpc_uds.as_deref())?;
        let core = load(&args.model, Metrics::new())?;
        server::run(core, listeners, options, server::shutdown_signal()).await
    });
    // the spans of the drained requests are exported before the runtime (which runs the
    // exporter's connection) stops
    if let Some(t) = telemetry {
        t.shutdown();
    }
    // run() has drained within --drain-timeout-ms; a blocking task still going (a model
    // reload warming up) must not keep the process past it
    rt.shutdown_timeout(Duration::from_millis(500));
    result
}

fn complete(args: CompleteArgs) -> Result<(), StartupError> {
    let input = match args.input.as_deref() {
        None => read_stdin()?,
        Some(p) if p.as_os_str() == "-" => read_stdin()?,
        Some(p) => std::fs::read(p).map_err(|source| StartupError::Io {
            context: format!("cannot read {}", p.display()),
            source,
        })?,
    };
    let req: CompleteRequest = parse_json(&input).map_err(|e| bad_input(&e))?;
    let rt = runtime()?;
    let response = rt.block_on(async {
        let core = load(&args.model, Metrics::new())?;
        core.complete(&req).await.map_err(|e| bad_input(&e))
    })?;
    let text = if args.pretty {
        serde_json::to_string_pretty(&response)
    } else {
        serde_json::to_string(&response)
    }
    .map_err(|e| StartupError::Config(format!("cannot encode the response: {e}")))?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "{text}").map_err(|source| StartupError::Io {
        context: "cannot write the response".into(),
        source,
    })
}

fn bad_input(e: &crate::Error) -> StartupError {
    StartupError::Rejected {
        code: e.code(),
        message: e.to_string(),
    }
}

fn read_stdin() -> Result<Vec<u8>, StartupError> {
    let mut buf = Vec::new();
    std::io::stdin()
        .read_to_end(&mut buf)
        .map_err(|source| StartupError::Io {
            context: "cannot read stdin".into(),
            source,
        })?;
    Ok(buf)
}

/// GET /readyz over a plain TCP connection (no HTTP client library needed).
fn health(args: &HealthArgs) -> ExitCode {
    let mut addr = args.http_addr;
    if addr.ip().is_unspecified() {
        let local: IpAddr = if addr.is_ipv4() {
            Ipv4Addr::LOCALHOST.into()
        } else {
            Ipv6Addr::LOCALHOST.into()
        };
        addr = SocketAddr::new(local, addr.port());
    }
    let timeout = Duration::from_millis(args.timeout_ms.max(1));
    let check = || -> std::io::Result<String> {
        let mut s = TcpStream::connect_timeout(&addr, timeout)?;
        s.set_read_timeout(Some(timeout))?;
        s.set_write_timeout(Some(timeout))?;
        write!(
            s,
            "GET /readyz HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
        )?;
        let mut response = String::new();
        s.read_to_string(&mut response)?;
        Ok(response)
    };
    match check() {
        Ok(response) if response.starts_with("HTTP/1.1 200") => {
            println!("ready");
            ExitCode::SUCCESS
        }
        Ok(response) => {
            let status = response.lines().next().unwrap_or("no response");
            eprintln!("not ready: {status}");
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("not ready: cannot reach http://{addr}/readyz: {e}");
            ExitCode::FAILURE
        }
    }
}
