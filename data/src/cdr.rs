//! ROS 2 messages in CDR (little-endian, XCDR1 as rmw's Fast DDS writes them): the encapsulation header
//! `00 01 00 00`, then each primitive aligned to its size relative to the end of the header, strings as a
//! u32 length (with the NUL) + bytes + NUL, sequences as a u32 count + elements.
//!
//! Decoding never trusts a length: every count is checked against the bytes left, so corrupt input gives an
//! error, not a panic or a huge allocation.

use crate::{Error, Result};

fn bad(msg: impl Into<String>) -> Error {
    Error::Invalid(format!("CDR: {}", msg.into()))
}

pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::new()
    }
}

impl CdrWriter {
    pub fn new() -> Self {
        Self { buf: vec![0, 1, 0, 0] }
    }
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
    }
    pub fn f64s(&mut self, v: &[f64]) {
        self.u32(v.len() as u32);
        for x in v {
            self.f64(*x);
        }
    }
    pub fn strings(&mut self, v: &[String]) {
        self.u32(v.len() as u32);
        for s in v {
            self.string(s);
        }
    }
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

pub struct CdrReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    pub fn new(data: &'a [u8]) -> Result<Self> {
        match data {
            [0, 1, _, _, ..] => Ok(Self { data, pos: 4 }),
            [0, 0, _, _, ..] => Err(bad("big-endian CDR is not supported")),
            _ => Err(bad("missing or unknown encapsulation header")),
        }
    }
    fn align(&mut self, n: usize) {
        let rel = self.pos - 4;
        self.pos += (n - rel % n) % n;
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|e| *e <= self.data.len())
            .ok_or_else(|| bad(format!("truncated: {n} more bytes needed at offset {}", self.pos)))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    pub fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    pub fn u32(&mut self) -> Result<u32> {
        self.align(4);
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    pub fn i32(&mut self) -> Result<i32> {
        self.align(4);
        Ok(i32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    pub fn f64(&mut self) -> Result<f64> {
        self.align(8);
        Ok(f64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }
    /// A count of elements of at least `min_size` bytes each, checked against what is left.
    fn count(&mut self, min_size: usize) -> Result<usize> {
        let n = self.u32()? as usize;
        if n.saturating_mul(min_size) > self.data.len().saturating_sub(self.pos) {
            return Err(bad(format!("sequence of {n} elements does not fit in the {} bytes left", self.data.len() - self.pos)));
        }
        Ok(n)
    }
    pub fn string(&mut self) -> Result<String> {
        let n = self.count(1)?;
        let bytes = self.take(n)?;
        let bytes = bytes.strip_suffix(&[0]).unwrap_or(bytes);
        String::from_utf8(bytes.to_vec()).map_err(|_| bad("string is not UTF-8"))
    }
    pub fn bytes(&mut self) -> Result<Vec<u8>> {
        let n = self.count(1)?;
        Ok(self.take(n)?.to_vec())
    }
    pub fn f64s(&mut self) -> Result<Vec<f64>> {
        let n = self.count(8)?;
        (0..n).map(|_| self.f64()).collect()
    }
    pub fn strings(&mut self) -> Result<Vec<String>> {
        let n = self.count(4)?;
        (0..n).map(|_| self.string()).collect()
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    pub sec: i32,
    pub nanosec: u32,
    pub frame_id: String,
}

impl Header {
    pub fn at_nanos(t: u64) -> Self {
        Self { sec: (t / 1_000_000_000) as i32, nanosec: (t % 1_000_000_000) as u32, frame_id: String::new() }
    }
    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
        w.string(&self.frame_id);
    }
    fn read(r: &mut CdrReader) -> Result<Self> {
        Ok(Self { sec: r.i32()?, nanosec: r.u32()?, frame_id: r.string()? })
    }
}

/// `sensor_msgs/msg/JointState`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

impl JointState {
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.strings(&self.name);
        w.f64s(&self.position);
        w.f64s(&self.velocity);
        w.f64s(&self.effort);
        w.finish()
    }
    pub fn decode(data: &[u8]) -> Result<Self> {
        let mut r = CdrReader::new(data)?;
        Ok(Self { header: Header::read(&mut r)?, name: r.strings()?, position: r.f64s()?, velocity: r.f64s()?, effort: r.f64s()? })
    }
}

/// `sensor_msgs/msg/CompressedImage` (png or jpeg).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: Vec<u8>,
}

impl CompressedImage {
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.string(&self.format);
        w.bytes(&self.data);
        w.finish()
    }
    pub fn decode(data: &[u8]) -> Result<Self> {
        let mut r = CdrReader::new(data)?;
        Ok(Self { header: Header::read(&mut r)?, format: r.string()?, data: r.bytes()? })
    }
}

/// `sensor_msgs/msg/Image` (only `rgb8` is read).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

impl Image {
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.encoding);
        w.u8(self.is_bigendian);
        w.u32(self.step);
        w.bytes(&self.data);
        w.finish()
    }
    pub fn decode(data: &[u8]) -> Result<Self> {
        let mut r = CdrReader::new(data)?;
        Ok(Self {
            header: Header::read(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            encoding: r.string()?,
            is_bigendian: r.u8()?,
            step: r.u32()?,
            data: r.bytes()?,
        })
    }
}

/// `std_msgs/msg/String`.
pub fn encode_string(s: &str) -> Vec<u8> {
    let mut w = CdrWriter::new();
    w.string(s);
    w.finish()
}

pub fn decode_string(data: &[u8]) -> Result<String> {
    CdrReader::new(data)?.string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn string_message_matches_the_ros2_wire_bytes() {
        // std_msgs/String "hi": header, u32 length 3, 'h' 'i' NUL.
        assert_eq!(encode_string("hi"), vec![0, 1, 0, 0, 3, 0, 0, 0, b'h', b'i', 0]);
        assert_eq!(decode_string(&encode_string("grasp the cube")).unwrap(), "grasp the cube");
    }

    #[test]
    fn messages_round_trip_with_alignment() {
        let js = JointState {
            header: Header { sec: 3, nanosec: 5, frame_id: "base".into() },
            name: vec!["a".into(), "bb".into()],
            position: vec![0.5, -1.25],
            velocity: vec![],
            effort: vec![2.0],
        };
        let bytes = js.encode();
        // header(4) + sec(4) + nanosec(4) + "base\0" (4+5) → 21; names count at 24 after alignment...
        assert_eq!((bytes.len() - 4) % 8, 0, "ends on an f64");
        assert_eq!(JointState::decode(&bytes).unwrap(), js);
        let img = Image { height: 2, width: 1, encoding: "rgb8".into(), step: 3, data: vec![1, 2, 3, 4, 5, 6], ..Default::default() };
        assert_eq!(Image::decode(&img.encode()).unwrap(), img);
        let c = CompressedImage { format: "png".into(), data: vec![9; 7], ..Default::default() };
        assert_eq!(CompressedImage::decode(&c.encode()).unwrap(), c);
    }

    #[test]
    fn random_and_truncated_bytes_never_panic() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let valid = JointState { position: vec![1.0; 14], name: vec!["j".into(); 14], ..Default::default() }.encode();
        for cut in 0..valid.len() {
            let _ = JointState::decode(&valid[..cut]);
        }
        for _ in 0..5000 {
            let n = rng.random_range(0..200);
            let mut bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            if n >= 2 && rng.random_bool(0.7) {
                bytes[0] = 0;
                bytes[1] = 1;
            }
            let _ = JointState::decode(&bytes);
            let _ = CompressedImage::decode(&bytes);
            let _ = Image::decode(&bytes);
            let _ = decode_string(&bytes);
        }
        assert!(JointState::decode(&[0, 1, 0, 0, 255, 255, 255, 255]).unwrap_err().to_string().contains("CDR"));
    }
}
