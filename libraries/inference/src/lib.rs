//! fastrlap-inference: the encoder and the actor through ONNX Runtime.
//!
//! The runtime library is loaded at start from a configured path (`ort` with
//! `load-dynamic`), so one build runs on a workstation with the PyPI build and on a Jetson
//! with NVIDIA's; a missing or wrong library is an error at start. Models are checked
//! against the contract (names, shapes, element types, kind) before they are used, and each
//! runner keeps its tensors across calls so that steady-state inference reuses its memory.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use fastrlap_core::config::{Config, ExecutionProvider, OnnxRuntimeConfig};
use fastrlap_onnx::nets::{self, ACTIONS, ENCODER_CHANNELS, FEATURES, IMAGE_SIZE, PROPRIO, names};
use ort::environment::Environment;
use ort::ep::{ExecutionProvider as _, ExecutionProviderDispatch};
use ort::session::{Session, builder::GraphOptimizationLevel};
use ort::value::{Tensor, TensorElementType, ValueType};

// The bus's messages (core) and the networks' tensors (onnx) are sized in two crates that
// do not know each other; here, where the one feeds the other, a mismatch fails the build.
const _: () = {
    use fastrlap_core::messages::{ACTION_DIM, FEATURE_DIM, FRAME_SIZE, PROPRIO_DIM};
    assert!(
        FEATURES == FEATURE_DIM,
        "the encoder's output is not a step's features"
    );
    assert!(
        PROPRIO == PROPRIO_DIM,
        "the actor's input is not a step's proprioception"
    );
    assert!(
        ACTIONS == ACTION_DIM,
        "the actor's output is not a command's action"
    );
    assert!(
        IMAGE_SIZE == FRAME_SIZE,
        "the encoder's input is not a camera frame"
    );
};

/// The ONNX Runtime release the project is built and tested against.
pub const ORT_VERSION: &str = "1.31.1";
/// Environment variable naming the runtime library (also read by `ort`).
pub const ORT_ENV: &str = "ORT_DYLIB_PATH";

/// Why inference could not be set up or run.
#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    #[error(
        "ONNX Runtime library not found (looked for {tried}); run scripts/setup.sh, or set \
         [onnxruntime] library in the config or {ORT_ENV}"
    )]
    LibraryNotFound { tried: String },
    #[error("cannot load ONNX Runtime from {path}: {detail}")]
    LibraryLoad { path: PathBuf, detail: String },
    #[error(
        "ONNX Runtime was already loaded from {loaded} in this process; cannot switch to {wanted}"
    )]
    LibraryConflict { loaded: PathBuf, wanted: PathBuf },
    #[error(
        "execution provider {provider} was requested ([onnxruntime] execution_providers) but \
         cannot be used with {library}: {detail}"
    )]
    ProviderUnavailable {
        provider: &'static str,
        library: PathBuf,
        detail: String,
    },
    #[error("model {path}: {detail}")]
    Model { path: PathBuf, detail: String },
    #[error("running {what}: {detail}")]
    Run { what: &'static str, detail: String },
}

fn model_error(path: &Path, detail: impl std::fmt::Display) -> InferenceError {
    InferenceError::Model {
        path: path.to_path_buf(),
        detail: detail.to_string(),
    }
}

/// The library path the config, the environment, the checkout or the install points at.
pub fn library_path(ort: &OnnxRuntimeConfig, config: &Config) -> Result<PathBuf, InferenceError> {
    let mut tried = Vec::new();
    let candidates = [
        ort.library
            .as_ref()
            .map(|p| (config.resolve(p), "[onnxruntime] library")),
        std::env::var_os(ORT_ENV).map(|p| (PathBuf::from(p), ORT_ENV)),
        Some((
            PathBuf::from(format!(".ort/libonnxruntime.so.{ORT_VERSION}")),
            "the project's .ort folder",
        )),
        // An install with the library beside it: PREFIX/bin/<service>, PREFIX/lib/<library>.
        std::env::current_exe()
            .ok()
            .and_then(|exe| Some(exe.parent()?.parent()?.join("lib")))
            .map(|lib| {
                (
                    lib.join(format!("libonnxruntime.so.{ORT_VERSION}")),
                    "the install's lib folder",
                )
            }),
    ];
    for (path, source) in candidates.into_iter().flatten() {
        if path.is_file() {
            return Ok(path);
        }
        tried.push(format!("{} ({source})", path.display()));
    }
    Err(InferenceError::LibraryNotFound {
        tried: tried.join(", "),
    })
}

static LOADED: OnceLock<(PathBuf, Environment)> = OnceLock::new();

fn provider_name(p: ExecutionProvider) -> &'static str {
    match p {
        ExecutionProvider::Cpu => "cpu",
        ExecutionProvider::Cuda => "cuda",
        ExecutionProvider::Tensorrt => "tensorrt",
    }
}

/// The provider to register before the CPU's, set to fail the session rather than fall back;
/// `None` for the CPU, which ONNX Runtime always has. Refused when the loaded library lacks
/// it, so that a CPU-only build is named at start, not found out by a slow car.
fn provider(
    p: ExecutionProvider,
    settings: &OnnxRuntimeConfig,
    config: &Config,
    library: &Path,
) -> Result<Option<ExecutionProviderDispatch>, InferenceError> {
    let available = match p {
        ExecutionProvider::Cpu => return Ok(None),
        ExecutionProvider::Cuda => ort::ep::CUDA::is_available(),
        ExecutionProvider::Tensorrt => ort::ep::TensorRT::is_available(),
    };
    let unavailable = |detail: String| InferenceError::ProviderUnavailable {
        provider: provider_name(p),
        library: library.to_path_buf(),
        detail,
    };
    match available {
        Ok(true) => {}
        Ok(false) => return Err(unavailable("this build of ONNX Runtime lacks it".into())),
        Err(e) => return Err(unavailable(e.to_string())),
    }
    let dispatch = match p {
        ExecutionProvider::Cpu => return Ok(None),
        ExecutionProvider::Cuda => ort::ep::CUDA::default().build(),
        ExecutionProvider::Tensorrt => {
            let trt = &settings.tensorrt;
            let mut ep = ort::ep::TensorRT::default().with_fp16(trt.fp16);
            if let Some(dir) = &trt.engine_cache {
                ep = ep
                    .with_engine_cache(true)
                    .with_engine_cache_path(config.resolve(dir).display());
            }
            ep.build()
        }
    };
    Ok(Some(dispatch.error_on_failure()))
}

/// ONNX Runtime, loaded once per process, with the configured execution providers.
#[derive(Clone)]
pub struct Runtime {
    env: &'static Environment,
    providers: Vec<ExecutionProviderDispatch>,
    intra_threads: usize,
}

impl std::fmt::Debug for Runtime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let providers: Vec<&str> = self.providers.iter().map(|p| p.name()).collect();
        f.debug_struct("Runtime")
            .field("providers", &providers)
            .field("intra_threads", &self.intra_threads)
            .finish()
    }
}

impl Runtime {
    /// Loads the runtime library named by the configuration (first call) and checks that it
    /// offers each requested execution provider.
    pub fn init(config: &Config) -> Result<Runtime, InferenceError> {
        let settings = &config.onnxruntime;
        let path = library_path(settings, config)?;
        let (loaded, env) = match LOADED.get() {
            Some(l) => l,
            None => {
                let builder = ort::init_from(&path).map_err(|e| InferenceError::LibraryLoad {
                    path: path.clone(),
                    detail: e.to_string(),
                })?;
                let env = builder.with_name("fastrlap").build().map_err(|e| {
                    InferenceError::LibraryLoad {
                        path: path.clone(),
                        detail: e.to_string(),
                    }
                })?;
                tracing::info!(library = %path.display(), "ONNX Runtime loaded");
                LOADED.get_or_init(|| (path.clone(), env))
            }
        };
        if loaded.canonicalize().ok() != path.canonicalize().ok() {
            return Err(InferenceError::LibraryConflict {
                loaded: loaded.clone(),
                wanted: path,
            });
        }
        let providers = settings
            .execution_providers
            .iter()
            .filter_map(|&p| provider(p, settings, config, &path).transpose())
            .collect::<Result<Vec<_>, _>>()?;
        tracing::info!(providers = ?settings.execution_providers, "execution providers");
        Ok(Runtime {
            env,
            providers,
            intra_threads: settings.intra_threads,
        })
    }

    fn session(&self, path: &Path, bytes: &[u8]) -> Result<Session, InferenceError> {
        let fail = |e: ort::Error| model_error(path, e);
        let dispatch = self.providers.clone();
        // `All`, not `Level3`: ort maps Level3 to ORT_ENABLE_LAYOUT, which ONNX Runtime
        // 1.20 refuses ("graph_optimization_level is not valid").
        Session::builder(self.env)
            .map_err(fail)?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(|e| fail(e.into()))?
            .with_intra_threads(self.intra_threads)
            .map_err(|e| fail(e.into()))?
            .with_execution_providers(dispatch)
            .map_err(|e| fail(e.into()))?
            .commit_from_memory(bytes)
            .map_err(fail)
    }

    /// Loads and checks an encoder model.
    pub fn encoder(&self, path: &Path) -> Result<Encoder, InferenceError> {
        let (bytes, info) = read_model(path)?;
        let session = self.session(path, &bytes)?;
        let side = IMAGE_SIZE as i64;
        check_io(
            path,
            &session,
            &[(names::FRAMES, &[-1, ENCODER_CHANNELS as i64, side, side])],
            &[(names::FEATURES, &[-1, FEATURES as i64])],
        )?;
        let info = info.with_session(path, &session, "encoder")?;
        let frames = Tensor::<f32>::from_array((
            [1usize, ENCODER_CHANNELS, IMAGE_SIZE, IMAGE_SIZE],
            vec![0.0f32; ENCODER_CHANNELS * IMAGE_SIZE * IMAGE_SIZE],
        ))
        .map_err(|e| model_error(path, e))?;
        let mut encoder = Encoder {
            session,
            frames,
            features: vec![0.0; FEATURES],
            info,
        };
        encoder.run()?;
        Ok(encoder)
    }

    /// Loads and checks an actor model.
    pub fn actor(&self, path: &Path) -> Result<Actor, InferenceError> {
        let (bytes, info) = read_model(path)?;
        let session = self.session(path, &bytes)?;
        check_io(
            path,
            &session,
            &[
                (names::FEATURES, &[-1, FEATURES as i64]),
                (names::PROPRIO, &[-1, PROPRIO as i64]),
            ],
            &[
                (names::MEAN, &[-1, ACTIONS as i64]),
                (names::LOG_STD, &[-1, ACTIONS as i64]),
            ],
        )?;
        let info = info.with_session(path, &session, "actor")?;
        let fail = |e: ort::Error| model_error(path, e);
        let mut actor = Actor {
            session,
            features: Tensor::<f32>::from_array(([1usize, FEATURES], vec![0.0f32; FEATURES]))
                .map_err(fail)?,
            proprio: Tensor::<f32>::from_array(([1usize, PROPRIO], vec![0.0f32; PROPRIO]))
                .map_err(fail)?,
            info,
        };
        actor.run(&[0.0; FEATURES], &[0.0; PROPRIO])?;
        Ok(actor)
    }
}

/// What a loaded model is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelInfo {
    pub path: PathBuf,
    pub version: u64,
    /// SHA-256 of the file, hex.
    pub sha256: String,
    pub description: String,
}

impl ModelInfo {
    fn with_session(
        mut self,
        path: &Path,
        session: &Session,
        kind: &str,
    ) -> Result<ModelInfo, InferenceError> {
        let meta = session.metadata().map_err(|e| model_error(path, e))?;
        let found = meta.custom(nets::meta::KIND);
        if found.as_deref() != Some(kind) {
            return Err(model_error(
                path,
                format!(
                    "is not a fastrlap {kind}: its {} is {}",
                    nets::meta::KIND,
                    found.map_or("missing".to_string(), |k| format!("{k:?}"))
                ),
            ));
        }
        let version = meta.custom(nets::meta::VERSION);
        self.version = version
            .as_deref()
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| model_error(path, format!("has no numeric {}", nets::meta::VERSION)))?;
        self.description = meta.description().unwrap_or_default();
        Ok(self)
    }
}

fn read_model(path: &Path) -> Result<(Vec<u8>, ModelInfo), InferenceError> {
    let bytes = std::fs::read(path).map_err(|e| model_error(path, format!("cannot read: {e}")))?;
    let info = ModelInfo {
        path: path.to_path_buf(),
        version: 0,
        sha256: fastrlap_onnx::sha256_hex(&bytes),
        description: String::new(),
    };
    Ok((bytes, info))
}

fn describe(t: &ValueType) -> String {
    match (t.tensor_type(), t.tensor_shape()) {
        (Some(ty), Some(shape)) => format!("{ty:?} {:?}", shape.iter().collect::<Vec<_>>()),
        _ => format!("{t:?}"),
    }
}

/// Checks inputs and outputs by name, element type (f32) and shape (-1 for the batch).
fn check_io(
    path: &Path,
    session: &Session,
    inputs: &[(&str, &[i64])],
    outputs: &[(&str, &[i64])],
) -> Result<(), InferenceError> {
    let list = |outlets: &[ort::value::Outlet]| {
        outlets
            .iter()
            .map(|o| format!("{} {}", o.name(), describe(o.dtype())))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let check = |kind: &str, actual: &[ort::value::Outlet], wanted: &[(&str, &[i64])]| {
        let expected = wanted
            .iter()
            .map(|(n, s)| format!("{n} Float32 {s:?}"))
            .collect::<Vec<_>>()
            .join(", ");
        let ok = actual.len() == wanted.len()
            && wanted.iter().all(|(name, shape)| {
                actual.iter().any(|o| {
                    o.name() == *name
                        && o.dtype().tensor_type() == Some(TensorElementType::Float32)
                        && o.dtype().tensor_shape().is_some_and(|s| {
                            s.len() == shape.len()
                                && s.iter().zip(shape.iter()).all(|(a, b)| {
                                    a == b || (*b == -1 && *a <= 0) || (*b == -1 && *a == 1)
                                })
                        })
                })
            });
        if ok {
            Ok(())
        } else {
            Err(model_error(
                path,
                format!("{kind} are [{}], expected [{expected}]", list(actual)),
            ))
        }
    };
    check("inputs", session.inputs(), inputs)?;
    check("outputs", session.outputs(), outputs)
}

fn run_error(what: &'static str) -> impl Fn(ort::Error) -> InferenceError {
    move |e| InferenceError::Run {
        what,
        detail: e.to_string(),
    }
}

/// The encoder with its input and output kept between frames.
pub struct Encoder {
    session: Session,
    frames: Tensor<f32>,
    features: Vec<f32>,
    pub info: ModelInfo,
}

impl Encoder {
    /// The input to fill: CHW [9, 128, 128], oldest frame first, values in [0, 1].
    pub fn input_mut(&mut self) -> &mut [f32] {
        self.frames.extract_tensor_mut().1
    }

    /// Runs on the current input; returns the 1568 features.
    pub fn run(&mut self) -> Result<&[f32], InferenceError> {
        let fail = run_error("the encoder");
        let outputs = self
            .session
            .run(ort::inputs![names::FRAMES => &self.frames])
            .map_err(&fail)?;
        let (_, values) = outputs[names::FEATURES]
            .try_extract_tensor::<f32>()
            .map_err(&fail)?;
        if values.len() != FEATURES {
            return Err(InferenceError::Run {
                what: "the encoder",
                detail: format!("{} features, expected {FEATURES}", values.len()),
            });
        }
        self.features.copy_from_slice(values);
        Ok(&self.features)
    }
}

/// The actor with its inputs kept between ticks.
pub struct Actor {
    session: Session,
    features: Tensor<f32>,
    proprio: Tensor<f32>,
    pub info: ModelInfo,
}

/// The actor's output for one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionDistribution {
    pub mean: [f32; ACTIONS],
    pub log_std: [f32; ACTIONS],
}

impl Actor {
    pub fn run(
        &mut self,
        features: &[f32],
        proprio: &[f32],
    ) -> Result<ActionDistribution, InferenceError> {
        let fail = run_error("the actor");
        self.features
            .extract_tensor_mut()
            .1
            .copy_from_slice(features);
        self.proprio.extract_tensor_mut().1.copy_from_slice(proprio);
        let outputs = self
            .session
            .run(ort::inputs![
                names::FEATURES => &self.features,
                names::PROPRIO => &self.proprio
            ])
            .map_err(&fail)?;
        let mut out = ActionDistribution {
            mean: [0.0; ACTIONS],
            log_std: [0.0; ACTIONS],
        };
        for (name, dest) in [
            (names::MEAN, &mut out.mean),
            (names::LOG_STD, &mut out.log_std),
        ] {
            let (_, v) = outputs[name].try_extract_tensor::<f32>().map_err(&fail)?;
            if v.len() != ACTIONS || v.iter().any(|x| !x.is_finite()) {
                return Err(InferenceError::Run {
                    what: "the actor",
                    detail: format!("{name} is {v:?}"),
                });
            }
            dest.copy_from_slice(v);
        }
        Ok(out)
    }
}
