//! The tensor and feature names every other module shares: the prefixes the network builds its modules
//! under, the batch keys, and the predicates that sort a tensor name into frozen base, LoRA and the modules
//! trained in full. A leaf (it imports nothing of the crate), so that loading, fine-tuning, auditing and the
//! policy can all ask "what is this tensor?" without importing each other.

use maq::params::is_under;

pub use maq::ACTION_KEY;

/// The batch key of the proprio state `(B, P)`.
pub const STATE_KEY: &str = "observation.state";

/// Where the query provider's tensors live.
pub const QUERY_PREFIX: &str = "action_queries";

/// Where an audited model's LoRA tensors are recorded.
pub(crate) const LORA_PREFIX: &str = "lora";

/// FiLM's per-block `scale` / `shift` projections inside the vision towers.
pub(crate) fn is_film(name: &str) -> bool {
    name.starts_with("vision_backbone.")
        && [".scale.weight", ".scale.bias", ".shift.weight", ".shift.bias"].iter().any(|s| name.ends_with(s))
}

/// The modules that train in full (not through LoRA): FiLM, the proprio projector, the action head and
/// the query provider. Everything else is base weight.
pub fn is_trained_in_full(name: &str) -> bool {
    is_film(name) || is_under(name, "proprio_projector") || is_under(name, "action_head") || is_under(name, QUERY_PREFIX)
}

pub use maq_lora::is_lora;
