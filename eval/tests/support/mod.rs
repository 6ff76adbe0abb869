//! What the server tests share.

/// `{"state": [1.0, 2.0]}` as a plain msgpack list (clients without numpy), for a policy reading
/// `observation.state` of width 2.
pub fn state_request() -> Vec<u8> {
    let mut out = Vec::new();
    rmp::encode::write_map_len(&mut out, 1).unwrap();
    rmp::encode::write_str(&mut out, "state").unwrap();
    rmp::encode::write_array_len(&mut out, 2).unwrap();
    rmp::encode::write_f32(&mut out, 1.0).unwrap();
    rmp::encode::write_f32(&mut out, 2.0).unwrap();
    out
}
