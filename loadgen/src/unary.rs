//! Drivers for protocols with one answer per request (HTTP, unary gRPC).
//!
//! Open loop: every tick of the schedule becomes its own task at once, however many
//! requests are still unanswered (up to the connection limit), and its latency runs from the
//! tick's due time. Closed loop: `connections × depth` workers, each sending its next
//! request as soon as the previous one is answered.

use std::{
    future::Future,
    sync::{
        Arc,
        atomic::{AtomicU64, Ordering},
    },
    time::{Duration, Instant},
};

use tokio::sync::{Notify, mpsc::UnboundedReceiver};

use crate::{
    failure::Failure,
    record::{self, Shared},
    schedule::{Tick, Timeline},
};

/// After a connection failure a closed-loop worker waits this long before trying again, so
/// a dead server is not hammered in a busy loop that would only measure the generator.
pub const RETRY_PAUSE: Duration = Duration::from_millis(10);

/// One request/answer exchange with the server.
pub trait Unary: Send + Sync + 'static {
    /// Sends body `body` (an index into the pre-encoded bodies) and waits for the complete
    /// answer. `slot` spreads requests over connections where the protocol has a fixed set.
    fn call(&self, slot: usize, body: usize) -> impl Future<Output = Result<(), Failure>> + Send;

    /// How many distinct bodies there are.
    fn bodies(&self) -> usize;
}

/// Requests started and not yet finished, with the peak.
#[derive(Default)]
pub struct InFlight {
    /// Unfinished now.
    now: AtomicU64,
    /// Most unfinished at once.
    peak: AtomicU64,
    /// Woken whenever one finishes.
    done: Notify,
}

/// Marks one request in flight until dropped.
pub struct InFlightGuard(Arc<InFlight>);

impl Drop for InFlightGuard {
    fn drop(&mut self) {
        self.0.now.fetch_sub(1, Ordering::AcqRel);
        self.0.done.notify_waiters();
    }
}

impl InFlight {
    /// One more request in flight.
    pub fn enter(self: &Arc<Self>) -> InFlightGuard {
        let now = self.now.fetch_add(1, Ordering::AcqRel) + 1;
        self.peak.fetch_max(now, Ordering::AcqRel);
        InFlightGuard(self.clone())
    }

    /// The most requests that were in flight at once.
    pub fn peak(&self) -> u64 {
        self.peak.load(Ordering::Acquire)
    }

    /// Waits until nothing is in flight or `deadline` passes.
    pub async fn wait_idle(&self, deadline: Instant) {
        loop {
            let notified = self.done.notified();
            if self.now.load(Ordering::Acquire) == 0 {
                return;
            }
            let deadline = tokio::time::Instant::from_std(deadline);
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                return;
            }
        }
    }
}

/// Runs `call` with a deadline; a missed deadline is a `timeout` failure.
async fn bounded(
    deadline: Instant,
    limit: Duration,
    call: impl Future<Output = Result<(), Failure>>,
) -> Result<(), Failure> {
    match tokio::time::timeout_at(tokio::time::Instant::from_std(deadline), call).await {
        Ok(result) => result,
        Err(_) => Err(Failure::timeout(limit)),
    }
}

/// Open loop: one task per tick until the schedule ends, then waits for the last answers
/// (each bounded by `timeout` from its due time).
pub async fn open_loop<T: Unary>(
    target: Arc<T>,
    mut ticks: UnboundedReceiver<Tick>,
    rec: Shared,
    timeout: Duration,
    flight: Arc<InFlight>,
    timeline: Timeline,
) {
    let bodies = target.bodies().max(1) as u64;
    while let Some(tick) = ticks.recv().await {
        let guard = flight.enter();
        let (target, rec) = (target.clone(), rec.clone());
        tokio::spawn(async move {
            let _guard = guard;
            let started = Instant::now();
            let body = (tick.index % bodies) as usize;
            let call = target.call(tick.index as usize, body);
            let result = bounded(tick.due + timeout, timeout, call).await;
            let end = Instant::now();
            let mut r = record::lock(&rec);
            r.record_lag(tick.due, started);
            r.record(tick.due, end, result);
        });
    }
    flight.wait_idle(timeline.drain_deadline).await;
}

/// Closed loop: `connections × depth` workers until the measurement ends. Worker `w` uses
/// connection slot `w / depth` and bodies `w, w + workers, …`.
pub async fn closed_loop<T: Unary>(
    target: Arc<T>,
    connections: usize,
    depth: usize,
    rec: Shared,
    timeout: Duration,
    flight: Arc<InFlight>,
    timeline: Timeline,
) {
    let workers = connections * depth;
    let bodies = target.bodies().max(1);
    let mut tasks = Vec::with_capacity(workers);
    for w in 0..workers {
        let (target, rec, flight) = (target.clone(), rec.clone(), flight.clone());
        tasks.push(tokio::spawn(async move {
            let mut body = w % bodies;
            while Instant::now() < timeline.measure_end {
                let started = Instant::now();
                let guard = flight.enter();
                let result =
                    bounded(started + timeout, timeout, target.call(w / depth, body)).await;
                drop(guard);
                let broken = matches!(&result, Err(f) if f.is_transport());
                record::lock(&rec).record(started, Instant::now(), result);
                body = (body + workers) % bodies;
                if broken {
                    tokio::time::sleep(RETRY_PAUSE).await;
                }
            }
        }));
    }
    for t in tasks {
        // A worker only ends by returning; a panic (a bug) is reported and the others go on.
        if let Err(e) = t.await {
            eprintln!("sdr-gain-load: a worker failed: {e}");
        }
    }
}
