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
    /// `None` for [`MultiheadAttention::input_projection_only`], whose caller projects the output itself.
    out_proj: Option<Linear>,
    num_heads: usize,
    head_dim: usize,
    dropout: f32,
}

impl MultiheadAttention {
    /// Reads (or initializes, as PyTorch does) the packed projection under `vb`.
    pub fn new(embed_dim: usize, num_heads: usize, dropout: f32, vb: VarBuilder) -> Result<Self> {
        let mut attn = Self::input_projection_only(embed_dim, num_heads, dropout, vb.clone())?;
        let d = embed_dim;
        // PyTorch: out_proj weight U(±1/sqrt(D)), zero bias.
        let bound = 1.0 / (d as f64).sqrt();
        let out_w = vb.pp("out_proj").get_with_hints((d, d), "weight", Init::Uniform { lo: -bound, up: bound })?;
        let out_b = vb.pp("out_proj").get_with_hints(d, "bias", Init::Const(0.0))?;
        attn.out_proj = Some(Linear::new(out_w, Some(out_b)));
        Ok(attn)
    }

    /// Only the packed input projection (`in_proj_weight`, `in_proj_bias`), for a caller that applies its
    /// own output projection to [`MultiheadAttention::attend`] — e.g. one carrying a LoRA adapter, which
    /// PEFT puts on `out_proj` (an `nn.Linear`) but never on `in_proj` (a bare parameter). Such an
    /// attention has no [`MultiheadAttention::forward`].
    pub fn input_projection_only(embed_dim: usize, num_heads: usize, dropout: f32, vb: VarBuilder) -> Result<Self> {
        if num_heads == 0 || !embed_dim.is_multiple_of(num_heads) {
            candle_core::bail!("attention {}: embed dim {embed_dim} is not divisible by {num_heads} heads", vb.prefix())
        }
        let d = embed_dim;
        // PyTorch: xavier_uniform on the packed (3D, D) matrix, zero biases.
        let xavier = (6.0 / (d + 3 * d) as f64).sqrt();
        let in_w = vb.get_with_hints((3 * d, d), "in_proj_weight", Init::Uniform { lo: -xavier, up: xavier })?;
        let in_b = vb.get_with_hints(3 * d, "in_proj_bias", Init::Const(0.0))?;
        // Narrowing is a view: gradients of the three projections flow back into the packed tensors.
        let part = |i: usize| -> Result<Linear> { Ok(Linear::new(in_w.narrow(0, i * d, d)?, Some(in_b.narrow(0, i * d, d)?))) };
        Ok(Self { q_proj: part(0)?, k_proj: part(1)?, v_proj: part(2)?, out_proj: None, num_heads, head_dim: d / num_heads, dropout })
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
        self.forward_masked(query, key, value, None, key_padding_mask, rng)
    }

    /// [`MultiheadAttention::forward`] with an additive `attn_mask` on the scores, PyTorch's float mask:
    /// `(T, S)` for every sample or `(B, T, S)`, the same for every head; −∞ where a query must not see a
    /// key (e.g. [`causal_mask`]).
    pub fn forward_masked(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        attn_mask: Option<&Tensor>,
        key_padding_mask: Option<&Tensor>,
        rng: Option<&TrainRng>,
    ) -> Result<Tensor> {
        let Some(out_proj) = &self.out_proj else {
            candle_core::bail!("attention built with input_projection_only has no output projection: use attend")
        };
        out_proj.forward(&self.attend(query, key, value, attn_mask, key_padding_mask, rng)?)
    }

    /// The attention before the output projection, `(B, T, D)`: the heads' `softmax(q kᵀ / √hd + mask) v`,
    /// concatenated. Arguments as in [`MultiheadAttention::forward_masked`].
    pub fn attend(
        &self,
        query: &Tensor,
        key: &Tensor,
        value: &Tensor,
        attn_mask: Option<&Tensor>,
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
        if let Some(m) = attn_mask {
            if m.dims() != [t, s] && m.dims() != [b, t, s] {
                candle_core::bail!("attention: attn_mask {:?} should be (T, S) = ({t}, {s}) or (B, T, S) = ({b}, {t}, {s})", m.dims())
            }
        }
        let masks = Masks { attn: attn_mask, padding: key_padding_mask };
        if key.id() == value.id() && t * (d + self.num_heads * s) < s * (d + t) {
            self.attend_few_queries(query, key, &masks, rng)
        } else {
            self.attend_plain(query, key, value, &masks, rng)
        }
    }

    /// `softmax(q kᵀ / √hd) v` per head, before the output projection: `(B, T, D)`.
    fn attend_plain(&self, query: &Tensor, key: &Tensor, value: &Tensor, masks: &Masks, rng: Option<&TrainRng>) -> Result<Tensor> {
        let ((b, t, d), s) = (query.dims3()?, key.dim(1)?);
        let heads =
            |x: Tensor, len: usize| -> Result<Tensor> { x.reshape((b, len, self.num_heads, self.head_dim))?.transpose(1, 2)?.contiguous() };
        // The scale goes on q, as in PyTorch's attention: the graph then keeps a (T, hd) map per head
        // instead of a second (T, S) one.
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let q = heads((self.q_proj.forward(query)? * scale)?, t)?; // (B, H, T, hd)
        let k = heads(self.k_proj.forward(key)?, s)?; // (B, H, S, hd)
        let v = heads(self.v_proj.forward(value)?, s)?; // (B, H, S, hd)
        let scores = q.matmul(&k.t()?)?; // (B, H, T, S)
        let weights = self.weights(scores, masks, rng)?;
        weights.matmul(&v)?.transpose(1, 2)?.reshape((b, t, d)) // (B, T, D)
    }

    /// [`Self::attend`] for a few queries over many keys that are also the values (a latent pooling router's
    /// cross-attention: 4 latents over every encoder token), with the key and value projections moved onto
    /// the query side, so that no `(S, D) · (D, D)` projection of the keys is made. Per head h, with
    /// `k_j = W_k,h x_j + b_k,h` and `v_j = W_v,h x_j + b_v,h`:
    /// `q_h · k_j = (q_h W_k,h) · x_j + q_h · b_k,h` and `Σ_j w_j v_j = W_v,h (Σ_j w_j x_j) + (Σ_j w_j) b_v,h`,
    /// the same function (and gradient) for `T · H ≪ D`-sized work instead of `S · D`.
    fn attend_few_queries(&self, query: &Tensor, x: &Tensor, masks: &Masks, rng: Option<&TrainRng>) -> Result<Tensor> {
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
        let weights = self.weights(scores, masks, rng)?; // (B, H, T, S)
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

    /// This attention, for queries `(T, D)` that do not depend on the input, over keys that are also the
    /// values, folded into [`FixedQueryAttention`], followed by `then` (a linear map of the output) when
    /// given. An inference pass then makes three products with the input instead of a dozen ops.
    pub fn fold_fixed_queries(&self, query: &Tensor, then: Option<&Linear>) -> Result<FixedQueryAttention> {
        let Some(out_proj) = &self.out_proj else {
            candle_core::bail!("attention built with input_projection_only has no output projection to fold")
        };
        let (t, d) = query.dims2()?;
        let (h, hd) = (self.num_heads, self.head_dim);
        // Scores: (q_h W_k,h) · x_j / √hd. The key bias adds q_h · b_k,h to every score of a row, which the
        // softmax ignores. Rows ordered (t, h), so that the pooled rows of one query are adjacent.
        let q = self.q_proj.forward(query)?.reshape((t, h, hd))?.transpose(0, 1)?.contiguous()?; // (H, T, hd)
        let scores = (q.matmul(&self.k_proj.weight().reshape((h, hd, d))?)? * (1.0 / (hd as f64).sqrt()))?; // (H, T, D)
        let scores = scores.transpose(0, 1)?.reshape((t * h, d))?;
        // What follows the pooling is linear: per head W_v,h, then the output projection (and `then`),
        // one (D, E) map per head, stacked to (H·D, E).
        let after = match then {
            Some(l) => out_proj.weight().t()?.matmul(&l.weight().t()?)?,
            None => out_proj.weight().t()?.contiguous()?,
        }; // (D, E)
        let e = after.dim(1)?;
        let values = self.v_proj.weight().reshape((h, hd, d))?.transpose(1, 2)?.matmul(&after.reshape((h, hd, e))?)?.reshape((h * d, e))?;
        // The weights of a row sum to one (inference has no dropout), so the value bias passes through whole.
        let value_bias = match self.v_proj.bias() {
            Some(b) => b.unsqueeze(0)?,
            None => Tensor::zeros((1, d), query.dtype(), query.device())?,
        };
        let mut bias = out_proj.forward(&value_bias)?;
        if let Some(l) = then {
            bias = l.forward(&bias)?;
        }
        let bias = bias.broadcast_as((t, e))?.contiguous()?;
        Ok(FixedQueryAttention { scores: scores.detach(), values: values.detach(), bias: bias.detach() })
    }

    /// Attention weights from scores `(B, H, T, S)`: the additive mask added, padded keys masked out, softmax,
    /// dropout in training.
    fn weights(&self, scores: Tensor, masks: &Masks, rng: Option<&TrainRng>) -> Result<Tensor> {
        let mut scores = scores;
        if let Some(mask) = masks.attn {
            // (T, S) or (B, T, S) → (B|1, 1, T, S), broadcast over the heads.
            let mask = if mask.rank() == 2 { mask.unsqueeze(0)? } else { mask.clone() }.unsqueeze(1)?;
            scores = scores.broadcast_add(&mask.to_dtype(scores.dtype())?)?;
        }
        if let Some(mask) = masks.padding {
            let (b, _, _, s) = scores.dims4()?;
            // Any dtype: non-zero means "ignore this key".
            let ignore = mask.to_dtype(DType::U8)?.reshape((b, 1, 1, s))?.broadcast_as(scores.shape())?;
            let neg_inf = Tensor::full(f32::NEG_INFINITY, scores.shape(), scores.device())?.to_dtype(scores.dtype())?;
            scores = ignore.where_cond(&neg_inf, &scores)?;
        }
        dropout(&softmax(&scores, D::Minus1)?, self.dropout, rng)
    }
}

/// [`MultiheadAttention::fold_fixed_queries`]: `x ↦ then(attention(q, x, x)) + offset` for fixed queries
/// `q`, without masks or dropout (an inference pass). Products of the parameters, detached (no gradient)
/// and stale once the parameters change.
#[derive(Debug, Clone)]
pub struct FixedQueryAttention {
    /// `(T·H, D)`: row `t·H + h` scores query t's head h against a key.
    scores: Tensor,
    /// `(H·D, E)`: block h maps head h's weighted sum of the keys to the output.
    values: Tensor,
    /// `(T, E)`: the output's part that does not depend on the keys.
    bias: Tensor,
}

impl FixedQueryAttention {
    /// Adds `offset (T, E)` to every output, e.g. a residual's image under the same `then`.
    pub fn offset(mut self, offset: &Tensor) -> Result<Self> {
        self.bias = (&self.bias + offset)?.detach();
        Ok(self)
    }

    /// The attention of the fixed queries over `x (B, S, D)`: `(B, T, E)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, _, d) = x.dims3()?;
        let (t, e) = self.bias.dims2()?;
        if self.scores.dim(1)? != d {
            candle_core::bail!("fixed-query attention: keys {:?} do not have the folded width {}", x.dims(), self.scores.dim(1)?)
        }
        let scores = self.scores.broadcast_left(b)?.matmul(&x.t()?)?; // (B, T·H, S)
        let weights = softmax(&scores, D::Minus1)?;
        let pooled = weights.matmul(x)?.reshape((b * t, self.values.dim(0)?))?; // (B·T, H·D)
        pooled.matmul(&self.values)?.reshape((b, t, e))?.broadcast_add(&self.bias)
    }
}

/// The optional masks of one attention call.
struct Masks<'a> {
    /// Additive, `(T, S)` or `(B, T, S)`.
    attn: Option<&'a Tensor>,
    /// `(B, S)`, non-zero where a key is ignored.
    padding: Option<&'a Tensor>,
}

/// The additive causal mask `(T, T)` of a decoder's self-attention: 0 where query `i` may see key `j ≤ i`,
/// −∞ above the diagonal (open_clip's text tower, GPT).
pub fn causal_mask(t: usize, dtype: DType, device: &candle_core::Device) -> Result<Tensor> {
    let values: Vec<f32> = (0..t).flat_map(|i| (0..t).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 })).collect();
    Tensor::from_vec(values, (t, t), device)?.to_dtype(dtype)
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
            let masks = Masks { attn: None, padding: mask };
            let fast = attn.attend_few_queries(q.as_tensor(), x.as_tensor(), &masks, None)?;
            let plain = attn.attend_plain(q.as_tensor(), x.as_tensor(), x.as_tensor(), &masks, None)?;
            let d = (&fast - &plain)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-5, "outputs differ by {d}");
            let (gf, gp) = ((&fast * &target)?.sum_all()?.backward()?, (&plain * &target)?.sum_all()?.backward()?);
            // The output projection comes after both (in `forward`).
            let mut vars: Vec<(String, Var)> = varmap
                .data()
                .lock()
                .unwrap()
                .iter()
                .filter(|(n, _)| !n.starts_with("out_proj"))
                .map(|(n, v)| (n.clone(), v.clone()))
                .collect();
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

    /// Fixed queries folded into three products are the attention (and a linear map after it), with
    /// non-zero biases, over a batch of two; a width the fold was not made for is an error.
    #[test]
    fn folded_fixed_queries_equal_the_attention() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = crate::params::seeded_var_builder(&varmap, 7, DType::F32, &dev);
        let attn = MultiheadAttention::new(32, 4, 0.0, vb.pp("attn"))?;
        let then = crate::nn::linear(32, 6, vb.pp("then"))?;
        for var in varmap.all_vars() {
            if var.dims().len() == 1 {
                var.set(&Tensor::randn(0f32, 0.5, var.dims(), &dev)?)?;
            }
        }
        let q = Tensor::randn(0f32, 1.0, (3, 32), &dev)?;
        let x = Tensor::randn(0f32, 1.0, (2, 11, 32), &dev)?;
        let offset = Tensor::randn(0f32, 1.0, (3, 6), &dev)?;
        let plain = attn.forward(&q.unsqueeze(0)?.repeat((2, 1, 1))?, &x, &x, None, None)?; // (2, 3, 32)
        let folded = attn.fold_fixed_queries(&q, None)?.forward(&x)?;
        assert!((folded - &plain)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-5);
        let then_plain = then.forward(&plain)?.broadcast_add(&offset)?;
        let then_folded = attn.fold_fixed_queries(&q, Some(&then))?.offset(&offset)?.forward(&x)?;
        assert_eq!(then_folded.dims(), [2, 3, 6]);
        assert!((then_folded - then_plain)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-5);
        assert!(attn.fold_fixed_queries(&q, None)?.forward(&Tensor::zeros((1, 4, 16), DType::F32, &dev)?).is_err());
        Ok(())
    }

    /// A causal mask makes position i attend to keys 0..=i only: row i equals the attention of the prefix
    /// of length i + 1; gradients reach the inputs; a per-sample (B, T, S) mask and the few-queries path
    /// agree with the plain one; an input-projection-only attention plus the same out_proj is `forward`.
    #[test]
    fn additive_and_causal_masks() -> Result<()> {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = crate::params::seeded_var_builder(&varmap, 5, DType::F32, &dev);
        let attn = MultiheadAttention::new(16, 2, 0.0, vb.clone())?;
        let (b, t) = (2, 6);
        let x = Var::randn(0f32, 1.0, (b, t, 16), &dev)?;
        let mask = causal_mask(t, DType::F32, &dev)?;
        let masked = attn.forward_masked(x.as_tensor(), x.as_tensor(), x.as_tensor(), Some(&mask), None, None)?;
        for i in 0..t {
            let prefix = x.as_tensor().narrow(1, 0, i + 1)?;
            let alone = attn.forward(&prefix, &prefix, &prefix, None, None)?.narrow(1, i, 1)?;
            let d = (masked.narrow(1, i, 1)? - alone)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-5, "position {i} differs from its prefix's attention by {d}");
        }
        let unmasked = attn.forward(x.as_tensor(), x.as_tensor(), x.as_tensor(), None, None)?;
        assert!((&masked - &unmasked)?.abs()?.max_all()?.to_scalar::<f32>()? > 1e-3, "the mask changes the result");
        let g = masked.sqr()?.sum_all()?.backward()?;
        assert!(g.get(x.as_tensor()).expect("input gradient").abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
        // The same mask per sample, and on the few-queries path (one query over many keys).
        let per_sample = Tensor::stack(&[&mask, &mask], 0)?;
        let batched = attn.forward_masked(x.as_tensor(), x.as_tensor(), x.as_tensor(), Some(&per_sample), None, None)?;
        assert!((&batched - &masked)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-6);
        let q = Tensor::randn(0f32, 1.0, (b, 1, 16), &dev)?;
        let keys = Tensor::randn(0f32, 1.0, (b, 40, 16), &dev)?;
        let hide = Tensor::from_vec((0..40).map(|j| if j % 3 == 0 { f32::NEG_INFINITY } else { 0.0 }).collect::<Vec<_>>(), (1, 40), &dev)?;
        let masks = Masks { attn: Some(&hide), padding: None };
        let fast = attn.attend_few_queries(&q, &keys, &masks, None)?;
        let plain = attn.attend_plain(&q, &keys, &keys, &masks, None)?;
        assert!((fast - plain)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-5);
        let inner = MultiheadAttention::input_projection_only(16, 2, 0.0, vb.clone())?;
        assert!(inner.forward(&q, &keys, &keys, None, None).is_err(), "no output projection, no forward");
        let out_w = varmap.data().lock().unwrap()["out_proj.weight"].as_tensor().clone();
        let out_b = varmap.data().lock().unwrap()["out_proj.bias"].as_tensor().clone();
        let outside = Linear::new(out_w, Some(out_b)).forward(&inner.attend(
            x.as_tensor(),
            x.as_tensor(),
            x.as_tensor(),
            Some(&mask),
            None,
            None,
        )?)?;
        assert!((outside - &masked)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-6);
        let bad = Tensor::zeros((t, t + 1), DType::F32, &dev)?;
        assert!(attn.forward_masked(x.as_tensor(), x.as_tensor(), x.as_tensor(), Some(&bad), None, None).is_err());
        Ok(())
    }
}
