//! Parameter audit of ACT / MAQ-ACT, counted on the real constructor without allocating weights.

use candle_core::DType;
use maq::{Audit, ParamCount};

use crate::config::ActConfig;
use crate::model::{query_prefix, ActModel};

/// Counts `cfg`'s parameters (frozen batch-norm buffers excluded, as `policy.parameters()` in PyTorch).
pub fn audit(cfg: &ActConfig) -> crate::Result<Audit> {
    let count = |cfg: &ActConfig| -> crate::Result<ParamCount> {
        let (act, count) = ParamCount::record(DType::F32, |vb| ActModel::new(cfg, vb).map_err(|e| maq::Error::Config(e.to_string())))?;
        let frozen: std::collections::HashSet<&String> = act.frozen_tensors().iter().collect();
        Ok(count.filter(|n| !frozen.contains(&n.to_string())))
    };
    let params = count(cfg)?;
    let default_query = cfg.chunk_size * cfg.dim_model; // ACT's own decoder_pos_embed
    let qp = query_prefix(cfg);
    let router = format!("{qp}.router");
    let components: [(&str, &[&str], bool); 8] = [
        ("vision backbone (ResNet18)", &["backbone"], true),
        ("image feature projection", &["encoder_img_feat_input_proj"], true),
        ("transformer encoder", &["encoder"], true),
        ("transformer decoder", &["decoder"], true),
        ("CVAE encoder", &["vae_encoder"], true),
        (
            "CVAE embeddings and projections",
            &[
                "vae_encoder_cls_embed",
                "vae_encoder_robot_state_input_proj",
                "vae_encoder_action_input_proj",
                "vae_encoder_latent_output_proj",
            ],
            true,
        ),
        (
            "input projections, 1D position embedding, action head",
            &[
                "encoder_robot_state_input_proj",
                "encoder_env_state_input_proj",
                "encoder_latent_input_proj",
                "encoder_1d_feature_pos_embed",
                "action_head",
            ],
            true,
        ),
        ("action queries", &[qp], true),
    ];
    let mut a = Audit::from_count("act", cfg.queries.kind().name(), &params, &components, qp, &router, default_query);
    // The router is part of the provider; show it as its own row.
    if a.router_params > 0 {
        if let Some(row) = a.components.iter_mut().find(|c| c.name == "action queries") {
            row.params -= a.router_params;
        }
        a.components.push(maq::AuditComponent { name: "router".into(), params: a.router_params, trainable: true });
    }
    Ok(a)
}
