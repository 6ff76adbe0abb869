//! ROS 2 CDR messages read from MCAP files.
#![no_main]

use libfuzzer_sys::fuzz_target;
use maq_data::cdr::{decode_string, CompressedImage, Image, JointState};

fuzz_target!(|data: &[u8]| {
    let _ = JointState::decode(data);
    let _ = CompressedImage::decode(data);
    let _ = Image::decode(data);
    let _ = decode_string(data);
});
