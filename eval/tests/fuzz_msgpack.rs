//! Fuzzing the policy server's request decoding (msgpack frames, then the observation layout): seeded
//! mutations of openpi-style and LeRobot-style requests, no panic, no single allocation beyond a small
//! multiple of the frame.

use maq::fuzzing::{fuzz, CountingAllocator};
use maq::{Feature, FeatureKind};
use maq_eval::server::{msgpack, parse_request, CameraMap};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

fn features() -> Vec<Feature> {
    vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 2, 4] },
    ]
}

/// msgpack-numpy's array encoding, with bin keys as openpi-client writes it.
fn ndarray(out: &mut Vec<u8>, dtype: &str, shape: &[u32], data: &[u8]) {
    rmp::encode::write_map_len(out, 4).unwrap();
    for (key, write) in [("__ndarray__", 0), ("data", 1), ("dtype", 2), ("shape", 3)] {
        rmp::encode::write_bin(out, key.as_bytes()).unwrap();
        match write {
            0 => rmp::encode::write_bool(out, true).unwrap(),
            1 => rmp::encode::write_bin(out, data).unwrap(),
            2 => rmp::encode::write_str(out, dtype).unwrap(),
            _ => {
                rmp::encode::write_array_len(out, shape.len() as u32).unwrap();
                for d in shape {
                    rmp::encode::write_uint(out, *d as u64).unwrap();
                }
            }
        }
    }
}

fn seeds() -> Vec<Vec<u8>> {
    let state: Vec<u8> = [1f32, 2., 3.].iter().flat_map(|v| v.to_le_bytes()).collect();
    let image: Vec<u8> = (0..24).collect();
    let mut openpi = Vec::new();
    rmp::encode::write_map_len(&mut openpi, 3).unwrap();
    rmp::encode::write_str(&mut openpi, "state").unwrap();
    ndarray(&mut openpi, "<f4", &[3], &state);
    rmp::encode::write_str(&mut openpi, "images").unwrap();
    rmp::encode::write_map_len(&mut openpi, 1).unwrap();
    rmp::encode::write_str(&mut openpi, "cam_high").unwrap();
    ndarray(&mut openpi, "|u1", &[2, 4, 3], &image);
    rmp::encode::write_str(&mut openpi, "prompt").unwrap();
    rmp::encode::write_str(&mut openpi, "transfer the cube").unwrap();
    let mut lerobot = Vec::new();
    rmp::encode::write_map_len(&mut lerobot, 3).unwrap();
    rmp::encode::write_str(&mut lerobot, "observation.state").unwrap();
    rmp::encode::write_array_len(&mut lerobot, 3).unwrap();
    for v in [1.0f64, -2.5, 3.25] {
        rmp::encode::write_f64(&mut lerobot, v).unwrap();
    }
    rmp::encode::write_str(&mut lerobot, "observation.images.top").unwrap();
    ndarray(&mut lerobot, "<f4", &[1, 3, 2, 4], &(0..24).flat_map(|i| (i as f32 / 24.0).to_le_bytes()).collect::<Vec<_>>());
    rmp::encode::write_str(&mut lerobot, "reset").unwrap();
    rmp::encode::write_bool(&mut lerobot, true).unwrap();
    vec![openpi, lerobot]
}

#[test]
fn request_frames_never_panic_or_allocate_beyond_their_size() {
    let inputs = features();
    let cameras = CameraMap::default().with_defaults(&inputs).unwrap();
    let read = |bytes: &[u8]| msgpack::decode(bytes).is_ok_and(|v| parse_request(&v, &inputs, &cameras).is_ok());
    let seeds = seeds();
    assert!(seeds.iter().all(|s| read(s)), "the seeds are valid requests");
    let report = fuzz(&seeds, 200_000, 16, |n| 16 * n + (4 << 20), read);
    eprintln!("msgpack request fuzz: {report:?}");
    assert!(report.accepted > seeds.len(), "{report:?}");
}
