//! The inference core shared by every front end (HTTP, gRPC, CLI): validate → preprocess →
//! batch → postprocess. Cloning is cheap (one `Arc`).
//!
//! Parts whose status is not `imputed` never reach the model; a request with nothing to
//! impute never reaches the batcher at all.

use std::{
    sync::{
        Arc, OnceLock, RwLock,
        atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering},
    },
    time::{Duration, Instant},
};

use serde::{
    Deserialize, Deserializer, Serialize, Serializer,
    de::{self, SeqAccess, Visitor},
    ser::SerializeMap,
};
use tokio::sync::{Notify, oneshot};

use crate::{
    batcher::{Admitted, Batcher, BatcherConfig, PartRows, Reply},
    error::{Error, StartupError},
    layout::{self, CanonicalPose, Keypoint, Layout, MAX_COORDINATE, OP18_LEN},
    metrics::{Metrics, Stage, Tally},
    model::Model,
    telemetry,
    transforms::{self, Frame, PartSpec, Status},
};

/// `POST /v1/complete` request body (also the CLI's input and the gRPC request's meaning).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompleteRequest {
    /// Layout of the poses in and out (default openpose18).
    #[serde(default)]
    pub layout: Layout,
    /// A keypoint with `c <= min_confidence` is missing (default 0).
    #[serde(default)]
    pub min_confidence: f64,
    /// The poses of one frame.
    pub poses: Vec<Pose>,
}

/// One pose of a request. An unknown field is an error here as in the request itself: a
/// misspelt `bbox` would otherwise be dropped without a word.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    /// `[x, y, c]` or null per keypoint of the layout.
    #[serde(deserialize_with = "deserialize_keypoints")]
    pub keypoints: Vec<Keypoint>,
    /// The person box `[x_min, y_min, x_max, y_max]` (pixels, the keypoints' image
    /// coordinates) from the detector; absent or null: none. Read by a model whose `features`
    /// end with the box row (CONTRACT section 5), validated and otherwise unused.
    #[serde(default, deserialize_with = "deserialize_bbox")]
    pub bbox: Option<[f64; 4]>,
}

/// `POST /v1/complete` response body.
#[derive(Debug, Clone, Serialize)]
pub struct CompleteResponse {
    /// `<name>@<version>` of the model that answered.
    pub model: Arc<str>,
    /// Layout of the keypoints (the request's).
    pub layout: Layout,
    /// Probabilities of the uncertainty radii of every pose's `radius` (e.g. [0.5, 0.9]);
    /// absent when the model gives no radii.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub radius_levels: Option<Arc<[f64]>>,
    /// One completed pose per request pose, in order.
    pub poses: Vec<CompletedPose>,
}

/// One completed pose.
#[derive(Debug, Clone, Serialize)]
pub struct CompletedPose {
    /// Every keypoint: observed ones exactly as sent, imputed ones `[x, y, c sent]`, the rest
    /// as sent (null stays null).
    pub keypoints: Vec<Keypoint>,
    /// Per keypoint: filled in by the model.
    pub imputed: Vec<bool>,
    /// Per part (manifest order), what happened to it; serialized as an object by name.
    pub parts: Parts,
    /// Per keypoint: for an imputed one, its uncertainty radii in pixels, one per level of
    /// the response's `radius_levels` (the true position lies within the radius with that
    /// probability); null for every other keypoint. Absent when the model gives no radii.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub radius: Option<Vec<Option<Radius>>>,
}

/// The radii of one imputed keypoint (pixels), serialized as an array of the model's levels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Radius {
    /// The radii; the first `levels` are meaningful.
    pub values: transforms::Radii,
    /// How many levels the model has.
    pub levels: u8,
}

impl Radius {
    /// The meaningful radii, one per level.
    pub fn as_slice(&self) -> &[f64] {
        &self.values[..usize::from(self.levels)]
    }
}

impl Serialize for Radius {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.as_slice())
    }
}

/// Part outcomes of one pose, serialized as `{"head": {"status": ...}, "body": {...}}`.
#[derive(Debug, Clone, PartialEq)]
pub struct Parts(pub Vec<(&'static str, Status)>);

impl Serialize for Parts {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct PartOut {
            status: Status,
        }
        let mut map = s.serialize_map(Some(self.0.len()))?;
        for (name, status) in &self.0 {
            map.serialize_entry(name, &PartOut { status: *status })?;
        }
        map.end()
    }
}

/// Deserializes `[[x, y, c] | null, ...]` with messages that say what a keypoint must be.
fn deserialize_keypoints<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Keypoint>, D::Error> {
    struct KeypointsVisitor;
    impl<'de> Visitor<'de> for KeypointsVisitor {
        type Value = Vec<Keypoint>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("an array of keypoints, each [x, y, c] or null")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(18).min(64));
            while let Some(KeypointIn(k)) = seq.next_element()? {
                out.push(k);
            }
            Ok(out)
        }
    }
    d.deserialize_seq(KeypointsVisitor)
}

/// One keypoint on the wire: `[x, y, c]` or null.
struct KeypointIn(Keypoint);

impl<'de> Deserialize<'de> for KeypointIn {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct KpVisitor;
        impl<'de> Visitor<'de> for KpVisitor {
            type Value = KeypointIn;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a keypoint [x, y, c] (three numbers) or null")
            }
            fn visit_unit<E: de::Error>(self) -> Result<KeypointIn, E> {
                Ok(KeypointIn(None))
            }
            fn visit_none<E: de::Error>(self) -> Result<KeypointIn, E> {
                Ok(KeypointIn(None))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<KeypointIn, A::Error> {
                let mut v = [0.0f64; 3];
                for (i, slot) in v.iter_mut().enumerate() {
                    *slot = seq.next_element()?.ok_or_else(|| {
                        de::Error::custom(format!(
                            "a keypoint must be [x, y, c] (three numbers) or null, got {i} numbers"
                        ))
                    })?;
                }
                if seq.next_element::<de::IgnoredAny>()?.is_some() {
                    return Err(de::Error::custom(
                        "a keypoint must be [x, y, c] (three numbers) or null, got more than 3",
                    ));
                }
                Ok(KeypointIn(Some(v)))
            }
        }
        d.deserialize_any(KpVisitor)
    }
}

/// Deserializes a person box, `[x_min, y_min, x_max, y_max]` or null, with messages that say
/// what it must be.
fn deserialize_bbox<'de, D: Deserializer<'de>>(d: D) -> Result<Option<[f64; 4]>, D::Error> {
    const RULE: &str = "a bbox must be [x_min, y_min, x_max, y_max] (four numbers) or null";
    struct BboxVisitor;
    impl<'de> Visitor<'de> for BboxVisitor {
        type Value = Option<[f64; 4]>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a person box [x_min, y_min, x_max, y_max] (four numbers) or null")
        }
        fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_none<E: de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            let mut v = [0.0f64; 4];
            for (i, slot) in v.iter_mut().enumerate() {
                *slot = seq
                    .next_element()?
                    .ok_or_else(|| de::Error::custom(format!("{RULE}, got {i} numbers")))?;
            }
            if seq.next_element::<de::IgnoredAny>()?.is_some() {
                return Err(de::Error::custom(format!("{RULE}, got more than 4")));
            }
            Ok(Some(v))
        }
    }
    d.deserialize_any(BboxVisitor)
}

/// Request limits enforced by the core.
#[derive(Clone, Debug)]
pub struct CoreConfig {
    /// Batching.
    pub batcher: BatcherConfig,
    /// Most poses in one request.
    pub max_poses_per_request: usize,
}

impl Default for CoreConfig {
    fn default() -> Self {
        CoreConfig {
            batcher: BatcherConfig::default(),
            max_poses_per_request: 1024,
        }
    }
}

/// What `/v1/models` reports about the model.
#[derive(Debug, Clone, Serialize)]
pub struct ModelInfo {
    /// `<name>@<version>`.
    pub id: Arc<str>,
    /// Model name.
    pub name: String,
    /// Model version.
    pub version: String,
    /// Creation time from the manifest.
    pub created: Option<String>,
    /// The model's own layout.
    pub layout: Layout,
    /// Layouts accepted in requests.
    pub layouts: Vec<Layout>,
    /// Execution provider in use.
    pub provider: &'static str,
    /// ONNX Runtime library in use.
    pub ort_library: String,
    /// The parts and their settings.
    pub parts: Vec<PartInfo>,
    /// Batching settings.
    pub batching: BatchingInfo,
    /// Most poses in one request.
    pub max_poses_per_request: usize,
}

/// One part in [`ModelInfo`].
#[derive(Debug, Clone, Serialize)]
pub struct PartInfo {
    /// Part name.
    pub name: &'static str,
    /// Keypoint names in vector order.
    pub keypoints: Vec<&'static str>,
    /// Normalization span.
    pub span: f64,
    /// Minimum observed keypoints.
    pub min_observed: usize,
    /// Minimum observed extent in pixels.
    pub min_extent_px: f64,
    /// Probabilities of the part's uncertainty radii (empty without radii).
    pub radius_levels: Vec<f64>,
    /// Whether the part's model reads the poses' `bbox` (the box row of its `features`).
    pub uses_bbox: bool,
}

/// Batching settings in [`ModelInfo`].
#[derive(Debug, Clone, Serialize)]
pub struct BatchingInfo {
    /// Most poses per batch.
    pub max_batch: usize,
    /// Wait for fuller batches, in microseconds.
    pub max_wait_us: u64,
    /// Most poses admitted and not yet answered.
    pub queue_capacity: usize,
    /// Inference threads.
    pub inference_threads: usize,
    /// Requests of at most this many poses may run on the receiving thread when idle.
    pub inline_max_poses: usize,
    /// Longest idle spell of those runs' sessions before a keeper runs them, in microseconds
    /// (0: no keeper).
    pub keep_warm_us: u64,
}

/// A loaded model: what requests admitted on it complete with. Replaced as a whole by
/// [`Core::reload`]; a request holds its `Arc` from preprocessing to postprocessing, so work
/// admitted on a model finishes on it.
struct Loaded {
    /// Model id answered in responses.
    model_id: Arc<str>,
    /// Reported by /v1/models.
    info: ModelInfo,
    /// Part constants, manifest order.
    specs: Vec<PartSpec>,
    /// Part names, manifest order.
    names: Vec<&'static str>,
    /// The radius levels of the parts that have radii (the manifest makes them agree).
    radius_levels: Option<Arc<[f64]>>,
    /// Queue and inference threads (taken on drop, see below).
    batcher: Option<Batcher>,
}

impl Drop for Loaded {
    fn drop(&mut self) {
        // The last request on a replaced model may drop it on an async worker: its inference
        // threads are joined on a thread of their own, not there.
        if let Some(b) = self.batcher.take() {
            std::thread::spawn(move || drop(b));
        }
    }
}

impl Loaded {
    /// Starts `model`'s batcher (sessions created and warmed up) and records the model in the
    /// metrics.
    fn start(
        model: &Model,
        config: &CoreConfig,
        metrics: &Metrics,
    ) -> Result<Loaded, StartupError> {
        let specs = model.specs();
        let names: Vec<&'static str> = specs.iter().map(|s| s.name).collect();
        let radius_levels = specs
            .iter()
            .find(|s| !s.radius_levels.is_empty())
            .map(|s| Arc::from(s.radius_levels.as_slice()));
        let manifest = &model.manifest;
        let model_id: Arc<str> = manifest.model_id().into();
        let info = ModelInfo {
            id: model_id.clone(),
            name: manifest.name.clone(),
            version: manifest.version.clone(),
            created: manifest.created.clone(),
            layout: Layout::Openpose18,
            layouts: Layout::ALL.to_vec(),
            provider: model.provider.as_str(),
            ort_library: model.ort_library.display().to_string(),
            parts: specs
                .iter()
                .map(|s| PartInfo {
                    name: s.name,
                    keypoints: s.indices.iter().map(|&i| layout::OPENPOSE18[i]).collect(),
                    span: s.span,
                    min_observed: s.min_observed,
                    min_extent_px: s.min_extent_px,
                    radius_levels: s.radius_levels.clone(),
                    uses_bbox: s.box_input,
                })
                .collect(),
            batching: BatchingInfo {
                max_batch: config.batcher.max_batch,
                max_wait_us: config.batcher.max_wait.as_micros() as u64,
                queue_capacity: config.batcher.queue_capacity,
                inference_threads: config.batcher.threads,
                inline_max_poses: config.batcher.inline_max_poses,
                keep_warm_us: config.batcher.keep_warm.as_micros() as u64,
            },
            max_poses_per_request: config.max_poses_per_request,
        };
        let batcher = Batcher::start(model, config.batcher.clone(), metrics.clone())?;
        metrics.describe_model(
            &manifest.name,
            &manifest.version,
            model.provider.as_str(),
            &names,
        );
        tracing::info!(
            model = %model_id,
            provider = model.provider.as_str(),
            ort_library = %model.ort_library.display(),
            max_batch = config.batcher.max_batch,
            max_wait_us = config.batcher.max_wait.as_micros() as u64,
            queue_capacity = config.batcher.queue_capacity,
            inference_threads = config.batcher.threads,
            inline_max_poses = config.batcher.inline_max_poses,
            keep_warm_us = config.batcher.keep_warm.as_micros() as u64,
            "model loaded and warmed up"
        );
        Ok(Loaded {
            model_id,
            info,
            specs,
            names,
            radius_levels,
            batcher: Some(batcher),
        })
    }

    /// Names this model in the metrics (`build_info`, the part label sets).
    fn describe(&self, metrics: &Metrics) {
        let i = &self.info;
        metrics.describe_model(&i.name, &i.version, i.provider, &self.names);
    }

    fn batcher(&self) -> &Batcher {
        match &self.batcher {
            Some(b) => b,
            None => unreachable!("the batcher is only taken on drop (this is a bug)"),
        }
    }
}

/// Shared state behind [`Core`]: the model in use and what outlives it.
struct Inner {
    /// The model new requests get.
    loaded: RwLock<Arc<Loaded>>,
    /// The settings every model is started with.
    config: CoreConfig,
    /// Metrics.
    metrics: Metrics,
    /// Most poses per request.
    max_poses: usize,
    /// Set when draining: new work is refused.
    draining: AtomicBool,
    /// Requests inside `complete`.
    in_flight: AtomicUsize,
    /// Notified when `in_flight` drops to 0.
    idle: Notify,
    /// Becomes true when draining begins (streams end on it).
    drain_tx: tokio::sync::watch::Sender<bool>,
}

impl Inner {
    /// The model in use now.
    fn loaded(&self) -> Arc<Loaded> {
        match self.loaded.read() {
            Ok(l) => l.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        }
    }
}

/// The inference core. Cheap to clone; every clone is the same core.
#[derive(Clone)]
pub struct Core {
    inner: Arc<Inner>,
}

/// The model information of a core at one moment (see [`Core::info`]).
pub struct InfoRef(Arc<Loaded>);

impl std::ops::Deref for InfoRef {
    type Target = ModelInfo;

    fn deref(&self) -> &ModelInfo {
        &self.0.info
    }
}

impl std::fmt::Debug for Core {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Core")
            .field("model", &self.inner.loaded().model_id)
            .finish_non_exhaustive()
    }
}

/// Counts a request in flight for as long as it lives (also when its future is dropped).
struct InFlight<'a>(&'a Inner);

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.metrics.in_flight.dec();
        if self.0.in_flight.fetch_sub(1, Ordering::AcqRel) == 1 {
            self.0.idle.notify_waiters();
        }
    }
}

/// A preprocessed request, waiting for its model outputs. Public with [`Core::preprocess`] and
/// [`Core::postprocess`] so that the stage benchmark can time each stage alone.
pub struct Prepared {
    /// Canonical pose per request pose.
    canonical: Vec<CanonicalPose>,
    /// Frame per (pose, part), pose-major.
    frames: Vec<Frame>,
    /// Row in the part's batch per (pose, part), `u32::MAX` when the model is not run.
    rows: Vec<u32>,
    /// Rows per part for the batcher.
    parts: Vec<PartRows>,
    /// Poses with at least one row.
    poses_to_run: usize,
    /// The model it was prepared for (and is completed with).
    loaded: Arc<Loaded>,
}

impl Prepared {
    /// The rows each part's model runs over, manifest order.
    pub fn part_rows(&self) -> &[PartRows] {
        &self.parts
    }
}

impl Core {
    /// Starts the batcher on `model` (sessions created and warmed up before this returns).
    pub fn new(model: Model, config: CoreConfig, metrics: Metrics) -> Result<Core, StartupError> {
        if config.max_poses_per_request == 0 {
            return Err(StartupError::Config(
                "max poses per request must be at least 1".into(),
            ));
        }
        if config.max_poses_per_request > config.batcher.queue_capacity {
            return Err(StartupError::Config(format!(
                "max poses per request ({}) exceeds the queue capacity ({}): such a request \
                 could never be admitted",
                config.max_poses_per_request, config.batcher.queue_capacity
            )));
        }
        let loaded = Loaded::start(&model, &config, &metrics)?;
        loaded.describe(&metrics);
        metrics.ready.set(1);
        Ok(Core {
            inner: Arc::new(Inner {
                loaded: RwLock::new(Arc::new(loaded)),
                max_poses: config.max_poses_per_request,
                config,
                metrics,
                draining: AtomicBool::new(false),
                in_flight: AtomicUsize::new(0),
                idle: Notify::new(),
                drain_tx: tokio::sync::watch::channel(false).0,
            }),
        })
    }

    /// Replaces the model: starts and warms up `model` (sessions, inference threads), checks
    /// it on probe poses, then swaps it in at once. Requests admitted before the swap finish on
    /// the old model; later ones get the new one. A model that does not start or fails its
    /// check is refused with the reason, and the old one keeps serving. Blocking (seconds):
    /// call it off the async executor.
    pub fn reload(&self, model: Model) -> Result<ModelInfo, StartupError> {
        let loaded = Arc::new(Loaded::start(
            &model,
            &self.inner.config,
            &self.inner.metrics,
        )?);
        self.self_check(&loaded)?;
        let info = loaded.info.clone();
        let old = {
            let mut current = match self.inner.loaded.write() {
                Ok(g) => g,
                Err(poisoned) => poisoned.into_inner(),
            };
            // checked again under the lock: a drain that began while this model warmed up
            // keeps the model it began with
            if self.is_draining() {
                return Err(StartupError::Config("the server is shutting down".into()));
            }
            // the metrics name the model serving: set with the swap, under the same lock
            loaded.describe(&self.inner.metrics);
            std::mem::replace(&mut *current, loaded)
        };
        tracing::info!(from = %old.model_id, to = %info.id, "model reloaded");
        Ok(info)
    }

    /// A new model's check before it serves: every probe pose (one keypoint missing at a time,
    /// and the legs, without and with the person box) completes on it with observed keypoints
    /// unchanged and every missing one filled with a finite point.
    fn self_check(&self, loaded: &Arc<Loaded>) -> Result<(), StartupError> {
        let refuse = |why: String| {
            StartupError::Config(format!(
                "model {} refused by its self-check: {why}",
                loaded.model_id
            ))
        };
        // the legs' probe twice: without a box, and with the person's (for a model that reads
        // it; one that does not ignores it)
        let legs = vec![9, 10, 12, 13];
        let missing: Vec<Vec<usize>> = (0..OP18_LEN)
            .map(|k| vec![k])
            .chain([legs.clone(), legs])
            .collect();
        let with_box = missing.len() - 1;
        let poses = missing
            .iter()
            .enumerate()
            .map(|(i, m)| Pose {
                keypoints: (0..OP18_LEN)
                    .map(|k| (!m.contains(&k)).then_some(PROBE_POSE[k]))
                    .collect(),
                bbox: (i == with_box).then_some(PROBE_BOX),
            })
            .collect();
        let req = CompleteRequest {
            layout: Layout::Openpose18,
            min_confidence: 0.1,
            poses,
        };
        let answer = (|| {
            let (prepared, rx) = self.prepare_and_submit_on(loaded.clone(), &req, None)?;
            let outputs = match rx {
                None => Vec::new(),
                Some(Admitted::Done(reply)) => Self::unwrap_reply(Ok(reply))?,
                Some(Admitted::Queued(rx)) => Self::unwrap_reply(rx.blocking_recv())?,
            };
            Self::answer(&req, &prepared, &outputs).map(|(answer, _)| answer)
        })()
        .map_err(|e| refuse(e.to_string()))?;
        for (pose, (sent, m)) in answer.poses.iter().zip(req.poses.iter().zip(&missing)) {
            for (k, (got, sent)) in pose.keypoints.iter().zip(&sent.keypoints).enumerate() {
                match (sent, got) {
                    (Some(s), Some(g)) if s == g => {}
                    (None, Some(g)) if g.iter().all(|v| v.is_finite()) => {}
                    (None, None) if !m.contains(&k) => {}
                    (None, None) => {
                        return Err(refuse(format!(
                            "no usable output (not finite, or a negative radius) for keypoint \
                             {k} of the probe missing {m:?}"
                        )));
                    }
                    _ => {
                        return Err(refuse(format!(
                            "keypoint {k} of the probe missing {m:?}: sent {sent:?}, got {got:?}"
                        )));
                    }
                }
            }
        }
        Ok(())
    }

    /// What /v1/models reports about the model in use now.
    pub fn info(&self) -> InfoRef {
        InfoRef(self.inner.loaded())
    }

    /// The metrics this core records into.
    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    /// Ready to take work (model loaded and warmed up, not draining).
    pub fn is_ready(&self) -> bool {
        !self.inner.draining.load(Ordering::Acquire)
    }

    /// Whether draining has begun.
    pub fn is_draining(&self) -> bool {
        self.inner.draining.load(Ordering::Acquire)
    }

    /// Starts draining: readiness goes false and new requests get [`Error::ShuttingDown`];
    /// admitted requests are answered as usual.
    pub fn begin_drain(&self) {
        if !self.inner.draining.swap(true, Ordering::AcqRel) {
            self.inner.metrics.ready.set(0);
            self.inner.drain_tx.send_replace(true);
            tracing::info!(
                in_flight = self.in_flight(),
                "draining: refusing new work, answering admitted work"
            );
        }
    }

    /// A receiver that turns true when draining begins.
    pub fn drain_signal(&self) -> tokio::sync::watch::Receiver<bool> {
        self.inner.drain_tx.subscribe()
    }

    /// Requests being processed.
    pub fn in_flight(&self) -> usize {
        self.inner.in_flight.load(Ordering::Acquire)
    }

    /// Waits until no request is in flight, or `timeout`; returns whether it became idle.
    pub async fn wait_idle(&self, timeout: Duration) -> bool {
        let until = tokio::time::Instant::now() + timeout;
        loop {
            let notified = self.inner.idle.notified();
            if self.in_flight() == 0 {
                return true;
            }
            if tokio::time::timeout_at(until, notified).await.is_err() {
                return self.in_flight() == 0;
            }
        }
    }

    /// Completes one frame of poses.
    pub async fn complete(&self, req: &CompleteRequest) -> Result<CompleteResponse, Error> {
        self.complete_with_deadline(req, None).await
    }

    /// Completes one frame of poses, giving up with [`Error::DeadlineExceeded`] at `deadline`.
    pub async fn complete_with_deadline(
        &self,
        req: &CompleteRequest,
        deadline: Option<Instant>,
    ) -> Result<CompleteResponse, Error> {
        let _guard = self.enter()?;
        let (prepared, rx) = self.prepare_and_submit(req, deadline)?;
        let outputs = match rx {
            None => Vec::new(),
            Some(Admitted::Done(reply)) => Self::unwrap_reply(Ok(reply))?,
            Some(Admitted::Queued(rx)) => {
                let reply = match deadline {
                    None => rx.await,
                    Some(d) => tokio::time::timeout_at(d.into(), rx)
                        .await
                        .map_err(|_| Error::DeadlineExceeded)?,
                };
                Self::unwrap_reply(reply)?
            }
        };
        crate::stage_span!("postprocess").in_scope(|| self.postprocess(req, &prepared, &outputs))
    }

    /// Blocking variant of [`Core::complete`] for callers outside an async runtime (benchmarks,
    /// embedding). Must not be called from inside a Tokio runtime.
    pub fn complete_blocking(&self, req: &CompleteRequest) -> Result<CompleteResponse, Error> {
        let _guard = self.enter()?;
        let (prepared, rx) = self.prepare_and_submit(req, None)?;
        let outputs = match rx {
            None => Vec::new(),
            Some(Admitted::Done(reply)) => Self::unwrap_reply(Ok(reply))?,
            Some(Admitted::Queued(rx)) => Self::unwrap_reply(rx.blocking_recv())?,
        };
        self.postprocess(req, &prepared, &outputs)
    }

    fn enter(&self) -> Result<InFlight<'_>, Error> {
        // Counted before the draining check, so a drain that starts in between waits for us.
        self.inner.in_flight.fetch_add(1, Ordering::AcqRel);
        self.inner.metrics.in_flight.inc();
        let guard = InFlight(&self.inner);
        if self.is_draining() {
            return Err(Error::ShuttingDown);
        }
        Ok(guard)
    }

    fn unwrap_reply(
        reply: Result<Reply, oneshot::error::RecvError>,
    ) -> Result<Vec<Vec<f32>>, Error> {
        match reply {
            Ok(Ok(out)) => Ok(out.parts),
            Ok(Err(e)) => Err(e),
            Err(_) => Err(Error::Internal(
                "the inference thread dropped the request".into(),
            )),
        }
    }

    /// Validates the request and preprocesses it; submits the rows to the batcher if any part
    /// of any pose needs the model.
    #[allow(clippy::type_complexity)]
    fn prepare_and_submit(
        &self,
        req: &CompleteRequest,
        deadline: Option<Instant>,
    ) -> Result<(Prepared, Option<Admitted>), Error> {
        self.prepare_and_submit_on(self.inner.loaded(), req, deadline)
    }

    /// [`Core::prepare_and_submit`] on a given model.
    #[allow(clippy::type_complexity)]
    fn prepare_and_submit_on(
        &self,
        loaded: Arc<Loaded>,
        req: &CompleteRequest,
        deadline: Option<Instant>,
    ) -> Result<(Prepared, Option<Admitted>), Error> {
        if telemetry::enabled() {
            // the request's span (the front end's) says what it was run on
            let span = tracing::Span::current();
            span.record("model", &*loaded.model_id);
            span.record("poses", req.poses.len());
        }
        let preprocess = crate::stage_span!("preprocess");
        let entered = preprocess.enter();
        let started = Instant::now();
        validate(req, self.inner.max_poses)?;
        // Admission before preprocessing: under overload, a request that cannot be admitted
        // is refused before its transforms are computed (the reservation itself is made at
        // submission, below, for the poses that need the model).
        loaded.batcher().check_room(may_need_model(req))?;
        let prepared = Self::preprocess_on(loaded, req);
        self.inner
            .metrics
            .stage(Stage::Preprocess, started.elapsed());
        // the stages that follow are the request's children, not this one's
        drop(entered);
        drop(preprocess);
        if prepared.poses_to_run == 0 {
            return Ok((prepared, None));
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return Err(Error::DeadlineExceeded);
        }
        let Prepared {
            canonical,
            frames,
            rows,
            parts,
            poses_to_run,
            loaded,
        } = prepared;
        let rx = loaded.batcher().submit(parts, poses_to_run, deadline)?;
        Ok((
            Prepared {
                canonical,
                frames,
                rows,
                parts: Vec::new(),
                poses_to_run,
                loaded,
            },
            Some(rx),
        ))
    }

    /// Preprocessing stage: layout conversion and the forward transforms of every part of
    /// every pose (the request must be valid, see [`validate`]).
    pub fn preprocess(&self, req: &CompleteRequest) -> Prepared {
        Self::preprocess_on(self.inner.loaded(), req)
    }

    fn preprocess_on(loaded: Arc<Loaded>, req: &CompleteRequest) -> Prepared {
        let specs = &loaded.specs;
        let n = req.poses.len();
        let mut canonical = Vec::with_capacity(n);
        let mut frames = Vec::with_capacity(n * specs.len());
        let mut rows = Vec::with_capacity(n * specs.len());
        let mut parts: Vec<PartRows> = specs.iter().map(|_| PartRows::default()).collect();
        let mut poses_to_run = 0;
        for pose in &req.poses {
            let c = layout::to_openpose18(req.layout, &pose.keypoints, req.min_confidence);
            let mut runs = false;
            for (spec, part) in specs.iter().zip(parts.iter_mut()) {
                let f = transforms::forward(&c, spec);
                if f.frame.status == Status::Imputed {
                    if part.features.capacity() == 0 {
                        part.features.reserve(n * spec.in_width());
                    }
                    // the model's `features` row (CONTRACT section 5)
                    let (values, mask) = (f.normalized(), f.mask());
                    let masked = values.iter().zip(mask).map(|(&v, &m)| (v * m) as f32);
                    part.features.extend(masked);
                    part.features.extend(mask.iter().map(|&m| m as f32));
                    if spec.box_input {
                        let row = transforms::box_row(pose.bbox, &f.frame);
                        part.features.extend(row.iter().map(|&v| v as f32));
                    }
                    rows.push(part.rows as u32);
                    part.rows += 1;
                    runs = true;
                } else {
                    rows.push(u32::MAX);
                }
                frames.push(f.frame);
            }
            poses_to_run += usize::from(runs);
            canonical.push(c);
        }
        Prepared {
            canonical,
            frames,
            rows,
            parts,
            poses_to_run,
            loaded,
        }
    }

    /// Postprocessing stage: the inverse transforms of the model outputs (per part, manifest
    /// order, in the rows of `prepared`), the merge with the observed keypoints and the layout
    /// conversion back; recorded in the metrics.
    pub fn postprocess(
        &self,
        req: &CompleteRequest,
        prepared: &Prepared,
        outputs: &[Vec<f32>],
    ) -> Result<CompleteResponse, Error> {
        let started = Instant::now();
        let (response, tally) = Self::answer(req, prepared, outputs)?;
        let unusable: u64 = tally.parts.iter().map(|p| p.unusable).sum();
        if unusable > 0 {
            warn_unusable(&response.model, unusable);
        }
        self.inner.metrics.tally(&tally);
        self.inner
            .metrics
            .stage(Stage::Postprocess, started.elapsed());
        Ok(response)
    }

    /// [`Core::postprocess`]'s answer and its tally, recorded nowhere (the reload self-check's
    /// probe is not served work).
    fn answer(
        req: &CompleteRequest,
        prepared: &Prepared,
        outputs: &[Vec<f32>],
    ) -> Result<(CompleteResponse, Tally), Error> {
        let loaded = &prepared.loaded;
        let specs = &loaded.specs;
        let np = specs.len();
        let mut tally = Tally::new(&loaded.names);
        let mut poses = Vec::with_capacity(req.poses.len());
        let mut statuses: Vec<(Status, u64, u64)> = Vec::with_capacity(np);
        let levels = loaded.radius_levels.as_ref().map_or(0, |l| l.len());
        for (i, pose) in req.poses.iter().enumerate() {
            let c = &prepared.canonical[i];
            let mut completed = [[0.0f64; 2]; OP18_LEN];
            let mut imputed = [false; OP18_LEN];
            let mut radii: [Option<transforms::Radii>; OP18_LEN] = [None; OP18_LEN];
            let mut parts = Vec::with_capacity(np);
            statuses.clear();
            for (p, spec) in specs.iter().enumerate() {
                let frame = &prepared.frames[i * np + p];
                let row = prepared.rows[i * np + p];
                let (mut filled, mut left) = (0u64, 0u64);
                if row != u32::MAX {
                    let (d, w) = (spec.d(), spec.out_width());
                    let start = row as usize * w;
                    let Some(slice) = outputs.get(p).and_then(|o| o.get(start..start + w)) else {
                        return Err(Error::Internal(format!(
                            "no model output for part {} of pose {i} (this is a bug)",
                            spec.name
                        )));
                    };
                    let (point, radius) = slice.split_at(d);
                    let before = imputed.iter().filter(|f| **f).count();
                    let merged = transforms::Merged {
                        completed: &mut completed,
                        imputed: &mut imputed,
                        radii: &mut radii,
                    };
                    // CONTRACT 6: keypoints without a usable output stay missing; the rest of
                    // the request is answered.
                    left = transforms::inverse_into(c, spec, frame, point, radius, merged);
                    filled = (imputed.iter().filter(|f| **f).count() - before) as u64;
                }
                parts.push((spec.name, frame.status));
                statuses.push((frame.status, filled, left));
            }
            let (keypoints, flags) =
                layout::from_openpose18(req.layout, &pose.keypoints, &completed, &imputed);
            let radius = (levels > 0).then(|| {
                layout::to_layout(req.layout, pose.keypoints.len(), &radii)
                    .into_iter()
                    .map(|r| {
                        r.map(|values| Radius {
                            values,
                            levels: levels as u8,
                        })
                    })
                    .collect()
            });
            tally.add_pose(statuses.iter().copied());
            poses.push(CompletedPose {
                keypoints,
                imputed: flags,
                parts: Parts(parts),
                radius,
            });
        }
        let response = CompleteResponse {
            model: loaded.model_id.clone(),
            layout: req.layout,
            radius_levels: loaded.radius_levels.clone(),
            poses,
        };
        Ok((response, tally))
    }
}

/// Says that a model gave unusable outputs (a defective model), at most once every 10 s: one
/// that does it for every pose would otherwise log a line per pose at full rate. The metric
/// counts every keypoint.
fn warn_unusable(model: &str, keypoints: u64) {
    static START: OnceLock<Instant> = OnceLock::new();
    /// When it last warned, in ms since `START`; `u64::MAX`: never.
    static LAST_MS: AtomicU64 = AtomicU64::new(u64::MAX);
    let now = START.get_or_init(Instant::now).elapsed().as_millis() as u64;
    let last = LAST_MS.load(Ordering::Relaxed);
    if (last == u64::MAX || now.saturating_sub(last) >= 10_000)
        && LAST_MS
            .compare_exchange(last, now, Ordering::Relaxed, Ordering::Relaxed)
            .is_ok()
    {
        tracing::warn!(
            model,
            keypoints,
            "the model gave unusable outputs (not finite, or a negative radius) for keypoints of \
             this request: they stay missing (sdr_gain_model_outputs_unusable_total counts \
             every one; this warning comes at most every 10 s)"
        );
    }
}

/// An upright person (OpenPose-18 x, y, c; 200 px tall, from a COCO pose): the probe of
/// [`Core::reload`]'s self-check, and the tests' standard pose.
pub const PROBE_POSE: [[f64; 3]; OP18_LEN] = [
    [169.0, 345.0, 0.9],
    [149.5, 393.5, 0.9],
    [128.0, 398.0, 0.9],
    [121.0, 457.0, 0.8],
    [115.0, 505.0, 0.7],
    [171.0, 389.0, 0.9],
    [185.0, 431.0, 0.8],
    [190.0, 470.0, 0.7],
    [133.0, 509.0, 0.9],
    [130.0, 565.0, 0.8],
    [128.0, 615.0, 0.8],
    [160.0, 506.0, 0.9],
    [164.0, 560.0, 0.8],
    [166.0, 610.0, 0.7],
    [162.0, 341.0, 0.9],
    [174.0, 339.0, 0.9],
    [150.0, 348.0, 0.8],
    [184.0, 346.0, 0.8],
];

/// The person box of [`PROBE_POSE`] (its keypoints' extent, a little wider, as a detector
/// draws it): the box of the self-check's probe.
pub const PROBE_BOX: [f64; 4] = [105.0, 325.0, 200.0, 625.0];

/// How many poses of a request may need the model: an upper bound of what it submits, known
/// before preprocessing (the admission check). A pose whose modelled keypoints (the layout's
/// OpenPose-18 ones; BODY_25's mid-hip and feet only pass through) are all observed never
/// does.
fn may_need_model(req: &CompleteRequest) -> usize {
    let source = req.layout.source();
    req.poses
        .iter()
        .filter(|p| {
            !source.iter().flatten().all(|&s| {
                p.keypoints
                    .get(s)
                    .is_some_and(|k| layout::is_observed(k, req.min_confidence))
            })
        })
        .count()
}

/// The missing-keypoint threshold's rule: a finite number in [0, 1e6].
pub fn check_min_confidence(mc: f64) -> Result<(), Error> {
    if mc.is_finite() && (0.0..=MAX_COORDINATE).contains(&mc) {
        return Ok(());
    }
    Err(Error::invalid(
        "min_confidence",
        format!("must be a finite number in [0, 1e6], got {mc}"),
    ))
}

/// Checks every rule a request must meet; the error names the field and the rule.
pub fn validate(req: &CompleteRequest, max_poses: usize) -> Result<(), Error> {
    if req.poses.is_empty() {
        return Err(Error::invalid("poses", "must contain at least one pose"));
    }
    if req.poses.len() > max_poses {
        return Err(Error::invalid(
            "poses",
            format!(
                "at most {max_poses} poses per request, got {}",
                req.poses.len()
            ),
        ));
    }
    check_min_confidence(req.min_confidence)?;
    let want = req.layout.len();
    for (i, pose) in req.poses.iter().enumerate() {
        if pose.keypoints.len() != want {
            return Err(Error::invalid(
                format!("poses[{i}].keypoints"),
                format!(
                    "layout {} needs exactly {want} keypoints, got {}",
                    req.layout,
                    pose.keypoints.len()
                ),
            ));
        }
        for (j, kp) in pose.keypoints.iter().enumerate() {
            let Some(v) = kp else { continue };
            for (axis, (&value, what)) in v.iter().zip(["x", "y", "c"]).enumerate() {
                let unit = if axis < 2 { " pixels" } else { "" };
                check_number(value, what, unit, || {
                    format!("poses[{i}].keypoints[{j}][{axis}]")
                })?;
            }
        }
        if let Some(b) = &pose.bbox {
            validate_bbox(b, i)?;
        }
    }
    Ok(())
}

/// One number of a request (a keypoint's x, y or c; a box corner): finite and in [0, 1e6];
/// the field's name is only formatted for an error.
fn check_number(
    value: f64,
    what: &str,
    unit: &str,
    field: impl FnOnce() -> String,
) -> Result<(), Error> {
    if !value.is_finite() {
        return Err(Error::invalid(
            field(),
            format!("{what} must be a finite number, got {value}"),
        ));
    }
    if !(0.0..=MAX_COORDINATE).contains(&value) {
        return Err(Error::invalid(
            field(),
            format!("{what} must be in [0, 1e6]{unit}, got {value}"),
        ));
    }
    Ok(())
}

/// A person box's rules: four finite numbers in [0, 1e6] pixels, the max corner beyond the
/// min one on both axes.
fn validate_bbox(b: &[f64; 4], i: usize) -> Result<(), Error> {
    let names = ["x_min", "y_min", "x_max", "y_max"];
    for (k, (&value, what)) in b.iter().zip(names).enumerate() {
        check_number(value, what, " pixels", || format!("poses[{i}].bbox[{k}]"))?;
    }
    for axis in 0..2 {
        let (lo, hi) = (b[axis], b[axis + 2]);
        if hi <= lo {
            return Err(Error::invalid(
                format!("poses[{i}].bbox"),
                format!(
                    "{} must be greater than {}, got {lo} and {hi}",
                    names[axis + 2],
                    names[axis]
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(json: &str) -> Result<CompleteRequest, String> {
        let de = &mut serde_json::Deserializer::from_str(json);
        serde_path_to_error::deserialize(de).map_err(|e| e.to_string())
    }

    fn pose18() -> String {
        let kps: Vec<String> = (0..18)
            .map(|i| format!("[{}, {}, 0.9]", 10 + i, 20 + i))
            .collect();
        format!("{{\"keypoints\": [{}]}}", kps.join(","))
    }

    #[test]
    fn only_poses_missing_a_modelled_keypoint_count_for_admission() {
        let full = |n: usize| -> Vec<Keypoint> {
            (0..n).map(|i| Some([10.0 + i as f64, 20.0, 0.9])).collect()
        };
        let req = |layout, poses: Vec<Vec<Keypoint>>| CompleteRequest {
            layout,
            min_confidence: 0.1,
            poses: poses
                .into_iter()
                .map(|keypoints| Pose {
                    keypoints,
                    bbox: None,
                })
                .collect(),
        };
        // BODY_25: mid-hip (8) and the feet (19-24) pass through; r_knee (10) is modelled.
        let mut feet = full(25);
        for k in [8, 19, 20, 21, 22, 23, 24] {
            feet[k] = None;
        }
        let mut knee = full(25);
        knee[10] = Some([1.0, 2.0, 0.1]); // at the threshold: missing
        let r = req(Layout::Body25, vec![full(25), feet.clone(), knee, feet]);
        assert_eq!(may_need_model(&r), 1);
        // COCO-17 has no neck to miss; any missing keypoint counts.
        let mut ear = full(17);
        ear[3] = None;
        assert_eq!(may_need_model(&req(Layout::Coco17, vec![full(17), ear])), 1);
        let mut nose = full(18);
        nose[0] = None;
        assert_eq!(
            may_need_model(&req(Layout::Openpose18, vec![nose, full(18)])),
            1
        );
    }

    #[test]
    fn parses_keypoints_and_nulls() {
        let r = parse(r#"{"layout": "coco17", "min_confidence": 0.2, "poses": [{"keypoints": [[1, 2, 0.5], null]}]}"#).unwrap();
        assert_eq!(r.layout, Layout::Coco17);
        assert_eq!(r.poses[0].keypoints, vec![Some([1.0, 2.0, 0.5]), None]);
        let r = parse(&format!("{{\"poses\": [{}]}}", pose18())).unwrap();
        assert_eq!(r.layout, Layout::Openpose18);
        assert_eq!(r.min_confidence, 0.0);
        validate(&r, 10).unwrap();
    }

    #[test]
    fn parse_errors_name_the_field() {
        let e = parse(r#"{"poses": [{"keypoints": [[1, 2]]}]}"#).unwrap_err();
        assert!(
            e.contains("poses[0].keypoints[0]") && e.contains("three numbers"),
            "{e}"
        );
        let e = parse(r#"{"poses": [{"keypoints": [[1, 2, 3, 4]]}]}"#).unwrap_err();
        assert!(e.contains("more than 3"), "{e}");
        let e = parse(r#"{"poses": [{"keypoints": [[1, "a", 3]]}]}"#).unwrap_err();
        assert!(e.contains("poses[0].keypoints[0]"), "{e}");
        let e = parse(r#"{"layout": "coco18", "poses": []}"#).unwrap_err();
        assert!(e.contains("layout") && e.contains("openpose18"), "{e}");
        let e = parse(r#"{"poses": [], "min_confidnce": 1}"#).unwrap_err();
        assert!(e.contains("min_confidnce"), "{e}");
        let e = parse(r#"{"poses": [{"keypoints": [[1e400, 2, 3]]}]}"#).unwrap_err();
        assert!(e.contains("out of range"), "{e}");
        let e = parse(r#"{"poses": [{"keypoints": 5}]}"#).unwrap_err();
        assert!(e.contains("poses[0].keypoints"), "{e}");
    }

    #[test]
    fn validation_rules() {
        let ok = parse(&format!("{{\"poses\": [{}]}}", pose18())).unwrap();
        let check = |mutate: &dyn Fn(&mut CompleteRequest), field: &str, rule: &str| {
            let mut r = ok.clone();
            mutate(&mut r);
            let e = validate(&r, 4).unwrap_err();
            let msg = e.to_string();
            assert!(matches!(e, Error::InvalidArgument { .. }), "{msg}");
            assert!(msg.starts_with(field), "{msg} should start with {field}");
            assert!(msg.contains(rule), "{msg} should contain {rule}");
        };
        check(&|r| r.poses.clear(), "poses", "at least one");
        check(
            &|r| r.poses = vec![r.poses[0].clone(); 5],
            "poses",
            "at most 4",
        );
        check(
            &|r| r.poses[0].keypoints.pop().map(|_| ()).unwrap_or(()),
            "poses[0].keypoints",
            "exactly 18",
        );
        check(
            &|r| r.layout = Layout::Body25,
            "poses[0].keypoints",
            "body25 needs exactly 25",
        );
        check(
            &|r| r.poses[0].keypoints[3] = Some([f64::NAN, 1.0, 1.0]),
            "poses[0].keypoints[3][0]",
            "finite",
        );
        check(
            &|r| r.poses[0].keypoints[3] = Some([1.0, f64::INFINITY, 1.0]),
            "poses[0].keypoints[3][1]",
            "finite",
        );
        check(
            &|r| r.poses[0].keypoints[4] = Some([-1.0, 1.0, 1.0]),
            "poses[0].keypoints[4][0]",
            "[0, 1e6] pixels",
        );
        check(
            &|r| r.poses[0].keypoints[4] = Some([1.0, 2e6, 1.0]),
            "poses[0].keypoints[4][1]",
            "[0, 1e6] pixels",
        );
        check(
            &|r| r.poses[0].keypoints[4] = Some([1.0, 1.0, -0.5]),
            "poses[0].keypoints[4][2]",
            "c must be in",
        );
        check(&|r| r.min_confidence = f64::NAN, "min_confidence", "finite");
        check(&|r| r.min_confidence = -0.1, "min_confidence", "[0, 1e6]");
    }

    #[test]
    fn bbox_parses_as_four_numbers_or_null() {
        let with = |bbox: &str| {
            let kps = pose18();
            let pose = format!("{},\"bbox\": {bbox}}}", &kps[..kps.len() - 1]);
            parse(&format!("{{\"poses\": [{pose}]}}"))
        };
        let r = with("[1, 2.5, 30, 40]").unwrap();
        assert_eq!(r.poses[0].bbox, Some([1.0, 2.5, 30.0, 40.0]));
        validate(&r, 4).unwrap();
        let r = with("null").unwrap();
        assert_eq!(r.poses[0].bbox, None);
        validate(&r, 4).unwrap();
        let r = parse(&format!("{{\"poses\": [{}]}}", pose18())).unwrap();
        assert_eq!(r.poses[0].bbox, None);
        for (bad, needle) in [
            ("[1, 2, 3]", "got 3 numbers"),
            ("[]", "got 0 numbers"),
            ("[1, 2, 3, 4, 5]", "got more than 4"),
            ("[1, \"a\", 3, 4]", "poses[0].bbox"),
            ("5", "four numbers"),
            ("{\"x_min\": 1}", "four numbers"),
        ] {
            let e = with(bad).unwrap_err();
            assert!(
                e.starts_with("poses[0].bbox") && e.contains(needle),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn bbox_validation_rules() {
        let mut ok = parse(&format!("{{\"poses\": [{}]}}", pose18())).unwrap();
        ok.poses[0].bbox = Some([10.0, 20.0, 30.0, 60.0]);
        validate(&ok, 4).unwrap();
        let check = |bbox: [f64; 4], field: &str, rule: &str| {
            let mut r = ok.clone();
            r.poses.push(r.poses[0].clone());
            r.poses[1].bbox = Some(bbox);
            let e = validate(&r, 4).unwrap_err();
            let msg = e.to_string();
            assert!(matches!(e, Error::InvalidArgument { .. }), "{msg}");
            assert!(msg.starts_with(field), "{msg} should start with {field}");
            assert!(msg.contains(rule), "{msg} should contain {rule}");
        };
        check(
            [f64::NAN, 20.0, 30.0, 60.0],
            "poses[1].bbox[0]: ",
            "x_min must be a finite number, got NaN",
        );
        check(
            [10.0, f64::INFINITY, 30.0, 60.0],
            "poses[1].bbox[1]: ",
            "y_min must be a finite number, got inf",
        );
        check(
            [10.0, 20.0, f64::NEG_INFINITY, 60.0],
            "poses[1].bbox[2]: ",
            "x_max must be a finite number",
        );
        check(
            [-1.0, 20.0, 30.0, 60.0],
            "poses[1].bbox[0]: ",
            "x_min must be in [0, 1e6] pixels, got -1",
        );
        check(
            [10.0, 20.0, 30.0, 2e6],
            "poses[1].bbox[3]: ",
            "y_max must be in [0, 1e6] pixels, got 2000000",
        );
        check(
            [30.0, 20.0, 30.0, 60.0],
            "poses[1].bbox: ",
            "x_max must be greater than x_min, got 30 and 30",
        );
        check(
            [10.0, 60.0, 30.0, 20.0],
            "poses[1].bbox: ",
            "y_max must be greater than y_min, got 60 and 20",
        );
        // the edges of the range are fine
        let mut edge = ok.clone();
        edge.poses[0].bbox = Some([0.0, 0.0, MAX_COORDINATE, MAX_COORDINATE]);
        validate(&edge, 4).unwrap();
    }

    #[test]
    fn parts_serialize_as_object() {
        let p = Parts(vec![
            ("head", Status::Imputed),
            ("body", Status::Degenerate),
        ]);
        assert_eq!(
            serde_json::to_string(&p).unwrap(),
            r#"{"head":{"status":"imputed"},"body":{"status":"degenerate_extent"}}"#
        );
    }
}
