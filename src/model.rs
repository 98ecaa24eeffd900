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

/// One part's session (CONTRACT section 5: one `features` input, one `estimate` output).
pub struct PartSession {
    /// The ONNX Runtime session.
    session: Session,
    /// Vector length d.
    d: usize,
    /// Values per row of `features`.
    in_width: usize,
    /// Values per row of `estimate`: d, then the radius columns.
    out_width: usize,
    /// The one-row run's tensors, bound to the session once (CPU sessions only).
    one_row: Option<OneRow>,
}

/// A one-row run's input and output, bound to the session once (ONNX Runtime's I/O
/// binding), so that a single pose's run neither wraps its buffer nor allocates its output:
/// 2–7 µs of a one-pose run of the default model on the AMD EPYC VM (docs/BENCHMARKS.md,
/// "Inside one session run"). Only on the CPU provider: a CUDA session would copy host tensors
/// on its own terms, untested here.
struct OneRow {
    /// The session's binding of `features` and of the [1, out_width] `estimate`.
    binding: IoBinding,
    /// The bound `features` tensor, [1, in_width], rewritten before every run.
    features: Tensor<f32>,
}

impl OneRow {
    fn new(session: &Session, in_width: usize, out_width: usize) -> ort::Result<OneRow> {
        let features = Tensor::from_array(([1usize, in_width], vec![0f32; in_width]))?;
        let mut binding = session.create_binding()?;
        binding.bind_input(INPUT, &features)?;
        let estimate = Tensor::<f32>::new(&Allocator::default(), [1usize, out_width])?;
        binding.bind_output(OUTPUT, estimate)?;
        Ok(OneRow { binding, features })
    }
}

/// The model's input and output (CONTRACT section 5).
const INPUT: &str = "features";
const OUTPUT: &str = "estimate";

impl PartSession {
    /// Checks the session's tensors against the contract: exactly one input `features` and one
    /// output `estimate`, float32 [N, width] with dynamic N, of the manifest part's widths.
    /// With `bind_one_row`, one-row runs go through tensors bound once ([`OneRow`]).
    fn new(session: Session, spec: &PartSpec, bind_one_row: bool) -> Result<PartSession, String> {
        let (in_width, out_width) = (spec.in_width(), spec.out_width());
        let check = |what: &str, io: &[ort::value::Outlet], name: &str, width: usize| {
            let found: Vec<&str> = io.iter().map(|o| o.name()).collect();
            if found != [name] {
                return Err(format!(
                    "{what} must be exactly `{name}` (CONTRACT section 5), the file has {found:?}"
                ));
            }
            match io[0].dtype() {
                ValueType::Tensor {
                    ty: TensorElementType::Float32,
                    shape,
                    ..
                } if shape.len() == 2 && shape[0] < 0 && shape[1] == width as i64 => Ok(()),
                other => Err(format!(
                    "tensor {name} must be float32 [N, {width}] with a dynamic batch axis, as the \
                     manifest declares it (CONTRACT section 5), the file has {other:?}"
                )),
            }
        };
        check("inputs", session.inputs(), INPUT, in_width)?;
        check("outputs", session.outputs(), OUTPUT, out_width)?;
        let one_row = bind_one_row
            .then(|| OneRow::new(&session, in_width, out_width))
            .transpose()
            .map_err(|e| format!("cannot bind a one-row run's tensors: {e}"))?;
        Ok(PartSession {
            session,
            d: spec.d(),
            in_width,
            out_width,
            one_row,
        })
    }

    /// Vector length d of this part.
    pub fn d(&self) -> usize {
        self.d
    }

    /// Values per row of the `features` input.
    pub fn in_width(&self) -> usize {
        self.in_width
    }

    /// Output values per row: the point estimate (d) then the log radii (none without radii).
    pub fn out_width(&self) -> usize {
        self.out_width
    }

    /// Runs `rows` rows of `features` (`rows × in_width`, row-major) and appends the `rows ×
    /// out_width` values of `estimate` to `out`, each row its point estimate then its log radii
    /// (CONTRACT section 5; [`crate::transforms::inverse_into`] takes the exp of those it uses).
    /// One row goes through the bound tensors where the session has them ([`OneRow`]).
    pub fn run(&mut self, features: &[f32], rows: usize, out: &mut Vec<f32>) -> Result<(), String> {
        let out_width = self.out_width;
        if features.len() != rows * self.in_width {
            return Err(format!(
                "batch of {rows} rows needs {} feature values, got {}",
                rows * self.in_width,
                features.len()
            ));
        }
        if rows == 1
            && let Some(one) = &mut self.one_row
        {
            one.features
                .extract_tensor_mut()
                .1
                .copy_from_slice(features);
            let outputs = self
                .session
                .run_binding(&one.binding)
                .map_err(|e| e.to_string())?;
            let (_, data) = outputs
                .get(OUTPUT)
                .ok_or_else(|| format!("bound output `{OUTPUT}` missing (this is a bug)"))?
                .try_extract_tensor::<f32>()
                .map_err(|e| e.to_string())?;
            out.extend_from_slice(data);
        } else {
            let input = TensorRef::from_array_view(([rows, self.in_width], features))
                .map_err(|e| e.to_string())?;
            let outputs = self
                .session
                .run([SessionInputValue::from(input)])
                .map_err(|e| e.to_string())?;
            let (shape, data) = outputs[0]
                .try_extract_tensor::<f32>()
                .map_err(|e| e.to_string())?;
            if shape.len() != 2 || data.len() != rows * out_width {
                return Err(format!(
                    "model returned shape {:?} for a batch of {rows} × {out_width}",
                    &shape[..]
                ));
            }
            out.extend_from_slice(data);
        }
        Ok(())
    }
}

impl PartSession {
    /// `rows` made-up `features` rows for runs whose answer nobody reads: the warm-up, and the
    /// batcher's keep-warm runs. Alternate observed and missing entries, as real inputs do;
    /// with the box input, every other row with a box around the observed ones.
    pub fn synthetic_rows(&self, rows: usize) -> Vec<f32> {
        let d = self.d;
        let with_box = [0.25f32, 0.2, 0.75, 0.8, 1.0];
        let mut features = Vec::with_capacity(rows * self.in_width);
        for row in 0..rows {
            let mask = (0..d).map(|i| (i % 3 == 0) as u8 as f32);
            features.extend(mask.clone().map(|m| 0.5 * m));
            features.extend(mask);
            if self.in_width > 2 * d {
                let b = if row % 2 == 0 {
                    with_box
                } else {
                    [0.0; BOX_WIDTH]
                };
                features.extend_from_slice(&b);
            }
        }
        features
    }

    /// Runs `rows` rows in session runs of at most `max_batch` rows, appending the outputs to
    /// `out`; `ran` is told the rows of each run.
    pub fn run_chunked(
        &mut self,
        features: &[f32],
        rows: usize,
        max_batch: usize,
        out: &mut Vec<f32>,
        mut ran: impl FnMut(usize),
    ) -> Result<(), String> {
        let w = self.in_width;
        if features.len() != rows * w {
            return Err(format!(
                "batch of {rows} rows needs {} feature values, got {}",
                rows * w,
                features.len()
            ));
        }
        for chunk in features.chunks(max_batch.max(1) * w) {
            let n = chunk.len() / w;
            self.run(chunk, n, out)?;
            ran(n);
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
    /// checks that the outputs are finite, the radii too (the exp of the log radii, as
    /// [`crate::transforms::inverse_into`] takes it). A part that reads the box gets rows with
    /// and without one.
    pub fn warm_up(&mut self, max_batch: usize) -> Result<(), String> {
        for part in &mut self.parts {
            let (d, w) = (part.d(), part.out_width());
            for rows in [1, max_batch.max(1)] {
                let features = part.synthetic_rows(rows);
                let mut out = Vec::with_capacity(rows * w);
                part.run(&features, rows, &mut out)?;
                let usable = |(e, v): (usize, &f32)| {
                    v.is_finite() && (e % w < d || f64::from(*v).exp().is_finite())
                };
                if let Some((e, bad)) = out.iter().enumerate().find(|&x| !usable(x)) {
                    let what = if e % w < d { "output" } else { "log radius" };
                    return Err(format!("warm-up produced a non-finite {what} {bad}"));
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
