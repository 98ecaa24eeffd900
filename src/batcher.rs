//! The batcher: bounded admission, a queue, and inference threads that pack queued jobs into
//! batches of up to `max_batch` poses and run them, off the async executor.
//!
//! A job is one request's rows for every part (already preprocessed). Admission counts poses
//! admitted and not yet answered; over `queue_capacity` a job is refused at once
//! ([`Error::Overloaded`]) instead of queueing without bound. Jobs whose caller went away
//! (receiver dropped) are skipped before inference. Each inference thread owns its own ONNX
//! Runtime sessions; each part of the model (the whole pose, or the paper model's head and
//! body) is a session run of its own.
//!
//! A small job that arrives while nothing is admitted runs inline, on the caller's thread, on
//! a session set kept for that. With nothing to batch it with, handing it to an inference
//! thread would only add two thread wake-ups, and on a virtual machine with idle vCPUs each
//! costs tens of microseconds. Whatever arrives meanwhile sees the admitted poses and is
//! queued, so under load everything is batched as before.
//!
//! An inline run after an idle spell costs 2–3 × a back-to-back one: the session's weights,
//! ONNX Runtime's code and our buffers have left the caches meanwhile (spinning through the gap
//! does not keep them; running the model does). With `keep_warm` set, a keeper thread runs the
//! inline sessions on made-up rows whenever they have been idle that long, so a request after a
//! quiet spell finds them warm. It costs one one-pose run per period of idleness (at 100 µs a
//! fifth of a core on the development VM) and never delays a caller by more than one such
//! run; off by default.

use std::{
    panic::AssertUnwindSafe,
    sync::{
        Arc, Mutex,
        atomic::{AtomicUsize, Ordering},
        mpsc,
    },
    thread::JoinHandle,
    time::{Duration, Instant},
};

use tokio::sync::oneshot;
use tracing::Span;

use crate::{
    error::{Error, StartupError},
    metrics::{Metrics, Stage},
    model::{Model, Sessions},
    telemetry,
};

/// Batching settings.
#[derive(Clone, Debug)]
pub struct BatcherConfig {
    /// Most poses per batch (rows per session run).
    pub max_batch: usize,
    /// How long an inference thread waits for more work after the first job (0: run at once).
    pub max_wait: Duration,
    /// Most poses admitted and not yet answered; beyond it requests are refused at once.
    pub queue_capacity: usize,
    /// Inference threads, each with its own sessions.
    pub threads: usize,
    /// Jobs of at most this many poses that find nothing admitted run on the caller's thread
    /// (0: never; never either with a `max_wait` window).
    pub inline_max_poses: usize,
    /// With inline runs on: the longest the inline sessions stay idle before the keeper runs
    /// them on made-up rows (zero: no keeper).
    pub keep_warm: Duration,
}

impl Default for BatcherConfig {
    fn default() -> Self {
        BatcherConfig {
            max_batch: 512,
            max_wait: Duration::ZERO,
            queue_capacity: 8192,
            threads: 1,
            inline_max_poses: 32,
            keep_warm: Duration::ZERO,
        }
    }
}

/// One part's rows of a job: the model's `features` input (CONTRACT section 5), `rows ×`
/// [`crate::transforms::PartSpec::in_width`] values, row-major, float32.
#[derive(Debug, Default, Clone)]
pub struct PartRows {
    /// Each row values·mask, mask and, for a part that reads it, the box row.
    pub features: Vec<f32>,
    /// Number of rows.
    pub rows: usize,
}

/// The model outputs of one job: per part `rows × out_width` values (each row its point
/// estimate then its log radii, [`crate::transforms::PartSpec::out_width`]), in the job's row
/// order.
#[derive(Debug, Default)]
pub struct JobOutput {
    /// Per part, manifest order.
    pub parts: Vec<Vec<f32>>,
}

/// What an inference thread answers a job with.
pub type Reply = Result<JobOutput, Error>;

/// An admitted job: answered already (it ran inline) or queued.
#[derive(Debug)]
pub enum Admitted {
    /// It ran on the caller's thread; here is the answer.
    Done(Reply),
    /// Queued; the answer comes on this channel.
    Queued(oneshot::Receiver<Reply>),
}

/// Releases the job's admitted poses when the job is answered or dropped, wherever that is.
struct Permit {
    /// Poses held.
    poses: usize,
    /// Shared admission counter.
    admitted: Arc<AtomicUsize>,
    /// For the queue depth gauge.
    metrics: Metrics,
}

impl Drop for Permit {
    fn drop(&mut self) {
        self.admitted.fetch_sub(self.poses, Ordering::AcqRel);
        self.metrics.queue_depth.sub(self.poses as i64);
    }
}

/// A queued job.
struct Job {
    /// Admission held until the job is dropped. First, because fields drop in order: a job
    /// dropped unanswered releases its capacity before its caller sees the channel close.
    _permit: Permit,
    /// Rows per part, manifest order.
    parts: Vec<PartRows>,
    /// Poses in the job (the most rows of any part), for packing.
    poses: usize,
    /// Where the answer goes; closed when the caller went away.
    reply: oneshot::Sender<Reply>,
    /// When it was admitted (queue wait metric).
    enqueued: Instant,
    /// Past this instant the job is answered with DeadlineExceeded instead of being run.
    deadline: Option<Instant>,
    /// The trace spans of the job (all `Span::none()` with traces off).
    spans: JobSpans,
}

/// A job's trace spans: its request's span (their parent), the wait in the queue (closed when
/// an inference thread takes the job) and its inference (closed when it is answered).
struct JobSpans {
    /// The request's span at submission.
    request: Span,
    /// Open while the job is queued.
    queue_wait: Span,
    /// Open while the job's batch runs.
    inference: Span,
}

impl JobSpans {
    /// No spans (traces off).
    fn none() -> JobSpans {
        JobSpans {
            request: Span::none(),
            queue_wait: Span::none(),
            inference: Span::none(),
        }
    }
}

impl Job {
    /// Answers the caller. The admission is released first, so a caller that follows up the
    /// moment it has its answer finds the capacity free (a send error means it went away).
    fn answer(self, reply: Reply) {
        let Job {
            reply: tx,
            _permit,
            spans,
            ..
        } = self;
        // the inference span ends when the answer is ready, not when the caller resumes
        drop(spans);
        drop(_permit);
        let _ = tx.send(reply);
    }
}

/// Handle to the queue and its inference threads. Dropping it stops the threads once the
/// queue is empty.
pub struct Batcher {
    /// Queue sender (`None` once shut down); `Sender` is `Sync`, so no lock.
    tx: Option<mpsc::Sender<Job>>,
    /// Poses admitted and not yet answered.
    admitted: Arc<AtomicUsize>,
    /// Settings.
    config: BatcherConfig,
    /// Metrics.
    metrics: Metrics,
    /// The inference threads.
    threads: Vec<JoinHandle<()>>,
    /// Sessions for inline jobs (`None`: inline disabled). An inline job starts only when
    /// nothing is admitted, so at most one runs at a time; the lock is contended only by the
    /// keeper's runs.
    inline: Option<Arc<Mutex<Runner>>>,
    /// Dropped to stop the keep-warm thread (`None`: no keeper).
    keeper_stop: Option<mpsc::Sender<()>>,
}

impl std::fmt::Debug for Batcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Batcher")
            .field("config", &self.config)
            .field("admitted", &self.admitted.load(Ordering::Relaxed))
            .finish()
    }
}

impl Batcher {
    /// Creates the sessions (one set per thread), warms them up, and starts the threads.
    pub fn start(
        model: &Model,
        config: BatcherConfig,
        metrics: Metrics,
    ) -> Result<Batcher, StartupError> {
        if config.max_batch == 0 || config.threads == 0 || config.queue_capacity == 0 {
            return Err(StartupError::Config(
                "max batch, inference threads and queue capacity must be at least 1".into(),
            ));
        }
        let inline_on = config.inline_max_poses > 0 && config.max_wait.is_zero();
        if !config.keep_warm.is_zero() && !inline_on {
            return Err(StartupError::Config(
                "--keep-warm-us keeps the inline sessions warm: it needs --inline-max-poses \
                 above 0 and --max-wait-us 0"
                    .into(),
            ));
        }
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let names: Vec<&'static str> = model.manifest.parts.iter().map(|p| p.spec.name).collect();
        let runner = || -> Result<Runner, StartupError> {
            let mut sessions = model.sessions()?;
            sessions
                .warm_up(config.max_batch)
                .map_err(|reason| StartupError::ModelFile {
                    path: model.manifest.path.clone(),
                    reason: format!("warm-up failed: {reason}"),
                })?;
            Ok(Runner {
                buffers: Buffers::new(sessions.parts.len()),
                sessions,
                max_batch: config.max_batch,
                metrics: metrics.clone(),
                names: names.clone(),
                last_run: Instant::now(),
            })
        };
        // A wait window asks for fuller batches at the cost of latency: no inline runs then.
        let inline = match inline_on {
            true => Some(Arc::new(Mutex::new(runner()?))),
            false => None,
        };
        let admitted = Arc::new(AtomicUsize::new(0));
        let mut threads = Vec::with_capacity(config.threads + 1);
        let mut keeper_stop = None;
        if let Some(inline) = &inline
            && !config.keep_warm.is_zero()
        {
            let (stop, stopped) = mpsc::channel::<()>();
            let keeper = Keeper {
                inline: inline.clone(),
                admitted: admitted.clone(),
                rows: Runner::synthetic(&inline.lock().unwrap_or_else(|p| p.into_inner())),
                period: config.keep_warm,
                metrics: metrics.clone(),
            };
            let handle = std::thread::Builder::new()
                .name("sdr-gain-keep-warm".into())
                .spawn(move || keeper.run(&stopped))
                .map_err(|e| StartupError::Io {
                    context: "cannot start the keep-warm thread".into(),
                    source: e,
                })?;
            threads.push(handle);
            keeper_stop = Some(stop);
        }
        for i in 0..config.threads {
            let worker = Worker {
                rx: rx.clone(),
                runner: runner()?,
                config: config.clone(),
                metrics: metrics.clone(),
            };
            let handle = std::thread::Builder::new()
                .name(format!("sdr-gain-infer-{i}"))
                .spawn(move || worker.run())
                .map_err(|e| StartupError::Io {
                    context: "cannot start an inference thread".into(),
                    source: e,
                })?;
            threads.push(handle);
        }
        Ok(Batcher {
            tx: Some(tx),
            admitted,
            config,
            metrics,
            threads,
            inline,
            keeper_stop,
        })
    }

    /// Settings.
    pub fn config(&self) -> &BatcherConfig {
        &self.config
    }

    /// Poses admitted and not yet answered.
    pub fn admitted(&self) -> usize {
        self.admitted.load(Ordering::Acquire)
    }

    /// Refuses at once ([`Error::Overloaded`]) when `poses` more poses would not fit in the
    /// queue now: the cheap check before a request's preprocessing, so that an overloaded
    /// server spends nothing on work it will refuse. It reserves nothing; [`Batcher::submit`]
    /// does, for the poses that need the model.
    pub fn check_room(&self, poses: usize) -> Result<(), Error> {
        let capacity = self.config.queue_capacity;
        if self.admitted() + poses > capacity {
            return Err(Error::Overloaded { capacity });
        }
        Ok(())
    }

    /// Admits a job of `poses` poses or refuses it at once when the queue is full. A small
    /// job that finds nothing admitted runs here, on the caller's thread (see the module doc).
    pub fn submit(
        &self,
        parts: Vec<PartRows>,
        poses: usize,
        deadline: Option<Instant>,
    ) -> Result<Admitted, Error> {
        if let Some(inline) = &self.inline
            && poses <= self.config.inline_max_poses
            && poses <= self.config.queue_capacity
            && self
                .admitted
                .compare_exchange(0, poses, Ordering::AcqRel, Ordering::Acquire)
                .is_ok()
        {
            self.metrics.queue_depth.add(poses as i64);
            let _permit = Permit {
                poses,
                admitted: self.admitted.clone(),
                metrics: self.metrics.clone(),
            };
            if deadline.is_some_and(|d| Instant::now() >= d) {
                return Ok(Admitted::Done(Err(Error::DeadlineExceeded)));
            }
            self.metrics.stage(Stage::QueueWait, Duration::ZERO);
            self.metrics.inline_jobs.inc();
            let span = crate::stage_span!(
                "inference",
                inline = true,
                batch_jobs = 1,
                batch_poses = poses
            );
            let _entered = span.enter();
            let mut runner = inline.lock().unwrap_or_else(|p| p.into_inner());
            let started = Instant::now();
            let reply = guarded(|| runner.run_one(&parts)).map_err(|reason| {
                tracing::error!(error = %reason, "inline inference failed");
                Error::Internal(format!("inference failed: {reason}"))
            });
            self.metrics.stage(Stage::Inference, started.elapsed());
            return Ok(Admitted::Done(reply));
        }
        self.enqueue(parts, poses, deadline).map(Admitted::Queued)
    }

    /// Admits a job to the queue of the inference threads.
    fn enqueue(
        &self,
        parts: Vec<PartRows>,
        poses: usize,
        deadline: Option<Instant>,
    ) -> Result<oneshot::Receiver<Reply>, Error> {
        let capacity = self.config.queue_capacity;
        // Reserve capacity without a lock; refuse rather than wait.
        let mut current = self.admitted.load(Ordering::Acquire);
        loop {
            if current + poses > capacity {
                return Err(Error::Overloaded { capacity });
            }
            match self.admitted.compare_exchange_weak(
                current,
                current + poses,
                Ordering::AcqRel,
                Ordering::Acquire,
            ) {
                Ok(_) => break,
                Err(actual) => current = actual,
            }
        }
        self.metrics.queue_depth.add(poses as i64);
        let permit = Permit {
            poses,
            admitted: self.admitted.clone(),
            metrics: self.metrics.clone(),
        };
        let (reply, rx) = oneshot::channel();
        let spans = match telemetry::enabled() {
            true => JobSpans {
                request: Span::current(),
                queue_wait: tracing::info_span!("queue_wait"),
                inference: Span::none(),
            },
            false => JobSpans::none(),
        };
        let job = Job {
            parts,
            poses,
            reply,
            enqueued: Instant::now(),
            deadline,
            _permit: permit,
            spans,
        };
        match self.tx.as_ref() {
            Some(tx) => tx
                .send(job)
                .map_err(|_| Error::Internal("inference threads have stopped".into()))?,
            None => return Err(Error::ShuttingDown),
        }
        Ok(rx)
    }
}

impl Drop for Batcher {
    fn drop(&mut self) {
        // Closing the queue lets each thread finish what is queued and exit; the keeper
        // stops when its channel closes.
        self.tx.take();
        self.keeper_stop.take();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Runs `f`, turning a panic into an error (its message), so that a bug in one batch costs
/// that batch an internal error and not the thread.
fn guarded<T>(f: impl FnOnce() -> Result<T, String>) -> Result<T, String> {
    std::panic::catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|payload| {
        let cause = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_owned())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic payload".into());
        Err(format!("panicked (this is a bug): {cause}"))
    })
}

/// One inference thread.
struct Worker {
    /// Shared queue; whoever holds the lock is gathering a batch.
    rx: Arc<Mutex<mpsc::Receiver<Job>>>,
    /// This thread's sessions and buffers.
    runner: Runner,
    /// Settings.
    config: BatcherConfig,
    /// Metrics.
    metrics: Metrics,
}

/// Result of gathering: a batch, or the queue is closed.
enum Gathered {
    /// Run these.
    Batch,
    /// Queue closed and empty.
    Closed,
}

impl Worker {
    fn run(mut self) {
        let mut carry: Option<Job> = None;
        let mut batch: Vec<Job> = Vec::with_capacity(64);
        loop {
            batch.clear();
            if let Gathered::Closed = self.gather(&mut carry, &mut batch) {
                return;
            }
            if batch.is_empty() {
                continue;
            }
            if telemetry::enabled() {
                // each job's own span for the run of the whole batch, under its request
                let (jobs, poses) = (batch.len(), batch.iter().map(|j| j.poses).sum::<usize>());
                for job in batch.iter_mut() {
                    job.spans.inference = tracing::info_span!(
                        parent: &job.spans.request,
                        "inference",
                        inline = false,
                        batch_jobs = jobs,
                        batch_poses = poses
                    );
                }
            }
            let started = Instant::now();
            let outcome = guarded(|| self.runner.run_batch(&mut batch));
            self.metrics.stage(Stage::Inference, started.elapsed());
            if let Err(reason) = outcome {
                tracing::error!(error = %reason, jobs = batch.len(), "inference failed");
                for job in batch.drain(..) {
                    job.answer(Err(Error::Internal(format!("inference failed: {reason}"))));
                }
            }
        }
    }

    /// Whether a job should be run; answers or drops it otherwise.
    fn live(&self, mut job: Job) -> Option<Job> {
        // taken off the queue: its wait ends here, whatever happens to it next
        job.spans.queue_wait = Span::none();
        if job.reply.is_closed() {
            self.metrics.cancelled.inc();
            return None;
        }
        if job.deadline.is_some_and(|d| Instant::now() >= d) {
            job.answer(Err(Error::DeadlineExceeded));
            return None;
        }
        self.metrics.stage(Stage::QueueWait, job.enqueued.elapsed());
        Some(job)
    }

    /// The next job (blocking); `None` when the queue is closed. No polling: on a shared
    /// 2-core machine a spinning thread starves the very callers it waits for.
    fn next_job(&self, rx: &mpsc::Receiver<Job>) -> Option<Job> {
        rx.recv().ok()
    }

    /// Takes the first job (blocking), then more until `max_batch` poses, the wait window
    /// ends, or the queue is empty.
    fn gather(&self, carry: &mut Option<Job>, batch: &mut Vec<Job>) -> Gathered {
        let rx = self.rx.lock().unwrap_or_else(|p| p.into_inner());
        // A carried job waited through the last batch: its caller may have gone meanwhile.
        let carried = carry.take().filter(|job| {
            let gone = job.reply.is_closed();
            if gone {
                self.metrics.cancelled.inc();
            }
            !gone
        });
        let first = match carried {
            Some(job) => job,
            None => loop {
                match self.next_job(&rx) {
                    Some(job) => {
                        if let Some(job) = self.live(job) {
                            break job;
                        }
                    }
                    None => return Gathered::Closed,
                }
            },
        };
        let mut poses = first.poses;
        batch.push(first);
        let window_end = Instant::now() + self.config.max_wait;
        while poses < self.config.max_batch {
            let now = Instant::now();
            let job = if now < window_end {
                match rx.recv_timeout(window_end - now) {
                    Ok(m) => m,
                    Err(_) => break,
                }
            } else {
                match rx.try_recv() {
                    Ok(m) => m,
                    Err(_) => break,
                }
            };
            let Some(job) = self.live(job) else { continue };
            if poses + job.poses > self.config.max_batch {
                *carry = Some(job);
                break;
            }
            poses += job.poses;
            batch.push(job);
        }
        if !self.config.max_wait.is_zero() {
            // Callers may have gone away during the wait window.
            let before = batch.len();
            batch.retain(|j| !j.reply.is_closed());
            self.metrics.cancelled.inc_by((before - batch.len()) as u64);
        }
        Gathered::Batch
    }
}

/// Sessions and buffers that run jobs: an inference thread's, or the inline set.
struct Runner {
    /// One session per part, manifest order.
    sessions: Sessions,
    /// Reused buffers.
    buffers: Buffers,
    /// Most rows per session run.
    max_batch: usize,
    /// Metrics.
    metrics: Metrics,
    /// Part names, manifest order (batch size metric).
    names: Vec<&'static str>,
    /// When the sessions last ran one job alone or the keeper's rows (what the keeper reads,
    /// of the inline set).
    last_run: Instant,
}

impl Runner {
    /// One made-up row per part, for the keeper's runs.
    fn synthetic(&self) -> Vec<PartRows> {
        let rows = |s: &crate::model::PartSession| PartRows {
            features: s.synthetic_rows(1),
            rows: 1,
        };
        self.sessions.parts.iter().map(rows).collect()
    }

    /// Runs `rows` (one row per part) when the sessions have been idle for `period`; the
    /// answer is dropped and no metric but the keeper's counter sees it. Whether it ran.
    fn keep_warm(&mut self, rows: &[PartRows], period: Duration) -> Result<bool, String> {
        if self.last_run.elapsed() < period {
            return Ok(false);
        }
        self.last_run = Instant::now();
        for (p, r) in rows.iter().enumerate() {
            let out = &mut self.buffers.outputs[p];
            out.clear();
            self.sessions.parts[p].run(&r.features, 1, out)?;
        }
        Ok(true)
    }

    /// Runs one job's rows; the outputs are moved out of the buffers, not copied.
    fn run_one(&mut self, parts: &[PartRows]) -> Result<JobOutput, String> {
        self.last_run = Instant::now();
        for (p, rows) in parts.iter().enumerate() {
            self.run_part(p, Input::Own(rows))?;
        }
        let parts = self
            .buffers
            .outputs
            .iter_mut()
            .map(std::mem::take)
            .collect();
        Ok(JobOutput { parts })
    }

    /// Runs every part over the whole batch and answers each job with its rows.
    fn run_batch(&mut self, batch: &mut Vec<Job>) -> Result<(), String> {
        if batch.len() == 1
            && let Some(job) = batch.pop()
        {
            match self.run_one(&job.parts) {
                Ok(out) => job.answer(Ok(out)),
                Err(e) => {
                    batch.push(job);
                    return Err(e);
                }
            }
            return Ok(());
        }
        for p in 0..self.sessions.parts.len() {
            self.run_part(p, Input::Packed(batch))?;
        }
        let outputs = &self.buffers.outputs;
        let widths: Vec<usize> = self.sessions.parts.iter().map(|s| s.out_width()).collect();
        let mut offsets = vec![0usize; outputs.len()];
        for job in batch.drain(..) {
            let mut parts = Vec::with_capacity(offsets.len());
            for (p, off) in offsets.iter_mut().enumerate() {
                let n = job.parts[p].rows * widths[p];
                parts.push(outputs[p][*off..*off + n].to_vec());
                *off += n;
            }
            // A send error means the caller went away meanwhile: nothing to do.
            job.answer(Ok(JobOutput { parts }));
        }
        Ok(())
    }

    /// Runs part `p` over its input rows, in chunks of `max_batch` rows, into the part's
    /// output buffer.
    fn run_part(&mut self, p: usize, input: Input<'_>) -> Result<(), String> {
        let buf = &mut self.buffers;
        let (features, total): (&[f32], usize) = match input {
            Input::Own(r) => (&r.features, r.rows),
            Input::Packed(batch) => {
                buf.features.clear();
                let mut total = 0;
                for job in batch.iter() {
                    let r = &job.parts[p];
                    buf.features.extend_from_slice(&r.features);
                    total += r.rows;
                }
                (&buf.features, total)
            }
        };
        let out = &mut buf.outputs[p];
        out.clear();
        let (metrics, name) = (&self.metrics, self.names[p]);
        self.sessions.parts[p].run_chunked(features, total, self.max_batch, out, |rows| {
            metrics.batch(name, rows)
        })
    }
}

/// The keep-warm thread: runs the inline sessions whenever they have been idle for `period`.
struct Keeper {
    /// The batcher's inline sessions.
    inline: Arc<Mutex<Runner>>,
    /// The batcher's admitted poses: while any are, the server is busy and it does not run.
    admitted: Arc<AtomicUsize>,
    /// The made-up rows it runs (one per part).
    rows: Vec<PartRows>,
    /// The longest idle spell it lets the sessions have.
    period: Duration,
    /// Metrics (its runs' counter).
    metrics: Metrics,
}

impl Keeper {
    /// Until `stop` closes: wakes every `period`, and runs the sessions when nothing is
    /// admitted and they have not run for a period. A job never waits for the lock longer
    /// than one such run, and a busy server never sees one.
    fn run(self, stop: &mpsc::Receiver<()>) {
        while let Err(mpsc::RecvTimeoutError::Timeout) = stop.recv_timeout(self.period) {
            if self.admitted.load(Ordering::Acquire) != 0 {
                continue;
            }
            let Ok(mut runner) = self.inline.try_lock() else {
                continue; // an inline job is running: warm already
            };
            match guarded(|| runner.keep_warm(&self.rows, self.period)) {
                Ok(true) => self.metrics.keep_warm_runs.inc(),
                Ok(false) => {}
                Err(reason) => {
                    // what fails here fails a request too, which reports it; the keeper stops
                    tracing::error!(error = %reason, "keep-warm run failed; the keeper stops");
                    return;
                }
            }
        }
    }
}

/// The rows a part runs over.
enum Input<'a> {
    /// One job's rows, used in place.
    Own(&'a PartRows),
    /// Several jobs' rows, packed into the runner's buffer.
    Packed(&'a [Job]),
}

/// Reused buffers of a runner.
struct Buffers {
    /// The features of a multi-job batch, one job's rows after another's.
    features: Vec<f32>,
    /// Outputs per part.
    outputs: Vec<Vec<f32>>,
}

impl Buffers {
    fn new(parts: usize) -> Buffers {
        Buffers {
            features: Vec::new(),
            outputs: vec![Vec::new(); parts],
        }
    }
}
