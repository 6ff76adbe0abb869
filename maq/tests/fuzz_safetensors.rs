//! Fuzzing the safetensors header reader (`maq::SafetensorsHeader::parse`): seeded mutations of real
//! files, no panic, no single allocation beyond a small multiple of the input (see `maq::fuzzing`).

use candle_core::{DType, Device, Tensor};
use maq::fuzzing::{fuzz, CountingAllocator};
use maq::SafetensorsHeader;

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

fn seeds() -> Vec<Vec<u8>> {
    let dev = Device::Cpu;
    let t = |shape: &[usize], dtype: DType| Tensor::zeros(shape, DType::F32, &dev).unwrap().to_dtype(dtype).unwrap();
    let files: Vec<Vec<(&str, Tensor)>> = vec![
        vec![("model.action_head.weight", t(&[3, 8], DType::F32)), ("model.action_head.bias", t(&[3], DType::F32))],
        vec![("a", t(&[2, 2, 2], DType::BF16)), ("b", t(&[5], DType::F16)), ("ids", t(&[4], DType::U32)), ("scalar", t(&[], DType::F64))],
        vec![],
    ];
    let mut seeds: Vec<Vec<u8>> = files.iter().map(|f| safetensors::serialize(f.iter().map(|(k, v)| (*k, v)), None).unwrap()).collect();
    let meta = std::collections::HashMap::from([("format".to_string(), "pt".to_string())]);
    seeds.push(safetensors::serialize([("w", &t(&[4, 4], DType::F32))], Some(meta)).unwrap());
    seeds
}

#[test]
fn safetensors_headers_never_panic_or_allocate_beyond_their_size() {
    let seeds = seeds();
    for s in &seeds {
        assert!(SafetensorsHeader::parse(s).is_ok(), "the seeds are valid files");
    }
    let report = fuzz(&seeds, 100_000, 14, |n| 16 * n + (64 << 10), |bytes| SafetensorsHeader::parse(bytes).is_ok());
    eprintln!("safetensors header fuzz: {report:?}");
    assert!(report.accepted > seeds.len(), "some mutants are still valid files: {report:?}");
}
