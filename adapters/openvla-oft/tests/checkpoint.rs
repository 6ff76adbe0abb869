//! Loading OpenVLA-OFT's Hugging Face checkpoint layout, against the tiny checkpoint and reference outputs of
//! scripts/gen_oft_checkpoint.py (PyTorch / PEFT / transformers / TensorFlow on CPU), and the FiLM (OFT+) one
//! of scripts/gen_oft_film_checkpoint.py.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use maq::{Batch, ComputeDtype};
use maq_openvla_oft::preprocess::{center_crop, prepare_images, resize_lanczos3, RgbImage};
use maq_openvla_oft::{load_checkpoint, BoundsNormalization, HfLoadOptions, OftConfig, OftPolicy, PromptTokenizer};

const UNNORM_KEY: &str = "libero_spatial_no_noops";

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/openvla_oft_ckpt")
}

fn checkpoint_dir() -> PathBuf {
    fixtures().join("checkpoint")
}

fn film_fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/openvla_oft_film_ckpt")
}

fn film_dir() -> PathBuf {
    film_fixtures().join("checkpoint")
}

const FILM_PICKLE: &str = "vision_backbone--150000_checkpoint.pt";

fn options(apply_lora_adapter: bool) -> HfLoadOptions {
    HfLoadOptions { preset: Some(OftConfig::tiny()), unnorm_key: Some(UNNORM_KEY.into()), apply_lora_adapter, normalization: None }
}

fn reference() -> (HashMap<String, Tensor>, Vec<String>) {
    read_reference(&fixtures())
}

fn read_reference(root: &Path) -> (HashMap<String, Tensor>, Vec<String>) {
    let path = root.join("reference.safetensors");
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let instructions: Vec<String> = serde_json::from_str(&meta.metadata().as_ref().unwrap()["instructions"]).unwrap();
    (tensors, instructions)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

fn predict(policy: &OftPolicy, reference: &HashMap<String, Tensor>, instructions: &[String]) -> Tensor {
    let raw = &reference["raw_images"]; // (B, cameras, 3, S, S)
    let mut batch = Batch::new();
    for (i, camera) in policy.config().cameras.iter().enumerate() {
        batch.tensors.insert(camera.clone(), raw.narrow(1, i, 1).unwrap().squeeze(1).unwrap());
    }
    batch.tensors.insert("observation.state".into(), reference["proprio"].clone());
    batch.instructions = instructions.to_vec();
    policy.predict_chunk(&batch).unwrap()
}

#[test]
fn tiny_hf_checkpoint_reproduces_the_reference_actions_and_tokens() {
    let (reference, instructions) = reference();
    let policy = OftPolicy::from_hf_checkpoint(&checkpoint_dir(), &options(false), ComputeDtype::F32, &Device::Cpu).unwrap();
    let cfg = policy.config();
    // What the HF files do not say came from the preset; the rest from the tensors.
    assert_eq!((cfg.chunk_size, cfg.action_dim, cfg.proprio_dim, cfg.llm.vocab_size, cfg.use_film), (3, 4, Some(5), 128, false));
    for (i, instruction) in instructions.iter().enumerate() {
        let want: Vec<u32> = reference[&format!("prompt_ids.{i}")].to_vec1::<i64>().unwrap().into_iter().map(|x| x as u32).collect();
        let ids =
            maq_openvla_oft::HfTokenizer::from_file(&checkpoint_dir().join("tokenizer.json")).unwrap().encode_prompt(instruction).unwrap();
        assert_eq!(ids, want, "token ids of {instruction:?}");
    }
    // Both samples in one padded batch; the reference ran them one at a time (batch 1, as OFT's eval does).
    let actions = predict(&policy, &reference, &instructions);
    let diff = max_abs_diff(&actions, &reference["actions"]);
    assert!(diff <= 1e-4, "un-normalized actions differ from the reference by {diff}");

    let with_lora = OftPolicy::from_hf_checkpoint(&checkpoint_dir(), &options(true), ComputeDtype::F32, &Device::Cpu).unwrap();
    let actions = predict(&with_lora, &reference, &instructions);
    let diff = max_abs_diff(&actions, &reference["actions_with_lora_adapter"]);
    assert!(diff <= 1e-4, "actions with the PEFT adapter differ from PEFT's by {diff}");
}

#[test]
fn weights_load_in_the_requested_dtype() {
    for dtype in [DType::BF16, DType::F16, DType::F32] {
        let ckpt = load_checkpoint(&checkpoint_dir(), &options(false), dtype, &Device::Cpu).unwrap();
        let t = ckpt.weights.get((128, 32), "language_model.model.embed_tokens.weight").unwrap();
        assert_eq!(t.dtype(), dtype);
        let head = ckpt.weights.get((4, 32), "action_head.model.fc2.weight").unwrap();
        assert_eq!(head.dtype(), DType::F32, "the modules trained in full (the .pt heads) stay f32 master weights");
        assert!(ckpt.lora_adapter.is_none(), "the merged shards need no adapter: it is read only when applied");
        assert_eq!(ckpt.statistics.unnorm_key, UNNORM_KEY);
        assert_eq!(ckpt.statistics.action.mask, vec![true, true, true, false]);
    }
    // 4-d actions: q01/q99 by default (BOUNDS_Q99); min/max (ALOHA's BOUNDS) when asked for.
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(checkpoint_dir().join("dataset_statistics.json")).unwrap()).unwrap();
    let values = |stat: &str| -> Vec<f32> {
        json[UNNORM_KEY]["action"][stat].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect()
    };
    let ckpt = load_checkpoint(&checkpoint_dir(), &options(false), DType::F32, &Device::Cpu).unwrap();
    assert_eq!((ckpt.statistics.normalization, &ckpt.statistics.action.low), (BoundsNormalization::Quantiles, &values("q01")));
    let min_max = HfLoadOptions { normalization: Some(BoundsNormalization::MinMax), ..options(false) };
    let ckpt = load_checkpoint(&checkpoint_dir(), &min_max, DType::F32, &Device::Cpu).unwrap();
    assert_eq!((&ckpt.statistics.action.low, &ckpt.statistics.action.high), (&values("min"), &values("max")));
}

/// A copy of the fixture checkpoint to break.
fn scratch() -> tempfile::TempDir {
    scratch_of(&checkpoint_dir())
}

/// A copy of checkpoint directory `from` (and its `lora_adapter/`, if any).
fn scratch_of(from: &Path) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let copy = |from: &Path, to: &Path| {
        for entry in std::fs::read_dir(from).unwrap() {
            let p = entry.unwrap().path();
            if p.is_file() {
                std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
            }
        }
    };
    copy(from, dir.path());
    if from.join("lora_adapter").is_dir() {
        std::fs::create_dir(dir.path().join("lora_adapter")).unwrap();
        copy(&from.join("lora_adapter"), &dir.path().join("lora_adapter"));
    }
    dir
}

fn load_error(dir: &Path, options: &HfLoadOptions) -> String {
    match load_checkpoint(dir, options, DType::F32, &Device::Cpu) {
        Ok(_) => panic!("loading {} must fail", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_checkpoints_are_rejected_with_the_file_and_key() {
    let opts = options(false);
    // Statistics of two datasets: unnorm_key must choose, and a wrong one lists the keys.
    let err = load_error(&checkpoint_dir(), &HfLoadOptions { unnorm_key: None, ..opts.clone() });
    assert!(err.contains("unnorm_key") && err.contains("libero_object_no_noops"), "{err}");
    let err = load_error(&checkpoint_dir(), &HfLoadOptions { unnorm_key: Some("bridge".into()), ..opts.clone() });
    assert!(err.contains("'bridge'") && err.contains(UNNORM_KEY), "{err}");
    // Without a preset the chunk length cannot be known for 4-d actions.
    let err = load_error(&checkpoint_dir(), &HfLoadOptions { preset: None, ..opts.clone() });
    assert!(err.contains("4-d actions") && err.contains("preset"), "{err}");

    let dir = scratch();
    let shard = dir.path().join("model-00002-of-00002.safetensors");
    let bytes = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_error(dir.path(), &opts);
    assert!(err.contains("model-00002-of-00002.safetensors"), "a truncated shard is named: {err}");
    std::fs::remove_file(&shard).unwrap();
    let err = load_error(dir.path(), &opts);
    assert!(err.contains("model-00002-of-00002.safetensors") && err.contains("missing"), "{err}");
    std::fs::write(&shard, &bytes).unwrap();

    // A tensor the index lists in another shard than the one holding it.
    let index_path = dir.path().join("model.safetensors.index.json");
    let index = std::fs::read_to_string(&index_path).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&index).unwrap();
    let name = "language_model.model.norm.weight";
    let listed = v["weight_map"][name].as_str().unwrap().to_string();
    let other = if listed.contains("00001") { "model-00002-of-00002.safetensors" } else { "model-00001-of-00002.safetensors" };
    v["weight_map"][name] = other.into();
    std::fs::write(&index_path, v.to_string()).unwrap();
    let err = load_error(dir.path(), &opts);
    assert!(err.contains(name) && err.contains(other), "{err}");
    std::fs::write(&index_path, index).unwrap();

    // The head's pickle without a tensor, then a mis-shaped config (more layers than the shards hold).
    let head = dir.path().join("action_head--150000_checkpoint.pt");
    let head_bytes = std::fs::read(&head).unwrap();
    std::fs::write(&head, b"not a zip").unwrap();
    let err = load_error(dir.path(), &opts);
    assert!(err.contains("action_head--150000_checkpoint.pt"), "{err}");
    std::fs::write(&head, head_bytes).unwrap();
    let mut preset = OftConfig::tiny();
    preset.dino.num_heads = 3;
    let err = load_error(dir.path(), &HfLoadOptions { preset: Some(preset), ..opts.clone() });
    assert!(err.contains("heads"), "{err}");

    std::fs::remove_file(dir.path().join("tokenizer.json")).unwrap();
    let err = load_error(dir.path(), &opts);
    assert!(err.contains("tokenizer.json") && err.contains("missing"), "{err}");
    assert!(load_error(&dir.path().join("nope"), &opts).contains("not a checkpoint directory"));
}

#[test]
fn preprocessing_matches_tensorflow() {
    let path = fixtures().join("preprocess.safetensors");
    let t = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let image = |name: &str| {
        let x = &t[name];
        let (h, w, _) = x.dims3().unwrap();
        RgbImage::new(h, w, x.flatten_all().unwrap().to_vec1::<u8>().unwrap()).unwrap()
    };
    let mismatches = |a: &RgbImage, b: &RgbImage| -> (usize, u8) {
        let d: Vec<u8> = a.pixels.iter().zip(&b.pixels).map(|(x, y)| x.abs_diff(*y)).collect();
        (d.iter().filter(|&&x| x > 0).count(), d.into_iter().max().unwrap_or(0))
    };
    for case in ["down", "up"] {
        let want = image(&format!("{case}.resized"));
        let got = resize_lanczos3(&image(&format!("{case}.input")), want.height, want.width).unwrap();
        // Same kernels, spans, f32 arithmetic and rounding as TensorFlow: identical bytes (measured), no tolerance.
        let (n, max) = mismatches(&got, &want);
        assert!(n == 0, "{case}: resize (max diff {max}) differs in {n} values, by up to {max}");
        // The batch entry point: (B, 3, H, W) in [0, 1] → resized, cropped, back in [0, 1].
        let input = t[&format!("{case}.input")].permute((2, 0, 1)).unwrap().unsqueeze(0).unwrap();
        let batch = prepare_images(&(input.to_dtype(DType::F32).unwrap() / 255.0).unwrap(), want.height, true).unwrap();
        let expected = t[&format!("{case}.cropped")].permute((2, 0, 1)).unwrap().to_dtype(DType::F32).unwrap();
        assert!(max_abs_diff(&batch.squeeze(0).unwrap(), &(expected / 255.0).unwrap()) < 1e-6, "{case}: prepare_images");
        let crop = center_crop(&want, 0.9).unwrap();
        let (n, max) = mismatches(&crop, &image(&format!("{case}.cropped")));
        assert!(n == 0, "{case}: center (max diff {max}) crop differs in {n} values, by up to {max}");
    }
}

#[test]
fn a_single_model_safetensors_loads_and_bad_tensors_are_named() {
    let (reference, instructions) = reference();
    let dir = scratch();
    let mut all: HashMap<String, Tensor> = HashMap::new();
    for shard in ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"] {
        all.extend(candle_core::safetensors::load(dir.path().join(shard), &Device::Cpu).unwrap());
        std::fs::remove_file(dir.path().join(shard)).unwrap();
    }
    std::fs::remove_file(dir.path().join("model.safetensors.index.json")).unwrap();
    let single = dir.path().join("model.safetensors");
    let save = |tensors: &HashMap<String, Tensor>| candle_core::safetensors::save(tensors, &single).unwrap();
    save(&all);
    let policy = OftPolicy::from_hf_checkpoint(dir.path(), &options(false), ComputeDtype::F32, &Device::Cpu).unwrap();
    let diff = max_abs_diff(&predict(&policy, &reference, &instructions), &reference["actions"]);
    assert!(diff <= 1e-4, "one model.safetensors: {diff}");

    let mut extra = all.clone();
    extra.insert("vision_backbone.featurizer.extra_token".into(), Tensor::zeros((2, 2), DType::BF16, &Device::Cpu).unwrap());
    save(&extra);
    let err = load_error(dir.path(), &options(false));
    assert!(err.contains("model.safetensors") && err.contains("unexpected tensor 'vision_backbone.featurizer.extra_token'"), "{err}");

    let mut misshaped = all.clone();
    misshaped.insert("projector.fc3.bias".into(), Tensor::zeros(31, DType::BF16, &Device::Cpu).unwrap());
    save(&misshaped);
    let err = load_error(dir.path(), &options(false));
    assert!(err.contains("'projector.fc3.bias' has shape [31], expected [32]"), "{err}");

    let mut missing = all;
    missing.remove("language_model.model.norm.weight");
    save(&missing);
    let err = load_error(dir.path(), &options(false));
    assert!(err.contains("missing tensor 'language_model.model.norm.weight'"), "{err}");
}

#[test]
fn film_checkpoint_reproduces_the_reference_actions() {
    let (reference, instructions) = read_reference(&film_fixtures());
    // The tiny preset only gives the head counts, chunk length and cameras; FiLM comes from the
    // vision_backbone pickle, also when the preset says otherwise.
    let mut preset = OftConfig::tiny();
    preset.use_film = false;
    let opts = HfLoadOptions { preset: Some(preset), ..options(false) };
    let policy = OftPolicy::from_hf_checkpoint(&film_dir(), &opts, ComputeDtype::F32, &Device::Cpu).unwrap();
    let cfg = policy.config();
    assert!(cfg.use_film, "a vision_backbone--*_checkpoint.pt turns FiLM on");
    assert_eq!((cfg.dino.width, cfg.siglip.width, cfg.dino.depth), (16, 16, 3), "widths from the tensors");
    let diff = max_abs_diff(&predict(&policy, &reference, &instructions), &reference["actions"]);
    println!("FiLM checkpoint: max |Δ| {diff:e} against the reference's actions");
    assert!(diff <= 1e-4, "FiLM actions differ from the reference by {diff}");

    // bf16: the merged vision weights in bf16 (the FiLM projections stay f32), within bf16's drift.
    let half = OftPolicy::from_hf_checkpoint(&film_dir(), &opts, ComputeDtype::Bf16, &Device::Cpu).unwrap();
    let actions = predict(&half, &reference, &instructions);
    let norm = |t: &Tensor| t.sqr().unwrap().sum_all().unwrap().sqrt().unwrap().to_scalar::<f32>().unwrap();
    let relative = norm(&(&actions - &reference["actions"]).unwrap()) / norm(&reference["actions"]);
    assert!(relative < 1.0 / 16.0, "bf16 FiLM actions are {relative} (relative L2) from the reference");
    let ckpt = load_checkpoint(&film_dir(), &opts, DType::BF16, &Device::Cpu).unwrap();
    assert_eq!(ckpt.weights.get((16, 32), "vision_backbone.featurizer.blocks.0.scale.weight").unwrap().dtype(), DType::F32);
    assert_eq!(ckpt.weights.get((48, 16), "vision_backbone.featurizer.blocks.0.attn.qkv.weight").unwrap().dtype(), DType::BF16);
}

/// `path` (a `torch.save` zip) with the key `from` renamed to `to` (as long, so that the pickle stays valid).
fn rename_in_pickle(path: &Path, from: &str, to: &str) {
    assert_eq!(from.len(), to.len());
    let mut archive = zip::ZipArchive::new(std::io::Cursor::new(std::fs::read(path).unwrap())).unwrap();
    let mut out = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    for i in 0..archive.len() {
        let name = archive.by_index(i).unwrap().name().unwrap().to_string();
        if name.ends_with("data.pkl") {
            let mut pickle = Vec::new();
            archive.by_index(i).unwrap().read_to_end(&mut pickle).unwrap();
            let at: Vec<usize> = pickle.windows(from.len()).enumerate().filter(|(_, w)| *w == from.as_bytes()).map(|(i, _)| i).collect();
            assert_eq!(at.len(), 1, "'{from}' once in the pickle");
            pickle[at[0]..at[0] + to.len()].copy_from_slice(to.as_bytes());
            let stored = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
            out.start_file(name, stored).unwrap();
            out.write_all(&pickle).unwrap();
        } else {
            out.raw_copy_file(archive.by_index_raw(i).unwrap()).unwrap();
        }
    }
    std::fs::write(path, out.finish().unwrap().into_inner()).unwrap();
}

#[test]
fn film_checkpoints_with_bad_keys_are_rejected_with_the_file_and_key() {
    let dir = scratch_of(&film_dir());
    let pt = dir.path().join(FILM_PICKLE);
    let original = std::fs::read(&pt).unwrap();
    let opts = options(false);
    // The rewritten archive itself loads: only the renamed key matters below.
    rename_in_pickle(&pt, "vision_backbone.featurizer.blocks.1.scale.weight", "vision_backbone.featurizer.blocks.1.scale.weight");
    load_checkpoint(dir.path(), &opts, DType::F32, &Device::Cpu).unwrap();
    for (from, to, want) in [
        // A FiLM projection under another name.
        ("vision_backbone.featurizer.blocks.1.scale.weight", "vision_backbone.featurizer.blocks.1.scalX.weight", "blocks.1.scalX.weight"),
        // A LoRA tensor of another kind than PEFT's lora_A / lora_B.
        ("fused_featurizer.blocks.0.block.attn.qkv.lora_B", "fused_featurizer.blocks.0.block.attn.qkv.lora_C", "qkv.lora_C.default.weight"),
        // A vision tensor of the shards that the file lacks (the reference loads the backbone whole from it).
        (
            "vision_backbone.fused_featurizer.pos_embed",
            "vision_backbone.fused_featurizer.pos_embeX",
            "'vision_backbone.fused_featurizer.pos_embed'",
        ),
        // FiLM's shift bias missing (renamed away).
        (
            "vision_backbone.featurizer.blocks.2.shift.bias",
            "vision_backbone.featurizer.blocks.2.shift.bia2",
            "missing tensor 'vision_backbone.featurizer.blocks.2.shift.bias'",
        ),
    ] {
        std::fs::write(&pt, &original).unwrap();
        rename_in_pickle(&pt, from, to);
        let err = load_error(dir.path(), &opts);
        assert!(err.contains(FILM_PICKLE) && err.contains(want), "{from} → {to}: {err}");
    }
    std::fs::write(&pt, &original).unwrap();
    rename_in_pickle(&pt, "fused_featurizer.blocks.0.block.attn.qkv.lora_A", "fused_featurizer.blocks.0.block.attn.qkv.lora_Z");
    let err = load_error(dir.path(), &opts);
    assert!(err.contains(FILM_PICKLE) && err.contains("qkv.lora_Z"), "{err}");
    // finetune.py's lora_adapter/ of a FiLM run names the wrapped vision modules: it is not applied.
    std::fs::write(&pt, &original).unwrap();
    std::fs::create_dir(dir.path().join("lora_adapter")).unwrap();
    let err = load_error(dir.path(), &options(true));
    assert!(err.contains("lora_adapter") && err.contains("FiLM"), "{err}");
    // Two FiLM pickles: which one the reference would load is ambiguous.
    std::fs::write(&pt, &original).unwrap();
    std::fs::write(dir.path().join("vision_backbone--200000_checkpoint.pt"), &original).unwrap();
    let err = load_error(dir.path(), &opts);
    assert!(err.contains("several vision_backbone checkpoints"), "{err}");
}
