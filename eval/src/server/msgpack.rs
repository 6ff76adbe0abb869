//! The msgpack half of openpi's wire format: a borrowing decoder with limits, and msgpack-numpy arrays.
//!
//! Requests are decoded into a tree that borrows the frame (an image's bytes are never copied before they
//! become the model's input). The decoder caps the number of values and the nesting depth: a 64 MiB frame of
//! one-byte values would otherwise become gigabytes of tree nodes, and deep nesting would overflow the stack.
//!
//! msgpack-numpy (openpi_client/msgpack_numpy.py) writes an array as a map with **bin** keys:
//! `{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": "<f4", b"shape": [..]}`, and a numpy scalar as
//! `{b"__npgeneric__": True, b"data": <value>, b"dtype": ".."}`. Reading also accepts str keys (other
//! languages' msgpack clients rarely write bin keys); writing always uses bin keys, as numpy's unpacker needs.

use rmp::Marker;

/// At most this many values in one request: an observation is a few arrays (whose bytes are one value each),
/// so this only rejects frames built to blow up into a huge tree.
pub const MAX_VALUES: usize = 1 << 16;
/// Maximum nesting of maps and arrays (`{"images": {"cam_high": {ndarray}}}` is 3 deep).
pub const MAX_DEPTH: usize = 32;

/// A decoded msgpack value borrowing the frame's bytes.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    Nil,
    Bool(bool),
    Int(i128),
    Float(f64),
    Str(&'a str),
    Bin(&'a [u8]),
    Array(Vec<Value<'a>>),
    Map(Vec<(Value<'a>, Value<'a>)>),
}

impl<'a> Value<'a> {
    /// The key as text: str keys as they are, bin keys when they are UTF-8 (msgpack-numpy's `b"shape"`).
    pub fn as_key(&self) -> Option<&'a str> {
        match *self {
            Value::Str(s) => Some(s),
            Value::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    /// A short description for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::Nil => "nil",
            Value::Bool(_) => "a bool",
            Value::Int(_) => "an integer",
            Value::Float(_) => "a float",
            Value::Str(_) => "a string",
            Value::Bin(_) => "bytes",
            Value::Array(_) => "a list",
            Value::Map(_) => "a map",
        }
    }

    /// The entry `key` of a map (str or bin key).
    pub fn get(&self, key: &str) -> Option<&Value<'a>> {
        match self {
            Value::Map(entries) => entries.iter().find(|(k, _)| k.as_key() == Some(key)).map(|(_, v)| v),
            _ => None,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DecodeError {
    #[error("the frame ends inside a msgpack value (at byte {0})")]
    Truncated(usize),
    #[error("byte {at}: marker 0x{marker:02x} is not a msgpack value this server reads (ext types and reserved markers are rejected)")]
    Unsupported { at: usize, marker: u8 },
    #[error("a string at byte {0} is not UTF-8")]
    Utf8(usize),
    #[error("more than {MAX_VALUES} msgpack values in one request")]
    TooManyValues,
    #[error("msgpack nesting deeper than {MAX_DEPTH}")]
    TooDeep,
    #[error("{0} bytes after the first msgpack value (one request is one value)")]
    Trailing(usize),
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    budget: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or(DecodeError::Truncated(self.bytes.len()))?;
        let out = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    fn uint(&mut self, n: usize) -> Result<u64, DecodeError> {
        Ok(self.take(n)?.iter().fold(0u64, |acc, b| acc << 8 | *b as u64))
    }

    fn int(&mut self, n: usize) -> Result<i64, DecodeError> {
        let u = self.uint(n)?;
        let shift = 64 - 8 * n as u32;
        Ok(((u << shift) as i64) >> shift) // sign-extend from n bytes
    }

    fn str(&mut self, n: usize) -> Result<Value<'a>, DecodeError> {
        let at = self.pos;
        std::str::from_utf8(self.take(n)?).map(Value::Str).map_err(|_| DecodeError::Utf8(at))
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        // Grows as values arrive: a header may announce 2^32 elements that never come.
        let mut items = Vec::new();
        for _ in 0..n {
            items.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(items))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value<'a>, DecodeError> {
        let mut entries = Vec::new();
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            let v = self.value(depth + 1)?;
            entries.push((k, v));
        }
        Ok(Value::Map(entries))
    }

    fn value(&mut self, depth: usize) -> Result<Value<'a>, DecodeError> {
        if depth > MAX_DEPTH {
            return Err(DecodeError::TooDeep);
        }
        self.budget = self.budget.checked_sub(1).ok_or(DecodeError::TooManyValues)?;
        let at = self.pos;
        let byte = self.take(1)?[0];
        Ok(match Marker::from_u8(byte) {
            Marker::FixPos(v) => Value::Int(v as i128),
            Marker::FixNeg(v) => Value::Int(v as i128),
            Marker::Null => Value::Nil,
            Marker::True => Value::Bool(true),
            Marker::False => Value::Bool(false),
            Marker::U8 => Value::Int(self.uint(1)? as i128),
            Marker::U16 => Value::Int(self.uint(2)? as i128),
            Marker::U32 => Value::Int(self.uint(4)? as i128),
            Marker::U64 => Value::Int(self.uint(8)? as i128),
            Marker::I8 => Value::Int(self.int(1)? as i128),
            Marker::I16 => Value::Int(self.int(2)? as i128),
            Marker::I32 => Value::Int(self.int(4)? as i128),
            Marker::I64 => Value::Int(self.int(8)? as i128),
            Marker::F32 => Value::Float(f32::from_bits(self.uint(4)? as u32) as f64),
            Marker::F64 => Value::Float(f64::from_bits(self.uint(8)?)),
            Marker::FixStr(n) => self.str(n as usize)?,
            Marker::Str8 => {
                let n = self.uint(1)? as usize;
                self.str(n)?
            }
            Marker::Str16 => {
                let n = self.uint(2)? as usize;
                self.str(n)?
            }
            Marker::Str32 => {
                let n = self.uint(4)? as usize;
                self.str(n)?
            }
            Marker::Bin8 => {
                let n = self.uint(1)? as usize;
                Value::Bin(self.take(n)?)
            }
            Marker::Bin16 => {
                let n = self.uint(2)? as usize;
                Value::Bin(self.take(n)?)
            }
            Marker::Bin32 => {
                let n = self.uint(4)? as usize;
                Value::Bin(self.take(n)?)
            }
            Marker::FixArray(n) => self.array(n as usize, depth)?,
            Marker::Array16 => {
                let n = self.uint(2)? as usize;
                self.array(n, depth)?
            }
            Marker::Array32 => {
                let n = self.uint(4)? as usize;
                self.array(n, depth)?
            }
            Marker::FixMap(n) => self.map(n as usize, depth)?,
            Marker::Map16 => {
                let n = self.uint(2)? as usize;
                self.map(n, depth)?
            }
            Marker::Map32 => {
                let n = self.uint(4)? as usize;
                self.map(n, depth)?
            }
            _ => return Err(DecodeError::Unsupported { at, marker: byte }),
        })
    }
}

/// Decodes one msgpack value that must fill `bytes` exactly.
pub fn decode(bytes: &[u8]) -> Result<Value<'_>, DecodeError> {
    let mut r = Reader { bytes, pos: 0, budget: MAX_VALUES };
    let v = r.value(0)?;
    if r.pos != bytes.len() {
        return Err(DecodeError::Trailing(bytes.len() - r.pos));
    }
    Ok(v)
}

/// Element types of msgpack-numpy arrays the server reads (numpy's `dtype.str`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    U8,
    I32,
    I64,
    F32,
    F64,
    Bool,
}

impl DType {
    /// Little-endian only: every platform openpi runs on is little-endian, and numpy writes `<`.
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "|u1" | "<u1" | "u1" => DType::U8,
            "<i4" => DType::I32,
            "<i8" => DType::I64,
            "<f4" => DType::F32,
            "<f8" => DType::F64,
            "|b1" => DType::Bool,
            _ => return None,
        })
    }

    pub fn size(self) -> usize {
        match self {
            DType::U8 | DType::Bool => 1,
            DType::I32 | DType::F32 => 4,
            DType::I64 | DType::F64 => 8,
        }
    }

    pub fn numpy(self) -> &'static str {
        match self {
            DType::U8 => "|u1",
            DType::I32 => "<i4",
            DType::I64 => "<i8",
            DType::F32 => "<f4",
            DType::F64 => "<f8",
            DType::Bool => "|b1",
        }
    }
}

/// A msgpack-numpy array borrowing the frame: `data` holds `shape.product() * dtype.size()` bytes, C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray<'a> {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

impl NdArray<'_> {
    /// Element `i` as f32 (no range checks beyond the conversion: uint8 stays 0..=255).
    #[inline]
    pub fn get_f32(&self, i: usize) -> f32 {
        let d = self.data;
        match self.dtype {
            DType::U8 | DType::Bool => d[i] as f32,
            DType::I32 => i32::from_le_bytes(d[4 * i..4 * i + 4].try_into().expect("4 bytes")) as f32,
            DType::I64 => i64::from_le_bytes(d[8 * i..8 * i + 8].try_into().expect("8 bytes")) as f32,
            DType::F32 => f32::from_le_bytes(d[4 * i..4 * i + 4].try_into().expect("4 bytes")),
            DType::F64 => f64::from_le_bytes(d[8 * i..8 * i + 8].try_into().expect("8 bytes")) as f32,
        }
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Reads `value` as a msgpack-numpy array; `Ok(None)` when it is not one (no `__ndarray__` entry).
/// `key` names the observation entry in errors.
pub fn ndarray<'a>(value: &Value<'a>, key: &str) -> Result<Option<NdArray<'a>>, String> {
    if value.get("__ndarray__").is_none() {
        return Ok(None);
    }
    let dtype = match value.get("dtype") {
        Some(v) => v.as_key().ok_or_else(|| format!("'{key}': the ndarray's dtype is {}, expected a string such as \"<f4\"", v.kind()))?,
        None => return Err(format!("'{key}': the ndarray has no dtype")),
    };
    let dtype = DType::parse(dtype).ok_or_else(|| {
        format!("'{key}': dtype '{dtype}' is not supported (send |u1, <i4, <i8, <f4, <f8 or |b1; little-endian, no object arrays)")
    })?;
    let shape = match value.get("shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| match d {
                Value::Int(n) if *n >= 0 && *n <= u32::MAX as i128 => Ok(*n as usize),
                other => Err(format!("'{key}': the ndarray's shape holds {}, expected non-negative integers", other.kind())),
            })
            .collect::<Result<Vec<_>, _>>()?,
        Some(other) => return Err(format!("'{key}': the ndarray's shape is {}, expected a list of integers", other.kind())),
        None => return Err(format!("'{key}': the ndarray has no shape")),
    };
    let data = match value.get("data") {
        Some(Value::Bin(b)) => *b,
        Some(other) => return Err(format!("'{key}': the ndarray's data is {}, expected bytes", other.kind())),
        None => return Err(format!("'{key}': the ndarray has no data")),
    };
    let expected = shape.iter().try_fold(dtype.size(), |acc, d| acc.checked_mul(*d));
    if expected != Some(data.len()) {
        return Err(format!(
            "'{key}': shape {shape:?} of {} needs {} bytes of data, got {}",
            dtype.numpy(),
            expected.map_or("too many".into(), |n| n.to_string()),
            data.len()
        ));
    }
    Ok(Some(NdArray { dtype, shape, data }))
}

/// Writes a msgpack-numpy f32 array exactly as openpi_client's `pack_array` does (bin keys, C order).
pub fn write_f32_ndarray(out: &mut Vec<u8>, shape: &[usize], values: &[f32]) {
    debug_assert_eq!(shape.iter().product::<usize>(), values.len());
    rmp::encode::write_map_len(out, 4).expect("Vec write");
    rmp::encode::write_bin(out, b"__ndarray__").expect("Vec write");
    rmp::encode::write_bool(out, true).expect("Vec write");
    rmp::encode::write_bin(out, b"data").expect("Vec write");
    rmp::encode::write_bin_len(out, (values.len() * 4) as u32).expect("Vec write");
    out.reserve(values.len() * 4);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    rmp::encode::write_bin(out, b"dtype").expect("Vec write");
    rmp::encode::write_str(out, "<f4").expect("Vec write");
    rmp::encode::write_bin(out, b"shape").expect("Vec write");
    rmp::encode::write_array_len(out, shape.len() as u32).expect("Vec write");
    for d in shape {
        rmp::encode::write_uint(out, *d as u64).expect("Vec write");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// REFERENCE §4: `msgpack_numpy.packb({"state": np.zeros(2, np.float32)})`.
    const OPENPI_STATE: &str =
        "81a5737461746584c40b5f5f6e6461727261795f5fc3c40464617461c4080000000000000000c4056474797065a33c6634c40573686170659102";

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    #[test]
    fn reads_openpi_client_bytes() {
        let bytes = hex(OPENPI_STATE);
        let v = decode(&bytes).unwrap();
        let state = v.get("state").unwrap();
        let a = ndarray(state, "state").unwrap().unwrap();
        assert_eq!(a.dtype, DType::F32);
        assert_eq!(a.shape, vec![2]);
        assert_eq!(a.data, &[0u8; 8]);
    }

    #[test]
    fn writes_what_openpi_client_writes() {
        let mut out = Vec::new();
        rmp::encode::write_map_len(&mut out, 1).unwrap();
        rmp::encode::write_str(&mut out, "state").unwrap();
        write_f32_ndarray(&mut out, &[2], &[0.0, 0.0]);
        assert_eq!(out, hex(OPENPI_STATE));
    }

    #[test]
    fn rejects_malformed_frames_with_reasons() {
        assert_eq!(decode(&[]), Err(DecodeError::Truncated(0)));
        assert_eq!(decode(&[0xc1]), Err(DecodeError::Unsupported { at: 0, marker: 0xc1 }));
        assert_eq!(decode(&[0x01, 0x02]), Err(DecodeError::Trailing(1)));
        // A bin32 header announcing 4 GiB that never comes: an error, not an allocation.
        assert_eq!(decode(&[0xc6, 0xff, 0xff, 0xff, 0xff, 0x00]), Err(DecodeError::Truncated(6)));
        // An array32 of 2^32 - 1 nils cut short: no preallocation, the frame simply ends.
        assert_eq!(decode(&[0xdd, 0xff, 0xff, 0xff, 0xff, 0xc0]), Err(DecodeError::Truncated(6)));
        let many: Vec<u8> = [0xdd, 0x00, 0x02, 0x00, 0x00].into_iter().chain(std::iter::repeat_n(0xc0, 1 << 17)).collect();
        assert_eq!(decode(&many), Err(DecodeError::TooManyValues));
        let deep = vec![0x91; 100];
        assert_eq!(decode(&deep), Err(DecodeError::TooDeep));
        assert_eq!(decode(&[0xa2, 0xff, 0xfe]), Err(DecodeError::Utf8(1)), "the string's bytes start at 1");
    }

    #[test]
    fn ndarray_errors_name_the_key_and_the_fault() {
        let mut out = Vec::new();
        rmp::encode::write_map_len(&mut out, 1).unwrap();
        rmp::encode::write_str(&mut out, "state").unwrap();
        write_f32_ndarray(&mut out, &[3], &[0.0, 0.0, 0.0]);
        // Lie about the shape: patch the last byte (shape [3] → [4]).
        *out.last_mut().unwrap() = 4;
        let v = decode(&out).unwrap();
        let e = ndarray(v.get("state").unwrap(), "state").unwrap_err();
        assert!(e.contains("'state'") && e.contains("[4]") && e.contains("16 bytes") && e.contains("got 12"), "{e}");
        let big_endian = {
            let mut out = Vec::new();
            rmp::encode::write_map_len(&mut out, 4).unwrap();
            for (k, v) in [("__ndarray__", None), ("dtype", Some(">f4"))] {
                rmp::encode::write_bin(&mut out, k.as_bytes()).unwrap();
                match v {
                    None => rmp::encode::write_bool(&mut out, true).unwrap(),
                    Some(s) => rmp::encode::write_str(&mut out, s).unwrap(),
                }
            }
            rmp::encode::write_bin(&mut out, b"data").unwrap();
            rmp::encode::write_bin(&mut out, &[0; 4]).unwrap();
            rmp::encode::write_bin(&mut out, b"shape").unwrap();
            rmp::encode::write_array_len(&mut out, 1).unwrap();
            rmp::encode::write_uint(&mut out, 1).unwrap();
            out
        };
        let e = ndarray(&decode(&big_endian).unwrap(), "images.cam_high").unwrap_err();
        assert!(e.contains("'images.cam_high'") && e.contains(">f4"), "{e}");
    }
}
