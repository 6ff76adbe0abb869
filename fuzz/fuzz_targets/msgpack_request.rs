//! Policy-server request frames: msgpack decoding, then the observation layout of a state + camera policy.
#![no_main]

use libfuzzer_sys::fuzz_target;
use maq::{Feature, FeatureKind};
use maq_eval::server::{msgpack, parse_request, CameraMap};

fuzz_target!(|data: &[u8]| {
    let inputs = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 2, 4] },
    ];
    let Ok(cameras) = CameraMap::default().with_defaults(&inputs) else { return };
    if let Ok(value) = msgpack::decode(data) {
        let _ = parse_request(&value, &inputs, &cameras);
    }
});
