//! `uavnav check`: a participant's submission judged before a host runs it. The five fixtures
//! are ready, each rule of the contract a model file can break is named as such (one test per
//! refusal), and the hostile and broken programs of the sandbox tests are not ready, with why.

use std::path::Path;
use std::process::Output;

use serde_json::Value;
use tempfile::tempdir;
use tract_onnx::pb;

use crate::bench::{uavnav, write_policy};
use crate::onnx::{edited, onnx_dir};

fn check(submission: &str, extra: &[&str]) -> Output {
    uavnav().args(["check", submission, "--format", "json", "--steps", "2"]).args(extra).output().unwrap()
}

/// The JSON report, after checking the exit code against its `ready`.
fn report(output: &Output) -> Value {
    let report: Value = serde_json::from_slice(&output.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}\n{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr))
    });
    let ready = report["ready"].as_bool().unwrap();
    assert_eq!(output.status.code(), Some(if ready { 0 } else { 1 }), "{report}");
    report
}

/// Not ready, with a failed finding that says every one of `words`.
fn not_ready(output: &Output, words: &[&str]) -> Value {
    let report = report(output);
    assert_eq!(report["ready"], false, "{report}");
    let failed: Vec<&str> = report["findings"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["status"] == "fail")
        .map(|f| f["detail"].as_str().unwrap())
        .collect();
    assert!(failed.iter().any(|d| words.iter().all(|w| d.contains(w))), "{words:?} not in {failed:?}");
    report
}

#[test]
fn every_fixture_is_ready_and_named_by_its_family() {
    for (file, family) in [
        ("classifier_mnv3s.onnx", "classification"),
        ("classifier_resnet18.onnx", "classification"),
        ("classifier_vit_tiny224.onnx", "classification"),
        ("matcher_mnv2_imagenet.onnx", "matching"),
        ("angle_tiny.onnx", "angle"),
    ] {
        let output = check(&format!("onnx:{}", onnx_dir().join(file).display()), &[]);
        let report = report(&output);
        assert_eq!(report["ready"], true, "{file}: {report}");
        assert_eq!(report["family"], family, "{file}");
        let findings = report["findings"].as_array().unwrap();
        let said = |what: &str| findings.iter().any(|f| f["what"].as_str().unwrap().contains(what));
        assert!(said("contract") && said("latency") && said("deterministic"), "{file}: {report}");
    }
    // The text form says the same to a person.
    let output = uavnav().args(["check"]).arg(onnx_dir().join("angle_tiny.onnx")).output().unwrap();
    let text = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success() && text.contains("family angle") && text.contains("ready: it will be scored"),
        "{text}"
    );
}

#[test]
fn a_file_that_is_no_model_is_not_ready() {
    let dir = tempdir().unwrap();
    let garbage = dir.path().join("garbage.onnx");
    std::fs::write(&garbage, b"\x89PNG\r\n\x1a\n not a model at all").unwrap();
    not_ready(&check(&format!("onnx:{}", garbage.display()), &[]), &["garbage.onnx", "not an ONNX model"]);
}

#[test]
fn a_truncated_model_is_not_ready() {
    let dir = tempdir().unwrap();
    let truncated = dir.path().join("truncated.onnx");
    let bytes = std::fs::read(onnx_dir().join("angle_tiny.onnx")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    not_ready(&check(&format!("onnx:{}", truncated.display()), &[]), &["truncated.onnx", "not an ONNX model"]);
}

fn edited_check(name: &str, edit: impl Fn(&mut pb::ModelProto), words: &[&str]) {
    let dir = tempdir().unwrap();
    let path = edited(dir.path(), name, edit);
    let report = not_ready(&check(&format!("onnx:{}", path.display()), &[]), words);
    // Nothing is run of a model that breaks the contract.
    assert!(!report.to_string().contains("loads it"), "{report}");
}

#[test]
fn weights_in_an_external_file_are_not_ready() {
    edited_check(
        "external.onnx",
        |m| {
            let tensor = &mut m.graph.as_mut().unwrap().initializer[0];
            tensor.data_location = Some(pb::tensor_proto::DataLocation::External as i32);
            tensor
                .external_data
                .push(pb::StringStringEntryProto { key: "location".into(), value: "weights.bin".into() });
        },
        &["external file"],
    );
}

#[test]
fn an_operator_outside_the_standard_domains_is_not_ready() {
    edited_check(
        "custom.onnx",
        |m| m.graph.as_mut().unwrap().node[0].domain = "com.example.fast".into(),
        &["com.example.fast", "standard domains"],
    );
}

#[test]
fn tensor_names_of_no_family_are_not_ready() {
    edited_check(
        "renamed.onnx",
        |m| {
            let graph = m.graph.as_mut().unwrap();
            graph.output[0].name = "logits".into();
            for node in &mut graph.node {
                for o in &mut node.output {
                    if o == "heading" {
                        *o = "logits".into();
                    }
                }
            }
        },
        &["fit no policy family", "logits"],
    );
}

#[test]
fn an_input_of_the_wrong_shape_is_not_ready() {
    edited_check(
        "wrong_shape.onnx",
        |m| {
            use pb::tensor_shape_proto::dimension::Value;
            let input = m.graph.as_mut().unwrap().input.iter_mut().find(|i| i.name == "displacement").unwrap();
            if let Some(pb::type_proto::Value::TensorType(t)) = input.r#type.as_mut().and_then(|t| t.value.as_mut()) {
                t.shape.as_mut().unwrap().dim[2].value = Some(Value::DimValue(3));
            }
        },
        &["displacement", "[1,5,3]", "[1,5,2]"],
    );
}

#[test]
fn an_input_of_another_element_type_is_not_ready() {
    edited_check(
        "doubles.onnx",
        |m| {
            let input = m.graph.as_mut().unwrap().input.iter_mut().find(|i| i.name == "displacement").unwrap();
            if let Some(pb::type_proto::Value::TensorType(t)) = input.r#type.as_mut().and_then(|t| t.value.as_mut()) {
                t.elem_type = pb::tensor_proto::DataType::Double as i32;
            }
        },
        &["displacement", "float32"],
    );
}

#[test]
fn metadata_that_contradicts_the_tensors_is_not_ready() {
    edited_check(
        "lying.onnx",
        |m| {
            m.metadata_props.retain(|p| p.key != "family");
            m.metadata_props.push(pb::StringStringEntryProto { key: "family".into(), value: "classification".into() });
        },
        &["family", "angle"],
    );
}

#[test]
fn class_logits_of_another_count_than_the_datasets_are_not_ready() {
    let dir = tempdir().unwrap();
    let (dataset, _) = crate::build_tiny(dir.path(), "tiny");
    let model = format!("onnx:{}", onnx_dir().join("classifier_mnv3s.onnx").display());
    not_ready(&check(&model, &["--dataset", dataset.to_str().unwrap()]), &["100 classes", "12"]);
}

#[test]
fn candidates_for_a_model_that_does_not_match_are_not_ready() {
    let model = format!("onnx:{}", onnx_dir().join("angle_tiny.onnx").display());
    not_ready(&check(&model, &["--candidates", "9"]), &["--candidates is for matching models"]);
}

#[test]
fn a_matching_model_on_a_dataset_counts_its_candidate_storage() {
    let dir = tempdir().unwrap();
    let (dataset, _) = crate::build_tiny(dir.path(), "tiny");
    let model = format!("onnx:{}", onnx_dir().join("matcher_mnv2_imagenet.onnx").display());
    let report = report(&check(&model, &["--dataset", dataset.to_str().unwrap(), "--candidates", "5"]));
    assert_eq!(report["ready"], true, "{report}");
    let storage = report["findings"].as_array().unwrap().iter().find(|f| f["what"] == "storage").unwrap();
    assert!(storage["detail"].as_str().unwrap().contains("MB"), "{storage}");
}

#[test]
fn a_missing_file_or_an_unknown_submission_is_bad_input() {
    let output = uavnav().args(["check", "onnx:/nonexistent/model.onnx"]).output().unwrap();
    assert_eq!(output.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&output.stderr).contains("/nonexistent/model.onnx"));
    let output = uavnav().args(["check", "docker:my-image"]).output().unwrap();
    assert_eq!(output.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&output.stderr).contains("expected onnx:FILE"));
}

/// A policy that answers every step as `answer` (a Python expression) says.
fn answering(dir: &Path, name: &str, answer: &str) -> String {
    let text = format!(
        "import json, sys\nfor line in sys.stdin:\n    m = json.loads(line)\n    if m['type'] == 'reset':\n        \
         print(json.dumps({{'type': 'ready'}}), flush=True)\n    elif m['type'] == 'step':\n        print({answer}, flush=True)\n    \
         else:\n        break\n"
    );
    format!("process:python3 {}", write_policy(dir, name, &text).display())
}

#[test]
fn programs_that_answer_wrongly_are_not_ready_and_a_good_one_is() {
    let dir = tempdir().unwrap();
    let good = answering(dir.path(), "good.py", "json.dumps({'heading_deg': 12.0})");
    let report = report(&check(&good, &[]));
    assert_eq!(report["ready"], true, "{report}");
    not_ready(&check(&answering(dir.path(), "garbage.py", "'not json at all'"), &[]), &["unparseable answer"]);
    not_ready(&check(&answering(dir.path(), "shape.py", "json.dumps({'speed': 3})"), &[]), &["wrong answer shape"]);
    not_ready(&check(&answering(dir.path(), "nan.py", "'{\"heading_deg\": NaN}'"), &[]), &["heading_deg"]);
    let slow = answering(dir.path(), "slow.py", "__import__('time').sleep(5) or json.dumps({'heading_deg': 0})");
    not_ready(&check(&slow, &["--step-timeout", "1"]), &["no answer within 1 s"]);
    not_ready(&check("process:/nonexistent/program", &[]), &["/nonexistent/program"]);
}

#[test]
fn hostile_programs_are_not_ready_with_what_the_sandbox_stopped() {
    assert!(uavnav::adapter::sandbox::find_program("bwrap").is_some(), "scripts/setup.sh installs bubblewrap");
    let dir = tempdir().unwrap();
    let outside = dir.path().join("escaped.txt");
    for (mode, target, error) in [
        ("write", outside.to_str().unwrap(), "PermissionError"),
        ("socket", "9", "BLOCKED socket"),
        ("fork", "", "BlockingIOError"),
        ("allocate", "", "MemoryError"),
    ] {
        let model = crate::sandbox::hostile(dir.path(), mode, target);
        let report = not_ready(&check(&model, &[]), &["exited", error]);
        assert_eq!(report["findings"][0]["what"], "sandbox", "{report}");
    }
    assert!(!outside.exists());
    let spin = crate::sandbox::hostile(dir.path(), "spin", "");
    not_ready(&check(&spin, &["--policy-cpu", "1"]), &["CPU time limit"]);
}
