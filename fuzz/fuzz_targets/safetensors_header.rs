//! safetensors headers (names, dtypes, shapes and offsets checked against the file).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = maq::SafetensorsHeader::parse(data);
});
