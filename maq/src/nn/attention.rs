//! Multi-head attention in PyTorch's `nn.MultiheadAttention` layout, so that ACT checkpoints load as is.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use super::{dropout, softmax, Linear, TrainRng};

/// `nn.MultiheadAttention` (batch-first here): a packed `in_proj_weight = [Wq; Wk; Wv]` of shape `(3D, D)`,
/// `in_proj_bias (3D)`, and `out_proj.{weight,bias}`. Dropout applies to the attention weights in training.
#[derive(Debug, Clone)]
pub struct MultiheadAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    num_heads: usize,
    head_dim: usize,
    dropout: f32,
}

impl MultiheadAttention {
    /// Reads (or initializes, as PyTorch does) the packed projection under `vb`.
    pub fn new(embed_dim: usize, num_heads: usize, dropout: f32, vb: VarBuilder) -> Result<Self> {
        if num_heads == 0 || embed_dim % num_heads != 0 {
            candle_core::bail!("attention {}: embed dim {embed_dim} is not divisible by {num_heads} heads", vb.prefix())
        }
        let d = embed_dim;
        // PyTorch: xavier_uniform on the packed (3D, D) matrix, zero biases, out_proj weight U(±1/sqrt(D)).
        let xavier = (6.0 / (d + 3 * d) as f64).sqrt();
        let in_w = vb.get_with_hints((3 * d, d), "in_proj_weight", Init::Uniform { lo: -xavier, up: xavier })?;
        let in_b = vb.get_with_hints(3 * d, "in_proj_bias", Init::Const(0.0))?;
        let bound = 1.0 / (d as f64).sqrt();
        let out_w = vb.pp("out_proj").get_with_hints((d, d), "weight", Init::Uniform { lo: -bound, up: bound })?;
        let out_b = vb.pp("out_proj").get_with_hints(d, "bias", Init::Const(0.0))?;
        // Narrowing is a view: gradients of the three projections flow back into the packed tensors.
        let part = |i: usize| -> Result<Linear> { Ok(Linear::new(in_w.narrow(0, i * d, d)?, Some(in_b.narrow(0, i * d, d)?))) };
        Ok(Self {
            q_proj: part(0)?,
            k_proj: part(1)?,
            v_proj: part(2)?,
            out_proj: Linear::new(out_w, Some(out_b)),
            num_heads,
            head_dim: d / num_heads,
            dropout,
        })
    }

    pub fn embed_dim(&self) -> usize {
        self.num_heads * self.head_dim
    }

    /// query `(B, T, D)`, key/value `(B, S, D)`; `key_padding_mask (B, S)` is non-zero where a key must be
    /// ignored (PyTorch's boolean convention); `rng` in training passes (attention dropout). Returns `(B, T, D)`.
    pub fn forward(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        key_padding_mask: Option<&Tensor>,
        rng: Option<&TrainRng>,
    ) -> Result<Tensor> {
        let (b, t, d) = query.dims3()?;
        let (kb, s, kd) = key.dims3()?;
        if kb != b || kd != d || value.dims3()? != (b, s, d) {
            candle_core::bail!(
                "attention: query {:?}, key {:?} and value {:?} disagree on batch, length or width",
                query.dims(),
                key.dims(),
                value.dims()
            )
        }
        let heads = |x: Tensor, len: usize| -> Result<Tensor> {
            x.reshape((b, len, self.num_heads, self.head_dim))?.transpose(1, 2)?.contiguous()
        };
        let q = heads(self.q_proj.forward(query)?, t)?; // (B, H, T, hd)
        let k = heads(self.k_proj.forward(key)?, s)?; // (B, H, S, hd)
        let v = heads(self.v_proj.forward(value)?, s)?; // (B, H, S, hd)
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let mut scores = (q.matmul(&k.t()?)? * scale)?; // (B, H, T, S)
        if let Some(mask) = key_padding_mask {
            if mask.dims() != [b, s] {
                candle_core::bail!("attention: key padding mask {:?} should be (B, S) = ({b}, {s})", mask.dims())
            }
            // Any dtype: non-zero means "ignore this key".
            let ignore = mask.to_dtype(DType::U8)?.reshape((b, 1, 1, s))?.broadcast_as(scores.shape())?;
            let neg_inf = Tensor::full(f32::NEG_INFINITY, scores.shape(), scores.device())?.to_dtype(scores.dtype())?;
            scores = ignore.where_cond(&neg_inf, &scores)?;
        }
        let weights = dropout(&softmax(&scores, D::Minus1)?, self.dropout, rng)?;
        let out = weights.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d))?; // (B, T, D)
        self.out_proj.forward(&out)
    }
}
