//! Command line: the doc comments below are the `--help` text. [`Settings`] is the checked
//! form a run uses; every error names the flag it is about.

use std::{
    net::{SocketAddr, ToSocketAddrs},
    path::PathBuf,
    time::Duration,
};

use clap::{Parser, ValueEnum};
use serde::Serialize;

use crate::http_client::HttpUrl;

/// Load generator for the sdr-gain service: open loop at a fixed rate (latency counted from
/// each request's scheduled send time, so stalls are not hidden) or closed loop over N
/// connections (maximum throughput), over HTTP/JSON, unary gRPC or the gRPC stream. Sends
/// real poses (the golden fixtures by default), prints a table and writes a JSON report.
#[derive(Debug, Parser)]
#[command(name = "sdr-gain-load", version, allow_negative_numbers = true)]
pub struct Args {
    /// Protocol: http (POST /v1/complete, JSON, HTTP/1.1 keep-alive), grpc (unary Complete)
    /// or grpc-stream (CompleteStream, frames pipelined, answers matched in order).
    #[arg(long, value_enum, default_value_t = Protocol::Http)]
    pub protocol: Protocol,

    /// Open loop: requests per second. Request i is due at t0 + i/RATE whatever happened to
    /// the others, and its latency is measured from that due time.
    #[arg(long, value_name = "REQ_PER_S", value_parser = parse_rate)]
    pub rate: Option<f64>,

    /// Without --rate: closed loop over this many connections, each sending its next request
    /// as soon as the last is answered. With --rate, http: the most connections opened on
    /// demand (default 1000; HTTP/1.1 has one request per connection in flight); grpc and
    /// grpc-stream: the HTTP/2 connections (one stream each) the schedule is spread over
    /// round-robin (default 1).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub connections: Option<u32>,

    /// Closed loop, grpc and grpc-stream: requests in flight per connection (concurrent
    /// unary calls sharing the connection, or frames pipelined on the stream).
    #[arg(long, value_name = "D", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=10_000))]
    pub depth: u32,

    /// Poses in every request (taken in turn from --poses, cycling).
    #[arg(long, value_name = "K", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub poses_per_request: u32,

    /// Poses to send: the trainer's golden fixture file (each case's input pose, hidden
    /// keypoints missing) or requests in the service's JSON format (one object or an array).
    /// Default: tests/fixtures/golden.json (in the working directory, else in the source tree
    /// this binary was built from).
    #[arg(long, value_name = "FILE")]
    pub poses: Option<PathBuf>,

    /// Seconds measured (after the warm-up).
    #[arg(long, value_name = "SECS", default_value = "10", value_parser = parse_positive_secs)]
    pub duration: Duration,

    /// Seconds of load before the measurement (connections opened, caches warm; not
    /// recorded).
    #[arg(long, value_name = "SECS", default_value = "1", value_parser = parse_secs)]
    pub warmup: Duration,

    /// HTTP target: http://HOST:PORT/PATH, http://HOST:PORT (path /v1/complete) or HOST:PORT.
    #[arg(
        long,
        visible_alias = "http-addr",
        value_name = "URL",
        default_value = "http://127.0.0.1:8080/v1/complete"
    )]
    pub url: String,

    /// gRPC target, HOST:PORT (or http://HOST:PORT).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: String,

    /// A request unanswered this many milliseconds after its start (open loop: after its due
    /// time) fails as a timeout; also the time allowed for the last answers after the
    /// measurement, and for a TCP connect.
    #[arg(long, value_name = "MS", default_value_t = 5000, value_parser = clap::value_parser!(u64).range(1..=3_600_000))]
    pub timeout_ms: u64,

    /// Worker threads of the generator's async runtime (1: a single-threaded runtime, which
    /// leaves the other cores to the server).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub threads: u16,

    /// The server's process id: its resident memory (VmRSS in /proc/PID/status) is sampled
    /// at the start, every second and at the end.
    #[arg(long, value_name = "PID")]
    pub pid: Option<u32>,

    /// Soak mode: print and record a window (rate, p50, p99, RSS) every SECS seconds, and
    /// report latency drift (last window against the first) and memory growth.
    #[arg(long, value_name = "SECS", value_parser = parse_interval_secs)]
    pub report_interval: Option<Duration>,

    /// Write the report as JSON to this file (parent folders are created).
    #[arg(long, value_name = "OUT")]
    pub json: Option<PathBuf>,

    /// A name for this run, copied into the report (e.g. the scenario).
    #[arg(long, value_name = "NAME")]
    pub label: Option<String>,

    /// http only: send every request with a layout the server does not know, so that it is
    /// refused (422) as soon as its first field, the layout, is parsed: the HTTP exchange and
    /// nothing of the work (no poses parsed, no preprocessing, no inference). A 422 is then the
    /// expected answer and counts as a success. The same bodies otherwise: this run is the
    /// floor of the HTTP path that a completion is compared with.
    #[arg(long)]
    pub refused: bool,
}

/// Wire protocol of a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Protocol {
    /// POST /v1/complete, JSON over HTTP/1.1.
    Http,
    /// Unary gRPC `Complete`.
    Grpc,
    /// Bidirectional gRPC `CompleteStream`.
    GrpcStream,
}

impl Protocol {
    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Protocol::Http => "http",
            Protocol::Grpc => "grpc",
            Protocol::GrpcStream => "grpc-stream",
        }
    }
}

/// Open or closed loop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    /// A fixed rate.
    Open {
        /// Requests per second.
        rate: f64,
        /// http: most connections; grpc: connections the schedule is spread over.
        connections: usize,
    },
    /// Back-to-back on each connection.
    Closed {
        /// Connections.
        connections: usize,
        /// Requests in flight per connection.
        depth: usize,
    },
}

/// Default open-loop connection limit for HTTP (one request in flight per connection).
const OPEN_HTTP_CONNECTIONS: usize = 1000;

/// The checked settings of a run.
#[derive(Clone, Debug)]
pub struct Settings {
    /// Protocol.
    pub protocol: Protocol,
    /// Loop and concurrency.
    pub mode: Mode,
    /// Poses per request.
    pub poses_per_request: usize,
    /// Poses file.
    pub poses: PathBuf,
    /// Measured time.
    pub duration: Duration,
    /// Warm-up time.
    pub warmup: Duration,
    /// HTTP target (for http).
    pub http: Option<HttpUrl>,
    /// gRPC target address and authority (for grpc, grpc-stream).
    pub grpc: Option<(SocketAddr, String)>,
    /// Request timeout.
    pub timeout: Duration,
    /// Runtime worker threads.
    pub threads: usize,
    /// Server process to sample.
    pub pid: Option<u32>,
    /// Soak window length.
    pub report_interval: Option<Duration>,
    /// JSON output.
    pub json: Option<PathBuf>,
    /// Run name.
    pub label: Option<String>,
    /// Requests are meant to be refused at their layout (`--refused`).
    pub refused: bool,
}

impl Settings {
    /// Checks the arguments together.
    pub fn from_args(a: Args) -> Result<Settings, String> {
        let mode = match (a.rate, a.connections) {
            (Some(rate), connections) => {
                if a.depth != 1 {
                    return Err(format!(
                        "--depth {}: only the closed loop has a depth; the open loop sends \
                         each request when it is due, however many are in flight",
                        a.depth
                    ));
                }
                let default = match a.protocol {
                    Protocol::Http => OPEN_HTTP_CONNECTIONS,
                    Protocol::Grpc | Protocol::GrpcStream => 1,
                };
                Mode::Open {
                    rate,
                    connections: connections.map_or(default, |c| c as usize),
                }
            }
            (None, Some(connections)) => {
                if a.protocol == Protocol::Http && a.depth != 1 {
                    return Err(format!(
                        "--depth {}: HTTP/1.1 carries one request per connection at a time; \
                         use more --connections",
                        a.depth
                    ));
                }
                Mode::Closed {
                    connections: connections as usize,
                    depth: a.depth as usize,
                }
            }
            (None, None) => {
                return Err(
                    "give --rate REQ_PER_S (open loop) or --connections N (closed loop)".into(),
                );
            }
        };
        if let Some(interval) = a.report_interval
            && interval > a.duration
        {
            return Err(format!(
                "--report-interval {} s is longer than --duration {} s",
                interval.as_secs_f64(),
                a.duration.as_secs_f64()
            ));
        }
        if a.refused && a.protocol != Protocol::Http {
            return Err(format!(
                "--refused: only with --protocol http (got {})",
                a.protocol.name()
            ));
        }
        let poses = match a.poses {
            Some(p) => p,
            None => crate::poses::default_path().ok_or(
                "--poses not given and tests/fixtures/golden.json not found; give --poses FILE",
            )?,
        };
        let (http, grpc) = match a.protocol {
            Protocol::Http => (Some(HttpUrl::parse(&a.url)?), None),
            Protocol::Grpc | Protocol::GrpcStream => (None, Some(parse_grpc_addr(&a.grpc_addr)?)),
        };
        Ok(Settings {
            protocol: a.protocol,
            mode,
            poses_per_request: a.poses_per_request as usize,
            poses,
            duration: a.duration,
            warmup: a.warmup,
            http,
            grpc,
            timeout: Duration::from_millis(a.timeout_ms),
            threads: usize::from(a.threads),
            pid: a.pid,
            report_interval: a.report_interval,
            json: a.json,
            label: a.label,
            refused: a.refused,
        })
    }
}

/// Resolves `host:port` to its first address.
pub fn resolve(host: &str, port: u16) -> Result<SocketAddr, String> {
    (host, port)
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve {host}: {e}"))?
        .next()
        .ok_or_else(|| format!("{host} has no address"))
}

/// `HOST:PORT` or `http://HOST:PORT` to an address and the authority sent as `:authority`.
fn parse_grpc_addr(text: &str) -> Result<(SocketAddr, String), String> {
    let authority = text
        .strip_prefix("http://")
        .unwrap_or(text)
        .trim_end_matches('/');
    let bad = |why: &str| format!("--grpc-addr {text:?}: {why}");
    let (host, port) = authority
        .rsplit_once(':')
        .ok_or_else(|| bad("expected HOST:PORT"))?;
    let port: u16 = port
        .parse()
        .map_err(|_| bad("the port is not a number 0-65535"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() {
        return Err(bad("no host"));
    }
    let addr = resolve(host, port).map_err(|e| bad(&e))?;
    Ok((addr, authority.to_string()))
}

fn parse_f64(text: &str) -> Result<f64, String> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a number"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{text:?} is not a finite number"))
    }
}

/// A request rate: finite, > 0, at most 10 million per second.
fn parse_rate(text: &str) -> Result<f64, String> {
    let v = parse_f64(text)?;
    if v > 0.0 && v <= 1e7 {
        Ok(v)
    } else {
        Err(format!("{v} is not a rate in (0, 1e7] requests per second"))
    }
}

/// Seconds, ≥ 0 and at most 30 days.
fn parse_secs(text: &str) -> Result<Duration, String> {
    let v = parse_f64(text)?;
    if (0.0..=30.0 * 86400.0).contains(&v) {
        Ok(Duration::from_secs_f64(v))
    } else {
        Err(format!("{v} is not a number of seconds in [0, 2592000]"))
    }
}

/// Seconds, > 0.
fn parse_positive_secs(text: &str) -> Result<Duration, String> {
    let d = parse_secs(text)?;
    if d.is_zero() {
        Err("must be more than 0 seconds".into())
    } else {
        Ok(d)
    }
}

/// A soak window: at least 0.1 s (windows are closed by the millisecond timer).
fn parse_interval_secs(text: &str) -> Result<Duration, String> {
    let d = parse_secs(text)?;
    if d < Duration::from_millis(100) {
        Err("must be at least 0.1 seconds".into())
    } else {
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    fn settings(args: &[&str]) -> Result<Settings, String> {
        let mut all = vec!["sdr-gain-load"];
        all.extend_from_slice(args);
        let a = Args::try_parse_from(all).map_err(|e| e.to_string())?;
        Settings::from_args(a)
    }

    #[test]
    fn cli_is_consistent() {
        Args::command().debug_assert();
    }

    #[test]
    fn modes() {
        let s = settings(&["--rate", "2000"]).unwrap();
        assert_eq!(
            s.mode,
            Mode::Open {
                rate: 2000.0,
                connections: 1000
            }
        );
        let s = settings(&["--rate", "5", "--protocol", "grpc-stream"]).unwrap();
        assert_eq!(
            s.mode,
            Mode::Open {
                rate: 5.0,
                connections: 1
            }
        );
        let s = settings(&["--connections", "4", "--protocol", "grpc", "--depth", "8"]).unwrap();
        assert_eq!(
            s.mode,
            Mode::Closed {
                connections: 4,
                depth: 8
            }
        );
        assert_eq!(s.grpc.unwrap().0, "127.0.0.1:50051".parse().unwrap());
        assert_eq!(s.duration, Duration::from_secs(10));
        assert_eq!(s.threads, 1);
    }

    #[test]
    fn errors_name_the_flag() {
        let e = settings(&[]).unwrap_err();
        assert!(e.contains("--rate") && e.contains("--connections"), "{e}");
        for (args, flag) in [
            (vec!["--rate", "-1"], "--rate"),
            (vec!["--rate", "nan"], "--rate"),
            (vec!["--rate", "0"], "--rate"),
            (vec!["--connections", "0"], "--connections"),
            (vec!["--rate", "1", "--duration", "0"], "--duration"),
            (vec!["--rate", "1", "--warmup", "-2"], "--warmup"),
            (vec!["--connections", "2", "--depth", "4"], "--depth"),
            (
                vec!["--rate", "1", "--protocol", "grpc", "--depth", "2"],
                "--depth",
            ),
            (vec!["--rate", "1", "--url", "https://x:1"], "--url"),
            (
                vec!["--rate", "1", "--protocol", "grpc", "--grpc-addr", "nohost"],
                "--grpc-addr",
            ),
            (
                vec!["--rate", "1", "--report-interval", "20"],
                "--report-interval",
            ),
            (
                vec!["--rate", "1", "--report-interval", "0.01"],
                "--report-interval",
            ),
            (vec!["--rate", "1", "--protocol", "udp"], "--protocol"),
        ] {
            let e = settings(&args).unwrap_err();
            assert!(e.contains(flag), "{args:?}: {e}");
        }
    }

    #[test]
    fn http_addr_is_an_alias_of_url() {
        let s = settings(&["--rate", "1", "--http-addr", "127.0.0.1:18080"]).unwrap();
        let u = s.http.unwrap();
        assert_eq!(u.addr.port(), 18080);
        assert_eq!(u.path, "/v1/complete");
    }
}
