//! The ACT network (`ACT` in LeRobot's `modeling_act.py`): optional CVAE encoder, ResNet18 camera
//! features, transformer encoder over `[latent, state, env, camera tokens]`, transformer decoder whose query
//! position embedding comes from the injected [`QueryProvider`], and the action head.

use std::collections::HashMap;
use std::sync::Mutex;

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use maq::nn::{
    add_rows, dropout, linear, sine_position_embedding_2d, sinusoid_table_1d, Activation, LayerNorm, Linear, MultiheadAttention, TrainRng,
};
use maq::{build_query_provider, QueryContext, QueryOutput, QueryProvider};

use crate::config::ActConfig;
use crate::resnet::ResNet18;

/// ACT's transformers initialize every matrix xavier-uniform (`_reset_parameters`).
fn xavier(rows: usize, cols: usize) -> Init {
    let bound = (6.0 / (rows + cols) as f64).sqrt();
    Init::Uniform { lo: -bound, up: bound }
}

/// `nn.Linear` with a xavier-uniform weight (PyTorch's default bias init).
fn xavier_linear(din: usize, dout: usize, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get_with_hints((dout, din), "weight", xavier(dout, din))?;
    let bound = 1.0 / (din as f64).sqrt();
    let b = vb.get_with_hints(dout, "bias", Init::Uniform { lo: -bound, up: bound })?;
    Ok(Linear::new(w, Some(b)))
}

fn add_pos(x: &Tensor, pos: Option<&Tensor>) -> Result<Tensor> {
    match pos {
        Some(p) => add_rows(x, p),
        None => Ok(x.clone()),
    }
}

struct FeedForward {
    linear1: Linear,
    linear2: Linear,
    activation: Activation,
    dropout: f32,
}

impl FeedForward {
    fn new(cfg: &ActConfig, vb: &VarBuilder) -> Result<Self> {
        let (d, f) = (cfg.dim_model, cfg.dim_feedforward);
        Ok(Self {
            linear1: xavier_linear(d, f, vb.pp("linear1"))?,
            linear2: xavier_linear(f, d, vb.pp("linear2"))?,
            activation: cfg.activation(),
            dropout: cfg.dropout,
        })
    }

    fn forward(&self, x: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let h = match self.activation {
            // One op on the CPU, keeping one hidden map for the backward instead of three.
            Activation::Relu => self.linear1.forward_relu_dropout(x, self.dropout, rng)?,
            other => dropout(&other.forward(&self.linear1.forward(x)?)?, self.dropout, rng)?,
        };
        self.linear2.forward(&h)
    }
}

fn attention(cfg: &ActConfig, vb: VarBuilder) -> Result<MultiheadAttention> {
    // LeRobot re-initializes every transformer matrix xavier-uniform; for the packed in_proj that is
    // PyTorch's MultiheadAttention default too. out_proj keeps the default U(±1/√D) instead of xavier's
    // U(±√(3/D)): an initialization detail only, irrelevant once a checkpoint is loaded.
    MultiheadAttention::new(cfg.dim_model, cfg.n_heads, cfg.dropout, vb)
}

struct EncoderLayer {
    self_attn: MultiheadAttention,
    ffn: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    pre_norm: bool,
    dropout: f32,
}

impl EncoderLayer {
    fn new(cfg: &ActConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: attention(cfg, vb.pp("self_attn"))?,
            ffn: FeedForward::new(cfg, &vb)?,
            norm1: LayerNorm::new(cfg.dim_model, 1e-5, vb.pp("norm1"))?,
            norm2: LayerNorm::new(cfg.dim_model, 1e-5, vb.pp("norm2"))?,
            pre_norm: cfg.pre_norm,
            dropout: cfg.dropout,
        })
    }

    /// x `(B, S, D)`, pos `(1 or B, S, D)` added to queries and keys only.
    fn forward(&self, x: &Tensor, pos: Option<&Tensor>, key_padding_mask: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let skip = x.clone();
        let h = if self.pre_norm { self.norm1.forward(x)? } else { x.clone() };
        let qk = add_pos(&h, pos)?;
        let h = self.self_attn.forward(&qk, &qk, &h, key_padding_mask, rng)?;
        let mut x = (skip + dropout(&h, self.dropout, rng)?)?;
        let skip;
        let h = if self.pre_norm {
            skip = x.clone();
            self.norm2.forward(&x)?
        } else {
            x = self.norm1.forward(&x)?;
            skip = x.clone();
            x
        };
        let x = (skip + dropout(&self.ffn.forward(&h, rng)?, self.dropout, rng)?)?;
        if self.pre_norm {
            Ok(x)
        } else {
            self.norm2.forward(&x)
        }
    }
}

/// `ACTEncoder`: layers, then `norm` only with pre-norm (post-norm's is `nn.Identity`, with no weights).
struct Encoder {
    layers: Vec<EncoderLayer>,
    norm: Option<LayerNorm>,
}

impl Encoder {
    fn new(cfg: &ActConfig, n_layers: usize, vb: VarBuilder) -> Result<Self> {
        let layers = (0..n_layers).map(|i| EncoderLayer::new(cfg, vb.pp("layers").pp(i))).collect::<Result<_>>()?;
        let norm = if cfg.pre_norm { Some(LayerNorm::new(cfg.dim_model, 1e-5, vb.pp("norm"))?) } else { None };
        Ok(Self { layers, norm })
    }

    fn forward(&self, x: &Tensor, pos: Option<&Tensor>, key_padding_mask: Option<&Tensor>, rng: Option<&TrainRng>) -> Result<Tensor> {
        let mut x = x.clone();
        for layer in &self.layers {
            x = layer.forward(&x, pos, key_padding_mask, rng)?;
        }
        match &self.norm {
            Some(n) => n.forward(&x),
            None => Ok(x),
        }
    }
}

struct DecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    ffn: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    pre_norm: bool,
    dropout: f32,
}

impl DecoderLayer {
    fn new(cfg: &ActConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: attention(cfg, vb.pp("self_attn"))?,
            multihead_attn: attention(cfg, vb.pp("multihead_attn"))?,
            ffn: FeedForward::new(cfg, &vb)?,
            norm1: LayerNorm::new(cfg.dim_model, 1e-5, vb.pp("norm1"))?,
            norm2: LayerNorm::new(cfg.dim_model, 1e-5, vb.pp("norm2"))?,
            norm3: LayerNorm::new(cfg.dim_model, 1e-5, vb.pp("norm3"))?,
            pre_norm: cfg.pre_norm,
            dropout: cfg.dropout,
        })
    }

    /// x `(B, K, D)`, memory `(B, S, D)`, query_pos `(B, K, D)`, memory_pos `(1, S, D)`.
    fn forward(&self, x: &Tensor, memory: &Tensor, query_pos: &Tensor, memory_pos: &Tensor, rng: Option<&TrainRng>) -> Result<Tensor> {
        let drop = |t: &Tensor| dropout(t, self.dropout, rng);
        // Self-attention block.
        let skip = x.clone();
        let h = if self.pre_norm { self.norm1.forward(x)? } else { x.clone() };
        let qk = (&h + query_pos)?;
        let mut x = (skip + drop(&self.self_attn.forward(&qk, &qk, &h, None, rng)?)?)?;
        // Cross-attention block.
        let (h, skip) = if self.pre_norm {
            (self.norm2.forward(&x)?, x.clone())
        } else {
            x = self.norm1.forward(&x)?;
            (x.clone(), x.clone())
        };
        let keys = add_rows(memory, memory_pos)?;
        let cross = self.multihead_attn.forward(&(&h + query_pos)?, &keys, memory, None, rng)?;
        x = (skip + drop(&cross)?)?;
        // Feed-forward block.
        let (h, skip) = if self.pre_norm {
            (self.norm3.forward(&x)?, x.clone())
        } else {
            x = self.norm2.forward(&x)?;
            (x.clone(), x.clone())
        };
        let x = (skip + drop(&self.ffn.forward(&h, rng)?)?)?;
        if self.pre_norm {
            Ok(x)
        } else {
            self.norm3.forward(&x)
        }
    }
}

struct Decoder {
    layers: Vec<DecoderLayer>,
    norm: LayerNorm,
}

/// The CVAE posterior encoder over `[cls, state?, actions]`.
struct VaeEncoder {
    encoder: Encoder,
    cls_embed: Tensor,
    robot_state_input_proj: Option<Linear>,
    action_input_proj: Linear,
    latent_output_proj: Linear,
    /// Fixed 1D sinusoid table `(1, 1 + state? + chunk, D)` (a buffer in LeRobot), built on first use:
    /// only training passes read it, and building a network (for a parameter audit, or to check a config
    /// against a checkpoint's shapes) must not allocate anything of the config's size.
    pos_enc: Mutex<Option<Tensor>>,
    n_tokens: usize,
    latent_dim: usize,
}

impl VaeEncoder {
    fn pos_enc(&self, d: usize, dtype: DType, device: &candle_core::Device) -> Result<Tensor> {
        let mut cached = self.pos_enc.lock().expect("position table lock");
        if let Some(t) = cached.as_ref().filter(|t| t.dtype() == dtype && t.device().same_device(device)) {
            return Ok(t.clone());
        }
        let t = sinusoid_table_1d(self.n_tokens, d, device)?.to_dtype(dtype)?.unsqueeze(0)?;
        *cached = Some(t.clone());
        Ok(t)
    }
}

/// Inputs of one forward pass, already normalized. Cameras are in config order.
pub struct ActInputs<'a> {
    pub state: Option<&'a Tensor>,
    pub env_state: Option<&'a Tensor>,
    pub images: Vec<&'a Tensor>,
    /// Target chunk `(B, K, A)` and its padding `(B, K)`: with both, training passes run the CVAE posterior.
    pub actions: Option<&'a Tensor>,
    pub action_is_pad: Option<&'a Tensor>,
    /// Standard-normal noise `(B, latent)` for the reparameterization (drawn here when `None`).
    pub latent_noise: Option<&'a Tensor>,
}

/// What the network returns.
pub struct ActOutput {
    /// `(B, K, A)` normalized actions.
    pub actions: Tensor,
    /// `(mu, log σ²)` of the CVAE posterior, each `(B, latent)`, in training passes with the VAE.
    pub latent: Option<(Tensor, Tensor)>,
    /// The query provider's output (its routing and auxiliary loss).
    pub query: QueryOutput,
}

pub struct ActModel {
    cfg: ActConfig,
    vae: Option<VaeEncoder>,
    backbone: Option<ResNet18>,
    encoder: Encoder,
    decoder: Decoder,
    encoder_robot_state_input_proj: Option<Linear>,
    encoder_env_state_input_proj: Option<Linear>,
    encoder_latent_input_proj: Linear,
    /// The 1×1 convolution `(D, 512, 1, 1)` applied as a linear map on channels-last features.
    encoder_img_feat_input_proj: Option<Linear>,
    encoder_1d_feature_pos_embed: Tensor,
    queries: Box<dyn QueryProvider>,
    action_head: Linear,
    /// Names of tensors that are buffers, never trained (frozen batch norm).
    frozen: Vec<String>,
    /// 2D sine embeddings by feature-map size: they depend only on (h, w).
    camera_pos_cache: Mutex<HashMap<(usize, usize), Tensor>>,
    /// The precision the ResNet18 computes in (f32, or bf16/f16 on a GPU): its maps are most of ACT's
    /// activation memory. Its weights stay f32 (cast on use), and the transformer computes in f32.
    backbone_dtype: DType,
}

/// Where the injected query provider's weights live: ACT's own `decoder_pos_embed`, or `maq.*` for a mixture.
pub fn query_prefix(cfg: &ActConfig) -> &'static str {
    match cfg.queries {
        maq::QueryConfig::Mixture(_) => MAQ_PREFIX,
        _ => FIXED_QUERY_PREFIX,
    }
}

/// Where the mixture of action queries keeps its parameters.
const MAQ_PREFIX: &str = "maq";
/// ACT's own learned query embedding (LeRobot's name).
const FIXED_QUERY_PREFIX: &str = "decoder_pos_embed";

/// Whether `name` (without `model.`) belongs to a query provider of either kind.
pub fn is_query_tensor(name: &str) -> bool {
    [MAQ_PREFIX, FIXED_QUERY_PREFIX].iter().any(|p| maq::params::is_under(name, p))
}

impl ActModel {
    /// Runs the ResNet18 in `dtype` (see [`ActModel`]'s field); f32 by default.
    pub fn set_backbone_dtype(&mut self, dtype: DType) {
        self.backbone_dtype = dtype;
    }

    /// Builds the network under `vb` (LeRobot's keys, without the `model.` prefix).
    pub fn new(cfg: &ActConfig, vb: VarBuilder) -> crate::Result<Self> {
        cfg.validate()?;
        let d = cfg.dim_model;
        let state_dim = cfg.state_dim();
        let mut frozen = Vec::new();
        let vae = if cfg.use_vae {
            let n_tokens = 1 + state_dim.is_some() as usize + cfg.chunk_size;
            Some(VaeEncoder {
                encoder: Encoder::new(cfg, cfg.n_vae_encoder_layers, vb.pp("vae_encoder"))?,
                cls_embed: vb.pp("vae_encoder_cls_embed").get_with_hints((1, d), "weight", Init::Randn { mean: 0.0, stdev: 1.0 })?,
                robot_state_input_proj: state_dim.map(|s| linear(s, d, vb.pp("vae_encoder_robot_state_input_proj"))).transpose()?,
                action_input_proj: linear(cfg.action_dim(), d, vb.pp("vae_encoder_action_input_proj"))?,
                latent_output_proj: linear(d, 2 * cfg.latent_dim, vb.pp("vae_encoder_latent_output_proj"))?,
                pos_enc: Mutex::new(None),
                n_tokens,
                latent_dim: cfg.latent_dim,
            })
        } else {
            None
        };
        let has_cameras = !cfg.image_features().is_empty();
        let backbone = if has_cameras { Some(ResNet18::new(vb.pp("backbone"), &mut frozen)?) } else { None };
        let encoder_img_feat_input_proj = if has_cameras {
            let pvb = vb.pp("encoder_img_feat_input_proj");
            let cin = ResNet18::OUT_CHANNELS;
            let bound = 1.0 / (cin as f64).sqrt();
            let w = pvb.get_with_hints((d, cin, 1, 1), "weight", Init::Uniform { lo: -bound, up: bound })?;
            let b = pvb.get_with_hints(d, "bias", Init::Uniform { lo: -bound, up: bound })?;
            Some(Linear::new(w.reshape((d, cin))?, Some(b)))
        } else {
            None
        };
        let decoder = Decoder {
            layers: (0..cfg.n_decoder_layers)
                .map(|i| DecoderLayer::new(cfg, vb.pp("decoder").pp("layers").pp(i)))
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(d, 1e-5, vb.pp("decoder").pp("norm"))?,
        };
        let queries = build_query_provider(&cfg.queries, cfg.chunk_size, d, vb.pp(query_prefix(cfg)))?;
        Ok(Self {
            vae,
            backbone,
            encoder: Encoder::new(cfg, cfg.n_encoder_layers, vb.pp("encoder"))?,
            decoder,
            encoder_robot_state_input_proj: state_dim.map(|s| linear(s, d, vb.pp("encoder_robot_state_input_proj"))).transpose()?,
            encoder_env_state_input_proj: cfg.env_state_dim().map(|e| linear(e, d, vb.pp("encoder_env_state_input_proj"))).transpose()?,
            encoder_latent_input_proj: linear(cfg.latent_dim, d, vb.pp("encoder_latent_input_proj"))?,
            encoder_img_feat_input_proj,
            encoder_1d_feature_pos_embed: vb.pp("encoder_1d_feature_pos_embed").get_with_hints(
                (cfg.n_1d_tokens(), d),
                "weight",
                Init::Randn { mean: 0.0, stdev: 1.0 },
            )?,
            queries,
            action_head: linear(d, cfg.action_dim(), vb.pp("action_head"))?,
            frozen,
            camera_pos_cache: Mutex::new(HashMap::new()),
            backbone_dtype: DType::F32,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &ActConfig {
        &self.cfg
    }

    pub fn query_provider(&self) -> &dyn QueryProvider {
        self.queries.as_ref()
    }

    /// Tensor names that are buffers (frozen batch norm), relative to the builder root.
    pub fn frozen_tensors(&self) -> &[String] {
        &self.frozen
    }

    fn camera_pos(&self, h: usize, w: usize, dtype: DType, device: &candle_core::Device) -> Result<Tensor> {
        let mut cache = self.camera_pos_cache.lock().expect("position cache lock");
        if let Some(t) = cache.get(&(h, w)) {
            return Ok(t.clone());
        }
        // (D, h, w) → (h·w, D), row-major over the feature map like `rearrange("b c h w -> (h w) b c")`.
        let pos = sine_position_embedding_2d(h, w, self.cfg.dim_model, device)?.to_dtype(dtype)?.flatten_from(1)?.t()?.contiguous()?;
        cache.insert((h, w), pos.clone());
        Ok(pos)
    }

    /// The CVAE posterior `(mu, log σ²)` over `[cls, state?, actions]`.
    fn posterior(
        &self,
        vae: &VaeEncoder,
        inputs: &ActInputs,
        actions: &Tensor,
        is_pad: &Tensor,
        rng: Option<&TrainRng>,
    ) -> Result<(Tensor, Tensor)> {
        let b = actions.dim(0)?;
        let mut tokens = vec![maq::nn::repeat_batch(&vae.cls_embed, b)?];
        if let (Some(proj), Some(state)) = (&vae.robot_state_input_proj, inputs.state) {
            tokens.push(proj.forward(state)?.unsqueeze(1)?);
        }
        let n_prefix = tokens.len();
        tokens.push(vae.action_input_proj.forward(actions)?);
        let x = Tensor::cat(&tokens, 1)?; // (B, 1 + state? + K, D)
        let prefix_pad = Tensor::zeros((b, n_prefix), DType::U8, actions.device())?;
        let mask = Tensor::cat(&[prefix_pad, is_pad.to_dtype(DType::U8)?], 1)?;
        let pos_enc = vae.pos_enc(self.cfg.dim_model, x.dtype(), x.device())?;
        let out = vae.encoder.forward(&x, Some(&pos_enc), Some(&mask), rng)?;
        let params = vae.latent_output_proj.forward(&out.narrow(1, 0, 1)?.squeeze(1)?)?; // (B, 2·latent)
        Ok((params.narrow(1, 0, vae.latent_dim)?, params.narrow(1, vae.latent_dim, vae.latent_dim)?))
    }

    /// One forward pass; a training pass when `rng` is given (dropout, CVAE posterior), whose `step`
    /// drives the router temperature.
    pub fn forward(&self, inputs: &ActInputs, rng: Option<&TrainRng>, step: usize) -> crate::Result<ActOutput> {
        let train = rng.is_some();
        let d = self.cfg.dim_model;
        let reference = inputs.images.first().copied().or(inputs.env_state).or(inputs.state);
        let reference = reference.ok_or_else(|| crate::Error::Input("ACT needs camera images or an environment state".into()))?;
        let (b, device, dtype) = (reference.dim(0)?, reference.device().clone(), reference.dtype());

        let latent = match (&self.vae, inputs.actions, inputs.action_is_pad, train) {
            (Some(vae), Some(actions), Some(is_pad), true) => Some(self.posterior(vae, inputs, actions, is_pad, rng)?),
            _ => None,
        };
        // The posterior runs only in training passes, so `rng` is there whenever `latent` is.
        let latent_sample = match (&latent, rng) {
            (Some((mu, logvar)), Some(rng)) => {
                let noise = match inputs.latent_noise {
                    Some(n) => n.clone(),
                    None => rng.normal(mu.dims(), mu.device())?.to_dtype(mu.dtype())?,
                };
                (mu + (logvar / 2.0)?.exp()? * noise)?
            }
            _ => Tensor::zeros((b, self.cfg.latent_dim), dtype, &device)?,
        };

        // Encoder tokens: [latent, state?, env?, camera tokens...], each with its position embedding.
        let mut tokens = vec![self.encoder_latent_input_proj.forward(&latent_sample)?.unsqueeze(1)?];
        if let Some(proj) = &self.encoder_robot_state_input_proj {
            let state = inputs.state.ok_or_else(|| crate::Error::Input("missing observation.state".into()))?;
            tokens.push(proj.forward(state)?.unsqueeze(1)?);
        }
        if let Some(proj) = &self.encoder_env_state_input_proj {
            let env = inputs.env_state.ok_or_else(|| crate::Error::Input("missing observation.environment_state".into()))?;
            tokens.push(proj.forward(env)?.unsqueeze(1)?);
        }
        let mut pos = vec![self.encoder_1d_feature_pos_embed.clone()];
        if let (Some(backbone), Some(proj)) = (&self.backbone, &self.encoder_img_feat_input_proj) {
            for img in &inputs.images {
                // The backbone runs channels-last, so its map is already token-major.
                let img = img.permute((0, 2, 3, 1))?.to_dtype(self.backbone_dtype)?.contiguous()?;
                let feat = backbone.forward(&img, train)?.to_dtype(dtype)?; // (B, h, w, 512)
                let (_, h, w, _) = feat.dims4()?;
                pos.push(self.camera_pos(h, w, dtype, &device)?);
                tokens.push(proj.forward(&feat.flatten(1, 2)?)?); // (B, h·w, D)
            }
        }
        let x = Tensor::cat(&tokens, 1)?; // (B, S, D)
        let pos = Tensor::cat(&pos, 0)?.unsqueeze(0)?; // (1, S, D)
        let memory = self.encoder.forward(&x, Some(&pos), None, rng)?;

        // The chunk query: ACT's learned embedding, or MAQ's routed mixture over the encoder memory.
        let ctx = if train { QueryContext::training(step) } else { QueryContext::inference() };
        let query = self.queries.forward(&ctx.with_group("encoder", memory.clone())?)?;
        let query_pos = query.queries.to_dtype(dtype)?; // (B, K, D)
        let mut y = Tensor::zeros((b, self.cfg.chunk_size, d), dtype, &device)?;
        for layer in &self.decoder.layers {
            y = layer.forward(&y, &memory, &query_pos, &pos, rng)?;
        }
        let y = self.decoder.norm.forward(&y)?;
        let actions = self.action_head.forward(&y)?; // (B, K, A)
        Ok(ActOutput { actions, latent, query })
    }
}

/// `mean_batch Σ_latent −½(1 + log σ² − μ² − σ²)`, LeRobot's KL term.
pub fn kl_divergence(mu: &Tensor, logvar: &Tensor) -> Result<Tensor> {
    let inner = ((logvar + 1.0)? - mu.sqr()? - logvar.exp()?)?;
    (inner * -0.5)?.sum(D::Minus1)?.mean_all()
}
