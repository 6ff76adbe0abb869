//! `maq::nn::MultiheadAttention` against `torch.nn.MultiheadAttention` (fixtures/core/mha.safetensors,
//! written by scripts/gen_core_fixtures.py).

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use maq::nn::MultiheadAttention;

#[test]
fn packed_in_proj_attention_matches_pytorch() -> Result<(), Box<dyn std::error::Error>> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/core/mha.safetensors");
    let t = candle_core::safetensors::load(&path, &Device::Cpu)?;
    let vb = VarBuilder::from_tensors(t.clone(), DType::F32, &Device::Cpu);
    let attn = MultiheadAttention::new(32, 4, 0.0, vb.pp("attn"))?;
    let diff = |a: &Tensor, b: &Tensor| -> candle_core::Result<f32> { (a - b)?.abs()?.max_all()?.to_scalar::<f32>() };

    let unmasked = attn.forward(&t["query"], &t["key"], &t["value"], None, None)?;
    assert_eq!(unmasked.dims(), [2, 5, 32]);
    let d = diff(&unmasked, &t["output"])?;
    assert!(d <= 1e-5, "unmasked attention differs from PyTorch by {d}");

    let out = attn.forward(&t["query"], &t["key"], &t["value"], Some(&t["key_padding_mask"]), None)?;
    let d = diff(&out, &t["output_masked"])?;
    assert!(d <= 1e-5, "masked attention differs from PyTorch by {d}");
    assert!(diff(&t["output"], &t["output_masked"])? > 1e-3, "the fixture's mask must matter");

    // In eval mode dropout is off: a second pass is identical.
    let again = attn.forward(&t["query"], &t["key"], &t["value"], None, None)?;
    assert_eq!(again.to_vec3::<f32>()?, unmasked.to_vec3::<f32>()?);

    // Bad input names the shapes.
    let err = attn.forward(&t["query"], &t["key"].narrow(2, 0, 16)?, &t["value"], None, None).unwrap_err().to_string();
    assert!(err.contains("[2, 7, 16]"), "{err}");
    let bad_mask = Tensor::zeros((2, 3), DType::U8, &Device::Cpu)?;
    let err = attn.forward(&t["query"], &t["key"], &t["value"], Some(&bad_mask), None).unwrap_err().to_string();
    assert!(err.contains("key padding mask"), "{err}");
    Ok(())
}
