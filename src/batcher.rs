//! The batcher: bounded admission, a queue, and inference threads that pack queued jobs into
//! batches of up to `max_batch` poses and run them, off the async executor.
//!
//! A job is one request's rows for every part (already preprocessed). Admission counts poses
//! admitted and not yet answered; over `queue_capacity` a job is refused at once
//! ([`Error::Overloaded`]) instead of queueing without bound. Jobs whose caller went away
//! (receiver dropped) are skipped before inference. Each inference thread owns its own ONNX
//! Runtime sessions; head and body run as separate session runs.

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

use crate::{
    error::{Error, StartupError},
    metrics::{Metrics, Stage},
    model::{Model, Sessions},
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
}

impl Default for BatcherConfig {
    fn default() -> Self {
        BatcherConfig {
            max_batch: 512,
            max_wait: Duration::ZERO,
            queue_capacity: 8192,
            threads: 1,
        }
    }
}

/// One part's rows of a job: `rows × d` values and mask, row-major, float32.
#[derive(Debug, Default, Clone)]
pub struct PartRows {
    /// Normalized values (missing entries 0).
    pub values: Vec<f32>,
    /// 1 observed, 0 missing.
    pub mask: Vec<f32>,
    /// Number of rows.
    pub rows: usize,
}

/// The model outputs of one job: per part `rows × d` values, in the job's row order.
#[derive(Debug, Default)]
pub struct JobOutput {
    /// Per part, manifest order.
    pub parts: Vec<Vec<f32>>,
}

/// What an inference thread answers a job with.
pub type Reply = Result<JobOutput, Error>;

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
}

impl Job {
    /// Answers the caller. The admission is released first, so a caller that follows up the
    /// moment it has its answer finds the capacity free (a send error means it went away).
    fn answer(self, reply: Reply) {
        let Job {
            reply: tx, _permit, ..
        } = self;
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
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let names: Vec<&'static str> = model.manifest.parts.iter().map(|p| p.spec.name).collect();
        let mut threads = Vec::with_capacity(config.threads);
        for i in 0..config.threads {
            let mut sessions = model.sessions()?;
            sessions
                .warm_up(config.max_batch)
                .map_err(|reason| StartupError::ModelFile {
                    path: model.manifest.path.clone(),
                    reason: format!("warm-up failed: {reason}"),
                })?;
            let worker = Worker {
                rx: rx.clone(),
                sessions,
                config: config.clone(),
                metrics: metrics.clone(),
                names: names.clone(),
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
            admitted: Arc::new(AtomicUsize::new(0)),
            config,
            metrics,
            threads,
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

    /// Admits a job of `poses` poses or refuses it at once when the queue is full.
    pub fn submit(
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
        let job = Job {
            parts,
            poses,
            reply,
            enqueued: Instant::now(),
            deadline,
            _permit: permit,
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
        // Closing the queue lets each thread finish what is queued and exit.
        self.tx.take();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// One inference thread.
struct Worker {
    /// Shared queue; whoever holds the lock is gathering a batch.
    rx: Arc<Mutex<mpsc::Receiver<Job>>>,
    /// This thread's sessions.
    sessions: Sessions,
    /// Settings.
    config: BatcherConfig,
    /// Metrics.
    metrics: Metrics,
    /// Part names, manifest order (batch size metric).
    names: Vec<&'static str>,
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
        let mut buffers = Buffers::new(self.sessions.parts.len());
        loop {
            batch.clear();
            if let Gathered::Closed = self.gather(&mut carry, &mut batch) {
                return;
            }
            if batch.is_empty() {
                continue;
            }
            let started = Instant::now();
            let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
                self.run_batch(&mut batch, &mut buffers)
            }));
            self.metrics.stage(Stage::Inference, started.elapsed());
            match outcome {
                Ok(Ok(())) => {}
                Ok(Err(reason)) => {
                    tracing::error!(error = %reason, jobs = batch.len(), "inference failed");
                    for job in batch.drain(..) {
                        job.answer(Err(Error::Internal(format!("inference failed: {reason}"))));
                    }
                }
                Err(payload) => {
                    // Dropping the jobs closes their channels: callers get an internal error,
                    // and this thread goes on serving.
                    let cause = payload
                        .downcast_ref::<&str>()
                        .map(|s| (*s).to_owned())
                        .or_else(|| payload.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "unknown panic payload".into());
                    tracing::error!(jobs = batch.len(), error = %cause, "inference panicked");
                    batch.clear();
                }
            }
        }
    }

    /// Whether a job should be run; answers or drops it otherwise.
    fn live(&self, job: Job) -> Option<Job> {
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

    /// Runs every part over the whole batch (in chunks of `max_batch` rows) and answers each
    /// job with its rows.
    fn run_batch(&mut self, batch: &mut Vec<Job>, buf: &mut Buffers) -> Result<(), String> {
        let max = self.config.max_batch;
        for (p, session) in self.sessions.parts.iter_mut().enumerate() {
            let d = session.d();
            let out = &mut buf.outputs[p];
            out.clear();
            // A single job's rows are used in place; several are packed into one buffer.
            let (values, mask, total): (&[f32], &[f32], usize) = if batch.len() == 1 {
                let r = &batch[0].parts[p];
                (&r.values, &r.mask, r.rows)
            } else {
                buf.values.clear();
                buf.mask.clear();
                let mut total = 0;
                for job in batch.iter() {
                    let r = &job.parts[p];
                    buf.values.extend_from_slice(&r.values);
                    buf.mask.extend_from_slice(&r.mask);
                    total += r.rows;
                }
                (&buf.values, &buf.mask, total)
            };
            if total == 0 {
                continue;
            }
            let mut start = 0;
            while start < total {
                let rows = max.min(total - start);
                let range = start * d..(start + rows) * d;
                session.run(&values[range.clone()], &mask[range], rows, out)?;
                self.metrics.batch(self.names[p], rows);
                start += rows;
            }
        }
        if batch.len() == 1
            && let Some(job) = batch.pop()
        {
            // The single job takes the output buffers as they are: no copy.
            let parts = buf.outputs.iter_mut().map(std::mem::take).collect();
            job.answer(Ok(JobOutput { parts }));
            return Ok(());
        }
        let mut offsets = vec![0usize; buf.outputs.len()];
        for job in batch.drain(..) {
            let mut parts = Vec::with_capacity(offsets.len());
            for (p, off) in offsets.iter_mut().enumerate() {
                let n = job.parts[p].values.len();
                parts.push(buf.outputs[p][*off..*off + n].to_vec());
                *off += n;
            }
            // A send error means the caller went away meanwhile: nothing to do.
            job.answer(Ok(JobOutput { parts }));
        }
        Ok(())
    }
}

/// Reused per-thread buffers.
struct Buffers {
    /// Packed values of a multi-job batch.
    values: Vec<f32>,
    /// Packed mask of a multi-job batch.
    mask: Vec<f32>,
    /// Outputs per part.
    outputs: Vec<Vec<f32>>,
}

impl Buffers {
    fn new(parts: usize) -> Buffers {
        Buffers {
            values: Vec::new(),
            mask: Vec::new(),
            outputs: vec![Vec::new(); parts],
        }
    }
}
