//! An MCAP file's record structure checked against the bytes actually there, before the `mcap` crate
//! (0.26) parses a record: the crate trusts the length fields inside records (a string length of ≈4 GB
//! makes its binrw reader reserve 4 GB, records.rs:142), and a chunk's claimed uncompressed size becomes
//! the bound on every record the reader buffers.
//!
//! Record framing (MCAP spec): `opcode u8, length u64, body`. Strings are `u32 length + bytes`, byte
//! arrays likewise, maps `u32 byte length + entries`; integers are little-endian.

/// `\x89MCAP0\r\n`, at both ends of a file.
pub(super) const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const FOOTER: u8 = 0x02;
const SCHEMA: u8 = 0x03;
const CHANNEL: u8 = 0x04;
const MESSAGE: u8 = 0x05;
const CHUNK: u8 = 0x06;
const METADATA: u8 = 0x0C;

/// The largest uncompressed chunk accepted (writers default to well under a megabyte).
pub(super) const MAX_CHUNK_BYTES: u64 = 1 << 30;
/// A compressed chunk may claim at most this ratio of uncompressed to compressed bytes (zstd and lz4
/// reach a few hundred on real recordings; a corrupt size field claims millions)...
const MAX_COMPRESSION_RATIO: u64 = 1000;
/// ...unless its claim is this small anyway.
const ALWAYS_PLAUSIBLE_CHUNK: u64 = 4 << 20;

/// Reads the fields of one record body, each checked to lie inside it.
struct Fields<'a> {
    body: &'a [u8],
    pos: usize,
    record: &'static str,
}

impl<'a> Fields<'a> {
    fn new(body: &'a [u8], record: &'static str) -> Self {
        Self { body, pos: 0, record }
    }

    fn take(&mut self, n: u64, field: &str) -> Result<&'a [u8], String> {
        let left = self.body.len() - self.pos;
        if n > left as u64 {
            return Err(format!("{} record: {field} claims {n} bytes, {left} remain in the record", self.record));
        }
        let out = &self.body[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(out)
    }

    fn u32(&mut self, field: &str) -> Result<u32, String> {
        let b = self.take(4, field)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self, field: &str) -> Result<u64, String> {
        let b = self.take(8, field)?;
        Ok(u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
    }

    /// A length-prefixed string or byte array (u32 length).
    fn bytes(&mut self, field: &str) -> Result<&'a [u8], String> {
        let n = self.u32(field)?;
        self.take(n as u64, field)
    }

    /// A map of strings to strings, whose entries must end exactly at the map's end.
    fn string_map(&mut self, field: &str) -> Result<(), String> {
        let region = self.bytes(field)?;
        let mut entries = Fields::new(region, self.record);
        while entries.pos < region.len() {
            entries.bytes(field)?;
            entries.bytes(field)?;
        }
        Ok(())
    }
}

/// Checks that every length field of a record the reader parses (schema, channel, message, metadata) lies
/// inside the record, so parsing allocates nothing the record does not hold. Other records are not parsed.
pub(super) fn check_fields(opcode: u8, body: &[u8]) -> Result<(), String> {
    match opcode {
        SCHEMA => {
            let mut f = Fields::new(body, "schema");
            f.take(2, "id")?;
            f.bytes("name")?;
            f.bytes("encoding")?;
            f.bytes("data")?;
        }
        CHANNEL => {
            let mut f = Fields::new(body, "channel");
            f.take(4, "ids")?;
            f.bytes("topic")?;
            f.bytes("message encoding")?;
            f.string_map("metadata")?;
        }
        MESSAGE => {
            Fields::new(body, "message").take(2 + 4 + 8 + 8, "header")?;
        }
        METADATA => {
            let mut f = Fields::new(body, "metadata");
            f.bytes("name")?;
            f.string_map("metadata")?;
        }
        _ => {}
    }
    Ok(())
}

/// The uncompressed size a chunk record may be trusted with, after checking its header: an uncompressed
/// chunk's records must tile its data; a compressed one's claim must be plausible for its compressed size.
fn chunk_size(body: &[u8]) -> Result<u64, String> {
    let mut f = Fields::new(body, "chunk");
    f.take(16, "message times")?;
    let uncompressed = f.u64("uncompressed size")?;
    f.take(4, "uncompressed crc")?;
    let compression = f.bytes("compression")?;
    let compressed = f.u64("compressed size")?;
    let records = f.take(compressed, "records")?;
    if compression.is_empty() {
        if uncompressed != compressed {
            return Err(format!("an uncompressed chunk claims {uncompressed} bytes but holds {compressed}"));
        }
        walk(records, 0, |_, _| Ok(false))?;
        return Ok(uncompressed);
    }
    let plausible = uncompressed <= ALWAYS_PLAUSIBLE_CHUNK.max(compressed.saturating_mul(MAX_COMPRESSION_RATIO));
    if !plausible || uncompressed > MAX_CHUNK_BYTES {
        return Err(format!("a chunk of {compressed} compressed bytes claims {uncompressed} bytes uncompressed"));
    }
    Ok(uncompressed)
}

/// Walks `opcode, length, body` records in `bytes` from `start`, each within the bytes, calling `visit`
/// on each until it returns true (then returns where that record ended) or the bytes end exactly.
fn walk(bytes: &[u8], start: usize, mut visit: impl FnMut(u8, &[u8]) -> Result<bool, String>) -> Result<usize, String> {
    let mut pos = start;
    while pos < bytes.len() {
        let rest = &bytes[pos..];
        if rest.len() < 9 {
            return Err(format!("the data ends inside a record header at byte {pos}"));
        }
        let opcode = rest[0];
        let len = u64::from_le_bytes([rest[1], rest[2], rest[3], rest[4], rest[5], rest[6], rest[7], rest[8]]);
        let available = (rest.len() - 9) as u64;
        if len > available {
            return Err(format!("record 0x{opcode:02x} at byte {pos} claims {len} bytes, {available} remain"));
        }
        pos += 9 + len as usize;
        if visit(opcode, &rest[9..9 + len as usize])? {
            return Ok(pos);
        }
    }
    Ok(pos)
}

/// Walks the file's top-level records up to the footer, every length checked against the file and every
/// chunk header against its data. Returns the record-length limit for the reader: the file's length, or
/// the largest (plausible) uncompressed chunk when that is larger.
pub(super) fn prescan(bytes: &[u8]) -> Result<usize, String> {
    if bytes.len() < MAGIC.len() || bytes[..MAGIC.len()] != MAGIC[..] {
        return Err("not an MCAP file (no magic bytes at the start)".into());
    }
    let mut limit = bytes.len() as u64;
    let mut footer = false;
    walk(bytes, MAGIC.len(), |opcode, body| {
        if opcode == CHUNK {
            limit = limit.max(chunk_size(body)?);
        }
        footer = opcode == FOOTER;
        Ok(footer)
    })?;
    if !footer {
        return Err("the file ends without a footer record (truncated?)".into());
    }
    Ok(limit as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
        let mut out = vec![opcode];
        out.extend_from_slice(&(body.len() as u64).to_le_bytes());
        out.extend_from_slice(body);
        out
    }

    fn string(s: &[u8], claimed: Option<u32>) -> Vec<u8> {
        let mut out = claimed.unwrap_or(s.len() as u32).to_le_bytes().to_vec();
        out.extend_from_slice(s);
        out
    }

    #[test]
    fn length_fields_must_lie_inside_their_record() {
        let mut meta = string(b"maq.dataset", None);
        let mut map = string(b"fps", None);
        map.extend(string(b"50", None));
        meta.extend(string(&map, None));
        assert!(check_fields(METADATA, &meta).is_ok());
        // A name claiming ≈4 GB (what made the mcap crate reserve it).
        let mut lying = string(b"maq.dataset", Some(u32::MAX - 1));
        lying.extend(string(&map, None));
        let e = check_fields(METADATA, &lying).unwrap_err();
        assert!(e.contains("name claims 4294967294 bytes"), "{e}");
        // A map entry running past the map's end.
        let mut bad_map = string(b"fps", None);
        bad_map.extend(string(b"50", Some(30)));
        let mut meta = string(b"m", None);
        meta.extend(string(&bad_map, None));
        assert!(check_fields(METADATA, &meta).unwrap_err().contains("metadata claims 30 bytes"));
        assert!(check_fields(MESSAGE, &[0; 21]).is_err());
        assert!(check_fields(MESSAGE, &[0; 22]).is_ok());
    }

    #[test]
    fn the_prescan_bounds_records_and_chunks_by_the_file() {
        let mut file = MAGIC.to_vec();
        file.extend(record(0x01, &[string(b"", None), string(b"lib", None)].concat()));
        let footer = record(FOOTER, &[0; 20]);
        let good = [file.clone(), footer.clone(), MAGIC.to_vec()].concat();
        assert_eq!(prescan(&good), Ok(good.len()));
        assert!(prescan(&good[..good.len() - 10]).unwrap_err().contains("claims 20 bytes, 18 remain"), "truncated");
        assert!(prescan(&good[..good.len() - 30]).unwrap_err().contains("ends inside a record header"));
        assert!(prescan(b"\x89MCAP0\r\n").unwrap_err().contains("without a footer"));
        assert!(prescan(b"PK\x03\x04 not mcap").unwrap_err().contains("magic"));

        let chunk = |uncompressed: u64, compression: &[u8], data: &[u8]| {
            let mut body = [0u8; 16].to_vec();
            body.extend(uncompressed.to_le_bytes());
            body.extend([0u8; 4]);
            body.extend(string(compression, None));
            body.extend((data.len() as u64).to_le_bytes());
            body.extend_from_slice(data);
            [file.clone(), record(CHUNK, &body), footer.clone(), MAGIC.to_vec()].concat()
        };
        let inner = record(MESSAGE, &[0; 22]);
        assert!(prescan(&chunk(inner.len() as u64, b"", &inner)).is_ok());
        assert!(prescan(&chunk(1 << 33, b"", &inner)).unwrap_err().contains("uncompressed chunk claims"));
        let mut lying_inner = inner.clone();
        lying_inner[1..9].copy_from_slice(&(1u64 << 40).to_le_bytes());
        assert!(prescan(&chunk(lying_inner.len() as u64, b"", &lying_inner)).unwrap_err().contains("claims 1099511627776 bytes"));
        let zstd = chunk(3 << 20, b"zstd", &[0; 100]);
        assert_eq!(prescan(&zstd), Ok(3 << 20), "a small claim is trusted as the reader's bound");
        assert!(prescan(&chunk(1 << 29, b"zstd", &[0; 100])).unwrap_err().contains("claims 536870912 bytes uncompressed"));
    }
}
