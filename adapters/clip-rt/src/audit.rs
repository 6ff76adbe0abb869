//! Parameter audit of CLIP-RT+ / MAQ-CLIP-RT+, counted on the real constructor without allocating weights.
//!
//! With the LIBERO preset CLIP-RT+ has 1,350,195,976 parameters: the OpenCLIP ViT-H-14-378 (vision
//! 632,682,240; text 354,032,640; logit_scale 1), the decoder `text2` (354,013,184, its 49,408 × 1024 token
//! table included although only row 0, the pad token, is ever read — shown on its own rows) and the action
//! head (9,467,911). MAQ with N = 16 adds N·K·D = 16 · 56 · 1024 = 917,504 query parameters and a linear
//! token preserving router 2048 → 16 (32,784): 950,288, 0.070 %. The paper's "about 10M (0.77 %)" cannot
//! come from this geometry; the audit reports what the model builds.
//!
//! `total_params` is the policy as deployed; LoRA adapters are a row of their own, kept out of the total.
//! `trainable` marks what a full fine-tuning run (CLIP-RT+'s recipe) trains; with a LoRA rank, the towers are
//! frozen and LoRA trains instead. Tensors the action path never reads are not trainable.

use candle_core::DType;
use maq::params::is_under;
use maq::{Audit, AuditComponent, ParamCount, QueryConfig};
use maq_lora::LoraBuilder;

use crate::config::ClipRtConfig;
use crate::finetune::clip_rt_lora_config;
use crate::model::{is_clip_rt_addition, ClipRtBuilders, ClipRtModel, HEAD_PREFIX, QUERY_PREFIX};

/// Where an audited model's LoRA tensors are recorded.
pub(crate) const LORA_PREFIX: &str = "lora";
/// The text tower's tensors sit at the top level.
const TEXT_PREFIXES: [&str; 5] = ["token_embedding", "positional_embedding", "transformer", "ln_final", "text_projection"];

fn recorded(build: impl FnOnce(candle_nn::VarBuilder) -> crate::Result<ClipRtModel>) -> crate::Result<ParamCount> {
    let (_, count) = ParamCount::record(DType::F32, |vb| build(vb).map_err(|e| maq::Error::Config(e.to_string())))?;
    Ok(count)
}

/// Every tensor `cfg` builds, by name and shape.
pub fn count(cfg: &ClipRtConfig) -> crate::Result<ParamCount> {
    recorded(|vb| ClipRtModel::new(cfg, ClipRtBuilders::single(vb), None))
}

/// [`count`] with LoRA of rank `rank` on the towers' linear layers, recorded under `lora.`.
pub fn count_with_lora(cfg: &ClipRtConfig, rank: usize) -> crate::Result<ParamCount> {
    recorded(|vb| {
        let lora = LoraBuilder::fresh(clip_rt_lora_config(rank, 2.0 * rank as f64), vb.pp(LORA_PREFIX))?;
        ClipRtModel::new(cfg, ClipRtBuilders::single(vb), Some(&lora))
    })
}

/// What LoRA fine-tuning of `cfg` with rank `rank` holds (for a memory projection): the frozen base (the
/// towers), the LoRA matrices, and what trains in full (decoder, head, queries).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct FinetuneCounts {
    pub base_params: usize,
    pub lora_params: usize,
    pub trained_in_full_params: usize,
}

pub fn finetune_counts(cfg: &ClipRtConfig, rank: usize) -> crate::Result<FinetuneCounts> {
    let count = count_with_lora(cfg, rank)?;
    let lora_params = count.under(LORA_PREFIX);
    let trained_in_full_params = count.filter(|n| !is_under(n, LORA_PREFIX) && is_clip_rt_addition(n)).total();
    Ok(FinetuneCounts { base_params: count.total() - lora_params - trained_in_full_params, lora_params, trained_in_full_params })
}

/// The audit of `cfg`, with a LoRA row (and frozen towers) when `lora_rank` is given.
pub fn audit(cfg: &ClipRtConfig, lora_rank: Option<usize>) -> crate::Result<Audit> {
    let count = match lora_rank {
        Some(r) => count_with_lora(cfg, r)?,
        None => count(cfg)?,
    };
    let mut rows = tower_rows(cfg, &count, lora_rank.is_none());
    rows.extend(decoder_rows(cfg, &count));
    rows.extend(query_and_lora_rows(&count, lora_rank));
    let lora_params = count.under(LORA_PREFIX);
    let total = count.total() - lora_params;
    let components: Vec<AuditComponent> =
        rows.into_iter().filter(|(_, p, _)| *p > 0).map(|(name, params, trainable)| AuditComponent { name, params, trainable }).collect();
    debug_assert_eq!(components.iter().map(|c| c.params).sum::<usize>(), total + lora_params, "every tensor belongs to exactly one row");
    let query_params = count.under(QUERY_PREFIX);
    Ok(Audit {
        backbone: "clip-rt".into(),
        queries: cfg.queries.kind().name().into(),
        trainable_params: components.iter().filter(|c| c.trainable).map(|c| c.params).sum(),
        components,
        total_params: total,
        query_params,
        router_params: count.under(&format!("{QUERY_PREFIX}.router")),
        // CLIP-RT+'s pad is a row of the decoder's token table, which it builds whatever the provider.
        default_query_params: 0,
        overhead_percent: query_params as f64 / total.max(1) as f64 * 100.0,
    })
}

/// One audit row: label, parameters, trained.
type Row = (String, usize, bool);

/// open_clip's CLIP: the towers (trained unless LoRA freezes them) and `logit_scale` (never on the action path).
fn tower_rows(cfg: &ClipRtConfig, count: &ParamCount, towers_train: bool) -> Vec<Row> {
    let sum = |keep: &dyn Fn(&str) -> bool| -> usize { count.filter(keep).total() };
    vec![
        (format!("vision tower ({})", cfg.model_name), sum(&|n| is_under(n, "visual")), towers_train),
        ("text tower".into(), sum(&|n| TEXT_PREFIXES.iter().any(|p| is_under(n, p))), towers_train),
        ("logit scale (not on the action path)".into(), sum(&|n| n == "logit_scale" || n == "logit_bias"), false),
    ]
}

/// The decoder, its token table split into the pad row the placeholders read and the rows nothing reads,
/// and the action head.
fn decoder_rows(cfg: &ClipRtConfig, count: &ParamCount) -> Vec<Row> {
    let (vocab, d) = (cfg.text.vocab_size, cfg.text.width);
    let decoder_body = count
        .filter(|n| is_clip_rt_addition(n) && !is_under(n, HEAD_PREFIX) && !is_under(n, QUERY_PREFIX) && !is_under(n, "token_embedding2"))
        .total();
    let mut rows = vec![("action decoder (text2, non-causal)".to_string(), decoder_body, true)];
    if matches!(cfg.queries, QueryConfig::Placeholder { learned_pad: true }) {
        rows.push((format!("decoder pad embedding (token_embedding2 row {}: the K action queries)", cfg.pad_id), d, true));
        rows.push((
            format!("decoder token table, rows never read ({} × {d}; row {} is the pad)", vocab - 1, cfg.pad_id),
            (vocab - 1) * d,
            false,
        ));
    } else {
        rows.push((format!("decoder token table, never read ({vocab} × {d})"), vocab * d, false));
    }
    rows.push(("action head (MLPResNet L1)".into(), count.under(HEAD_PREFIX), true));
    rows
}

/// A mixture's queries and router, and LoRA (kept out of the total).
fn query_and_lora_rows(count: &ParamCount, lora_rank: Option<usize>) -> Vec<Row> {
    let router_prefix = format!("{QUERY_PREFIX}.router");
    let lora_label = lora_rank.map(|r| format!("LoRA r={r}, towers' out_proj / c_fc / c_proj (not in total)")).unwrap_or_default();
    vec![
        ("action queries".into(), count.filter(|n| is_under(n, QUERY_PREFIX) && !is_under(n, &router_prefix)).total(), true),
        ("router".into(), count.under(&router_prefix), true),
        (lora_label, count.under(LORA_PREFIX), true),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(a: &Audit, prefix: &str) -> usize {
        a.components.iter().find(|c| c.name.starts_with(prefix)).unwrap_or_else(|| panic!("no row {prefix}: {:?}", a.components)).params
    }

    #[test]
    fn libero_counts_are_clip_rt_plus() -> crate::Result<()> {
        let a = audit(&ClipRtConfig::libero(), None)?;
        assert_eq!(a.total_params, 1_350_195_976);
        assert_eq!(row(&a, "vision tower"), 632_682_240);
        assert_eq!(row(&a, "text tower"), 354_032_640);
        assert_eq!(row(&a, "logit scale"), 1);
        let text2 = row(&a, "action decoder") + row(&a, "decoder pad embedding") + row(&a, "decoder token table");
        assert_eq!(text2, 354_013_184);
        assert_eq!(row(&a, "decoder token table"), 49_407 * 1024);
        assert_eq!(row(&a, "action head"), 9_467_911);
        assert_eq!((a.query_params, a.router_params, a.queries.as_str()), (0, 0, "placeholder"));
        assert_eq!(a.trainable_params, 1_350_195_976 - 1 - 49_407 * 1024);
        Ok(())
    }

    #[test]
    fn maq_adds_queries_and_a_linear_router() -> crate::Result<()> {
        let mut cfg = ClipRtConfig::libero();
        cfg.queries = cfg.mixture_of_action_queries(16);
        let a = audit(&cfg, None)?;
        assert_eq!((a.query_params, a.router_params), (950_288, 32_784));
        assert_eq!(row(&a, "action queries"), 917_504);
        assert_eq!(a.total_params, 1_350_195_976 + 950_288);
        assert_eq!(row(&a, "decoder token table"), 49_408 * 1024, "no pad row is read with MAQ");
        assert!((a.overhead_percent - 0.0703).abs() < 1e-3, "{}", a.overhead_percent);
        Ok(())
    }

    #[test]
    fn lora_is_counted_apart_and_freezes_the_towers() -> crate::Result<()> {
        let cfg = ClipRtConfig::libero();
        let a = audit(&cfg, Some(8))?;
        assert_eq!(a.total_params, 1_350_195_976);
        // r (in + out) per adapted layer: vision 32 × (2·1280 + 1280+5120 + 5120+1280), text 24 × (2·1024 + 1024+4096 + 4096+1024).
        let vision = 32 * 8 * (2 * 1280 + 2 * (1280 + 5120));
        let text = 24 * 8 * (2 * 1024 + 2 * (1024 + 4096));
        assert_eq!(row(&a, "LoRA"), vision + text);
        assert!(a
            .components
            .iter()
            .filter(|c| c.name.starts_with("vision tower") || c.name.starts_with("text tower"))
            .all(|c| !c.trainable));
        let f = finetune_counts(&cfg, 8)?;
        assert_eq!((f.lora_params, f.base_params), (vision + text, 632_682_240 + 354_032_640 + 1));
        assert_eq!(f.trained_in_full_params, 354_013_184 + 9_467_911);
        Ok(())
    }
}
