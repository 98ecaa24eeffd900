//! ONNX Runtime: finding and loading the shared library, the execution provider, one session
//! per part, validation of the sessions' tensors against the manifest, and warm-up.

use std::{
    path::{Path, PathBuf},
    sync::{Arc, Mutex, OnceLock},
};

use ort::{
    environment::Environment,
    memory::Allocator,
    session::{IoBinding, Session, SessionInputValue, builder::GraphOptimizationLevel},
    value::{Tensor, TensorElementType, TensorRef, ValueType},
};

use crate::{
    error::StartupError,
    manifest::{Manifest, verify_file},
    transforms::{BOX_WIDTH, PartSpec},
};

/// Execution provider.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Provider {
    /// ONNX Runtime's CPU provider.
    Cpu,
    /// NVIDIA CUDA (needs the `cuda` cargo feature and the onnxruntime-gpu libraries); never
    /// falls back to CPU silently.
    Cuda,
}

impl Provider {
    /// Name used in logs, metrics and /v1/models.
    pub fn as_str(self) -> &'static str {
        match self {
            Provider::Cpu => "cpu",
            Provider::Cuda => "cuda",
        }
    }
}

impl std::fmt::Display for Provider {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How to load the model.
#[derive(Clone, Debug)]
pub struct ModelOptions {
    /// Directory with manifest.json and the ONNX files.
    pub dir: PathBuf,
    /// Execution provider.
    pub provider: Provider,
    /// Explicit ONNX Runtime library; `None` searches (see [`locate_ort_library`]).
    pub ort_library: Option<PathBuf>,
    /// ONNX Runtime intra-op threads per session.
    pub intra_op_threads: usize,
}

/// Whether `name` is the main ONNX Runtime library (`libonnxruntime.so[.VERSION]`), not one
/// of its provider plug-ins.
fn is_ort_library_name(name: &str) -> bool {
    name == "libonnxruntime.so"
        || name
            .strip_prefix("libonnxruntime.so.")
            .is_some_and(|v| v.chars().all(|c| c.is_ascii_digit() || c == '.'))
}

/// The version numbers in a library file name (`libonnxruntime.so.1.31.1` → [1, 31, 1]; the
/// unversioned name → []), for ordering: numerically, so that 1.31 comes after 1.9.
fn library_version(path: &Path) -> Vec<u64> {
    path.file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.strip_prefix("libonnxruntime.so."))
        .map(|v| v.split('.').filter_map(|p| p.parse().ok()).collect())
        .unwrap_or_default()
}

/// The ORT libraries in `dir`, highest version first.
fn ort_libraries_in(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_str().is_some_and(is_ort_library_name))
        .map(|e| e.path())
        .collect();
    found.sort_by_key(|p| std::cmp::Reverse(library_version(p)));
    found
}

/// `<root>/.venv/lib/python3*/site-packages/onnxruntime/capi`, for every python3 found.
fn venv_capi_dirs(root: &Path) -> Vec<PathBuf> {
    let lib = root.join(".venv").join("lib");
    let Ok(entries) = std::fs::read_dir(&lib) else {
        return vec![lib.join("python3*/site-packages/onnxruntime/capi")];
    };
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| {
            e.file_name()
                .to_str()
                .is_some_and(|n| n.starts_with("python3"))
        })
        .map(|e| e.path().join("site-packages/onnxruntime/capi"))
        .collect();
    dirs.sort();
    dirs
}

/// Finds the ONNX Runtime shared library, in this order: `explicit` (flag or
/// SDR_GAIN_ORT_LIBRARY), `ORT_DYLIB_PATH`, the onnxruntime wheel in `./.venv` (what
/// `scripts/setup` installs), next to the executable, `/usr/local/lib`, `/usr/lib`.
pub fn locate_ort_library(explicit: Option<&Path>) -> Result<PathBuf, StartupError> {
    let mut searched = Vec::new();
    if let Some(p) = explicit {
        if p.is_file() {
            return Ok(p.to_path_buf());
        }
        return Err(StartupError::OrtLibraryNotFound {
            searched: vec![p.to_path_buf()],
        });
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        searched.push(p);
    }
    let mut dirs = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        dirs.extend(venv_capi_dirs(&cwd));
    }
    if let Some(exe_dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        dirs.push(exe_dir);
    }
    dirs.extend(
        [
            "/usr/local/lib",
            "/usr/lib",
            "/usr/lib/x86_64-linux-gnu",
            "/usr/lib/aarch64-linux-gnu",
        ]
        .map(PathBuf::from),
    );
    for dir in dirs {
        if let Some(found) = ort_libraries_in(&dir).into_iter().next() {
            return Ok(found);
        }
        searched.push(dir);
    }
    Err(StartupError::OrtLibraryNotFound { searched })
}

/// The process-wide ONNX Runtime environment (ort loads one library per process).
static ENVIRONMENT: OnceLock<Result<(PathBuf, Environment), String>> = OnceLock::new();

/// Loads ONNX Runtime from `library` (once per process) and returns its environment and the
/// path actually loaded (a later call with another path gets the first one).
pub fn ort_environment(library: &Path) -> Result<(PathBuf, Environment), StartupError> {
    let result = ENVIRONMENT.get_or_init(|| {
        let builder = ort::init_from(library).map_err(|e| e.to_string())?;
        let env = builder
            .with_name("sdr-gain")
            .with_telemetry(false)
            .build()
            .map_err(|e| e.to_string())?;
        Ok((library.to_path_buf(), env))
    });
    match result {
        Ok((path, env)) => {
            if path != library {
                tracing::warn!(
                    loaded = %path.display(),
                    requested = %library.display(),
                    "ONNX Runtime is already loaded in this process; using the loaded library"
                );
            }
            Ok((path.clone(), env.clone()))
        }
        Err(reason) => Err(StartupError::OrtLoad {
            path: library.to_path_buf(),
            reason: reason.clone(),
        }),
    }
}

/// A loaded, validated model: manifest, ONNX bytes, and the ONNX Runtime environment.
/// Sessions are created per inference thread with [`Model::sessions`].
pub struct Model {
    /// The validated manifest.
    pub manifest: Manifest,
    /// The provider sessions run on.
    pub provider: Provider,
    /// The ONNX Runtime library in use.
    pub ort_library: PathBuf,
    /// ONNX Runtime build information string.
    pub ort_build_info: String,
    /// ONNX bytes per part (digest-checked), in manifest order.
    onnx: Vec<Arc<[u8]>>,
    /// The environment sessions are created in.
    env: Environment,
    /// Intra-op threads per session.
    intra_op_threads: usize,
    /// The session set created (and validated) while loading, handed to the first thread.
    spare: Mutex<Option<Sessions>>,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("model", &self.manifest.model_id())
            .field("provider", &self.provider)
            .field("ort_library", &self.ort_library)
            .finish_non_exhaustive()
    }
}

impl Model {
    /// Loads the manifest and ONNX files from `opts.dir`, checks digests, loads ONNX Runtime,
    /// creates one session per part and checks their tensors against the manifest.
    pub fn load(opts: &ModelOptions) -> Result<Model, StartupError> {
        let manifest = Manifest::load(&opts.dir)?;
        let onnx = manifest
            .parts
            .iter()
            .map(|p| verify_file(p).map(Arc::from))
            .collect::<Result<Vec<Arc<[u8]>>, _>>()?;
        let library = locate_ort_library(opts.ort_library.as_deref())?;
        let (ort_library, env) = ort_environment(&library)?;
        check_provider(opts.provider)?;
        let mut model = Model {
            manifest,
            provider: opts.provider,
            ort_library,
            ort_build_info: ort::info().to_string(),
            onnx,
            env,
            intra_op_threads: opts.intra_op_threads.max(1),
            spare: Mutex::new(None),
        };
        let first = model.create_sessions()?;
        model.spare = Mutex::new(Some(first));
        Ok(model)
    }

    /// Part specs in manifest order.
    pub fn specs(&self) -> Vec<PartSpec> {
        self.manifest.parts.iter().map(|p| p.spec.clone()).collect()
    }

    /// A session set for one inference thread (the one made while loading, then new ones).
    pub fn sessions(&self) -> Result<Sessions, StartupError> {
        let spare = self
            .spare
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .take();
        match spare {
            Some(s) => Ok(s),
            None => self.create_sessions(),
        }
    }

    fn create_sessions(&self) -> Result<Sessions, StartupError> {
        let parts = self
            .manifest
            .parts
            .iter()
            .zip(&self.onnx)
            .map(|(part, bytes)| {
                let fail = |reason: String| StartupError::ModelFile {
                    path: part.path.clone(),
                    reason,
                };
                let session = session_builder(&self.env, self.provider, self.intra_op_threads)
                    .map_err(|e| fail(format!("cannot configure ONNX Runtime: {e}")))?
                    .commit_from_memory(bytes)
                    .map_err(|e| fail(format!("ONNX Runtime cannot load it: {e}")))?;
                PartSession::new(session, &part.spec, self.provider == Provider::Cpu).map_err(fail)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Sessions { parts })
    }
}

/// The session options every inference session gets (benches/ort.rs times ONNX Runtime with
/// them too): full graph optimisation, `intra_op_threads` intra-op threads, one inter-op
/// thread, and the provider.
pub fn session_builder(
    env: &Environment,
    provider: Provider,
    intra_op_threads: usize,
) -> ort::Result<ort::session::builder::SessionBuilder> {
    let builder = Session::builder(env)?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(plain)?
        .with_intra_threads(intra_op_threads)
        .map_err(plain)?
        .with_inter_threads(1)
        .map_err(plain)?;
    match provider {
        Provider::Cpu => Ok(builder),
        Provider::Cuda => cuda_builder(builder),
    }
}

/// Drops the builder that ort hands back for error recovery.
fn plain(e: ort::Error<ort::session::builder::SessionBuilder>) -> ort::Error {
    e.into()
}

#[cfg(feature = "cuda")]
fn cuda_builder(
    builder: ort::session::builder::SessionBuilder,
) -> ort::Result<ort::session::builder::SessionBuilder> {
    builder
        .with_execution_providers([ort::ep::CUDA::default().build().error_on_failure()])
        .map_err(plain)
}

#[cfg(not(feature = "cuda"))]
fn cuda_builder(
    _builder: ort::session::builder::SessionBuilder,
) -> ort::Result<ort::session::builder::SessionBuilder> {
    Err(ort::Error::new(
        "this binary was built without the `cuda` cargo feature",
    ))
}

/// Refuses a provider that cannot work, before any session is made: no silent CPU fallback.
fn check_provider(provider: Provider) -> Result<(), StartupError> {
    match provider {
        Provider::Cpu => Ok(()),
        #[cfg(not(feature = "cuda"))]
        Provider::Cuda => Err(StartupError::Provider {
            provider: "cuda".into(),
            reason: "this binary was built without the `cuda` cargo feature; rebuild with \
                     `cargo build --release --features cuda` or use --provider cpu"
                .into(),
        }),
        #[cfg(feature = "cuda")]
        Provider::Cuda => {
            use ort::ep::ExecutionProvider;
            match ort::ep::CUDA::is_available() {
                Ok(true) => Ok(()),
                Ok(false) => Err(StartupError::Provider {
                    provider: "cuda".into(),
                    reason: "the loaded ONNX Runtime library has no CUDA provider; install the \
                             onnxruntime-gpu==1.31.1 wheel (libonnxruntime_providers_cuda.so and \
                             libonnxruntime_providers_shared.so beside the main library)"
                        .into(),
                }),
                Err(e) => Err(StartupError::Provider {
                    provider: "cuda".into(),
                    reason: e.to_string(),
                }),
            }
        }
    }
}

/// The inputs of a part's model (CONTRACT section 5), in the order [`PartSession`] keeps
/// their tensors before it puts them in the session's order.
const INPUT_NAMES: [&str; 3] = ["values", "mask", "box"];

/// The session's inputs `names` as indices into [`INPUT_NAMES`], in the session's order, when
/// they are exactly the first `wanted` of them (in any order).
fn input_order(names: &[&str], wanted: usize) -> Option<[usize; 3]> {
    let mut order = [0, 1, 2];
    let mut seen = [false; 3];
    if names.len() != wanted {
        return None;
    }
    for (name, slot) in names.iter().zip(order.iter_mut()) {
        let at = INPUT_NAMES[..wanted].iter().position(|n| n == name)?;
        if std::mem::replace(&mut seen[at], true) {
            return None;
        }
        *slot = at;
    }
    Some(order)
}

/// One part's session, with its input and output order resolved.
pub struct PartSession {
    /// The ONNX Runtime session.
    session: Session,
    /// Vector length d.
    d: usize,
    /// Width of the `radius` output per row (0: the model has none).
    radius_width: usize,
    /// Whether the model has the `box` input (then 3 inputs, else 2).
    box_input: bool,
    /// The session's inputs in its order, as indices into [`INPUT_NAMES`] (the first 2 only
    /// without a box input).
    input_order: [usize; 3],
    /// Position of `imputed` among the session's outputs (and of `radius`, the other one).
    imputed_at: usize,
    /// The one-row run's tensors, bound to the session once (CPU sessions only).
    one_row: Option<OneRow>,
}

/// A one-row run's inputs and outputs, bound to the session once (ONNX Runtime's I/O
/// binding), so that a single pose's run neither wraps its buffers nor allocates its outputs:
/// 2–7 µs of a one-pose run of the default model on the AMD EPYC VM (docs/BENCHMARKS.md,
/// "Inside one session run"). Only on the CPU provider: a CUDA session would copy host tensors
/// on its own terms, untested here.
struct OneRow {
    /// The session's binding of `inputs` and of the two [1, width] outputs.
    binding: IoBinding,
    /// `values`, `mask` and (with the box input) `box`, [1, width] each, in [`INPUT_NAMES`]
    /// order: the bound tensors, rewritten before every run.
    inputs: Vec<Tensor<f32>>,
}

impl OneRow {
    fn new(
        session: &Session,
        d: usize,
        radius_width: usize,
        box_input: bool,
    ) -> ort::Result<OneRow> {
        let widths = [d, d, BOX_WIDTH];
        let inputs = widths[..if box_input { 3 } else { 2 }]
            .iter()
            .map(|&w| Tensor::from_array(([1usize, w], vec![0f32; w])))
            .collect::<ort::Result<Vec<_>>>()?;
        let mut binding = session.create_binding()?;
        for (name, tensor) in INPUT_NAMES.iter().zip(&inputs) {
            binding.bind_input(*name, tensor)?;
        }
        let allocator = Allocator::default();
        binding.bind_output("imputed", Tensor::<f32>::new(&allocator, [1usize, d])?)?;
        if radius_width > 0 {
            let radius = Tensor::<f32>::new(&allocator, [1usize, radius_width])?;
            binding.bind_output("radius", radius)?;
        }
        Ok(OneRow { binding, inputs })
    }
}

impl PartSession {
    /// Checks the session's tensors against the contract (names, float32, [N, width] with
    /// dynamic N): inputs values, mask and, when the manifest declares it, box (by name, in
    /// any order); outputs imputed and, when the manifest declares radius levels, radius.
    /// With `bind_one_row`, one-row runs go through tensors bound once ([`OneRow`]).
    fn new(session: Session, spec: &PartSpec, bind_one_row: bool) -> Result<PartSession, String> {
        let d = spec.d();
        let radius_width = spec.radius_width();
        let describe = |ty: &ValueType| format!("{ty:?}");
        let check = |what: &str, width: usize, ty: &ValueType| -> Result<(), String> {
            match ty {
                ValueType::Tensor {
                    ty: TensorElementType::Float32,
                    shape,
                    ..
                } if shape.len() == 2 && shape[0] < 0 && shape[1] == width as i64 => Ok(()),
                other => Err(format!(
                    "tensor {what} must be float32 [N, {width}] with a dynamic batch axis \
                     (CONTRACT section 5), the file has {}",
                    describe(other)
                )),
            }
        };
        let inputs: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
        let Some(order) = input_order(&inputs, if spec.box_input { 3 } else { 2 }) else {
            let expected = if spec.box_input {
                "`values`, `mask` and `box`"
            } else {
                "`values` and `mask`"
            };
            let why = match (spec.box_input, inputs.contains(&"box")) {
                (false, true) => "the file has a `box` input but the manifest declares none; ",
                (true, false) => "the manifest declares a `box` input but the file has none; ",
                _ => "",
            };
            return Err(format!(
                "{why}inputs must be {expected} (CONTRACT section 5), the file has {inputs:?}"
            ));
        };
        for (o, &at) in session.inputs().iter().zip(&order) {
            let width = if at == 2 { BOX_WIDTH } else { d };
            check(o.name(), width, o.dtype())?;
        }
        let outputs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        let imputed_at = match (outputs.as_slice(), radius_width) {
            (["imputed"], 0) => 0,
            (["imputed", "radius"], w) if w > 0 => 0,
            (["radius", "imputed"], w) if w > 0 => 1,
            (other, 0) => {
                return Err(format!(
                    "outputs must be exactly `imputed` (CONTRACT section 5; the manifest declares \
                     no radius levels), the file has {other:?}"
                ));
            }
            (other, _) => {
                return Err(format!(
                    "outputs must be `imputed` and `radius` (CONTRACT section 5; the manifest \
                     declares radius levels), the file has {other:?}"
                ));
            }
        };
        check("imputed", d, session.outputs()[imputed_at].dtype())?;
        if radius_width > 0 {
            check(
                "radius",
                radius_width,
                session.outputs()[1 - imputed_at].dtype(),
            )?;
        }
        let one_row = bind_one_row
            .then(|| OneRow::new(&session, d, radius_width, spec.box_input))
            .transpose()
            .map_err(|e| format!("cannot bind a one-row run's tensors: {e}"))?;
        Ok(PartSession {
            session,
            d,
            radius_width,
            box_input: spec.box_input,
            input_order: order,
            imputed_at,
            one_row,
        })
    }

    /// Vector length d of this part.
    pub fn d(&self) -> usize {
        self.d
    }

    /// Whether the model has the `box` input ([`BOX_WIDTH`] values per row).
    pub fn box_input(&self) -> bool {
        self.box_input
    }

    /// Values of the `box` input per row: [`BOX_WIDTH`] with the input, else 0.
    pub fn box_width(&self) -> usize {
        if self.box_input { BOX_WIDTH } else { 0 }
    }

    /// Output values per row: `imputed` (d) then `radius` (0 without radii).
    pub fn out_width(&self) -> usize {
        self.d + self.radius_width
    }

    /// Runs `rows` rows (`values`, `mask`: `rows × d`, row-major; `boxes`: `rows ×`
    /// [`BOX_WIDTH`] for a model with the `box` input, empty otherwise) and appends the
    /// `rows × out_width` outputs to `out`, each row its `imputed` then its `radius` values.
    /// One row goes through the bound tensors where the session has them ([`OneRow`]).
    pub fn run(
        &mut self,
        values: &[f32],
        mask: &[f32],
        boxes: &[f32],
        rows: usize,
        out: &mut Vec<f32>,
    ) -> Result<(), String> {
        let n = rows * self.d;
        let (d, radius_width, imputed_at) = (self.d, self.radius_width, self.imputed_at);
        if values.len() != n || mask.len() != n {
            return Err(format!(
                "batch of {rows} rows needs {n} values, got {} values and {} mask entries",
                values.len(),
                mask.len()
            ));
        }
        if boxes.len() != rows * self.box_width() {
            return Err(format!(
                "batch of {rows} rows needs {} box values (the model {} a box input), got {}",
                rows * self.box_width(),
                if self.box_input { "has" } else { "has no" },
                boxes.len()
            ));
        }
        if rows == 1
            && let Some(one) = &mut self.one_row
        {
            for (tensor, data) in one.inputs.iter_mut().zip([values, mask, boxes]) {
                tensor.extract_tensor_mut().1.copy_from_slice(data);
            }
            let outputs = self
                .session
                .run_binding(&one.binding)
                .map_err(|e| e.to_string())?;
            for (name, width) in [("imputed", d), ("radius", radius_width)] {
                if width > 0 {
                    let (_, data) = outputs
                        .get(name)
                        .ok_or_else(|| format!("bound output `{name}` missing (this is a bug)"))?
                        .try_extract_tensor::<f32>()
                        .map_err(|e| e.to_string())?;
                    out.extend_from_slice(data);
                }
            }
            return Ok(());
        }
        let shape = [rows, self.d];
        let v = TensorRef::from_array_view((shape, values)).map_err(|e| e.to_string())?;
        let m = TensorRef::from_array_view((shape, mask)).map_err(|e| e.to_string())?;
        let b = if self.box_input {
            let shape = [rows, BOX_WIDTH];
            Some(TensorRef::from_array_view((shape, boxes)).map_err(|e| e.to_string())?)
        } else {
            None
        };
        // the tensors in the session's input order (CONTRACT section 5 names them)
        let mut by_name: [Option<SessionInputValue<'_>>; 3] =
            [Some(v.into()), Some(m.into()), b.map(Into::into)];
        let order = self.input_order;
        let mut take = |i: usize| {
            by_name[order[i]]
                .take()
                .ok_or_else(|| "an input missing or given twice (this is a bug)".to_string())
        };
        let outputs = if self.box_input {
            self.session.run([take(0)?, take(1)?, take(2)?])
        } else {
            self.session.run([take(0)?, take(1)?])
        }
        .map_err(|e| e.to_string())?;
        let extract = |at: usize, width: usize| -> Result<&[f32], String> {
            let (shape, data) = outputs[at]
                .try_extract_tensor::<f32>()
                .map_err(|e| e.to_string())?;
            if shape.len() != 2 || data.len() != rows * width {
                return Err(format!(
                    "model returned shape {:?} for a batch of {rows} × {width}",
                    &shape[..]
                ));
            }
            Ok(data)
        };
        let imputed = extract(imputed_at, d)?;
        if radius_width == 0 {
            out.extend_from_slice(imputed);
            return Ok(());
        }
        let radius = extract(1 - imputed_at, radius_width)?;
        out.reserve(rows * (d + radius_width));
        for (i, r) in imputed
            .chunks_exact(d)
            .zip(radius.chunks_exact(radius_width))
        {
            out.extend_from_slice(i);
            out.extend_from_slice(r);
        }
        Ok(())
    }
}

impl PartSession {
    /// `rows` made-up input rows (values, mask, box rows) for runs whose answer nobody reads:
    /// the warm-up, and the batcher's keep-warm runs.
    pub fn synthetic_rows(&self, rows: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let n = rows * self.d();
        let values = vec![0.5f32; n];
        // Alternate observed / missing entries, as real inputs do.
        let mask: Vec<f32> = (0..n).map(|i| (i % 3 == 0) as u8 as f32).collect();
        // Every other row with a box around the observed ones, the rest without.
        let with_box = [0.25f32, 0.2, 0.75, 0.8, 1.0];
        let boxes: Vec<f32> = (0..rows * self.box_width())
            .map(|i| match (i / BOX_WIDTH) % 2 {
                0 => with_box[i % BOX_WIDTH],
                _ => 0.0,
            })
            .collect();
        (values, mask, boxes)
    }

    /// Runs `rows` rows in session runs of at most `max_batch` rows, appending the outputs to
    /// `out`; `ran` is told the rows of each run. `boxes` as in [`PartSession::run`].
    #[allow(clippy::too_many_arguments)]
    pub fn run_chunked(
        &mut self,
        values: &[f32],
        mask: &[f32],
        boxes: &[f32],
        rows: usize,
        max_batch: usize,
        out: &mut Vec<f32>,
        mut ran: impl FnMut(usize),
    ) -> Result<(), String> {
        let (d, bw) = (self.d, self.box_width());
        let max_batch = max_batch.max(1);
        if boxes.len() != rows * bw {
            return Err(format!(
                "batch of {rows} rows needs {} box values, got {}",
                rows * bw,
                boxes.len()
            ));
        }
        let mut start = 0;
        while start < rows {
            let n = max_batch.min(rows - start);
            let range = start * d..(start + n) * d;
            let (Some(v), Some(m)) = (values.get(range.clone()), mask.get(range)) else {
                return Err(format!(
                    "batch of {rows} rows needs {} values, got {} values and {} mask entries",
                    rows * d,
                    values.len(),
                    mask.len()
                ));
            };
            let b = &boxes[start * bw..(start + n) * bw];
            self.run(v, m, b, n, out)?;
            ran(n);
            start += n;
        }
        Ok(())
    }
}

/// One inference thread's sessions, one per part in manifest order.
pub struct Sessions {
    /// Per part, manifest order.
    pub parts: Vec<PartSession>,
}

impl Sessions {
    /// Runs every part at batch 1 and at `max_batch` (allocates ORT's buffers up front) and
    /// checks that the outputs are finite. A part with the `box` input gets rows with and
    /// without a box.
    pub fn warm_up(&mut self, max_batch: usize) -> Result<(), String> {
        for part in &mut self.parts {
            for rows in [1, max_batch.max(1)] {
                let (values, mask, boxes) = part.synthetic_rows(rows);
                let mut out = Vec::with_capacity(rows * part.out_width());
                part.run(&values, &mask, &boxes, rows, &mut out)?;
                if let Some(bad) = out.iter().find(|v| !v.is_finite()) {
                    return Err(format!("warm-up produced a non-finite output {bad}"));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inputs_are_found_by_name() {
        assert_eq!(input_order(&["values", "mask"], 2), Some([0, 1, 2]));
        assert_eq!(input_order(&["mask", "values"], 2), Some([1, 0, 2]));
        assert_eq!(input_order(&["box", "values", "mask"], 3), Some([2, 0, 1]));
        assert_eq!(input_order(&["values", "mask", "box"], 2), None);
        assert_eq!(input_order(&["values", "mask"], 3), None);
        assert_eq!(input_order(&["values", "values"], 2), None);
        assert_eq!(input_order(&["values", "box"], 2), None);
        assert_eq!(input_order(&["values", "mask", "mask"], 3), None);
    }

    #[test]
    fn library_names() {
        assert!(is_ort_library_name("libonnxruntime.so"));
        assert!(is_ort_library_name("libonnxruntime.so.1.31.1"));
        assert!(!is_ort_library_name("libonnxruntime_providers_cuda.so"));
        assert!(!is_ort_library_name("libonnxruntime.so.bak"));
    }

    #[test]
    fn libraries_are_ordered_by_numeric_version() {
        let dir = std::env::temp_dir().join(format!("sdr-gain-ortlibs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for n in [
            "libonnxruntime.so.1.9.0",
            "libonnxruntime.so.1.31.1",
            "libonnxruntime.so",
        ] {
            std::fs::write(dir.join(n), b"").unwrap();
        }
        let names: Vec<String> = ort_libraries_in(&dir)
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(
            names,
            [
                "libonnxruntime.so.1.31.1",
                "libonnxruntime.so.1.9.0",
                "libonnxruntime.so"
            ]
        );
    }

    #[test]
    fn explicit_missing_library_is_a_clear_error() {
        let err = locate_ort_library(Some(Path::new("/nonexistent/libonnxruntime.so")))
            .unwrap_err()
            .to_string();
        assert!(err.contains("scripts/setup"), "{err}");
        assert!(err.contains("pip install onnxruntime==1.31.1"), "{err}");
        assert!(err.contains("/nonexistent/libonnxruntime.so"), "{err}");
    }
}
