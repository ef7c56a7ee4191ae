//! tract, the pure-Rust runtime (the `tract` cargo feature, on by default): a model is typed
//! and optimised once into a plan that every policy shares.

use std::sync::Arc;

use prost::Message;
use tract_onnx::prelude::*;

use super::contract::Contract;
use super::engine::{Engine, EngineError, EngineFactory, InputTensor};

/// tract: the model is optimised once into a plan every policy shares.
pub struct TractFactory {
    plan: Arc<TypedRunnableModel>,
    input_order: Vec<String>,
}

impl TractFactory {
    /// Parses, types and optimises the model for the contract's concrete shapes, with tract's
    /// multithreaded matrix products on `threads` threads.
    ///
    /// # Errors
    /// An operator tract does not have, or shapes it cannot infer.
    pub fn new(contract: &Contract, bytes: &[u8], threads: usize) -> Result<TractFactory, EngineError> {
        let load = |e: TractError| EngineError::Load {
            path: contract.path.clone(),
            runtime: "tract",
            reason: format!("{e:#}").replace('\n', " "),
        };
        // The contract read the file with a partial schema; tract decodes it whole.
        let model = tract_onnx::pb::ModelProto::decode(bytes).map_err(|e| EngineError::Load {
            path: contract.path.clone(),
            runtime: "tract",
            reason: format!("protobuf: {e}"),
        })?;
        let mut inference = tract_onnx::onnx().model_for_proto_model(&model).map_err(load)?;
        let shapes = contract.input_shapes();
        for (index, (_, shape)) in shapes.iter().enumerate() {
            inference = inference.with_input_fact(index, f32::fact(shape).into()).map_err(load)?;
        }
        inference.select_outputs_by_name([contract.output.tensor_name()]).map_err(load)?;
        let typed = inference.into_optimized().map_err(load)?;
        let executor = if threads > 1 { Some(tract_linalg::multithread::Executor::multithread(threads)) } else { None };
        let options = RunOptions { executor, ..RunOptions::default() };
        let plan = typed.into_runnable_with_options(&options).map_err(load)?;
        Ok(TractFactory { plan, input_order: shapes.into_iter().map(|(name, _)| name).collect() })
    }
}

impl EngineFactory for TractFactory {
    fn create(&self) -> Result<Box<dyn Engine>, EngineError> {
        Ok(Box::new(TractEngine { plan: self.plan.clone(), input_order: self.input_order.clone() }))
    }
}

struct TractEngine {
    plan: Arc<TypedRunnableModel>,
    input_order: Vec<String>,
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| (*s).to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".into())
}

impl Engine for TractEngine {
    fn run(&mut self, inputs: &[InputTensor], output: &str) -> Result<Vec<f32>, EngineError> {
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.run_model(inputs, output))).unwrap_or_else(
            |panic| {
                Err(EngineError::Run {
                    runtime: "tract",
                    reason: format!("tract panicked: {}", panic_message(panic.as_ref())),
                })
            },
        )
    }
}

impl TractEngine {
    fn run_model(&mut self, inputs: &[InputTensor], _output: &str) -> Result<Vec<f32>, EngineError> {
        let fail = |e: TractError| EngineError::Run { runtime: "tract", reason: format!("{e:#}") };
        let mut values = TVec::new();
        for name in &self.input_order {
            let input = inputs
                .iter()
                .find(|i| i.name == name)
                .ok_or_else(|| EngineError::Run { runtime: "tract", reason: format!("no value for input {name}") })?;
            values.push(Tensor::from_shape(input.shape, input.data).map_err(fail)?.into_tvalue());
        }
        let outputs = self.plan.run(values).map_err(fail)?;
        let first = outputs.first().ok_or_else(|| EngineError::Run { runtime: "tract", reason: "no output".into() })?;
        Ok(first.to_plain_array_view::<f32>().map_err(fail)?.iter().copied().collect())
    }
}
