//! `TemporalEnsembler` against LeRobot's `ACTTemporalEnsembler` (fixtures/act/temporal_ensemble.safetensors,
//! written by scripts/gen_act_fixtures.py): one new chunk per step, 12 steps, chunk 5, for m = 0.3 (older
//! predictions weigh more), m = −0.2 (newer ones do), m = 0 (an average), and m = 0.3 with the policy reset
//! after step 6 (a new episode).

use std::path::Path;

use candle_core::Device;
use maq_eval::{ChunkExecutor, TemporalEnsembler};

#[test]
fn ensemble_matches_lerobot() -> Result<(), Box<dyn std::error::Error>> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/act/temporal_ensemble.safetensors");
    let t = candle_core::safetensors::load(path, &Device::Cpu)?;
    for case in ["older", "newer", "uniform", "reset"] {
        let chunks = t[&format!("{case}.chunks")].to_vec3::<f32>()?; // (steps, K, A)
        let expected = t[&format!("{case}.actions")].to_vec2::<f32>()?; // (steps, A)
        let coeff = t[&format!("{case}.coeff")].to_vec1::<f32>()?[0] as f64;
        let reset_after = t[&format!("{case}.reset_after")].to_vec1::<i64>()?[0];
        let mut ex = TemporalEnsembler::new(coeff, chunks[0].len())?;
        for (step, (chunk, expect)) in chunks.iter().zip(&expected).enumerate() {
            ex.push_chunk(chunk)?;
            let a = ex.next_action()?;
            for (x, y) in a.iter().zip(expect) {
                assert!((x - y).abs() < 1e-5, "{case} (m = {coeff}), step {step}: {a:?} vs LeRobot {expect:?}");
            }
            if step as i64 == reset_after {
                ex.reset();
            }
        }
    }
    Ok(())
}
