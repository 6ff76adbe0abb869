//! `TemporalEnsembler` against LeRobot's `ACTTemporalEnsembler` (fixtures/act/temporal_ensemble.safetensors,
//! written by scripts/gen_act_fixtures.py): one new chunk per step, 12 steps, chunk 5, m = 0.3.

use std::path::Path;

use candle_core::Device;
use maq_eval::{ChunkExecutor, TemporalEnsembler};

#[test]
fn ensemble_matches_lerobot() -> Result<(), Box<dyn std::error::Error>> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/act/temporal_ensemble.safetensors");
    let t = candle_core::safetensors::load(path, &Device::Cpu)?;
    let chunks = t["chunks"].to_vec3::<f32>()?; // (steps, K, A)
    let expected = t["actions"].to_vec2::<f32>()?; // (steps, A)
    let coeff = t["coeff"].to_vec1::<f32>()?[0] as f64;
    let mut ex = TemporalEnsembler::new(coeff, chunks[0].len())?;
    for (step, (chunk, expect)) in chunks.iter().zip(&expected).enumerate() {
        ex.push_chunk(chunk)?;
        let a = ex.next_action()?;
        for (x, y) in a.iter().zip(expect) {
            assert!((x - y).abs() < 1e-5, "step {step}: {a:?} vs LeRobot {expect:?}");
        }
    }
    Ok(())
}
