//! OpenVLA-OFT configuration: the Prismatic fused vision backbone (DINOv2 + SigLIP), the Llama-2 language
//! model, the OFT heads and the action query provider, with presets for the released 7B geometry
//! (LIBERO, ALOHA) and a tiny random-weight model for tests.

use maq::nn::Activation;
use maq::{MixtureConfig, QueryConfig, RouterConfig};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// ImageNet statistics (DINOv2's `timm` data config).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
/// SigLIP's data config: `(x − 0.5) / 0.5`.
pub const SIGLIP_MEAN: [f32; 3] = [0.5, 0.5, 0.5];
pub const SIGLIP_STD: [f32; 3] = [0.5, 0.5, 0.5];

/// One `timm` VisionTransformer as Prismatic builds it (`num_classes = 0`, `img_size` overridden).
///
/// Both towers add their position embedding to the patch tokens only (DINOv2-reg is `no_embed_class`,
/// SigLIP has no class token), so `pos_embed` is always `(1, num_patches, width)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VitConfig {
    /// The `timm` model this geometry is, for reports.
    pub timm_model_id: String,
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub depth: usize,
    pub num_heads: usize,
    /// Hidden width of the block MLP (`mlp.fc1` output).
    pub mlp_hidden: usize,
    /// A `cls_token` (DINOv2) in front of the patches.
    pub class_token: bool,
    /// Register tokens after the class token (DINOv2-reg: 4).
    pub reg_tokens: usize,
    /// LayerScale (`ls1`, `ls2`) after attention and MLP (DINOv2).
    pub layer_scale: bool,
    pub activation: Activation,
    /// SigLIP's attention-pooling head (`attn_pool.*`): in the checkpoint, unused by OpenVLA.
    pub attention_pool: bool,
    pub norm_eps: f64,
    /// Per-channel normalization of `[0, 1]` pixels for this tower.
    pub pixel_mean: [f32; 3],
    pub pixel_std: [f32; 3],
}

impl VitConfig {
    /// DINOv2 ViT-L/14 with 4 registers at 224 px (`vit_large_patch14_reg4_dinov2.lvd142m`).
    pub fn dinov2_vit_large_reg4() -> Self {
        Self {
            timm_model_id: "vit_large_patch14_reg4_dinov2.lvd142m".into(),
            image_size: 224,
            patch_size: 14,
            width: 1024,
            depth: 24,
            num_heads: 16,
            mlp_hidden: 4096,
            class_token: true,
            reg_tokens: 4,
            layer_scale: true,
            activation: Activation::Gelu,
            attention_pool: false,
            norm_eps: 1e-6,
            pixel_mean: IMAGENET_MEAN,
            pixel_std: IMAGENET_STD,
        }
    }

    /// SigLIP SO400M/14 at 224 px (`vit_so400m_patch14_siglip_224`).
    pub fn siglip_so400m() -> Self {
        Self {
            timm_model_id: "vit_so400m_patch14_siglip_224".into(),
            image_size: 224,
            patch_size: 14,
            width: 1152,
            depth: 27,
            num_heads: 16,
            mlp_hidden: 4304,
            class_token: false,
            reg_tokens: 0,
            layer_scale: false,
            // timm 0.9's SigLIP port uses exact GELU, and Prismatic overrides no activation.
            activation: Activation::Gelu,
            attention_pool: true,
            norm_eps: 1e-6,
            pixel_mean: SIGLIP_MEAN,
            pixel_std: SIGLIP_STD,
        }
    }

    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Tokens in front of the patches (class + registers), dropped from the features.
    pub fn num_prefix_tokens(&self) -> usize {
        self.class_token as usize + self.reg_tokens
    }

    fn validate(&self, name: &str) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("{name}: {m}")));
        if self.patch_size == 0 || self.image_size == 0 || !self.image_size.is_multiple_of(self.patch_size) {
            return bad(format!("image size {} must be a positive multiple of the patch size {}", self.image_size, self.patch_size));
        }
        if self.num_heads == 0 || !self.width.is_multiple_of(self.num_heads) {
            return bad(format!("width {} is not divisible by {} heads", self.width, self.num_heads));
        }
        // Prismatic reads the output of block depth − 2 (the second-to-last).
        if self.depth < 2 {
            return bad(format!("depth {} < 2: there is no second-to-last block to read features from", self.depth));
        }
        if self.mlp_hidden == 0 {
            return bad("mlp_hidden must be positive".into());
        }
        if !matches!(self.activation, Activation::Gelu | Activation::GeluTanh) {
            return bad(format!("activation {:?}: timm's ViTs here use gelu or gelu_tanh", self.activation));
        }
        if self.pixel_std.iter().any(|s| !(*s > 0.0)) {
            return bad(format!("pixel_std {:?} must be positive", self.pixel_std));
        }
        Ok(())
    }
}

/// Llama-2 as `transformers`' `LlamaConfig` names it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LlamaConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    /// OpenVLA pads Llama-2's 32000 tokens (+ `<PAD>`) to a multiple of 64: 32064.
    pub vocab_size: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    pub max_position_embeddings: usize,
}

impl LlamaConfig {
    /// Llama-2-7B with OpenVLA's vocabulary.
    pub fn llama2_7b() -> Self {
        Self {
            hidden_size: 4096,
            intermediate_size: 11008,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: 32,
            vocab_size: 32064,
            rms_norm_eps: 1e-5,
            rope_theta: 10000.0,
            max_position_embeddings: 2048,
        }
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("language model: {m}")));
        let (h, kv) = (self.num_attention_heads, self.num_key_value_heads);
        if h == 0 || !self.hidden_size.is_multiple_of(h) {
            return bad(format!("hidden size {} is not divisible by {h} heads", self.hidden_size));
        }
        if kv == 0 || h % kv != 0 {
            return bad(format!("{h} attention heads are not a multiple of {kv} key/value heads"));
        }
        // Rotary embeddings rotate pairs of channels.
        if !self.head_dim().is_multiple_of(2) {
            return bad(format!("head dim {} must be even for rotary embeddings", self.head_dim()));
        }
        if self.num_hidden_layers == 0 || self.vocab_size == 0 || self.intermediate_size == 0 {
            return bad("layers, vocabulary and intermediate size must be positive".into());
        }
        Ok(())
    }
}

/// Token ids of the prompt layout `[BOS] + patches (+ proprio) + prompt (+ suffix) + K placeholders + [STOP]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromptTokens {
    pub bos_token_id: u32,
    /// `</s>` closes the sequence; the bidirectional model saw it there in training.
    pub stop_token_id: u32,
    pub pad_token_id: u32,
    /// Llama's empty token `▁` (29871) that training data has after `Out:`; appended when missing.
    pub prompt_suffix_token_id: Option<u32>,
}

/// The whole OpenVLA-OFT policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OftConfig {
    /// `vision_backbone.featurizer`: the first 3 channels of every image.
    pub dino: VitConfig,
    /// `vision_backbone.fused_featurizer`: the last 3 channels.
    pub siglip: VitConfig,
    pub llm: LlamaConfig,
    /// Camera features, in the order their patches are concatenated (LIBERO: third-person + wrist; ALOHA:
    /// top + two wrists). Each image runs through both towers.
    pub cameras: Vec<String>,
    /// Proprioceptive state width; `None` runs without the proprio token.
    pub proprio_dim: Option<usize>,
    /// Actions per chunk.
    pub chunk_size: usize,
    pub action_dim: usize,
    /// Hidden width of the MLPResNet L1 head (OpenVLA-OFT: the LLM width).
    pub head_hidden_dim: usize,
    pub head_blocks: usize,
    /// FiLM: the mean language embedding modulates every ViT block (OFT+, used for ALOHA).
    pub use_film: bool,
    pub prompt: PromptTokens,
    pub queries: QueryConfig,
}

impl OftConfig {
    fn seven_b(cameras: &[&str], proprio_dim: usize, chunk_size: usize, action_dim: usize, use_film: bool) -> Self {
        Self {
            dino: VitConfig::dinov2_vit_large_reg4(),
            siglip: VitConfig::siglip_so400m(),
            llm: LlamaConfig::llama2_7b(),
            cameras: cameras.iter().map(|c| c.to_string()).collect(),
            proprio_dim: Some(proprio_dim),
            chunk_size,
            action_dim,
            head_hidden_dim: 4096,
            head_blocks: 2,
            use_film,
            prompt: PromptTokens { bos_token_id: 1, stop_token_id: 2, pad_token_id: 32000, prompt_suffix_token_id: Some(29871) },
            queries: QueryConfig::Placeholder { learned_pad: false },
        }
    }

    /// `moojink/openvla-7b-oft-finetuned-libero-*`: 2 images, 8-d proprio, chunks of 8 × 7-d actions.
    pub fn libero() -> Self {
        Self::seven_b(&["observation.images.image", "observation.images.wrist_image"], 8, 8, 7, false)
    }

    /// OpenVLA-OFT+ on real ALOHA: 3 images, 14-d proprio, chunks of 25 × 14-d actions, FiLM on.
    pub fn aloha() -> Self {
        Self::seven_b(
            &["observation.images.cam_high", "observation.images.cam_left_wrist", "observation.images.cam_right_wrist"],
            14,
            25,
            14,
            true,
        )
    }

    /// A random-weight model small enough for unit tests that still runs every code path: two images of
    /// 2×2 patches, registers, LayerScale, SigLIP's pooling head, grouped-query attention, proprio, FiLM.
    pub fn tiny() -> Self {
        let vit = |id: &str, width, heads, mlp, dino: bool| VitConfig {
            timm_model_id: id.into(),
            image_size: 28,
            patch_size: 14,
            width,
            depth: 3,
            num_heads: heads,
            mlp_hidden: mlp,
            class_token: dino,
            reg_tokens: if dino { 4 } else { 0 },
            layer_scale: dino,
            activation: Activation::Gelu,
            attention_pool: !dino,
            norm_eps: 1e-6,
            pixel_mean: if dino { IMAGENET_MEAN } else { SIGLIP_MEAN },
            pixel_std: if dino { IMAGENET_STD } else { SIGLIP_STD },
        };
        Self {
            dino: vit("vit_large_patch14_reg4_dinov2 (tiny)", 32, 2, 64, true),
            siglip: vit("vit_so400m_patch14_siglip_224 (tiny)", 40, 2, 60, false),
            llm: LlamaConfig {
                hidden_size: 32,
                intermediate_size: 64,
                num_hidden_layers: 2,
                num_attention_heads: 4,
                num_key_value_heads: 2,
                vocab_size: 300,
                rms_norm_eps: 1e-5,
                rope_theta: 10000.0,
                max_position_embeddings: 256,
            },
            cameras: vec!["observation.images.top".into(), "observation.images.wrist".into()],
            proprio_dim: Some(5),
            chunk_size: 3,
            action_dim: 4,
            head_hidden_dim: 32,
            head_blocks: 2,
            use_film: true,
            prompt: PromptTokens { bos_token_id: 1, stop_token_id: 2, pad_token_id: 0, prompt_suffix_token_id: Some(3) },
            queries: QueryConfig::Placeholder { learned_pad: false },
        }
    }

    /// A preset by name: `libero`, `aloha` or `tiny`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "libero" => Ok(Self::libero()),
            "aloha" => Ok(Self::aloha()),
            "tiny" => Ok(Self::tiny()),
            other => Err(Error::Config(format!("unknown preset '{other}' (presets: libero, aloha, tiny)"))),
        }
    }

    /// The paper's MAQ for OpenVLA-OFT: N mixed queries routed by mean pooling, vision with proprio as one
    /// token and language as another, then one linear layer (`2D → N`).
    pub fn mixture_of_action_queries(&self, num_queries: usize) -> QueryConfig {
        QueryConfig::Mixture(MixtureConfig::new(num_queries, self.mean_pooling_router()))
    }

    /// The paper's router for OpenVLA-OFT: the mean of the vision and proprio tokens and the mean of the
    /// language tokens, then one linear layer.
    pub fn mean_pooling_router(&self) -> RouterConfig {
        let mut vision = vec!["vision".to_string()];
        if self.proprio_dim.is_some() {
            vision.push("proprio".to_string());
        }
        RouterConfig::MeanPooling { pools: vec![vision, vec!["language".to_string()]], hidden_dim: None }
    }

    pub fn num_images(&self) -> usize {
        self.cameras.len()
    }

    /// K: one placeholder token per action scalar of the chunk.
    pub fn action_tokens(&self) -> usize {
        self.chunk_size * self.action_dim
    }

    /// Patch tokens of all images (`256 × num_images` at 224 px).
    pub fn num_patch_tokens(&self) -> usize {
        self.dino.num_patches() * self.num_images()
    }

    /// Tokens the LLM sees in front of the prompt: patches, then the proprio token.
    pub fn num_vision_tokens(&self) -> usize {
        self.num_patch_tokens() + self.proprio_dim.is_some() as usize
    }

    /// Width of the fused patch features (1024 + 1152 = 2176).
    pub fn vision_dim(&self) -> usize {
        self.dino.width + self.siglip.width
    }

    pub fn validate(&self) -> Result<()> {
        self.dino.validate("DINOv2 (featurizer)")?;
        self.siglip.validate("SigLIP (fused_featurizer)")?;
        self.llm.validate()?;
        let bad = |m: String| Err(Error::Config(m));
        if self.dino.image_size != self.siglip.image_size || self.dino.patch_size != self.siglip.patch_size {
            return bad(format!(
                "both towers see the same image: sizes {} / {} and patches {} / {} must agree",
                self.dino.image_size, self.siglip.image_size, self.dino.patch_size, self.siglip.patch_size
            ));
        }
        // Prismatic supports 1–3 images (third-person + up to two wrist cameras).
        if !(1..=3).contains(&self.num_images()) {
            return bad(format!("OpenVLA-OFT takes 1, 2 or 3 camera images, got {} ({:?})", self.num_images(), self.cameras));
        }
        if self.chunk_size == 0 || self.action_dim == 0 || self.head_hidden_dim == 0 {
            return bad("chunk_size, action_dim and head_hidden_dim must be positive".into());
        }
        if self.proprio_dim == Some(0) {
            return bad("proprio_dim must be positive (or absent for no proprio token)".into());
        }
        let v = self.llm.vocab_size as u32;
        let p = &self.prompt;
        for (name, id) in [
            ("bos", Some(p.bos_token_id)),
            ("stop", Some(p.stop_token_id)),
            ("pad", Some(p.pad_token_id)),
            ("prompt suffix", p.prompt_suffix_token_id),
        ] {
            if let Some(id) = id {
                if id >= v {
                    return bad(format!("{name} token id {id} is outside the vocabulary of {v}"));
                }
            }
        }
        if let QueryConfig::Fixed = self.queries {
            return bad("OpenVLA-OFT's action queries are placeholder tokens: use placeholder or maq queries".into());
        }
        self.queries.validate()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_have_the_released_geometry() -> Result<()> {
        for name in ["libero", "aloha", "tiny"] {
            OftConfig::preset(name)?.validate()?;
        }
        let libero = OftConfig::libero();
        assert_eq!((libero.action_tokens(), libero.num_patch_tokens(), libero.vision_dim()), (56, 512, 2176));
        let aloha = OftConfig::aloha();
        assert_eq!((aloha.action_tokens(), aloha.num_patch_tokens(), aloha.num_images()), (350, 768, 3));
        assert!(OftConfig::preset("bridge").is_err());
        Ok(())
    }

    #[test]
    fn inconsistent_configs_are_rejected() {
        let mut c = OftConfig::tiny();
        c.cameras = (0..4).map(|i| format!("observation.images.{i}")).collect();
        assert!(c.validate().unwrap_err().to_string().contains("1, 2 or 3 camera images"));
        let mut c = OftConfig::tiny();
        c.siglip.image_size = 42;
        assert!(c.validate().unwrap_err().to_string().contains("same image"));
        let mut c = OftConfig::tiny();
        c.queries = QueryConfig::Fixed;
        assert!(c.validate().is_err());
        let mut c = OftConfig::tiny();
        c.dino.depth = 1;
        assert!(c.validate().unwrap_err().to_string().contains("second-to-last"));
    }
}
