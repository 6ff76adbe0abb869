//! Golden values from the PyTorch reference (scripts/gen_oft_fixtures.py): timm's DINOv2-reg4 and SigLIP
//! towers, transformers' Llama with a bidirectional mask, and the whole tiny OpenVLA-OFT assembled as
//! modeling_prismatic.py's `predict_action` does (zero placeholders and MAQ), matched to 1e-4.

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use maq::{MixtureConfig, QueryConfig};
use maq_openvla_oft::llama::Llama;
use maq_openvla_oft::vit::VisionTransformer;
use maq_openvla_oft::{fuse_camera_images, OftConfig, OftInputs, OftModel};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/openvla_oft").join(name)
}

fn load(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name), &Device::Cpu).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Tensors under `prefix.`, with the prefix removed.
fn section(all: &HashMap<String, Tensor>, prefix: &str) -> HashMap<String, Tensor> {
    all.iter().filter_map(|(k, v)| k.strip_prefix(&format!("{prefix}.")).map(|n| (n.to_string(), v.clone()))).collect()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

fn assert_close(what: &str, ours: &Tensor, reference: &Tensor) {
    let d = max_diff(ours, reference);
    assert!(d <= 1e-4, "{what}: max |Δ| = {d:e} > 1e-4");
    // A match must not be vacuous.
    let scale = reference.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(scale > 1e-3, "{what}: the reference is all ~zero ({scale})");
}

fn weights() -> HashMap<String, Tensor> {
    section(&load("tiny_model.safetensors"), "weights")
}

#[test]
fn fixture_geometry_is_the_tiny_preset() {
    let bytes = std::fs::read(fixture("tiny_model.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let g: serde_json::Value = serde_json::from_str(&meta.metadata().as_ref().unwrap()["geometry"]).unwrap();
    let c = OftConfig::tiny();
    let tower = |v: &serde_json::Value, t: &maq_openvla_oft::VitConfig| {
        assert_eq!(
            (v["width"].as_u64(), v["depth"].as_u64(), v["heads"].as_u64(), v["mlp_hidden"].as_u64()),
            (Some(t.width as u64), Some(t.depth as u64), Some(t.num_heads as u64), Some(t.mlp_hidden as u64))
        );
        assert_eq!((g["image_size"].as_u64(), g["patch_size"].as_u64()), (Some(t.image_size as u64), Some(t.patch_size as u64)));
    };
    tower(&g["dino"], &c.dino);
    tower(&g["siglip"], &c.siglip);
    let l = &g["llm"];
    assert_eq!(l["hidden"], c.llm.hidden_size);
    assert_eq!(l["intermediate"], c.llm.intermediate_size);
    assert_eq!(l["layers"], c.llm.num_hidden_layers);
    assert_eq!(l["heads"], c.llm.num_attention_heads);
    assert_eq!(l["kv_heads"], c.llm.num_key_value_heads);
    assert_eq!(l["vocab"], c.llm.vocab_size);
    assert_eq!(g["num_images"], c.num_images());
    assert_eq!(g["proprio_dim"], c.proprio_dim.unwrap());
    assert_eq!((g["chunk"].as_u64(), g["action_dim"].as_u64()), (Some(c.chunk_size as u64), Some(c.action_dim as u64)));
    assert_eq!((g["head_hidden"].as_u64(), g["head_blocks"].as_u64()), (Some(c.head_hidden_dim as u64), Some(c.head_blocks as u64)));
    assert_eq!((g["bos"].as_u64(), g["stop"].as_u64(), g["pad"].as_u64()), (Some(1), Some(2), Some(0)));
    assert_eq!(g["suffix"].as_u64(), c.prompt.prompt_suffix_token_id.map(u64::from));
}

#[test]
fn vision_towers_match_timm() {
    let io = load("vit.safetensors");
    let vb = VarBuilder::from_tensors(weights(), DType::F32, &Device::Cpu);
    let cfg = OftConfig::tiny();
    let dino = VisionTransformer::new(&cfg.dino, None, vb.pp("vision_backbone.featurizer"), None).unwrap();
    let siglip = VisionTransformer::new(&cfg.siglip, None, vb.pp("vision_backbone.fused_featurizer"), None).unwrap();
    assert_close("DINOv2-reg4 patch features", &dino.forward(&io["input"], None, None).unwrap(), &io["dino.output"]);
    assert_close("SigLIP patch features", &siglip.forward(&io["input"], None, None).unwrap(), &io["siglip.output"]);
}

#[test]
fn llama_matches_transformers_with_a_bidirectional_mask() {
    let io = load("llama.safetensors");
    let vb = VarBuilder::from_tensors(weights(), DType::F32, &Device::Cpu);
    let llm = Llama::new(&OftConfig::tiny().llm, vb.pp("language_model"), None).unwrap();
    let hidden = llm.forward_embeds(&io["input"], &io["valid"], None).unwrap();
    assert_close("final hidden states", &hidden, &io["output"]);
}

fn reference_inputs(io: &HashMap<String, Tensor>, cfg: &OftConfig) -> (Tensor, Vec<Vec<u32>>) {
    let raw = &io["raw_images"]; // (B, n, 3, S, S)
    let images: Vec<Tensor> = (0..cfg.num_images()).map(|i| raw.narrow(1, i, 1).unwrap().squeeze(1).unwrap()).collect();
    let pixels = fuse_camera_images(cfg, &images).unwrap();
    let prompts = (0..2).map(|i| io[&format!("prompt.{i}")].to_dtype(DType::U32).unwrap().to_vec1::<u32>().unwrap()).collect();
    (pixels, prompts)
}

#[test]
fn tiny_openvla_oft_matches_the_reference_assembly() {
    let all = load("tiny_model.safetensors");
    let io = section(&all, "io");
    let cfg = OftConfig::tiny();
    let vb = VarBuilder::from_tensors(weights(), DType::F32, &Device::Cpu);
    let model = OftModel::new(&cfg, vb, None).unwrap();
    let (pixels, prompts) = reference_inputs(&io, &cfg);
    let out = model.forward(&OftInputs { pixel_values: &pixels, proprio: Some(&io["proprio"]), prompt_ids: &prompts }, None, None).unwrap();
    assert_close("hidden states read by the head", &out.action_hidden_states, &io["action_hidden_states"]);
    assert_close("action chunk", &out.actions, &io["actions"]);
    assert!(out.query.routing.is_none());
}

#[test]
fn tiny_maq_oft_matches_the_reference_mixture() {
    let all = load("tiny_model.safetensors");
    let io = section(&all, "io");
    let mut cfg = OftConfig::tiny();
    let n: usize = 3;
    cfg.queries = cfg.mixture_of_action_queries(n);
    if let QueryConfig::Mixture(MixtureConfig { temperature, .. }) = &cfg.queries {
        assert_eq!(temperature.inference(), 0.5, "the generator mixes at τ = 0.5");
    }
    let mut tensors = weights();
    tensors.extend(section(&all, "maq"));
    let model = OftModel::new(&cfg, VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu), None).unwrap();
    let (pixels, prompts) = reference_inputs(&io, &cfg);
    let out = model.forward(&OftInputs { pixel_values: &pixels, proprio: Some(&io["proprio"]), prompt_ids: &prompts }, None, None).unwrap();
    assert_close("MAQ action chunk", &out.actions, &io["maq_actions"]);
    assert!(max_diff(&out.actions, &io["actions"]) > 1e-3, "the mixed query must change the chunk");
    let gates = out.query.routing.expect("MAQ routes").gates;
    assert_eq!(gates.dims(), [2, n]);
}
