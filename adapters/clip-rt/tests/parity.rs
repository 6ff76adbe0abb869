//! Golden values from the reference (scripts/gen_clip_rt_fixtures.py, open_clip 2.24.0 on PyTorch CPU):
//! the tiny CLIP-RT+ loaded from open_clip's files matches open_clip's image and text features and
//! CLIP-RT+'s actions to 1e-4, MAQ's actions and gates likewise, and the tokenizer gives open_clip's ids
//! exactly.

mod support;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use maq::{Batch, ComputeDtype, MixtureConfig, Policy, QueryConfig, RouterConfig};
use maq_clip_rt::preprocess::{normalize_pixels, resize_images};
use maq_clip_rt::{
    ClipRtBuilders, ClipRtCheckpoint, ClipRtConfig, ClipRtInputs, ClipRtLoadOptions, ClipRtModel, ClipRtPolicy, ClipTokenizer, ResizeMode,
};
use support::*;

const TOL: f32 = 1e-4;

fn ids_of(v: &serde_json::Value) -> Vec<Vec<u32>> {
    v.as_array().unwrap().iter().map(|row| row.as_array().unwrap().iter().map(|i| i.as_u64().unwrap() as u32).collect()).collect()
}

#[test]
fn fixture_geometry_is_the_tiny_preset() {
    let dir = checkpoint_dir();
    let ckpt = ClipRtCheckpoint::open(dir.path(), &ClipRtLoadOptions::default()).unwrap();
    let tiny = ClipRtConfig::tiny();
    let c = &ckpt.config;
    assert_eq!((&c.vision, &c.text, c.embed_dim, c.quick_gelu), (&tiny.vision, &tiny.text, tiny.embed_dim, tiny.quick_gelu));
    assert_eq!(
        (c.chunk_size, c.action_dim, c.head_hidden_dim, c.head_blocks),
        (tiny.chunk_size, tiny.action_dim, tiny.head_hidden_dim, tiny.head_blocks)
    );
    assert!(ckpt.has_decoder);
    assert_eq!(ckpt.tokenizer.source(), Some(dir.path().join("tokenizer.json").as_path()));
}

/// open_clip's ids for the LIBERO prompt of every instruction and for 150 ASCII strings, from the
/// checkpoint's tokenizer.json and the bundled one (the same file).
#[test]
fn token_ids_equal_open_clips() {
    let ids = token_ids();
    let template = ids["template"].as_str().unwrap();
    assert_eq!(template, ClipRtConfig::tiny().prompt_template);
    for tokenizer in [ClipTokenizer::bundled().unwrap(), ClipTokenizer::from_file(&fixture("checkpoint/tokenizer.json")).unwrap()] {
        for (instruction, want) in ids["instructions"].as_array().unwrap().iter().zip(ids_of(&ids["prompt_ids"])) {
            let prompt = ClipRtConfig::tiny().prompt(instruction.as_str().unwrap());
            assert_eq!(tokenizer.encode(&prompt, 77).unwrap(), want, "{prompt:?}");
        }
        let strings = ids["strings"].as_array().unwrap();
        for (s, want) in strings.iter().zip(ids_of(&ids["string_ids"])) {
            assert_eq!(tokenizer.encode(s.as_str().unwrap(), 77).unwrap(), want, "{s:?}");
        }
        assert_eq!(strings.len(), 150);
    }
    assert_eq!(std::fs::read_to_string(fixture("checkpoint/tokenizer.json")).unwrap(), maq_clip_rt::tokenizer::BUNDLED_TOKENIZER_JSON);
}

fn normalized_images(e: &HashMap<String, Tensor>) -> Tensor {
    let c = ClipRtConfig::tiny();
    normalize_pixels(&e["images"], c.pixel_mean, c.pixel_std).unwrap()
}

fn batch_ids(e: &HashMap<String, Tensor>) -> Vec<Vec<u32>> {
    e["token_ids"].to_dtype(DType::U32).unwrap().to_vec2::<u32>().unwrap()
}

#[test]
fn features_match_open_clip() {
    let dir = checkpoint_dir();
    let e = expected();
    let policy = ClipRtPolicy::from_checkpoint(dir.path(), &ClipRtLoadOptions::default(), ComputeDtype::F32, &Device::Cpu).unwrap();
    let net = policy.network();
    assert_close("image features", &net.encode_image(&normalized_images(&e), None).unwrap(), &e["image_features"], TOL);
    assert_close("text features", &net.encode_text(&batch_ids(&e), None).unwrap(), &e["text_features"], TOL);
    let all = ids_of(&token_ids()["prompt_ids"]);
    assert_close("text features, every prompt", &net.encode_text(&all, None).unwrap(), &e["all_text_features"], TOL);
}

/// The whole policy from raw inputs: [0, 1] pixels and instruction strings, through the prompt template,
/// the tokenizer, OpenAI CLIP's normalization, the towers, the decoder and the head.
#[test]
fn actions_match_clip_rt_from_the_pickle_and_the_training_checkpoint() {
    let e = expected();
    let batch = Batch::new().with("observation.images.agentview", e["images"].clone());
    let batch = Batch { instructions: batch_instructions(), ..batch };
    let dir = checkpoint_dir();
    let policy = ClipRtPolicy::from_checkpoint(dir.path(), &ClipRtLoadOptions::default(), ComputeDtype::F32, &Device::Cpu).unwrap();
    let maq::Prediction { actions, routing } = policy.predict(&batch).unwrap();
    assert!(routing.is_none());
    assert_close("actions (open_clip_pytorch_model.bin)", &actions, &e["actions"], TOL);
    // open_clip's training checkpoint: {"epoch", "name", "state_dict" (module.-prefixed), "optimizer"}, no config.
    let run = tempfile::tempdir().unwrap();
    gunzip(&fixture("epoch_1.pt.gz"), &run.path().join("epoch_1.pt"));
    assert!(maq_clip_rt::is_clip_rt_checkpoint(run.path()));
    let options = ClipRtLoadOptions { preset: Some(ClipRtConfig::tiny()), ..Default::default() };
    let from_run = ClipRtPolicy::from_checkpoint(run.path(), &options, ComputeDtype::F32, &Device::Cpu).unwrap();
    assert_close("actions (epoch_1.pt)", &from_run.predict(&batch).unwrap().actions, &e["actions"], TOL);
    // Without a config or a preset the geometry is LIBERO's, and the error says so.
    let err = ClipRtPolicy::from_checkpoint(run.path(), &ClipRtLoadOptions::default(), ComputeDtype::F32, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("epoch_1.pt") && err.contains("no open_clip_config.json") && err.contains("the model expects [1024]"), "{err}");
}

/// A Mixture of Action Queries (N = 4, token preserving router over [img_feat, inst_feat]) in place of
/// the pad tokens, with the reference's query and router tensors.
#[test]
fn maq_actions_and_gates_match_the_reference_mixture() {
    let dir = checkpoint_dir();
    let e = expected();
    let ckpt = ClipRtCheckpoint::open(dir.path(), &ClipRtLoadOptions::default()).unwrap();
    let mut tensors = ckpt.f32_tensors(&Device::Cpu).unwrap();
    for (k, v) in &e {
        if let Some(name) = k.strip_prefix("maq.action_queries.") {
            tensors.insert(format!("action_queries.{name}"), v.clone());
        }
    }
    let mut cfg = ckpt.config.clone();
    cfg.queries = QueryConfig::Mixture(MixtureConfig::new(4, RouterConfig::TokenPreserving { num_tokens: 2, hidden_dim: None }));
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    let net = ClipRtModel::new(&cfg, ClipRtBuilders::single(vb), None).unwrap();
    let pixels = normalized_images(&e);
    let ids = batch_ids(&e);
    let out = net.forward(&ClipRtInputs { pixel_values: &pixels, token_ids: &ids }, None, None).unwrap();
    let routing = out.query.routing.expect("MAQ routes");
    assert_close("MAQ gates", &routing.gates, &e["maq.gates"], TOL);
    assert_close("MAQ actions", &out.actions, &e["maq_actions"], TOL);
    assert!(max_diff(&out.actions, &e["actions"]) > 1e-2, "the mixed queries change the actions");
}

/// torchvision's `Resize(28, BICUBIC, antialias=True)` + `CenterCrop(28)` on float tensors, shrinking and
/// enlarging.
#[test]
fn resize_matches_torchvision() {
    let e = expected();
    for case in ["down", "up"] {
        let ours = resize_images(&e[&format!("resize.{case}.input")], 28, ResizeMode::Shortest).unwrap();
        assert_close(&format!("resize {case}"), &ours, &e[&format!("resize.{case}.output")], 1e-5);
    }
}
