//! Fuzzing ACT's `config.json` reading (serde into `ActConfig`, then `validate`): seeded mutations of the
//! fixture configs, no panic, no single allocation beyond a small multiple of the input.

use maq::fuzzing::{fuzz, CountingAllocator};
use maq_act::ActConfig;

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

fn read(bytes: &[u8]) -> bool {
    serde_json::from_slice::<ActConfig>(bytes).is_ok_and(|cfg| cfg.validate().is_ok())
}

#[test]
fn act_configs_never_panic_or_allocate_beyond_their_size() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/act");
    let mut seeds: Vec<Vec<u8>> =
        std::fs::read_dir(&root).unwrap().filter_map(|e| std::fs::read(e.unwrap().path().join("config.json")).ok()).collect();
    seeds.sort();
    assert!(seeds.len() >= 5 && seeds.iter().all(|s| read(s)), "the fixture configs are valid");
    let report = fuzz(&seeds, 100_000, 15, |n| 16 * n + (64 << 10), read);
    eprintln!("ACT config fuzz: {report:?}");
    assert!(report.accepted > seeds.len(), "{report:?}");
}
