//! `maq audit --backbone openvla-oft`: the 7B presets counted without allocating them.

use std::process::Command;

fn maq(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

fn json(args: &[&str]) -> serde_json::Value {
    let out = maq(args);
    assert!(out.status.success(), "maq {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("audit --json prints one JSON object")
}

fn row(a: &serde_json::Value, prefix: &str) -> u64 {
    let rows = a["components"].as_array().unwrap();
    rows.iter().find(|r| r["name"].as_str().unwrap().starts_with(prefix)).unwrap_or_else(|| panic!("no row {prefix}: {rows:?}"))["params"]
        .as_u64()
        .unwrap()
}

#[test]
fn libero_maq_audit_has_the_reference_counts() {
    let a = json(&["audit", "--backbone", "openvla-oft", "--preset", "libero", "--queries", "maq", "--num-queries", "10", "--json"]);
    assert_eq!(a["queries"], "maq");
    // 10 · 56 · 4096 queries + the mean pooling router's linear 8192 → 10.
    assert_eq!(a["query_params"], 2_375_690);
    assert_eq!(a["router_params"], 81_930);
    assert_eq!(row(&a, "action queries"), 2_293_760);
    assert_eq!(row(&a, "LLM"), 6_738_939_904);
    assert_eq!(row(&a, "DINOv2"), DINO_224);
    assert_eq!(row(&a, "SigLIP"), SIGLIP_224);
    assert_eq!(row(&a, "projector"), 71_385_600);
    assert_eq!(row(&a, "proprio projector"), 16_818_176);
    assert_eq!(row(&a, "action head"), 151_117_831);
    assert_eq!(row(&a, "LoRA"), 110_721_024);
    let total = a["total_params"].as_u64().unwrap();
    assert_eq!(total, LIBERO_OFT + 2_375_690, "MAQ adds its queries and router, nothing else");
    let overhead = a["overhead_percent"].as_f64().unwrap();
    assert!((overhead - 2_375_690.0 / total as f64 * 100.0).abs() < 1e-12);
    // Trained in OFT fine-tuning: LoRA, proprio projector, action head, queries and router.
    assert_eq!(a["trainable_params"], 110_721_024 + 16_818_176 + 151_117_831 + 2_375_690);
}

/// DINOv2 ViT-L/14-reg4 at 224 px (256 position embeddings): `sum(p.numel())` of timm 0.9.16's
/// `create_model("vit_large_patch14_reg4_dinov2.lvd142m", num_classes=0, img_size=224)`.
const DINO_224: u64 = 303_230_976;
/// SigLIP SO400M/14 at 224 px, attention-pooling head included (timm 0.9.16, `num_classes=0`).
const SIGLIP_224: u64 = 427_680_704;
/// OpenVLA-OFT for LIBERO with its placeholders: backbone + projector + LLM + proprio projector + head.
const LIBERO_OFT: u64 = DINO_224 + SIGLIP_224 + 71_385_600 + 6_738_939_904 + 16_818_176 + 151_117_831;

#[test]
fn placeholder_aloha_and_tiny_presets() {
    let libero = json(&["audit", "--backbone", "openvla-oft", "--json"]);
    assert_eq!(libero["queries"], "placeholder");
    assert_eq!(libero["total_params"], LIBERO_OFT);
    // The anchors: OpenVLA ≈ 7.541 B (vision + projector + LLM); with the OFT heads ≈ 7.709 B.
    assert_eq!(LIBERO_OFT - 16_818_176 - 151_117_831, 7_541_237_184);
    assert_eq!(LIBERO_OFT, 7_709_173_191);
    assert_eq!((libero["query_params"].as_u64(), libero["overhead_percent"].as_f64()), (Some(0), Some(0.0)));

    let aloha = json(&["audit", "--backbone", "openvla-oft", "--preset", "aloha", "--queries", "maq", "--json"]);
    // K = 25 · 14 = 350 placeholders, N = 10 by default.
    assert_eq!(aloha["query_params"], 10 * 350 * 4096 + 8192 * 10 + 10);
    assert!(row(&aloha, "FiLM") > 0, "ALOHA runs OFT+ with FiLM");

    let tiny = json(&["audit", "--backbone", "openvla-oft", "--preset", "tiny", "--json"]);
    assert!(tiny["total_params"].as_u64().unwrap() < 1_000_000);

    let table = maq(&["audit", "--backbone", "openvla-oft", "--queries", "maq"]);
    assert!(table.status.success());
    let text = String::from_utf8(table.stdout).unwrap();
    assert!(text.contains("router") && text.contains("LoRA") && text.contains("2,375,690"), "{text}");
}

#[test]
fn bad_openvla_oft_audit_requests_fail_clearly() {
    let out = maq(&["audit", "--backbone", "openvla-oft", "--preset", "bridge"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("libero, aloha, tiny"));
    let out = maq(&["audit", "--backbone", "openvla-oft", "--queries", "fixed"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("placeholder"));
    let out = maq(&["audit", "--backbone", "act", "--preset", "libero"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown preset 'libero' for act (presets: aloha, sim)"));
}

#[test]
fn memory_projection_of_lora_finetuning() {
    let a = json(&["audit", "--backbone", "openvla-oft", "--preset", "libero", "--queries", "maq", "--memory", "--json"]);
    let m = &a["finetune_memory"];
    // OpenVLA's 7.54 B base stays frozen in bf16; LoRA r = 32 (110.7 M, the audit's LoRA row) and the
    // modules trained in full carry f32 weights, gradients and two AdamW moments: 16 bytes each.
    assert_eq!(m["base_params"], 7_541_237_184u64);
    assert_eq!(m["lora_params"], 110_721_024u64);
    assert_eq!(m["base_bytes"], 2 * 7_541_237_184u64);
    let trainable = m["lora_params"].as_u64().unwrap() + m["trained_in_full_params"].as_u64().unwrap();
    assert_eq!(m["total_bytes"].as_u64().unwrap(), 2 * 7_541_237_184u64 + 16 * trainable);
    let e = String::from_utf8_lossy(&maq(&["audit", "--backbone", "act", "--memory"]).stderr).to_string();
    assert!(e.contains("openvla-oft"), "{e}");
}
