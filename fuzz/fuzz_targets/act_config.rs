//! ACT `config.json`: parsed, then validated (sizes, features, LeRobot's rejections).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(cfg) = serde_json::from_slice::<maq_act::ActConfig>(data) {
        let _ = cfg.validate();
    }
});
