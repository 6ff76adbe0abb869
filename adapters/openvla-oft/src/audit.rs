//! Parameter audit of OpenVLA-OFT / MAQ-OFT, counted on the real constructor without allocating weights.
//!
//! Rows follow the checkpoint's modules. `total_params` is the policy as deployed (backbone + heads + query
//! provider); LoRA adapters are counted on their own row and kept out of the total, since merging folds them
//! into the base weights. `trainable_params` is what OpenVLA-OFT's fine-tuning trains: LoRA, FiLM, the
//! proprio projector, the action head and the query provider (the base stays frozen).
//!
//! The paper quotes +655k parameters (0.0087 %) for MAQ on OpenVLA-OFT. The configured geometry gives
//! N·K·D = 10 · 56 · 4096 = 2,293,760 for the queries alone, plus 81,930 for the linear router: 2,375,690
//! (0.031 % of 7.71 B). The audit reports what the model builds.

use candle_core::DType;
use maq::params::is_under;
use maq::{Audit, AuditComponent, ParamCount};
use maq_lora::{LoraBuilder, LoraConfig, TargetModules};

use crate::config::OftConfig;
use crate::model::OftModel;
use crate::names::{is_film, LORA_PREFIX, QUERY_PREFIX};

/// OpenVLA-OFT's LoRA: `all-linear`, α = 16 (the count does not depend on α).
pub fn oft_lora_config(rank: usize) -> LoraConfig {
    LoraConfig::new(rank, 16.0, TargetModules::AllLinear)
}

/// Every tensor `cfg` builds, with LoRA of rank `lora_rank` on all linear layers when given (under `lora.`).
pub fn count(cfg: &OftConfig, lora_rank: Option<usize>) -> crate::Result<ParamCount> {
    let (_, count) = ParamCount::record(DType::F32, |vb| {
        let lora = match lora_rank {
            Some(r) => Some(LoraBuilder::fresh(oft_lora_config(r), vb.pp(LORA_PREFIX)).map_err(|e| maq::Error::Config(e.to_string()))?),
            None => None,
        };
        OftModel::new(cfg, vb, lora.as_ref()).map_err(|e| maq::Error::Config(e.to_string()))
    })?;
    Ok(count)
}

/// The audit of `cfg`, with a LoRA row when `lora_rank` is given.
pub fn audit(cfg: &OftConfig, lora_rank: Option<usize>) -> crate::Result<Audit> {
    let count = count(cfg, lora_rank)?;
    let router_prefix = format!("{QUERY_PREFIX}.router");
    let sum = |keep: &dyn Fn(&str) -> bool| -> usize { count.filter(keep).total() };
    let tower = |prefix: &'static str| move |n: &str| is_under(n, prefix) && !is_film(n);
    let lora_label = match lora_rank {
        Some(r) => format!("LoRA r={r}, all linear layers (not in total)"),
        None => String::new(),
    };
    let rows: Vec<(String, usize, bool)> = vec![
        (format!("DINOv2 ({})", cfg.dino.timm_model_id), sum(&tower("vision_backbone.featurizer")), false),
        (format!("SigLIP ({})", cfg.siglip.timm_model_id), sum(&tower("vision_backbone.fused_featurizer")), false),
        ("FiLM (language → vision modulation)".into(), sum(&is_film), true),
        ("projector".into(), sum(&|n| is_under(n, "projector")), false),
        ("LLM (Llama-2, bidirectional)".into(), sum(&|n| is_under(n, "language_model")), false),
        ("proprio projector".into(), sum(&|n| is_under(n, "proprio_projector")), true),
        ("action head (MLPResNet L1)".into(), sum(&|n| is_under(n, "action_head")), true),
        ("action queries".into(), sum(&|n| is_under(n, QUERY_PREFIX) && !is_under(n, &router_prefix)), true),
        ("router".into(), sum(&|n| is_under(n, &router_prefix)), true),
        (lora_label, sum(&|n| is_under(n, LORA_PREFIX)), true),
    ];
    let lora_params = count.under(LORA_PREFIX);
    let total = count.total() - lora_params;
    let components: Vec<AuditComponent> =
        rows.into_iter().filter(|(_, p, _)| *p > 0).map(|(name, params, trainable)| AuditComponent { name, params, trainable }).collect();
    let listed: usize = components.iter().map(|c| c.params).sum();
    debug_assert_eq!(listed, total + lora_params, "every tensor belongs to exactly one row");
    let query_params = count.under(QUERY_PREFIX);
    Ok(Audit {
        backbone: "openvla-oft".into(),
        queries: cfg.queries.kind().name().into(),
        trainable_params: components.iter().filter(|c| c.trainable).map(|c| c.params).sum(),
        components,
        total_params: total,
        query_params,
        router_params: count.under(&router_prefix),
        // OpenVLA-OFT's own placeholders are zero vectors: no parameters.
        default_query_params: 0,
        overhead_percent: query_params as f64 / total.max(1) as f64 * 100.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(a: &Audit, prefix: &str) -> usize {
        a.components.iter().find(|c| c.name.starts_with(prefix)).unwrap_or_else(|| panic!("no row {prefix}: {:?}", a.components)).params
    }

    #[test]
    fn libero_maq_counts_match_the_reference_geometry() -> crate::Result<()> {
        let mut cfg = OftConfig::libero();
        cfg.queries = cfg.mixture_of_action_queries(10);
        let a = audit(&cfg, Some(32))?;
        // N·K·D = 10 · 56 · 4096 queries + a linear router on the two pooled tokens, 8192 → 10.
        assert_eq!(a.query_params, 2_375_690);
        assert_eq!(a.router_params, 8192 * 10 + 10);
        // Llama-2-7B with OpenVLA's 32064-token vocabulary.
        assert_eq!(row(&a, "LLM"), 6_738_939_904);
        assert_eq!(row(&a, "projector"), 2176 * 8704 + 8704 + 8704 * 4096 + 4096 + 4096 * 4096 + 4096);
        assert_eq!(row(&a, "proprio projector"), 8 * 4096 + 4096 + 4096 * 4096 + 4096);
        assert_eq!(row(&a, "action head"), 2 * 28672 + 28672 * 4096 + 4096 + 2 * (2 * 4096 + 4096 * 4096 + 4096) + 2 * 4096 + 4096 * 7 + 7);
        // r = 32 on every linear layer, LM head and SigLIP's pooling head included.
        assert_eq!(row(&a, "LoRA"), 110_721_024);
        let sum: usize = a.components.iter().filter(|c| !c.name.starts_with("LoRA")).map(|c| c.params).sum();
        assert_eq!(sum, a.total_params, "the rows other than LoRA add up to the total");
        assert!(a.components.iter().all(|c| !c.name.starts_with("FiLM")), "LIBERO runs without FiLM");
        Ok(())
    }

    #[test]
    fn placeholders_cost_nothing_and_film_is_counted_for_aloha() -> crate::Result<()> {
        let a = audit(&OftConfig::aloha(), None)?;
        assert_eq!((a.query_params, a.router_params, a.overhead_percent), (0, 0, 0.0));
        assert_eq!(row(&a, "FiLM"), 24 * 2 * (4096 * 1024 + 1024) + 27 * 2 * (4096 * 1152 + 1152));
        assert!(a.components.iter().all(|c| !c.name.starts_with("LoRA")));
        Ok(())
    }
}
