//! OpenVLA-OFT's `MLPResNet` L1 regression head (also used by CLIP-RT+), with its key names.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::{linear, LayerNorm, Linear};

/// `x → LN → fc1 → ReLU → blocks × [x + ReLU(Linear(LN(x)))] → LN → fc2`.
///
/// Keys: `layer_norm1`, `fc1`, `mlp_resnet_blocks.{i}.ffn.{0: LayerNorm, 1: Linear}`, `layer_norm2`, `fc2`.
#[derive(Debug, Clone)]
pub struct MlpResNet {
    layer_norm1: LayerNorm,
    fc1: Linear,
    blocks: Vec<(LayerNorm, Linear)>,
    layer_norm2: LayerNorm,
    fc2: Linear,
}

impl MlpResNet {
    pub fn new(num_blocks: usize, input_dim: usize, hidden_dim: usize, output_dim: usize, vb: VarBuilder) -> Result<Self> {
        let blocks = (0..num_blocks)
            .map(|i| {
                let ffn = vb.pp("mlp_resnet_blocks").pp(i).pp("ffn");
                Ok((LayerNorm::new(hidden_dim, 1e-5, ffn.pp(0))?, linear(hidden_dim, hidden_dim, ffn.pp(1))?))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            layer_norm1: LayerNorm::new(input_dim, 1e-5, vb.pp("layer_norm1"))?,
            fc1: linear(input_dim, hidden_dim, vb.pp("fc1"))?,
            blocks,
            layer_norm2: LayerNorm::new(hidden_dim, 1e-5, vb.pp("layer_norm2"))?,
            fc2: linear(hidden_dim, output_dim, vb.pp("fc2"))?,
        })
    }
}

impl Module for MlpResNet {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut x = self.fc1.forward(&self.layer_norm1.forward(xs)?)?.relu()?;
        for (norm, fc) in &self.blocks {
            x = (fc.forward(&norm.forward(&x)?)?.relu()? + x)?;
        }
        self.fc2.forward(&self.layer_norm2.forward(&x)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn shapes_keys_and_gradients() -> Result<()> {
        let varmap = VarMap::new();
        let vb = crate::params::seeded_var_builder(&varmap, 0, DType::F32, &Device::Cpu);
        let head = MlpResNet::new(2, 12, 8, 3, vb)?;
        let x = Tensor::randn(0f32, 1.0, (4, 2, 12), &Device::Cpu)?;
        let y = head.forward(&x)?;
        assert_eq!(y.dims(), [4, 2, 3]);
        let vars = varmap.data().lock().unwrap().clone();
        for key in [
            "layer_norm1.weight",
            "fc1.weight",
            "mlp_resnet_blocks.1.ffn.0.bias",
            "mlp_resnet_blocks.1.ffn.1.weight",
            "layer_norm2.bias",
            "fc2.bias",
        ] {
            assert!(vars.contains_key(key), "missing OpenVLA-OFT key {key}");
        }
        assert_eq!(vars.len(), 4 + 2 * 4 + 4);
        let grads = y.sqr()?.sum_all()?.backward()?;
        for (name, v) in &vars {
            let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{name} gets no gradient"));
            assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0, "{name} has a zero gradient");
        }
        Ok(())
    }
}
