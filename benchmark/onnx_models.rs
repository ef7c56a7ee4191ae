//! Shared by the benchmark examples that run ONNX models: the MobileNetV2-224 file made from
//! the matcher fixture, opening a model as the `onnx:` backend does, and its bare run.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use prost::Message;
use tract_onnx::pb;
use uavnav::adapter::onnx::contract::{self, Contract};
use uavnav::adapter::onnx::engine::{EngineFactory, InputTensor};

use crate::timing::median_ms;

/// The matcher fixture with its input declared 224x224: the same fully convolutional
/// MobileNetV2 features, global mean, L2 norm.
pub fn mobilenet_v2_224(fixtures: &Path, out: &Path) -> PathBuf {
    use pb::tensor_shape_proto::dimension::Value;
    let bytes = std::fs::read(fixtures.join("matcher_mnv2_imagenet.onnx")).unwrap();
    let mut model = pb::ModelProto::decode(bytes.as_slice()).unwrap();
    let graph = model.graph.as_mut().unwrap();
    let input = graph.input.iter_mut().find(|i| i.name == "image").unwrap();
    if let Some(pb::type_proto::Value::TensorType(t)) = input.r#type.as_mut().and_then(|t| t.value.as_mut()) {
        let dims = &mut t.shape.as_mut().unwrap().dim;
        dims[2].value = Some(Value::DimValue(224));
        dims[3].value = Some(Value::DimValue(224));
    }
    graph.value_info.clear(); // intermediate shapes were those of 180x320
    let path = out.join("mobilenet_v2_224.onnx");
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    path
}

pub fn open(path: &Path) -> (Contract, Vec<u8>) {
    let bytes = contract::read_model_bytes(path).unwrap();
    let model = contract::decode(path, &bytes).unwrap();
    let contract = contract::inspect(path, &model, 100, (320, 180)).unwrap();
    (contract, bytes)
}

pub fn test_image(width: u32, height: u32) -> image::RgbImage {
    image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x * y) % 239) as u8])
    })
}

/// Median ms of a bare run of the model on prepared tensors.
pub fn bare_run_ms(contract: &Contract, engines: &dyn EngineFactory, runs: usize) -> f64 {
    let mut bare = bare_runner(contract, engines);
    median_ms(runs, &mut bare)
}

pub fn bare_runner<'a>(contract: &'a Contract, engines: &dyn EngineFactory) -> impl FnMut() + 'a {
    let mut engine = engines.create().unwrap();
    let shapes = contract.input_shapes();
    let data: Vec<Vec<f32>> = shapes.iter().map(|(_, s)| vec![100.0f32; s.iter().product()]).collect();
    let output = contract.output.tensor_name();
    move || {
        let inputs: Vec<InputTensor> =
            shapes.iter().zip(&data).map(|((name, shape), d)| InputTensor { name, shape, data: d }).collect();
        engine.run(&inputs, output).unwrap();
    }
}
