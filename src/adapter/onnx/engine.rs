//! The two runtimes an ONNX submission can be scored with, behind one small trait: tract (pure
//! Rust, the default, built in with the `tract` cargo feature, which is on by default) and ONNX
//! Runtime (the fast path, loaded at run time from the `libonnxruntime.so` that
//! `scripts/fetch_data.sh` takes out of the PyPI wheel, after its sha256 is checked again here).

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use super::contract::Contract;
use crate::dataset::manifest::sha256_file;

/// The tract-onnx release this binary is built with (Cargo.lock pins it; a test checks).
pub const TRACT_VERSION: &str = "0.23.10";
/// The ONNX Runtime release the fast path is verified against.
pub const ORT_VERSION: &str = "1.32.0";
/// sha256 of `libonnxruntime.so.1.32.0` in `onnxruntime-1.32.0-cp311-cp311-manylinux_2_28_x86_64.whl`.
pub const ORT_LIBRARY_SHA256: &str = "6c1585d1bbf45b0712ea4a21b705c5fcb4ba04ff2e30f1fbf81a49faf658638f";

/// A runtime's failure, as one line.
#[derive(Debug, Clone, thiserror::Error)]
pub enum EngineError {
    #[error("{path}: {runtime} cannot load the model: {reason}")]
    Load { path: PathBuf, runtime: &'static str, reason: String },
    #[error("ONNX Runtime library {path}: {reason}")]
    Library { path: PathBuf, reason: String },
    #[error("{runtime} run failed: {reason}")]
    Run { runtime: &'static str, reason: String },
    #[error("{path}: tract is not in this build of uavnav (built without the `tract` feature, as scripts/demo.sh builds it): pass --runtime ort, or build with the default features (`cargo build --release`)")]
    NotBuilt { path: PathBuf },
}

/// Whether this build has the tract runtime (the `tract` cargo feature).
pub const TRACT_BUILT: bool = cfg!(feature = "tract");

/// tract's engines for a checked model, on `threads` threads.
///
/// # Errors
/// A model tract cannot load, or a build without tract.
pub fn tract_factory(contract: &Contract, bytes: &[u8], threads: usize) -> Result<Box<dyn EngineFactory>, EngineError> {
    #[cfg(feature = "tract")]
    return Ok(Box::new(super::tract::TractFactory::new(contract, bytes, threads)?));
    #[cfg(not(feature = "tract"))]
    {
        let _ = (bytes, threads);
        Err(EngineError::NotBuilt { path: contract.path.clone() })
    }
}

/// Which runtime scores a submission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RuntimeKind {
    Tract,
    Ort,
}

impl RuntimeKind {
    /// # Errors
    /// A name other than `tract` or `ort`.
    pub fn parse(text: &str) -> Result<RuntimeKind, String> {
        match text {
            "tract" => Ok(RuntimeKind::Tract),
            "ort" => Ok(RuntimeKind::Ort),
            other => Err(format!("unknown runtime {other:?}: expected tract or ort")),
        }
    }

    /// The runtime and its version, as results record it.
    pub fn describe(self) -> String {
        match self {
            RuntimeKind::Tract => format!("tract-onnx {TRACT_VERSION}"),
            RuntimeKind::Ort => format!("onnxruntime {ORT_VERSION}"),
        }
    }
}

/// One input tensor, in the model's layout.
pub struct InputTensor<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub data: &'a [f32],
}

/// A loaded model, run by one policy at a time.
pub trait Engine: Send {
    /// Runs the model and returns the named output, flattened.
    ///
    /// # Errors
    /// The runtime failed.
    fn run(&mut self, inputs: &[InputTensor], output: &str) -> Result<Vec<f32>, EngineError>;
}

/// Loads a model once and makes an [`Engine`] per policy.
pub trait EngineFactory: Send + Sync {
    /// # Errors
    /// The runtime cannot make a session.
    fn create(&self) -> Result<Box<dyn Engine>, EngineError>;
}

/// The ONNX Runtime library, loaded once per process after its checksum is verified.
static ORT_ENVIRONMENT: OnceLock<Result<ort::environment::Environment, EngineError>> = OnceLock::new();

/// Finds the ONNX Runtime library: `explicit`, else `UAVNAV_ORT_LIBRARY`, else
/// [`crate::datadir::ORT_LIBRARY`] in the data folders.
pub fn locate_ort_library(explicit: Option<&Path>) -> PathBuf {
    if let Some(path) = explicit {
        return path.to_path_buf();
    }
    if let Some(path) = std::env::var_os("UAVNAV_ORT_LIBRARY").filter(|p| !p.is_empty()) {
        return PathBuf::from(path);
    }
    crate::datadir::locate(crate::datadir::ORT_LIBRARY)
}

fn ort_environment(library: &Path) -> Result<&'static ort::environment::Environment, EngineError> {
    let result = ORT_ENVIRONMENT.get_or_init(|| {
        let fail = |reason: String| EngineError::Library { path: library.to_path_buf(), reason };
        if !library.exists() {
            return Err(fail("not found; `bash scripts/fetch_data.sh` fetches it (or pass --ort-library)".into()));
        }
        let (sha, _) = sha256_file(library).map_err(|e| fail(e.to_string()))?;
        if sha != ORT_LIBRARY_SHA256 {
            return Err(fail(format!("sha256 {sha}, expected {ORT_LIBRARY_SHA256} (onnxruntime {ORT_VERSION})")));
        }
        let builder = ort::init_from(library).map_err(|e| fail(e.to_string()))?;
        builder.with_name("uavnav").with_telemetry(false).build().map_err(|e| fail(e.to_string()))
    });
    result.as_ref().map_err(Clone::clone)
}

/// ONNX Runtime: one session per policy (a session runs one call at a time).
pub struct OrtFactory {
    environment: &'static ort::environment::Environment,
    path: PathBuf,
    bytes: Arc<Vec<u8>>,
    threads: usize,
}

impl OrtFactory {
    /// Loads and verifies the library, and makes one session to check the model.
    ///
    /// # Errors
    /// A missing or unverified library, or a model ONNX Runtime refuses.
    pub fn new(contract: &Contract, bytes: Vec<u8>, library: &Path, threads: usize) -> Result<OrtFactory, EngineError> {
        let environment = ort_environment(library)?;
        let factory =
            OrtFactory { environment, path: contract.path.clone(), bytes: Arc::new(bytes), threads: threads.max(1) };
        factory.session()?;
        Ok(factory)
    }

    fn session(&self) -> Result<ort::session::Session, EngineError> {
        let load = |reason: String| EngineError::Load { path: self.path.clone(), runtime: "onnxruntime", reason };
        ort::session::Session::builder(self.environment)
            .map_err(|e| load(e.to_string()))?
            .with_optimization_level(ort::session::builder::GraphOptimizationLevel::All)
            .map_err(|e| load(e.to_string()))?
            // One thread (bench's default) has no pool to spin; more are for one flight at a time.
            .with_intra_threads(self.threads)
            .map_err(|e| load(e.to_string()))?
            .commit_from_memory(&self.bytes)
            .map_err(|e| load(e.to_string()))
    }
}

impl EngineFactory for OrtFactory {
    fn create(&self) -> Result<Box<dyn Engine>, EngineError> {
        Ok(Box::new(OrtEngine { session: self.session()? }))
    }
}

struct OrtEngine {
    session: ort::session::Session,
}

impl Engine for OrtEngine {
    fn run(&mut self, inputs: &[InputTensor], output: &str) -> Result<Vec<f32>, EngineError> {
        let fail = |e: ort::Error| EngineError::Run { runtime: "onnxruntime", reason: e.to_string() };
        let mut values: Vec<(std::borrow::Cow<str>, ort::session::SessionInputValue)> =
            Vec::with_capacity(inputs.len());
        for input in inputs {
            let shape: Vec<i64> = input.shape.iter().map(|&d| d as i64).collect();
            // A view of the caller's buffer: the frames are not copied again.
            let tensor = ort::value::TensorRef::from_array_view((shape, input.data)).map_err(fail)?;
            values.push((input.name.to_string().into(), tensor.into()));
        }
        let outputs = self.session.run(values).map_err(fail)?;
        let value = outputs
            .get(output)
            .ok_or_else(|| EngineError::Run { runtime: "onnxruntime", reason: format!("no output {output}") })?;
        let (_, data) = value.try_extract_tensor::<f32>().map_err(fail)?;
        Ok(data.to_vec())
    }
}
