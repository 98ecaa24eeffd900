//! Hot model reload: on SIGHUP (the `--model-dir` again) or `POST /v1/admin/reload` (a model
//! directory, authenticated), a model is loaded and validated (manifest, digests, tensors),
//! started and warmed up, checked on probe poses, then swapped in at once ([`Core::reload`]).
//! Work admitted before the swap finishes on the old model; a model that fails any step is
//! refused with the reason and the old one keeps serving. One reload at a time.

use std::{path::PathBuf, sync::Arc};

use crate::{
    core::{Core, ModelInfo},
    error::StartupError,
    model::{Model, ModelOptions},
};

/// Reloads models into a core.
#[derive(Clone)]
pub struct Reloader {
    /// The core whose model is replaced.
    core: Core,
    /// How models are loaded; its `dir` is what SIGHUP reloads.
    options: ModelOptions,
    /// Held while a reload runs.
    busy: Arc<tokio::sync::Mutex<()>>,
}

impl Reloader {
    /// A reloader of `core`'s model with `options`.
    pub fn new(core: Core, options: ModelOptions) -> Reloader {
        Reloader {
            core,
            options,
            busy: Arc::new(tokio::sync::Mutex::new(())),
        }
    }

    /// Loads the model of `dir` (default: the configured one) and swaps it in; the new
    /// model's information, or why it was refused.
    pub async fn reload(&self, dir: Option<PathBuf>) -> Result<ModelInfo, StartupError> {
        let _one_at_a_time = self.busy.lock().await;
        let mut options = self.options.clone();
        if let Some(dir) = dir {
            options.dir = dir;
        }
        let core = self.core.clone();
        let dir = options.dir.clone();
        // loading and warming up take seconds: off the async executor
        let result = tokio::task::spawn_blocking(move || {
            let model = Model::load(&options)?;
            core.reload(model)
        })
        .await
        .unwrap_or_else(|e| Err(StartupError::Config(format!("the reload task failed: {e}"))));
        self.core.metrics().reload(result.is_ok());
        match &result {
            Ok(info) => {
                tracing::info!(model = %info.id, dir = %dir.display(), "serving the reloaded model")
            }
            Err(e) => {
                tracing::warn!(dir = %dir.display(), error = %e, "model reload refused; the previous model keeps serving")
            }
        }
        result
    }

    /// Reloads on every SIGHUP until the process ends (installs the handler now).
    pub fn reload_on_sighup(&self) {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            let Ok(mut hup) = signal(SignalKind::hangup()) else {
                tracing::warn!(
                    "cannot install the SIGHUP handler; reload with POST /v1/admin/reload"
                );
                return;
            };
            let reloader = self.clone();
            tokio::spawn(async move {
                while hup.recv().await.is_some() {
                    tracing::info!("SIGHUP: reloading the model");
                    let _ = reloader.reload(None).await;
                }
            });
        }
    }
}
