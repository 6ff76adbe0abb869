//! LoRA layers against an adapter written by the real `peft` package (fixtures/peft, from
//! scripts/gen_core_fixtures.py), PEFT round trips and malformed adapter files.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use maq::train::{AdamW, AdamWConfig, ParamGroup};
use maq_lora::{adapter_tensors, load_adapter, save_adapter, LoraBuilder, LoraConfig, LoraLinear, TargetModules};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/peft")
}

/// TinyModel of the generator: head(relu(linear2(relu(linear1(x))))).
struct TinyModel {
    linear1: LoraLinear,
    linear2: LoraLinear,
    head: LoraLinear,
}

impl TinyModel {
    fn new(vb: VarBuilder, lora: Option<&LoraBuilder>) -> Result<Self> {
        let layer = vb.pp("encoder.layers.0");
        Ok(Self {
            linear1: LoraLinear::new(6, 8, true, layer.pp("linear1"), lora)?,
            linear2: LoraLinear::new(8, 6, true, layer.pp("linear2"), lora)?,
            head: LoraLinear::new(6, 3, true, vb.pp("head"), lora)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.linear1.forward(x)?.relu()?;
        let h = self.linear2.forward(&h)?.relu()?;
        Ok(self.head.forward(&h)?)
    }

    fn layers(&mut self) -> [&mut LoraLinear; 3] {
        [&mut self.linear1, &mut self.linear2, &mut self.head]
    }
}

fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
}

fn base_vb() -> Result<VarBuilder<'static>> {
    let base = candle_core::safetensors::load(fixtures().join("base.safetensors"), &Device::Cpu)?;
    Ok(VarBuilder::from_tensors(base, DType::F32, &Device::Cpu))
}

fn io() -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(fixtures().join("io.safetensors"), &Device::Cpu)?)
}

#[test]
fn adapter_written_by_peft_reproduces_its_outputs() -> Result<()> {
    let io = io()?;
    let adapter = load_adapter(&fixtures().join("adapter"), &Device::Cpu)?;
    assert_eq!(adapter.config.r, 4);
    assert_eq!(adapter.config.scale(), 2.0);
    assert_eq!(adapter.config.targets, TargetModules::Names(vec!["linear1".into(), "linear2".into()]));
    let lora = LoraBuilder::from_adapter(&adapter, DType::F32, &Device::Cpu)?;
    let mut model = TinyModel::new(base_vb()?, Some(&lora))?;
    lora.finish()?;
    assert_eq!(lora.adapted_modules(), vec!["encoder.layers.0.linear1", "encoder.layers.0.linear2"]);
    assert!(!model.head.has_adapter());

    let y = model.forward(&io["x"])?;
    let d = max_diff(&y, &io["y_lora"])?;
    assert!(d < 1e-5, "PEFT forward differs by {d}");
    assert!(max_diff(&y, &io["y_base"])? > 1e-2, "the fixture's adapter must change the output");

    for l in model.layers() {
        l.merge()?;
    }
    let d = max_diff(&model.forward(&io["x"])?, &io["y_merged"])?;
    assert!(d < 1e-5, "merged forward differs from PEFT's merge_and_unload by {d}");
    for l in model.layers() {
        if l.has_adapter() {
            l.unmerge()?;
        }
    }
    let d = max_diff(&model.forward(&io["x"])?, &io["y_lora"])?;
    assert!(d < 1e-5, "unmerge does not restore the adapter forward ({d})");

    let plain = TinyModel::new(base_vb()?, None)?;
    assert!(max_diff(&plain.forward(&io["x"])?, &io["y_base"])? < 1e-6);
    Ok(())
}

#[test]
fn fresh_adapter_is_identity_trains_and_round_trips() -> Result<()> {
    let io = io()?;
    let varmap = VarMap::new();
    let vb_lora = maq::params::seeded_var_builder(&varmap, 3, DType::F32, &Device::Cpu);
    let cfg = LoraConfig::new(2, 4.0, TargetModules::AllLinear);
    let lora = LoraBuilder::fresh(cfg.clone(), vb_lora)?;
    let model = TinyModel::new(base_vb()?, Some(&lora))?;
    assert_eq!(lora.adapted_modules().len(), 3, "all-linear adapts every linear layer");
    assert!(max_diff(&model.forward(&io["x"])?, &io["y_base"])? < 1e-6, "B = 0 must give the base output");

    // Train a few steps: every LoRA matrix must receive a gradient (A only once B is non-zero).
    let vars: Vec<(String, candle_core::Var)> = varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    assert_eq!(vars.len(), 6);
    let mut opt =
        AdamW::new(vec![ParamGroup { name: "lora".into(), lr: 1e-2, weight_decay: 0.0, vars: vars.clone() }], AdamWConfig::default())?;
    let target = (io["y_base"].clone() + 1.0)?;
    let mut last = None;
    for _ in 0..3 {
        let loss = (model.forward(&io["x"])? - &target)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        last = Some(
            vars.iter()
                .map(|(n, v)| {
                    (n.clone(), grads.get(v.as_tensor()).map(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap()))
                })
                .collect::<Vec<_>>(),
        );
        opt.step(&grads, 1.0)?;
    }
    for (name, g) in last.unwrap() {
        assert!(g.is_some_and(|g| g > 0.0), "{name} received no gradient");
    }

    let dir = tempfile::tempdir()?;
    save_adapter(dir.path(), &cfg, Some("tiny-model"), &adapter_tensors(&varmap))?;
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("adapter_config.json"))?)?;
    assert_eq!(config["peft_type"], "LORA");
    assert_eq!(config["target_modules"], "all-linear");
    let reloaded = load_adapter(dir.path(), &Device::Cpu)?;
    assert!(reloaded.tensors.keys().all(|k| k.starts_with("encoder.") || k.starts_with("head.")));
    let lora2 = LoraBuilder::from_adapter(&reloaded, DType::F32, &Device::Cpu)?;
    let model2 = TinyModel::new(base_vb()?, Some(&lora2))?;
    lora2.finish()?;
    let d = max_diff(&model.forward(&io["x"])?, &model2.forward(&io["x"])?)?;
    assert!(d < 1e-6, "reloaded adapter differs by {d}");
    Ok(())
}

fn copy_fixture_adapter() -> Result<tempfile::TempDir> {
    let dir = tempfile::tempdir()?;
    for f in ["adapter_config.json", "adapter_model.safetensors"] {
        std::fs::copy(fixtures().join("adapter").join(f), dir.path().join(f))?;
    }
    Ok(dir)
}

fn load_err(dir: &Path) -> String {
    match load_adapter(dir, &Device::Cpu) {
        Ok(_) => panic!("loading {} should fail", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn malformed_adapters_are_rejected_with_the_file_named() -> Result<()> {
    let empty = tempfile::tempdir()?;
    let e = load_err(empty.path());
    assert!(e.contains("adapter_config.json"), "{e}");

    let dir = copy_fixture_adapter()?;
    let cfg_path = dir.path().join("adapter_config.json");
    let original = std::fs::read_to_string(&cfg_path)?;
    std::fs::write(&cfg_path, "{ not json")?;
    assert!(load_err(dir.path()).contains("invalid JSON"));
    std::fs::write(&cfg_path, original.replace("\"LORA\"", "\"IA3\""))?;
    assert!(load_err(dir.path()).contains("peft_type"));
    std::fs::write(&cfg_path, original.replace("\"use_dora\": false", "\"use_dora\": true"))?;
    assert!(load_err(dir.path()).contains("use_dora"));
    std::fs::write(&cfg_path, original.replace("\"r\": 4", "\"r\": 8"))?;
    let e = load_err(dir.path());
    assert!(e.contains("adapter_model.safetensors") && e.contains("r = 8"), "{e}");
    std::fs::write(&cfg_path, &original)?;

    // Truncated weights.
    let weights = dir.path().join("adapter_model.safetensors");
    let bytes = std::fs::read(&weights)?;
    std::fs::write(&weights, &bytes[..bytes.len() / 2])?;
    assert!(load_err(dir.path()).contains("adapter_model.safetensors"));

    // A lora_A without its lora_B.
    let mut t = candle_core::safetensors::load(fixtures().join("adapter/adapter_model.safetensors"), &Device::Cpu)?;
    t.remove("base_model.model.encoder.layers.0.linear2.lora_B.weight");
    candle_core::safetensors::save(&t, &weights)?;
    let e = load_err(dir.path());
    assert!(e.contains("linear2") && e.contains("lora_B"), "{e}");

    // An adapter for a module the model does not have.
    let mut t = candle_core::safetensors::load(fixtures().join("adapter/adapter_model.safetensors"), &Device::Cpu)?;
    t.insert("base_model.model.decoder.linear1.lora_A.weight".into(), Tensor::zeros((4, 6), DType::F32, &Device::Cpu)?);
    t.insert("base_model.model.decoder.linear1.lora_B.weight".into(), Tensor::zeros((8, 4), DType::F32, &Device::Cpu)?);
    candle_core::safetensors::save(&t, &weights)?;
    let adapter = load_adapter(dir.path(), &Device::Cpu)?;
    let lora = LoraBuilder::from_adapter(&adapter, DType::F32, &Device::Cpu)?;
    TinyModel::new(base_vb()?, Some(&lora))?;
    let e = lora.finish().unwrap_err().to_string();
    assert!(e.contains("decoder.linear1"), "{e}");

    // Shapes that do not fit the model.
    let mut t = candle_core::safetensors::load(fixtures().join("adapter/adapter_model.safetensors"), &Device::Cpu)?;
    t.insert("base_model.model.encoder.layers.0.linear1.lora_A.weight".into(), Tensor::zeros((4, 5), DType::F32, &Device::Cpu)?);
    candle_core::safetensors::save(&t, &weights)?;
    let adapter = load_adapter(dir.path(), &Device::Cpu)?;
    let lora = LoraBuilder::from_adapter(&adapter, DType::F32, &Device::Cpu)?;
    let e = TinyModel::new(base_vb()?, Some(&lora)).err().expect("shape mismatch must fail").to_string();
    assert!(e.contains("encoder.layers.0.linear1"), "{e}");
    Ok(())
}
