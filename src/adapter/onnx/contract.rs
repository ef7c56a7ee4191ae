//! What an ONNX submission must look like, read off the file before any runtime sees it: the
//! graph's tensor names and shapes say which policy family it is, `metadata_props` may adjust
//! the pixel convention, and anything the runner cannot score safely (external data, custom
//! operator domains, a shape that fits no family) is refused with the file named.
//!
//! The contract (docs/submissions.md):
//! - inputs `image` `[1,3,H,W]`, or `frames` `[1,K,3,H,W]` + `end_frame` `[1,3,H,W]` +
//!   `displacement` `[1,K,2]`;
//! - one output of `class_logits` `[1,C]`, `embedding` `[1,D]` (with `image` only), `heading`
//!   `[1,2]` (sin, cos, counter-clockwise from east) or `position` `[1,2]` (map metres);
//! - pixels RGB, NCHW float32 in 0..255, unless `metadata_props` say `input_scale`, `mean`,
//!   `std` (three comma-separated numbers each).

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use prost::Message;

use super::proto::{self, DimensionValue};

/// Largest model file read, bytes. A protobuf message cannot exceed 2 GiB anyway; the bound
/// keeps a hostile "model" from filling memory before it is refused.
pub const MAX_MODEL_BYTES: u64 = 2 << 30;

/// Operator domains a submission may use: the standard ONNX ones, which every runtime has.
const STANDARD_DOMAINS: [&str; 3] = ["", "ai.onnx", "ai.onnx.ml"];

/// Why a model file is refused; each message names the file, what was found and what was
/// expected.
#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    #[error("{path}: cannot read the model: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: {size} bytes, larger than the {limit} bytes a model may have")]
    TooLarge { path: PathBuf, size: u64, limit: u64 },
    #[error("{path}: not an ONNX model ({reason}); expected a protobuf ModelProto as torch.onnx.export writes it")]
    NotOnnx { path: PathBuf, reason: String },
    #[error("{path}: initializer {tensor:?} keeps its weights in an external file; expected every weight inside the .onnx (export with external_data=False)")]
    ExternalData { path: PathBuf, tensor: String },
    #[error(
        "{path}: operator {op} of domain {domain:?}; expected only the standard domains (\"\", ai.onnx, ai.onnx.ml)"
    )]
    CustomDomain { path: PathBuf, op: String, domain: String },
    #[error("{path}: inputs {inputs:?} and outputs {outputs:?} fit no policy family; expected inputs image, or frames + end_frame + displacement, and one output of class_logits, embedding, heading, position")]
    NoFamily { path: PathBuf, inputs: Vec<String>, outputs: Vec<String> },
    #[error("{path}: {tensor} has shape {found}; expected {expected}")]
    Shape { path: PathBuf, tensor: String, found: String, expected: String },
    #[error("{path}: {tensor} is {found}; expected float32")]
    ElementType { path: PathBuf, tensor: String, found: String },
    #[error("{path}: class_logits has {found} classes; expected the dataset's {expected}")]
    ClassCount { path: PathBuf, found: usize, expected: usize },
    #[error("{path}: metadata {key}={value:?}: {reason}")]
    Metadata { path: PathBuf, key: String, value: String, reason: String },
}

/// The policy family a model's output makes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// `class_logits` `[1,C]`: the arg-max class's centroid is the position estimate.
    ClassLogits { classes: usize },
    /// `embedding` `[1,D]`: the nearest candidate by cosine similarity is the position estimate.
    Embedding { width: usize },
    /// `heading` `[1,2]`: (sin, cos) of the heading to fly.
    Heading,
    /// `position` `[1,2]`: the position estimate, map metres.
    Position,
}

impl Output {
    pub fn tensor_name(self) -> &'static str {
        match self {
            Output::ClassLogits { .. } => "class_logits",
            Output::Embedding { .. } => "embedding",
            Output::Heading => "heading",
            Output::Position => "position",
        }
    }

    /// The family name `metadata_props` may declare.
    pub fn family(self) -> &'static str {
        match self {
            Output::ClassLogits { .. } => "classification",
            Output::Embedding { .. } => "matching",
            Output::Heading => "angle",
            Output::Position => "position",
        }
    }
}

/// What a model reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    /// `image` `[1,3,H,W]`: the current frame.
    Image,
    /// `frames` `[1,K,3,H,W]`, `end_frame` `[1,3,H,W]`, `displacement` `[1,K,2]`.
    Sequence { history: usize },
}

/// How frame pixels become input values: `(pixel x scale - mean[c]) / std[c]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelConvention {
    pub scale: f32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Default for PixelConvention {
    /// RGB in 0..255, normalisation inside the model.
    fn default() -> Self {
        PixelConvention { scale: 1.0, mean: [0.0; 3], std: [1.0; 3] }
    }
}

/// A model file that passed every check, with what the runner needs to feed it.
#[derive(Debug, Clone)]
pub struct Contract {
    pub path: PathBuf,
    pub input: Input,
    pub output: Output,
    /// The model's frame size.
    pub height: usize,
    pub width: usize,
    pub pixels: PixelConvention,
    /// The graph's real inputs (initializers left out), in graph order.
    pub input_names: Vec<String>,
    pub opset: i64,
    pub producer: String,
}

impl Contract {
    /// The concrete shape of each input, in [`Contract::input_names`] order.
    pub fn input_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (h, w) = (self.height, self.width);
        self.input_names
            .iter()
            .map(|name| {
                let shape = match (self.input, name.as_str()) {
                    (Input::Sequence { history }, "frames") => vec![1, history, 3, h, w],
                    (Input::Sequence { history }, "displacement") => vec![1, history, 2],
                    _ => vec![1, 3, h, w],
                };
                (name.clone(), shape)
            })
            .collect()
    }
}

/// Reads at most [`MAX_MODEL_BYTES`] of a model file.
///
/// # Errors
/// An unreadable or oversized file.
pub fn read_model_bytes(path: &Path) -> Result<Vec<u8>, ContractError> {
    let read = |source| ContractError::Read { path: path.to_path_buf(), source };
    let file = std::fs::File::open(path).map_err(read)?;
    let mut bytes = Vec::new();
    file.take(MAX_MODEL_BYTES + 1).read_to_end(&mut bytes).map_err(read)?;
    if bytes.len() as u64 > MAX_MODEL_BYTES {
        let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(bytes.len() as u64);
        return Err(ContractError::TooLarge { path: path.to_path_buf(), size, limit: MAX_MODEL_BYTES });
    }
    Ok(bytes)
}

/// Decodes a model's bytes as an ONNX `ModelProto`.
///
/// # Errors
/// Bytes that are not a model with a graph.
pub fn decode(path: &Path, bytes: &[u8]) -> Result<proto::Model, ContractError> {
    let not_onnx = |reason: String| ContractError::NotOnnx { path: path.to_path_buf(), reason };
    let model = proto::Model::decode(bytes).map_err(|e| not_onnx(format!("protobuf: {e}")))?;
    if model.ir_version <= 0 {
        return Err(not_onnx("no IR version".into()));
    }
    match &model.graph {
        Some(graph) if !graph.node.is_empty() && !graph.output.is_empty() => Ok(model),
        _ => Err(not_onnx("no graph, or a graph without nodes or outputs".into())),
    }
}

fn check_graph(path: &Path, graph: &proto::Graph) -> Result<(), ContractError> {
    for tensor in &graph.initializer {
        let external = tensor.data_location == Some(proto::DATA_LOCATION_EXTERNAL) || !tensor.external_data.is_empty();
        if external {
            return Err(ContractError::ExternalData { path: path.to_path_buf(), tensor: tensor.name.clone() });
        }
    }
    for node in &graph.node {
        if !STANDARD_DOMAINS.contains(&node.domain.as_str()) {
            return Err(ContractError::CustomDomain {
                path: path.to_path_buf(),
                op: node.op_type.clone(),
                domain: node.domain.clone(),
            });
        }
        // Control-flow bodies (If, Loop, Scan) are graphs of their own.
        for attribute in &node.attribute {
            for sub in attribute.g.iter().chain(&attribute.graphs) {
                check_graph(path, sub)?;
            }
        }
    }
    Ok(())
}

/// A tensor's element type and dims as declared (`None` for a symbolic dimension).
fn declared(value: &proto::ValueInfo) -> (i32, Vec<Option<i64>>) {
    let Some(tensor) = value.r#type.as_ref().and_then(|t| t.tensor_type.as_ref()) else {
        return (0, Vec::new());
    };
    let dims = tensor
        .shape
        .as_ref()
        .map(|shape| {
            shape
                .dim
                .iter()
                .map(|d| match d.value {
                    Some(DimensionValue::DimValue(v)) if v > 0 => Some(v),
                    _ => None,
                })
                .collect()
        })
        .unwrap_or_default();
    (tensor.elem_type, dims)
}

fn show(dims: &[Option<i64>]) -> String {
    let parts: Vec<String> = dims.iter().map(|d| d.map_or("?".into(), |v| v.to_string())).collect();
    format!("[{}]", parts.join(","))
}

struct Shapes<'a> {
    path: &'a Path,
    by_name: BTreeMap<String, (i32, Vec<Option<i64>>)>,
}

impl Shapes<'_> {
    /// The dims of `name`, checked against `expected` (`None` = any size; a symbolic batch
    /// dimension is taken as 1). Returns the concrete sizes, `None` where the model leaves a
    /// dimension open.
    fn check(&self, name: &str, expected: &[Option<i64>], text: &str) -> Result<Vec<Option<usize>>, ContractError> {
        let Some((elem, dims)) = self.by_name.get(name) else {
            return Err(ContractError::Shape {
                path: self.path.to_path_buf(),
                tensor: name.into(),
                found: "no declared type".into(),
                expected: text.into(),
            });
        };
        if *elem != proto::FLOAT {
            let found = proto::element_type_name(*elem).map_or_else(|| format!("element type {elem}"), str::to_string);
            return Err(ContractError::ElementType { path: self.path.to_path_buf(), tensor: name.into(), found });
        }
        let fits = dims.len() == expected.len()
            && dims.iter().zip(expected).enumerate().all(|(i, (d, e))| match (d, e) {
                (Some(d), Some(e)) => d == e,
                // An open batch dimension runs with 1; other fixed expectations need fixed dims.
                (None, Some(1)) => i == 0,
                (None, Some(_)) => false,
                (_, None) => true,
            });
        if !fits {
            return Err(ContractError::Shape {
                path: self.path.to_path_buf(),
                tensor: name.into(),
                found: show(dims),
                expected: text.into(),
            });
        }
        Ok(dims.iter().map(|d| d.map(|v| v as usize)).collect())
    }
}

fn parse_triple(path: &Path, key: &str, value: &str) -> Result<[f32; 3], ContractError> {
    let numbers: Vec<f32> = value
        .trim_matches(|c| c == '[' || c == ']')
        .split(',')
        .map(|s| s.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|e| ContractError::Metadata {
            path: path.to_path_buf(),
            key: key.into(),
            value: value.into(),
            reason: format!("{e}; expected three comma-separated numbers"),
        })?;
    match numbers.as_slice() {
        [a, b, c] if numbers.iter().all(|v| v.is_finite()) => Ok([*a, *b, *c]),
        _ => Err(ContractError::Metadata {
            path: path.to_path_buf(),
            key: key.into(),
            value: value.into(),
            reason: "expected three finite numbers".into(),
        }),
    }
}

/// Checks a decoded model against the contract. `classes` is the dataset's class count;
/// `frame_size` (width, height) is used where the model leaves H and W open.
///
/// # Errors
/// The first rule the model breaks.
pub fn inspect(
    path: &Path,
    model: &proto::Model,
    classes: usize,
    frame_size: (usize, usize),
) -> Result<Contract, ContractError> {
    let graph = model
        .graph
        .as_ref()
        .ok_or_else(|| ContractError::NotOnnx { path: path.to_path_buf(), reason: "no graph".into() })?;
    for import in &model.opset_import {
        if !STANDARD_DOMAINS.contains(&import.domain.as_str()) {
            return Err(ContractError::CustomDomain {
                path: path.to_path_buf(),
                op: format!("set version {}", import.version),
                domain: import.domain.clone(),
            });
        }
    }
    check_graph(path, graph)?;

    let initializers: std::collections::HashSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&proto::ValueInfo> =
        graph.input.iter().filter(|v| !initializers.contains(v.name.as_str())).collect();
    let input_names: Vec<String> = inputs.iter().map(|v| v.name.clone()).collect();
    let output_names: Vec<String> = graph.output.iter().map(|v| v.name.clone()).collect();
    let no_family = || ContractError::NoFamily {
        path: path.to_path_buf(),
        inputs: input_names.clone(),
        outputs: output_names.clone(),
    };
    let shapes = Shapes {
        path,
        by_name: inputs.iter().copied().chain(&graph.output).map(|v| (v.name.clone(), declared(v))).collect(),
    };

    let mut sorted = input_names.clone();
    sorted.sort();
    let (input, image_dims) = match sorted.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        ["image"] => (Input::Image, shapes.check("image", &[Some(1), Some(3), None, None], "[1,3,H,W]")?),
        ["displacement", "end_frame", "frames"] => {
            let frames = shapes.check("frames", &[Some(1), None, Some(3), None, None], "[1,K,3,H,W]")?;
            let history = frames[1].ok_or_else(|| ContractError::Shape {
                path: path.to_path_buf(),
                tensor: "frames".into(),
                found: "an open K".into(),
                expected: "[1,K,3,H,W] with a fixed K".into(),
            })?;
            let end = shapes.check("end_frame", &[Some(1), Some(3), None, None], "[1,3,H,W]")?;
            if end[2..] != frames[3..] {
                return Err(ContractError::Shape {
                    path: path.to_path_buf(),
                    tensor: "end_frame".into(),
                    found: format!("{:?}", &end[2..]),
                    expected: format!("the frames' H and W {:?}", &frames[3..]),
                });
            }
            let k = Some(history as i64);
            let text = format!("[1,{history},2]");
            shapes.check("displacement", &[Some(1), k, Some(2)], &text)?;
            (Input::Sequence { history }, vec![Some(1), Some(3), frames[3], frames[4]])
        }
        _ => return Err(no_family()),
    };

    let known = ["class_logits", "embedding", "heading", "position"];
    let named: Vec<&str> = output_names.iter().map(String::as_str).filter(|n| known.contains(n)).collect();
    let output = match named.as_slice() {
        ["class_logits"] => {
            let dims = shapes.check("class_logits", &[Some(1), None], "[1,C]")?;
            let found = dims[1].unwrap_or(0);
            if found != classes {
                return Err(ContractError::ClassCount { path: path.to_path_buf(), found, expected: classes });
            }
            Output::ClassLogits { classes: found }
        }
        ["embedding"] if input == Input::Image => {
            let dims = shapes.check("embedding", &[Some(1), None], "[1,D]")?;
            let width = dims[1].ok_or_else(|| ContractError::Shape {
                path: path.to_path_buf(),
                tensor: "embedding".into(),
                found: "an open D".into(),
                expected: "[1,D] with a fixed D".into(),
            })?;
            Output::Embedding { width }
        }
        ["heading"] => {
            shapes.check("heading", &[Some(1), Some(2)], "[1,2] (sin, cos)")?;
            Output::Heading
        }
        ["position"] => {
            shapes.check("position", &[Some(1), Some(2)], "[1,2] (map metres)")?;
            Output::Position
        }
        _ => return Err(no_family()),
    };

    let metadata: BTreeMap<&str, &str> =
        model.metadata_props.iter().map(|e| (e.key.as_str(), e.value.as_str())).collect();
    let bad_metadata = |key: &str, value: &str, reason: String| ContractError::Metadata {
        path: path.to_path_buf(),
        key: key.into(),
        value: value.into(),
        reason,
    };
    if let Some(family) = metadata.get("family") {
        if *family != output.family() {
            return Err(bad_metadata(
                "family",
                family,
                format!("its output {} makes it family {}", output.tensor_name(), output.family()),
            ));
        }
    }
    if let (Some(declared), Output::ClassLogits { classes }) = (metadata.get("classes"), output) {
        if declared.trim().parse::<usize>().ok() != Some(classes) {
            return Err(bad_metadata("classes", declared, format!("class_logits has {classes}")));
        }
    }
    let mut pixels = PixelConvention::default();
    if let Some(value) = metadata.get("input_scale") {
        pixels.scale = value
            .trim()
            .parse::<f32>()
            .ok()
            .filter(|v| v.is_finite() && *v != 0.0)
            .ok_or_else(|| bad_metadata("input_scale", value, "expected a finite non-zero number".into()))?;
    }
    if let Some(value) = metadata.get("mean") {
        pixels.mean = parse_triple(path, "mean", value)?;
    }
    if let Some(value) = metadata.get("std") {
        pixels.std = parse_triple(path, "std", value)?;
        if pixels.std.contains(&0.0) {
            return Err(bad_metadata("std", value, "a zero standard deviation".into()));
        }
    }

    let opset =
        model.opset_import.iter().find(|i| i.domain.is_empty() || i.domain == "ai.onnx").map_or(0, |i| i.version);
    Ok(Contract {
        path: path.to_path_buf(),
        input,
        output,
        height: image_dims[2].unwrap_or(frame_size.1),
        width: image_dims[3].unwrap_or(frame_size.0),
        pixels,
        input_names,
        opset,
        producer: format!("{} {}", model.producer_name, model.producer_version).trim().to_string(),
    })
}
