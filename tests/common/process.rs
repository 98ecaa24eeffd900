//! The real `sdr-gain` binary as a child process: started on loopback port 0, its addresses
//! read from its own "serving" log line, signalled, measured (VmRSS) and reaped.

use std::{
    io::{BufRead, BufReader},
    net::SocketAddr,
    process::{Child, Command, ExitStatus, Stdio},
    sync::{Arc, Mutex, mpsc},
    time::{Duration, Instant},
};

/// The `sdr-gain` binary, run from the crate root (where `./.venv` and `models/` are), with
/// none of the test's own `SDR_GAIN_*` variables.
pub fn sdr_gain() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_sdr-gain"));
    cmd.current_dir(env!("CARGO_MANIFEST_DIR"));
    for (key, _) in std::env::vars_os() {
        if key.to_string_lossy().starts_with("SDR_GAIN_") {
            cmd.env_remove(&key);
        }
    }
    cmd
}

/// A running `sdr-gain serve`. Killed (SIGKILL) on drop if it is still running, so a failed
/// test leaves no process behind.
pub struct Spawned {
    child: Child,
    /// HTTP address it listens on.
    pub http: SocketAddr,
    /// gRPC address it listens on.
    pub grpc: SocketAddr,
    /// Every log line (JSON) so far.
    logs: Arc<Mutex<Vec<String>>>,
    /// The exit status, once reaped.
    status: Option<ExitStatus>,
}

/// Parses `Some(127.0.0.1:1234)` (how the "serving" line prints an `Option<SocketAddr>`).
fn addr_field(line: &serde_json::Value, field: &str) -> Option<SocketAddr> {
    let s = line.get(field)?.as_str()?;
    s.strip_prefix("Some(")?.strip_suffix(')')?.parse().ok()
}

impl Spawned {
    /// Starts `sdr-gain serve` on 127.0.0.1 port 0 (HTTP and gRPC) with JSON logs and `args`
    /// on top, and waits until it is serving. ONNX Runtime is found as the server finds it
    /// (./.venv of the crate, or `ORT_DYLIB_PATH`); no other `SDR_GAIN_*` variable leaks in.
    pub fn start(args: &[&str]) -> Spawned {
        Spawned::start_with_env(args, &[])
    }

    /// [`Spawned::start`] with these environment variables set as well.
    pub fn start_with_env(args: &[&str], env: &[(&str, &str)]) -> Spawned {
        let mut cmd = sdr_gain();
        cmd.envs(env.iter().copied());
        cmd.args([
            "serve",
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
            "--log-format",
            "json",
        ])
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
        let mut child = cmd.spawn().expect("spawn sdr-gain");
        let stderr = child.stderr.take().expect("stderr");
        let logs = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = mpsc::channel();
        {
            // Keep reading stderr for the whole life of the process (a full pipe would block
            // the server's logging).
            let logs = logs.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stderr).lines() {
                    let Ok(line) = line else { break };
                    if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line)
                        && v.get("message").and_then(|m| m.as_str()) == Some("serving")
                        && let (Some(h), Some(g)) = (addr_field(&v, "http"), addr_field(&v, "grpc"))
                    {
                        let _ = tx.send((h, g));
                    }
                    logs.lock().unwrap_or_else(|p| p.into_inner()).push(line);
                }
            });
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok((http, grpc)) => {
                    return Spawned {
                        child,
                        http,
                        grpc,
                        logs,
                        status: None,
                    };
                }
                Err(_) => {
                    if let Ok(Some(status)) = child.try_wait() {
                        std::thread::sleep(Duration::from_millis(100));
                        panic!(
                            "sdr-gain exited before serving ({status}):\n{}",
                            logs.lock().unwrap().join("\n")
                        );
                    }
                    if Instant::now() > deadline {
                        let _ = child.kill();
                        panic!(
                            "sdr-gain did not start serving within 60 s:\n{}",
                            logs.lock().unwrap().join("\n")
                        );
                    }
                }
            }
        }
    }

    /// Process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Resident set size (VmRSS) in KiB.
    pub fn rss_kib(&self) -> u64 {
        rss_kib(self.pid())
    }

    /// Sends SIGTERM.
    pub fn sigterm(&self) {
        self.signal(libc::SIGTERM);
    }

    /// Sends SIGHUP (reload the model).
    pub fn sighup(&self) {
        self.signal(libc::SIGHUP);
    }

    fn signal(&self, sig: libc::c_int) {
        let pid = libc::pid_t::try_from(self.pid()).expect("pid fits pid_t");
        // SAFETY: kill(2) with a pid this process spawned and has not reaped yet.
        let rc = unsafe { libc::kill(pid, sig) };
        assert_eq!(rc, 0, "kill({sig}): {}", std::io::Error::last_os_error());
    }

    /// Waits up to `timeout` for the process to exit (polling every 5 ms, so the exit time is
    /// known to within that); its status, or `None` if still running.
    pub async fn wait_exit(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let until = Instant::now() + timeout;
        loop {
            if let Some(s) = self.status {
                return Some(s);
            }
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                self.status = Some(s);
                return Some(s);
            }
            if Instant::now() >= until {
                return None;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    /// The log lines so far (JSON, one object a line).
    pub fn logs(&self) -> Vec<String> {
        self.logs.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

/// Resident set size (VmRSS) of process `pid` in KiB, from /proc/PID/status.
pub fn rss_kib(pid: u32) -> u64 {
    let status =
        std::fs::read_to_string(format!("/proc/{pid}/status")).expect("read /proc/PID/status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/PID/status")
}

impl Drop for Spawned {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let logs = self.logs();
            let tail = &logs[logs.len().saturating_sub(40)..];
            eprintln!("last server log lines:\n{}", tail.join("\n"));
        }
        if self.status.is_none() && matches!(self.child.try_wait(), Ok(None)) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
