//! A broken checkpoint is an error that names what is wrong, never a panic.

use std::path::Path;

use navheads_model::{LoadOptions, Navila, TinySpec, make_tiny};

fn tiny_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    make_tiny(dir.path(), &TinySpec::default()).unwrap();
    dir
}

fn load_err(dir: &Path) -> String {
    match Navila::load(dir.to_str().unwrap(), &LoadOptions::default()) {
        Ok(_) => panic!("a broken checkpoint loaded"),
        Err(e) => e.to_string(),
    }
}

fn edit_tensors(
    file: &Path,
    edit: impl FnOnce(&mut std::collections::HashMap<String, candle_core::Tensor>),
) {
    let mut tensors = candle_core::safetensors::load(file, &candle_core::Device::Cpu).unwrap();
    edit(&mut tensors);
    candle_core::safetensors::save(&tensors, file).unwrap();
}

fn edit_json(file: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(file, v.to_string()).unwrap();
}

#[test]
fn a_written_tiny_checkpoint_loads_and_matches_the_in_memory_one() {
    let dir = tiny_dir();
    let from_disk = Navila::load(dir.path().to_str().unwrap(), &LoadOptions::default()).unwrap();
    let in_memory = Navila::embedded_tiny().unwrap();
    let img = image::RgbImage::from_fn(40, 30, |x, y| image::Rgb([x as u8 * 5, y as u8 * 7, 99]));
    let a = from_disk.encode_frame(&img).unwrap();
    let b = in_memory.encode_frame(&img).unwrap();
    let diff: f32 = (a.tensor() - b.tensor())
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar()
        .unwrap();
    assert_eq!(diff, 0.0);
    let opts = navheads_model::StepOptions::default();
    let x = from_disk
        .step("Turn left at the hall.", &[a], &opts)
        .unwrap();
    let y = in_memory
        .step("Turn left at the hall.", &[b], &opts)
        .unwrap();
    assert_eq!(x.generated_token_ids, y.generated_token_ids);
    assert_eq!(x.prompt_token_ids, y.prompt_token_ids);
}

#[test]
fn missing_tensor_is_named_with_its_expected_shape() {
    let dir = tiny_dir();
    let name = "vision_model.encoder.layers.0.self_attn.q_proj.weight";
    edit_tensors(&dir.path().join("vision_tower/model.safetensors"), |t| {
        t.remove(name);
    });
    let err = load_err(dir.path());
    assert!(
        err.contains(name) && err.contains("[32, 32]") && err.contains("vision_tower/"),
        "{err}"
    );
}

#[test]
fn mis_shaped_tensor_is_named_with_both_shapes() {
    let dir = tiny_dir();
    edit_tensors(&dir.path().join("mm_projector/model.safetensors"), |t| {
        t.insert(
            "layers.2.weight".into(),
            candle_core::Tensor::zeros(
                (64, 100),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )
            .unwrap(),
        );
    });
    let err = load_err(dir.path());
    assert!(
        err.contains("layers.2.weight") && err.contains("[64, 100]") && err.contains("[64, 128]"),
        "{err}"
    );
}

#[test]
fn missing_config_field_and_unknown_projector_are_named() {
    let dir = tiny_dir();
    edit_json(&dir.path().join("llm/config.json"), |v| {
        v.as_object_mut().unwrap().remove("num_attention_heads");
    });
    let err = load_err(dir.path());
    assert!(
        err.contains("num_attention_heads") && err.contains("llm/config.json"),
        "{err}"
    );

    let dir = tiny_dir();
    edit_json(&dir.path().join("mm_projector/config.json"), |v| {
        v["mm_projector_type"] = "mlp2x_gelu".into();
    });
    let err = load_err(dir.path());
    assert!(
        err.contains("mlp2x_gelu") && err.contains("mlp_downsample"),
        "{err}"
    );
}

#[test]
fn missing_shard_and_wrong_vocabulary_are_reported() {
    let dir = tiny_dir();
    std::fs::remove_file(dir.path().join("llm/model-00002-of-00002.safetensors")).unwrap();
    let err = load_err(dir.path());
    assert!(err.contains("model-00002-of-00002.safetensors"), "{err}");

    let dir = tiny_dir();
    edit_tensors(
        &dir.path().join("llm/model-00001-of-00002.safetensors"),
        |t| {
            t.insert(
                "model.embed_tokens.weight".into(),
                candle_core::Tensor::zeros(
                    (10, 64),
                    candle_core::DType::F32,
                    &candle_core::Device::Cpu,
                )
                .unwrap(),
            );
        },
    );
    let err = load_err(dir.path());
    // The embedding defines the vocabulary; lm_head and the tokenizer must agree with it.
    assert!(
        err.contains("lm_head.weight") || err.contains("vocabulary"),
        "{err}"
    );
}

#[test]
fn a_source_that_is_neither_directory_nor_hub_id_is_refused() {
    let err = Navila::load("not a/valid/id", &LoadOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("neither a checkpoint directory nor a hub id"),
        "{err}"
    );
}
