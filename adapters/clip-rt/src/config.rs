//! CLIP-RT+ configuration: the OpenCLIP towers (open_clip's `vision_cfg` / `text_cfg`), what CLIP-RT+ adds
//! (the action chunk, the MLPResNet head, the prompt) and the action query provider, with presets for the
//! released LIBERO geometry (`ViT-H-14-378-quickgelu`) and a tiny random-weight model for tests and the
//! built-in simulator.
//!
//! The action decoder has no geometry of its own: CLIP-RT+ builds it from a copy of the text config (same
//! width, heads, layers, MLP and vocabulary) with a context of 2 + K tokens, K = chunk × action_dim.

use maq::{MixtureConfig, QueryChoice, QueryConfig, QueryDefaults, QueryKind, RouterConfig, RouterKind};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// OpenAI CLIP's pixel statistics (open_clip's `OPENAI_DATASET_MEAN` / `_STD`), which CLIP-RT+ uses,
/// with open_clip's digits.
#[allow(clippy::excessive_precision)]
pub const OPENAI_CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
pub const OPENAI_CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];
/// CLIP-RT+'s LIBERO prompt; `{}` is replaced by the task instruction.
pub const LIBERO_PROMPT: &str = "what motion should the robot arm perform to complete the instruction '{}'?";
/// N of MAQ on CLIP-RT+ (paper §4.6).
pub const DEFAULT_NUM_QUERIES: usize = 16;
/// CLIP-RT+'s action queries: its decoder's pad tokens by default, or the paper's MAQ (N = 16, the token
/// preserving router over the two feature tokens).
pub const QUERY_DEFAULTS: QueryDefaults = QueryDefaults {
    default: QueryKind::Placeholder,
    accepted: &[QueryKind::Placeholder, QueryKind::Maq],
    num_queries: DEFAULT_NUM_QUERIES,
    router: RouterKind::Token,
};
/// The query-context groups the towers expose, `(B, 1, D)` each: the L2-normalized image and instruction
/// features that also open the decoder's input.
pub const IMAGE_GROUP: &str = "image";
pub const INSTRUCTION_GROUP: &str = "instruction";

/// Limits that no real CLIP-RT+ comes near; a config past them is a typo that would allocate terabytes.
const MAX_IMAGE_SIZE: usize = 4096;
const MAX_WIDTH: usize = 16_384;
const MAX_LAYERS: usize = 256;
const MAX_VOCAB: usize = 1 << 20;
const MAX_CONTEXT: usize = 4096;

/// The vision tower (open_clip `VisionTransformer` with `pool_type='tok'`, learnable positions, `ln_pre`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub layers: usize,
    /// open_clip stores `head_width`; heads = width / head_width.
    pub heads: usize,
    /// `mlp.c_fc` output width (`width × mlp_ratio`).
    pub mlp_width: usize,
}

impl VisionConfig {
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Tokens through the tower: the class token and the patches.
    pub fn num_positions(&self) -> usize {
        self.grid() * self.grid() + 1
    }
}

/// The text tower (open_clip `TextTransformer`: causal mask, argmax (EOT) pooling, no projection bias).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    pub context_length: usize,
    pub vocab_size: usize,
    pub width: usize,
    pub heads: usize,
    pub layers: usize,
    pub mlp_width: usize,
}

/// How images of another size reach the tower's (open_clip's `resize_mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizeMode {
    /// Shorter side to the tower's size, then a center crop (open_clip's default, CLIP-RT+'s path).
    #[default]
    Shortest,
    /// Both sides to the tower's size, ignoring the aspect ratio.
    Squash,
}

/// The whole CLIP-RT+ policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipRtConfig {
    /// The open_clip model this geometry is, for reports (`ViT-H-14-378-quickgelu`).
    pub model_name: String,
    /// Width of the image and text features (`visual.proj`, `text_projection`); the decoder reads them as
    /// tokens, so it equals the text width.
    pub embed_dim: usize,
    /// `x · sigmoid(1.702 x)` in every MLP (else exact GELU).
    pub quick_gelu: bool,
    pub vision: VisionConfig,
    pub text: TextConfig,
    #[serde(default = "default_norm_eps")]
    pub norm_eps: f64,
    /// A `logit_bias` scalar beside `logit_scale` (open_clip's `init_logit_bias`); neither is on the action path.
    #[serde(default)]
    pub logit_bias: bool,
    #[serde(default = "default_mean")]
    pub pixel_mean: [f32; 3],
    #[serde(default = "default_std")]
    pub pixel_std: [f32; 3],
    #[serde(default)]
    pub resize_mode: ResizeMode,
    /// Actions per chunk (CLIP-RT+: 8).
    pub chunk_size: usize,
    /// Action width (CLIP-RT+ on LIBERO: 7).
    pub action_dim: usize,
    /// The decoder token whose embedding fills the K placeholder positions (CLIP-RT+: 0).
    #[serde(default)]
    pub pad_id: u32,
    /// Hidden width of the MLPResNet head (CLIP-RT+: `embed_dim`).
    pub head_hidden_dim: usize,
    pub head_blocks: usize,
    /// The prompt around the task instruction; `{}` marks where it goes.
    #[serde(default = "default_prompt")]
    pub prompt_template: String,
    /// The camera feature this policy reads (`observation.images.<cam>`); `None`: a batch's only camera.
    #[serde(default)]
    pub camera: Option<String>,
    pub queries: QueryConfig,
}

fn default_norm_eps() -> f64 {
    1e-5
}

fn default_mean() -> [f32; 3] {
    OPENAI_CLIP_MEAN
}

fn default_std() -> [f32; 3] {
    OPENAI_CLIP_STD
}

fn default_prompt() -> String {
    LIBERO_PROMPT.to_string()
}

impl ClipRtConfig {
    /// The pad-token placeholders of CLIP-RT+ itself.
    pub fn placeholder_queries() -> QueryConfig {
        QueryConfig::Placeholder { learned_pad: true }
    }

    fn with_geometry(model_name: &str, embed_dim: usize, vision: VisionConfig, text: TextConfig) -> Self {
        Self {
            model_name: model_name.into(),
            embed_dim,
            quick_gelu: true,
            vision,
            text,
            norm_eps: default_norm_eps(),
            logit_bias: false,
            pixel_mean: OPENAI_CLIP_MEAN,
            pixel_std: OPENAI_CLIP_STD,
            resize_mode: ResizeMode::Shortest,
            chunk_size: 8,
            action_dim: 7,
            pad_id: 0,
            head_hidden_dim: embed_dim,
            head_blocks: 2,
            prompt_template: default_prompt(),
            camera: None,
            queries: Self::placeholder_queries(),
        }
    }

    /// CLIP-RT+ on LIBERO: `ViT-H-14-378-quickgelu` (DFN5B weights) + the action decoder, chunks of 8 × 7.
    pub fn libero() -> Self {
        let vision = VisionConfig { image_size: 378, patch_size: 14, width: 1280, layers: 32, heads: 16, mlp_width: 5120 };
        let text = TextConfig { context_length: 77, vocab_size: 49408, width: 1024, heads: 16, layers: 24, mlp_width: 4096 };
        Self::with_geometry("ViT-H-14-378-quickgelu", 1024, vision, text)
    }

    /// A random-weight model for tests and the built-in simulator, the geometry of the reference fixtures
    /// (scripts/gen_clip_rt_fixtures.py): 28 px images of 2×2 patches, widths 64 / 32, two layers each, and
    /// the real CLIP vocabulary so that the CLIP tokenizer drives it.
    pub fn tiny() -> Self {
        let vision = VisionConfig { image_size: 28, patch_size: 14, width: 64, layers: 2, heads: 4, mlp_width: 256 };
        let text = TextConfig { context_length: 77, vocab_size: 49408, width: 32, heads: 4, layers: 2, mlp_width: 128 };
        Self::with_geometry("tiny (ViT-H-14-378-quickgelu layout)", 32, vision, text)
    }

    /// A preset by name: `libero` or `tiny`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "libero" => Ok(Self::libero()),
            "tiny" => Ok(Self::tiny()),
            other => Err(Error::Config(format!("unknown preset '{other}' (presets: libero, tiny)"))),
        }
    }

    /// K: one decoder token per action scalar of the chunk.
    pub fn action_tokens(&self) -> usize {
        self.chunk_size * self.action_dim
    }

    /// The decoder's context: the image feature, the instruction feature and the K action tokens.
    pub fn decoder_context(&self) -> usize {
        2 + self.action_tokens()
    }

    /// The paper's MAQ for CLIP-RT+: N queries routed by one linear layer over the two feature tokens
    /// `[img_feat, inst_feat]` flattened (`2D → N`).
    pub fn mixture_of_action_queries(&self, num_queries: usize) -> QueryConfig {
        QueryConfig::Mixture(MixtureConfig::new(num_queries, RouterConfig::TokenPreserving { num_tokens: 2, hidden_dim: None }))
    }

    /// The query provider for a command-line choice (see [`QUERY_DEFAULTS`]): CLIP-RT+'s pad tokens by
    /// default; MAQ with N (default [`DEFAULT_NUM_QUERIES`]) and the router: `token` (default: token
    /// preserving over the two feature tokens), `mean` (mean pooling, one pool per feature) or `latent`
    /// (Perceiver-style latent pooling).
    pub fn query_config(&self, choice: &QueryChoice) -> Result<QueryConfig> {
        let router = |kind| -> maq::Result<RouterConfig> {
            Ok(match kind {
                RouterKind::Token => RouterConfig::TokenPreserving { num_tokens: 2, hidden_dim: None },
                RouterKind::Mean => RouterConfig::MeanPooling {
                    pools: vec![vec![IMAGE_GROUP.to_string()], vec![INSTRUCTION_GROUP.to_string()]],
                    hidden_dim: None,
                },
                RouterKind::Latent => RouterConfig::latent_pooling_for_width(self.text.width),
            })
        };
        Ok(choice.resolve("clip-rt", &QUERY_DEFAULTS, |_| Self::placeholder_queries(), router)?)
    }

    /// The prompt for a task instruction.
    pub fn prompt(&self, instruction: &str) -> String {
        self.prompt_template.replacen("{}", instruction, 1)
    }

    pub fn validate(&self) -> Result<()> {
        self.validate_towers()?;
        let bad = |m: String| Err(Error::Config(m));
        if self.chunk_size == 0 || self.action_dim == 0 || self.decoder_context() > MAX_CONTEXT {
            return bad(format!(
                "chunk_size {} × action_dim {} must be positive with 2 + K ≤ {MAX_CONTEXT}",
                self.chunk_size, self.action_dim
            ));
        }
        if self.head_hidden_dim == 0 || self.head_hidden_dim > MAX_WIDTH || self.head_blocks > MAX_LAYERS {
            return bad(format!("head_hidden_dim {} must be in 1..={MAX_WIDTH}, head_blocks ≤ {MAX_LAYERS}", self.head_hidden_dim));
        }
        if self.pad_id as usize >= self.text.vocab_size {
            return bad(format!("pad_id {} is outside the decoder's vocabulary of {}", self.pad_id, self.text.vocab_size));
        }
        if !self.prompt_template.contains("{}") {
            return bad(format!("prompt_template {:?} has no '{{}}' for the instruction", self.prompt_template));
        }
        if let Some(c) = self.camera.as_ref().filter(|c| !c.starts_with("observation.images.")) {
            return bad(format!("camera '{c}' is not an 'observation.images.<name>' feature"));
        }
        match &self.queries {
            QueryConfig::Fixed => {
                return bad("CLIP-RT+'s action queries are its decoder's pad tokens: use placeholder or maq queries".into())
            }
            QueryConfig::Mixture(m) => check_router(&m.router)?,
            QueryConfig::Placeholder { .. } => {}
        }
        Ok(self.queries.validate()?)
    }

    /// The towers' geometry, the pixel statistics and the norm epsilon.
    fn validate_towers(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(m));
        let (v, t) = (&self.vision, &self.text);
        if v.patch_size == 0 || v.image_size == 0 || v.image_size % v.patch_size != 0 || v.image_size > MAX_IMAGE_SIZE {
            return bad(format!(
                "vision: image size {} must be a positive multiple of the patch size {} (at most {MAX_IMAGE_SIZE})",
                v.image_size, v.patch_size
            ));
        }
        check_tower("vision", v.width, v.heads, v.layers, v.mlp_width)?;
        check_tower("text", t.width, t.heads, t.layers, t.mlp_width)?;
        if t.vocab_size == 0 || t.vocab_size > MAX_VOCAB || t.context_length < 2 || t.context_length > MAX_CONTEXT {
            return bad(format!(
                "text: vocabulary {} must be in 1..={MAX_VOCAB} and the context {} in 2..={MAX_CONTEXT} (start and end tokens)",
                t.vocab_size, t.context_length
            ));
        }
        if self.embed_dim != t.width {
            return bad(format!(
                "embed_dim {} must equal the text width {}: the decoder (a copy of the text tower) reads the features as tokens",
                self.embed_dim, t.width
            ));
        }
        let eps_ok = self.norm_eps > 0.0 && self.norm_eps < 1.0;
        if !eps_ok || self.pixel_std.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            return bad(format!("norm_eps {} must be in (0, 1) and pixel_std {:?} positive", self.norm_eps, self.pixel_std));
        }
        Ok(())
    }
}

fn check_tower(name: &str, width: usize, heads: usize, layers: usize, mlp_width: usize) -> Result<()> {
    if width == 0 || width > MAX_WIDTH || heads == 0 || !width.is_multiple_of(heads) {
        return Err(Error::Config(format!("{name}: width {width} must be in 1..={MAX_WIDTH} and divisible by {heads} heads")));
    }
    if layers == 0 || layers > MAX_LAYERS || mlp_width == 0 || mlp_width > 8 * MAX_WIDTH {
        return Err(Error::Config(format!("{name}: {layers} layers (1..={MAX_LAYERS}) and MLP width {mlp_width} must be positive")));
    }
    Ok(())
}

/// The routers read the two feature tokens: a token preserving router must flatten exactly two, a mean
/// pooling router pools groups that exist.
fn check_router(router: &RouterConfig) -> Result<()> {
    match router {
        RouterConfig::TokenPreserving { num_tokens, .. } if *num_tokens != 2 => Err(Error::Config(format!(
            "the token preserving router sees the 2 feature tokens [{IMAGE_GROUP}, {INSTRUCTION_GROUP}], not {num_tokens}"
        ))),
        RouterConfig::MeanPooling { pools, .. } => match pools.iter().flatten().find(|g| *g != IMAGE_GROUP && *g != INSTRUCTION_GROUP) {
            Some(g) => Err(Error::Config(format!(
                "mean pooling router: no context group '{g}' (CLIP-RT+ has '{IMAGE_GROUP}' and '{INSTRUCTION_GROUP}')"
            ))),
            None => Ok(()),
        },
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_have_the_released_geometry() -> Result<()> {
        for name in ["libero", "tiny"] {
            ClipRtConfig::preset(name)?.validate()?;
        }
        let libero = ClipRtConfig::libero();
        assert_eq!((libero.action_tokens(), libero.decoder_context(), libero.vision.num_positions()), (56, 58, 730));
        assert!(ClipRtConfig::preset("bridge").is_err());
        assert_eq!(
            libero.prompt("open the drawer"),
            "what motion should the robot arm perform to complete the instruction 'open the drawer'?"
        );
        Ok(())
    }

    #[test]
    fn query_choices_map_to_providers() -> Result<()> {
        let c = ClipRtConfig::libero();
        let choice = |kind, n, router| QueryChoice { kind, num_queries: n, router };
        assert_eq!(c.query_config(&QueryChoice::default())?, QueryConfig::Placeholder { learned_pad: true });
        let QueryConfig::Mixture(m) = c.query_config(&choice(Some(QueryKind::Maq), None, None))? else { panic!("maq is a mixture") };
        assert_eq!((m.num_queries, &m.router), (16, &RouterConfig::TokenPreserving { num_tokens: 2, hidden_dim: None }));
        for router in [RouterKind::Mean, RouterKind::Latent] {
            let mut with = c.clone();
            with.queries = c.query_config(&choice(Some(QueryKind::Maq), Some(4), Some(router)))?;
            with.validate()?;
            assert_eq!(with.queries.kind(), QueryKind::Maq);
        }
        let err = c.query_config(&choice(Some(QueryKind::Fixed), None, None)).unwrap_err().to_string();
        assert!(err.contains("placeholder or maq"), "{err}");
        assert!(c.query_config(&choice(Some(QueryKind::Placeholder), Some(4), None)).is_err());
        Ok(())
    }

    #[test]
    fn inconsistent_configs_are_rejected() {
        let reject = |edit: &dyn Fn(&mut ClipRtConfig), needle: &str| {
            let mut c = ClipRtConfig::tiny();
            edit(&mut c);
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains(needle), "{err} (expected '{needle}')");
        };
        reject(&|c| c.vision.image_size = 30, "multiple of the patch size");
        reject(&|c| c.vision.heads = 3, "divisible by 3 heads");
        reject(&|c| c.embed_dim = 48, "must equal the text width");
        reject(&|c| c.text.vocab_size = 1 << 30, "vocabulary");
        reject(&|c| c.vision.layers = 100_000, "layers");
        reject(&|c| c.chunk_size = 0, "chunk_size");
        reject(&|c| c.pad_id = 49408, "pad_id");
        reject(&|c| c.prompt_template = "no slot".into(), "prompt_template");
        reject(&|c| c.camera = Some("top".into()), "observation.images");
        reject(&|c| c.queries = QueryConfig::Fixed, "pad tokens");
        reject(
            &|c| c.queries = QueryConfig::Mixture(MixtureConfig::new(4, RouterConfig::TokenPreserving { num_tokens: 3, hidden_dim: None })),
            "2 feature tokens",
        );
        reject(
            &|c| {
                c.queries = QueryConfig::Mixture(MixtureConfig::new(
                    4,
                    RouterConfig::MeanPooling { pools: vec![vec!["vision".into()]], hidden_dim: None },
                ))
            },
            "no context group 'vision'",
        );
    }
}
