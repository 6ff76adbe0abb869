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
        if let Some(mask) = key_padding_mask {
            if mask.dims() != [b, s] {
                candle_core::bail!("attention: key padding mask {:?} should be (B, S) = ({b}, {s})", mask.dims())
            }
        }
        let out = if key.id() == value.id() && t * (d + self.num_heads * s) < s * (d + t) {
            self.attend_few_queries(query, key, key_padding_mask, rng)?
        } else {
            self.attend(query, key, value, key_padding_mask, rng)?
        };
        self.out_proj.forward(&out)
    }

    /// `softmax(q kᵀ / √hd) v` per head, before the output projection: `(B, T, D)`.
    fn attend(&self, query: &Tensor, key: &Tensor, value: &Tensor, key_padding_mask: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let ((b, t, d), s) = (query.dims3()?, key.dim(1)?);
        let heads = |x: Tensor, len: usize| -> Result<Tensor> {
            x.reshape((b, len, self.num_heads, self.head_dim))?.transpose(1, 2)?.contiguous()
        };
        let q = heads(self.q_proj.forward(query)?, t)?; // (B, H, T, hd)
        let k = heads(self.k_proj.forward(key)?, s)?; // (B, H, S, hd)
        let v = heads(self.v_proj.forward(value)?, s)?; // (B, H, S, hd)
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let scores = (q.matmul(&k.t()?)? * scale)?; // (B, H, T, S)
        let weights = self.weights(scores, key_padding_mask, rng)?;
        weights.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d)) // (B, T, D)
    }

    /// [`Self::attend`] for a few queries over many keys that are also the values (a latent pooling router's
    /// cross-attention: 4 latents over every encoder token), with the key and value projections moved onto
    /// the query side, so that no `(S, D) · (D, D)` projection of the keys is made. Per head h, with
    /// `k_j = W_k,h x_j + b_k,h` and `v_j = W_v,h x_j + b_v,h`:
    /// `q_h · k_j = (q_h W_k,h) · x_j + q_h · b_k,h` and `Σ_j w_j v_j = W_v,h (Σ_j w_j x_j) + (Σ_j w_j) b_v,h`,
    /// the same function (and gradient) for `T · H ≪ D`-sized work instead of `S · D`.
    fn attend_few_queries(&self, query: &Tensor, x: &Tensor, key_padding_mask: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let ((b, t, d), s) = (query.dims3()?, x.dim(1)?);
        let (h, hd) = (self.num_heads, self.head_dim);
        // (H, B·T, hd): the heads as the batch of the products with the per-head weight blocks.
        let q = self.q_proj.forward(query)?.reshape((b * t, h, hd))?.transpose(0, 1)?.contiguous()?;
        let per_head = |w: &Tensor| w.reshape((h, hd, d));
        let bias = |l: &Linear| l.bias().map(|b| b.reshape((h, 1, hd))).transpose();
        // Scores (B, H·T, S): (q_h W_k,h) · x_j, plus the per-query constant q_h · b_k,h.
        let qk = q.matmul(&per_head(self.k_proj.weight())?)?; // (H, B·T, D)
        let qk = qk.reshape((h, b, t, d))?.transpose(0, 1)?.reshape((b, h * t, d))?;
        let mut scores = qk.matmul(&x.t()?)?; // (B, H·T, S)
        if let Some(bk) = bias(&self.k_proj)? {
            let qb = q.broadcast_mul(&bk)?.sum_keepdim(2)?; // (H, B·T, 1)
            scores = scores.broadcast_add(&qb.reshape((h, b, t, 1))?.transpose(0, 1)?.reshape((b, h * t, 1))?)?;
        }
        let scores = (scores * (1.0 / (hd as f64).sqrt()))?.reshape((b, h, t, s))?;
        let weights = self.weights(scores, key_padding_mask, rng)?; // (B, H, T, S)
        // Σ_j w_j x_j, then W_v,h and (Σ_j w_j) b_v,h.
        let pooled = weights.reshape((b, h * t, s))?.matmul(x)?; // (B, H·T, D)
        let pooled = pooled.reshape((b, h, t, d))?.transpose(0, 1)?.reshape((h, b * t, d))?;
        let mut out = pooled.matmul(&per_head(self.v_proj.weight())?.transpose(1, 2)?)?; // (H, B·T, hd)
        if let Some(bv) = bias(&self.v_proj)? {
            let mass = weights.sum_keepdim(3)?.transpose(0, 1)?.reshape((h, b * t, 1))?; // Σ_j w_j (1 without dropout)
            out = (out + mass.broadcast_mul(&bv)?)?;
        }
        out.reshape((h, b, t, hd))?.permute((1, 2, 0, 3))?.reshape((b, t, d)) // (B, T, D)
    }

    /// Attention weights from scores `(B, H, T, S)`: padded keys masked out, softmax, dropout in training.
    fn weights(&self, scores: Tensor, key_padding_mask: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let mut scores = scores;
        if let Some(mask) = key_padding_mask {
            let (b, _, _, s) = scores.dims4()?;
            // Any dtype: non-zero means "ignore this key".
            let ignore = mask.to_dtype(DType::U8)?.reshape((b, 1, 1, s))?.broadcast_as(scores.shape())?;
            let neg_inf = Tensor::full(f32::NEG_INFINITY, scores.shape(), scores.device())?.to_dtype(scores.dtype())?;
            scores = ignore.where_cond(&neg_inf, &scores)?;
        }
        dropout(&softmax(&scores, D::Minus1)?, self.dropout, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::VarMap;

    /// The few-queries order of work is the same function as the plain one, gradients included, with and
    /// without padded keys, and `forward` picks it for a router's shape (4 latents over 40 tokens).
    #[test]
    fn few_query_attention_equals_the_plain_order() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = crate::params::seeded_var_builder(&varmap, 3, DType::F32, &dev);
        let attn = MultiheadAttention::new(32, 4, 0.0, vb)?;
        // Non-zero biases, so that both bias terms are exercised.
        for var in varmap.all_vars() {
            if var.dims().len() == 1 {
                var.set(&Tensor::randn(0f32, 0.5, var.dims(), &dev)?)?;
            }
        }
        let (b, t, s) = (2, 4, 40);
        assert!(t * (32 + 4 * s) < s * (32 + t), "forward takes the few-queries path for this shape");
        let q = Var::randn(0f32, 1.0, (b, t, 32), &dev)?;
        let x = Var::randn(0f32, 1.0, (b, s, 32), &dev)?;
        let mask = Tensor::from_vec((0..b * s).map(|i| u8::from(i % s >= s - 7 && i >= s)).collect::<Vec<_>>(), (b, s), &dev)?;
        let target = Tensor::randn(0f32, 1.0, (b, t, 32), &dev)?;
        for mask in [None, Some(&mask)] {
            let fast = attn.attend_few_queries(q.as_tensor(), x.as_tensor(), mask, None)?;
            let plain = attn.attend(q.as_tensor(), x.as_tensor(), x.as_tensor(), mask, None)?;
            let d = (&fast - &plain)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-5, "outputs differ by {d}");
            let (gf, gp) = ((&fast * &target)?.sum_all()?.backward()?, (&plain * &target)?.sum_all()?.backward()?);
            // The output projection comes after both (in `forward`).
            let mut vars: Vec<(String, Var)> =
                varmap.data().lock().unwrap().iter().filter(|(n, _)| !n.starts_with("out_proj")).map(|(n, v)| (n.clone(), v.clone())).collect();
            vars.extend([("query".to_string(), q.clone()), ("keys".to_string(), x.clone())]);
            for (name, v) in vars {
                let (a, r) = (gf.get(v.as_tensor()), gp.get(v.as_tensor()).expect("plain gradient"));
                let a = a.unwrap_or_else(|| panic!("{name}: no gradient on the few-queries path"));
                let d = (a - r)?.abs()?.max_all()?.to_scalar::<f32>()?;
                let scale = r.abs()?.max_all()?.to_scalar::<f32>()?.max(1.0);
                // The key bias's gradient is zero in exact arithmetic (softmax ignores a per-query shift).
                assert!(d <= 1e-4 * scale, "{name}: gradients differ by {d}");
            }
        }
        Ok(())
    }
}
