//! MCAP episode files: as a maq file, then as a foreign recording at 50 fps.
#![no_main]

use libfuzzer_sys::fuzz_target;
use maq::{Feature, FeatureKind};
use maq_data::{read_mcap_bytes, ReadOptions};

fuzz_target!(|data: &[u8]| {
    let path = std::path::Path::new("fuzz.mcap");
    let _ = read_mcap_bytes(path, data, &ReadOptions { fps: None, features: None });
    let features = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 4, 5] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ];
    let _ = read_mcap_bytes(path, data, &ReadOptions { fps: Some(50.0), features: Some(features) });
});
