//! `--dtype` reaches the model: a server started in bf16 serves it and says so in /v1/model, with
//! half the frame-feature bytes of f32; in q8_0 (the LLM's block linears quantised, the rest bf16)
//! it says q8_0, with bf16's frame features.

mod common;

use common::{TestServer, test_config};
use navheads_model::{DeviceChoice, LoadOptions, Precision};
use navheads_server::ServeConfig;

fn model_info(precision: Precision) -> serde_json::Value {
    let t = TestServer::start(ServeConfig {
        load: LoadOptions::new(DeviceChoice::Cpu, Some(precision)).unwrap(),
        ..test_config()
    });
    let (status, model) = t.get("/v1/model");
    assert_eq!(status, 200, "{model}");
    model
}

#[test]
fn v1_model_reports_the_dtype_and_device_the_server_runs() {
    let f32_model = model_info(Precision::F32);
    let bf16_model = model_info(Precision::Bf16);
    assert_eq!(
        (&f32_model["dtype"], &f32_model["device"]),
        (&"f32".into(), &"cpu".into())
    );
    assert_eq!(
        (&bf16_model["dtype"], &bf16_model["device"]),
        (&"bf16".into(), &"cpu".into())
    );
    assert_eq!(
        bf16_model["frame_bytes"].as_u64().unwrap() * 2,
        f32_model["frame_bytes"].as_u64().unwrap()
    );
    let q8_model = model_info(Precision::Q8_0);
    assert_eq!(
        (&q8_model["dtype"], &q8_model["device"]),
        (&"q8_0".into(), &"cpu".into())
    );
    assert_eq!(q8_model["frame_bytes"], bf16_model["frame_bytes"]);
}

#[test]
fn cuda_without_a_gpu_is_an_error_that_names_the_way_out() {
    if cfg!(feature = "cuda") && LoadOptions::new(DeviceChoice::Cuda, None).is_ok() {
        return; // a GPU is there: nothing to refuse
    }
    let err = LoadOptions::new(DeviceChoice::Cuda, None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("--device cpu"), "{err}");
}
