//! ONNX submissions: the five fixtures of `../shared/fixtures/onnx/` (exported by PyTorch, with
//! ONNX Runtime 1.32's outputs on the fixture frames) reproduce those outputs through tract and
//! through ONNX Runtime, fly the closed loop, and files that break the contract are refused
//! before any flight with the file named.

use std::path::{Path, PathBuf};
use std::process::Command;

use prost::Message;
use serde_json::Value;
use tempfile::tempdir;
use tract_onnx::pb;

use uavnav::adapter::onnx::contract::{self, Contract, Input};
use uavnav::adapter::onnx::engine::{
    locate_ort_library, EngineFactory, InputTensor, OrtFactory, ORT_LIBRARY_SHA256, TRACT_VERSION,
};
use uavnav::adapter::onnx::frame_tensor;
use uavnav::adapter::onnx::tract::TractFactory;

use crate::{fixture, tiny_options};

fn shared() -> PathBuf {
    std::env::var("SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"))
}

pub(crate) fn onnx_dir() -> PathBuf {
    let dir = shared().join("fixtures/onnx");
    assert!(dir.exists(), "{} is missing (set SHARED to the shared folder)", dir.display());
    dir
}

fn reference() -> Value {
    serde_json::from_str(&std::fs::read_to_string(onnx_dir().join("reference.json")).unwrap()).unwrap()
}

const FIXTURES: [&str; 5] =
    ["classifier_mnv3s", "classifier_resnet18", "classifier_vit_tiny224", "matcher_mnv2_imagenet", "angle_tiny"];

fn images(list: &str, dir: &Path) -> Vec<image::RgbImage> {
    reference()[list]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| image::open(dir.join(n.as_str().unwrap())).unwrap().to_rgb8())
        .collect()
}

fn open(name: &str, classes: usize) -> (Contract, Vec<u8>) {
    let path = onnx_dir().join(format!("{name}.onnx"));
    let bytes = contract::read_model_bytes(&path).unwrap();
    let model = contract::decode(&path, &bytes).unwrap();
    let contract = contract::inspect(&path, &model, classes, (320, 180)).unwrap();
    (contract, bytes)
}

/// Runs a fixture on its reference inputs, one row per run, as reference.json describes.
fn outputs(contract: &Contract, engines: &dyn EngineFactory) -> Vec<Vec<f32>> {
    let mut engine = engines.create().unwrap();
    let output = contract.output.tensor_name();
    let (h, w) = (contract.height, contract.width);
    let tensor = |image: &image::RgbImage| frame_tensor(image, w, h, &contract.pixels);
    match contract.input {
        Input::Image => {
            let frames = if w == 224 {
                images("inputs_224", &shared().join("fixtures/backbone"))
            } else {
                images("inputs_320x180", &shared().join("fixtures/augment/inputs"))
            };
            frames
                .iter()
                .map(|f| {
                    let data = tensor(f);
                    engine.run(&[InputTensor { name: "image", shape: &[1, 3, h, w], data: &data }], output).unwrap()
                })
                .collect()
        }
        Input::Sequence { history } => {
            let frames = images("inputs_320x180", &shared().join("fixtures/augment/inputs"));
            let stacked: Vec<f32> = frames[..history].iter().flat_map(tensor).collect();
            let end = tensor(&frames[5]);
            let moves = [0.0, 0.0, 1.0, 0.0, 2.0, 0.1, 2.9, 0.3, 3.8, 0.7];
            let inputs = [
                InputTensor { name: "frames", shape: &[1, history, 3, h, w], data: &stacked },
                InputTensor { name: "end_frame", shape: &[1, 3, h, w], data: &end },
                InputTensor { name: "displacement", shape: &[1, history, 2], data: &moves },
            ];
            vec![engine.run(&inputs, output).unwrap()]
        }
    }
}

/// max |ours - reference| over max(1, max |reference|), reference.json's agreement measure.
fn relative_error(name: &str, got: &[Vec<f32>]) -> f32 {
    let want = candle_core::Tensor::read_npy(onnx_dir().join(format!("{name}.out.npy"))).unwrap();
    let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let got: Vec<f32> = got.concat();
    assert_eq!(got.len(), want.len(), "{name}: output size");
    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max) / scale
}

#[test]
fn every_fixture_reproduces_onnx_runtimes_outputs_through_tract() {
    for name in FIXTURES {
        let (contract, bytes) = open(name, 100);
        let engines = TractFactory::new(&contract, &bytes, 2).unwrap();
        let error = relative_error(name, &outputs(&contract, &engines));
        eprintln!("{name}: tract within {error:.1e} of ONNX Runtime's reference");
        assert!(error <= 1e-4, "{name}: tract differs by {error:e}");
    }
}

#[test]
fn every_fixture_reproduces_onnx_runtimes_outputs_through_ort() {
    let library = locate_ort_library(None);
    if !library.exists() {
        eprintln!("skipped: {} is missing (scripts/fetch_data.sh fetches it)", library.display());
        return;
    }
    for name in FIXTURES {
        let (contract, bytes) = open(name, 100);
        let engines = OrtFactory::new(&contract, bytes, &library, 2).unwrap();
        let error = relative_error(name, &outputs(&contract, &engines));
        eprintln!("{name}: onnxruntime within {error:.1e} of the reference");
        assert!(error <= 1e-4, "{name}: onnxruntime differs by {error:e}");
    }
}

#[test]
fn the_tract_version_results_record_is_the_one_cargo_lock_pins() {
    let lock = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.lock")).unwrap();
    let entry = lock.split("[[package]]").find(|p| p.contains("name = \"tract-onnx\"")).unwrap();
    assert!(entry.contains(&format!("version = \"{TRACT_VERSION}\"")), "{entry}");
    assert_eq!(ORT_LIBRARY_SHA256.len(), 64);
}

fn uavnav() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uavnav"))
}

/// The tiny dataset with 100 position classes, as the fixtures' classifiers have.
fn tiny_with_100_classes(dir: &Path) -> PathBuf {
    let mut options = tiny_options(&dir.join("tiny100"));
    options.preset.classes = 100;
    uavnav::dataset::build_dataset(&options, &indicatif::ProgressBar::hidden()).unwrap();
    options.out
}

/// A one-flight scenario: enough to show a model flies, quick enough for every fixture.
fn one_flight_scenario(dir: &Path) -> PathBuf {
    let path = dir.join("one_flight.toml");
    let text = "name = \"one-flight\"\nseed = 3\nstep_m = 30.0\narrival_m = 25.0\nmax_steps = 6\n\
                start_jitter_m = 25.0\nhistory_frames = 3\ncandidate_spacing_m = 50.0\n\n\
                [[sets]]\nname = \"ideal\"\nflights = 1\n";
    std::fs::write(&path, text).unwrap();
    path
}

fn bench_onnx(dataset: &Path, scenario: &Path, model: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    uavnav()
        .args(["bench", "--dataset"])
        .arg(dataset)
        .arg("--model")
        .arg(format!("onnx:{}", model.display()))
        .arg("--scenario")
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .args(["--threads", "2"])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn every_fixture_flies_the_closed_loop_and_the_results_name_the_runtime() {
    let dir = tempdir().unwrap();
    let dataset = tiny_with_100_classes(dir.path());
    let scenario = one_flight_scenario(dir.path());
    let ort = locate_ort_library(None).exists();
    for name in FIXTURES {
        let model = onnx_dir().join(format!("{name}.onnx"));
        let extra: &[&str] = if name.starts_with("matcher") { &["--candidates", "9"] } else { &[] };
        let runtimes: &[&str] = if ort { &["tract", "ort"] } else { &["tract"] };
        for runtime in runtimes {
            let out = dir.path().join(format!("{name}-{runtime}"));
            let mut args = extra.to_vec();
            args.extend(["--runtime", runtime]);
            let output = bench_onnx(&dataset, &scenario, &model, &out, &args);
            assert!(output.status.success(), "{name} {runtime}: {}", String::from_utf8_lossy(&output.stderr));
            let results: Value =
                serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
            assert_eq!(results["model"], format!("onnx:{name}"));
            let (sha, _) = uavnav::dataset::manifest::sha256_file(&model).unwrap();
            assert_eq!(results["model_files"][format!("{name}.onnx")], sha.as_str(), "{name}");
            let recorded = results["runtime"].as_str().unwrap();
            assert!(
                recorded.starts_with(if *runtime == "tract" { "tract-onnx" } else { "onnxruntime 1.32" }),
                "{recorded}"
            );
            let flight = &results["flights"][0];
            assert!(flight["steps"].as_u64().unwrap() >= 1, "{name}: {flight}");
            assert!(!flight["termination"].to_string().contains("policy_failed"), "{name}: {flight}");
        }
    }
    // Wrapped with homing, like any other backend; the runtime is still recorded.
    let out = dir.path().join("angle_tiny-homing");
    let output = bench_onnx(&dataset, &scenario, &onnx_dir().join("angle_tiny.onnx"), &out, &["--homing"]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let results: Value = serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(results["model"], "onnx:angle_tiny+homing");
    assert!(results["runtime"].as_str().unwrap().starts_with("tract-onnx"));
}

/// Writes a fixture after `edit`, for the refusals.
pub(crate) fn edited(dir: &Path, name: &str, edit: impl Fn(&mut pb::ModelProto)) -> PathBuf {
    let bytes = std::fs::read(onnx_dir().join("angle_tiny.onnx")).unwrap();
    let mut model = pb::ModelProto::decode(bytes.as_slice()).unwrap();
    edit(&mut model);
    let path = dir.join(name);
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    path
}

/// Exit code 2, nothing written, and one line naming the file and the problem.
fn refused(output: std::process::Output, out: &Path, file: &str, words: &[&str]) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{file}: {stderr}");
    assert!(!out.exists(), "{file}: output written");
    let line = stderr.trim();
    assert_eq!(line.lines().count(), 1, "{line}");
    assert!(line.contains(file), "{line}");
    for word in words {
        assert!(line.contains(word), "{word:?} not in {line}");
    }
}

#[test]
fn model_files_that_break_the_contract_are_refused_before_any_flight() {
    let dir = tempdir().unwrap();
    let (dataset, _) = crate::build_tiny(dir.path(), "tiny");
    let scenario = fixture("tiny_scenario.toml");
    let out = dir.path().join("out");
    let fixtures = onnx_dir();
    let run = |model: &Path, extra: &[&str]| bench_onnx(&dataset, &scenario, model, &out, extra);

    let garbage = dir.path().join("garbage.onnx");
    std::fs::write(&garbage, b"\x89PNG\r\n\x1a\n not a model at all").unwrap();
    refused(run(&garbage, &[]), &out, "garbage.onnx", &["not an ONNX model"]);

    let truncated = dir.path().join("truncated.onnx");
    let bytes = std::fs::read(fixtures.join("angle_tiny.onnx")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    refused(run(&truncated, &[]), &out, "truncated.onnx", &["not an ONNX model"]);

    let missing = dir.path().join("missing.onnx");
    refused(run(&missing, &[]), &out, "missing.onnx", &["cannot read"]);

    // The tiny dataset has 12 classes; the fixture classifiers 100.
    refused(run(&fixtures.join("classifier_mnv3s.onnx"), &[]), &out, "classifier_mnv3s.onnx", &["100 classes", "12"]);

    let renamed = edited(dir.path(), "renamed.onnx", |m| {
        m.graph.as_mut().unwrap().output[0].name = "logits".into();
        let graph = m.graph.as_mut().unwrap();
        for node in &mut graph.node {
            for o in &mut node.output {
                if o == "heading" {
                    *o = "logits".into();
                }
            }
        }
    });
    refused(run(&renamed, &[]), &out, "renamed.onnx", &["fit no policy family", "logits", "class_logits"]);

    let external = edited(dir.path(), "external.onnx", |m| {
        let tensor = &mut m.graph.as_mut().unwrap().initializer[0];
        tensor.data_location = Some(pb::tensor_proto::DataLocation::External as i32);
        tensor.external_data.push(pb::StringStringEntryProto { key: "location".into(), value: "weights.bin".into() });
    });
    refused(run(&external, &[]), &out, "external.onnx", &["external file"]);

    let custom = edited(dir.path(), "custom.onnx", |m| {
        let node = &mut m.graph.as_mut().unwrap().node[0];
        node.domain = "com.example.fast".into();
    });
    refused(run(&custom, &[]), &out, "custom.onnx", &["com.example.fast", "standard domains"]);

    let wrong_shape = edited(dir.path(), "wrong_shape.onnx", |m| {
        use pb::tensor_shape_proto::dimension::Value;
        let input = m.graph.as_mut().unwrap().input.iter_mut().find(|i| i.name == "displacement").unwrap();
        if let Some(pb::type_proto::Value::TensorType(t)) = input.r#type.as_mut().and_then(|t| t.value.as_mut()) {
            t.shape.as_mut().unwrap().dim[2].value = Some(Value::DimValue(3));
        }
    });
    refused(run(&wrong_shape, &[]), &out, "wrong_shape.onnx", &["displacement", "[1,5,3]", "[1,5,2]"]);

    let lying = edited(dir.path(), "lying.onnx", |m| {
        m.metadata_props.retain(|p| p.key != "family");
        m.metadata_props.push(pb::StringStringEntryProto { key: "family".into(), value: "classification".into() });
    });
    refused(run(&lying, &[]), &out, "lying.onnx", &["family", "angle"]);

    refused(
        run(&fixtures.join("matcher_mnv2_imagenet.onnx"), &[]),
        &out,
        "matcher_mnv2_imagenet.onnx",
        &["--candidates"],
    );
    refused(
        run(&fixtures.join("angle_tiny.onnx"), &["--candidates", "9"]),
        &out,
        "angle_tiny.onnx",
        &["--candidates is for matching models"],
    );
    refused(
        run(
            &fixtures.join("angle_tiny.onnx"),
            &["--runtime", "ort", "--ort-library", "/nonexistent/libonnxruntime.so"],
        ),
        &out,
        "/nonexistent/libonnxruntime.so",
        &["not found"],
    );
    let impostor = dir.path().join("libonnxruntime.so");
    std::fs::write(&impostor, b"\x7fELF not really").unwrap();
    let output =
        run(&fixtures.join("angle_tiny.onnx"), &["--runtime", "ort", "--ort-library", impostor.to_str().unwrap()]);
    refused(output, &out, "libonnxruntime.so", &["sha256"]);
}
