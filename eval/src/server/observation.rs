//! From a request's observation (openpi's ALOHA layout or LeRobot's feature names) to the policy's batch.
//!
//! Nested maps are flattened with dots, so `{"images": {"cam_high": a}}` and `{"images.cam_high": a}` are
//! the same key. Each key then resolves to one of the policy's features:
//!
//! | request key | feature |
//! |---|---|
//! | the feature's own name (`observation.state`, `observation.images.top`, ...) | itself |
//! | `state` | the STATE feature (`observation.state`) |
//! | `environment_state`, `env_state` | the ENV feature (`observation.environment_state`) |
//! | `images.<cam>` or `<cam>` with a camera mapping `<cam>=<feature>` | the mapped camera |
//! | `images.<cam>` | `observation.images.<cam>` when the policy reads it |
//!
//! The default camera mapping sends openpi's ALOHA top camera `cam_high` to `observation.images.top`, or
//! to the policy's only camera when it has one under another name. `prompt` (a string) becomes the batch's
//! instruction and `reset` (a bool) starts a new episode for server-side execution; anything else is an
//! error that names the key, because a misspelled camera silently dropped would be worse.
//!
//! Images are uint8 `(3, H, W)` or `(H, W, 3)` (scaled to [0, 1]) or float `(3, H, W)` / `(H, W, 3)` already
//! in [0, 1], at exactly the policy's size: resizing is the client's choice (openpi resizes with padding,
//! LeRobot crops), so a wrong size is rejected with both shapes. A leading batch axis of 1 is accepted.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};
use maq::{Batch, Feature, FeatureKind};

use super::msgpack::{ndarray, DType, NdArray, Value};

/// Request camera names → the policy's camera features.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CameraMap(pub Vec<(String, String)>);

impl CameraMap {
    /// Parses `cam_high=observation.images.top` (repeatable on the command line).
    pub fn parse_entry(s: &str) -> Result<(String, String), String> {
        let (cam, feature) =
            s.split_once('=').ok_or_else(|| format!("camera mapping '{s}' is not CAM=FEATURE (e.g. cam_high=observation.images.top)"))?;
        if cam.is_empty() || feature.is_empty() {
            return Err(format!("camera mapping '{s}' has an empty side"));
        }
        Ok((cam.trim_start_matches("images.").to_string(), feature.to_string()))
    }

    /// The given mappings, then the defaults for `inputs` where they do not clash: `cam_high` → the top
    /// camera (openpi's ALOHA name for it). Every target must be one of the policy's cameras.
    pub fn with_defaults(mut self, inputs: &[Feature]) -> Result<Self, String> {
        let cameras: Vec<&Feature> = inputs.iter().filter(|f| f.kind == FeatureKind::Visual).collect();
        for (cam, feature) in &self.0 {
            if !cameras.iter().any(|f| &f.name == feature) {
                let names: Vec<&str> = cameras.iter().map(|f| f.name.as_str()).collect();
                return Err(format!("camera mapping {cam}={feature}: the policy has no camera '{feature}' (its cameras: {names:?})"));
            }
        }
        if !self.0.iter().any(|(c, _)| c == "cam_high") {
            let top =
                cameras.iter().find(|f| f.name == "observation.images.top").or(if cameras.len() == 1 { cameras.first() } else { None });
            if let Some(top) = top {
                self.0.push(("cam_high".into(), top.name.clone()));
            }
        }
        Ok(self)
    }

    fn get(&self, cam: &str) -> Option<&str> {
        self.0.iter().find(|(c, _)| c == cam).map(|(_, f)| f.as_str())
    }
}

/// One parsed request.
#[derive(Debug)]
pub struct Request {
    pub batch: Batch,
    /// `reset: true`: forget the execution state (a new episode) before this step.
    pub reset: bool,
}

/// Which feature a flattened request key names, if any.
fn resolve<'f>(key: &str, inputs: &'f [Feature], cameras: &CameraMap) -> Option<&'f Feature> {
    let by_name = |n: &str| inputs.iter().find(|f| f.name == n);
    let by_kind = |k: FeatureKind| inputs.iter().find(|f| f.kind == k);
    if let Some(f) = by_name(key) {
        return Some(f);
    }
    match key {
        "state" => return by_kind(FeatureKind::State),
        "environment_state" | "env_state" => return by_kind(FeatureKind::Env),
        _ => {}
    }
    let cam = key.strip_prefix("images.").unwrap_or(key);
    if let Some(f) = cameras.get(cam).and_then(by_name) {
        return Some(f);
    }
    key.strip_prefix("images.").and_then(|cam| by_name(&format!("observation.images.{cam}")))
}

/// What the server accepts, for error messages: each feature with its shape and the request names for it.
pub fn describe_inputs(inputs: &[Feature], cameras: &CameraMap) -> String {
    inputs
        .iter()
        .map(|f| {
            let mut aliases: Vec<String> = match f.kind {
                FeatureKind::State => vec!["state".into()],
                FeatureKind::Env => vec!["environment_state".into()],
                _ => vec![],
            };
            aliases.extend(cameras.0.iter().filter(|(_, t)| *t == f.name).map(|(c, _)| format!("images.{c}")));
            if let Some(cam) = f.name.strip_prefix("observation.images.") {
                aliases.push(format!("images.{cam}"));
            }
            aliases.dedup();
            let shape = f.shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ");
            if aliases.is_empty() {
                format!("{} ({shape})", f.name)
            } else {
                format!("{} ({shape}) as {} or {}", f.name, f.name, aliases.join(" or "))
            }
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Flattens nested maps (not ndarrays) into dotted keys.
fn flatten<'v, 'a>(prefix: &str, value: &'v Value<'a>, out: &mut Vec<(String, &'v Value<'a>)>) -> Result<(), String> {
    let Value::Map(entries) = value else {
        return Err(format!("the request is {}, expected a map of observation names to arrays", value.kind()));
    };
    for (k, v) in entries {
        let k = k.as_key().ok_or_else(|| format!("a request key is {}, expected a string", k.kind()))?;
        let key = if prefix.is_empty() { k.to_string() } else { format!("{prefix}.{k}") };
        let is_array = v.get("__ndarray__").is_some() || v.get("__npgeneric__").is_some();
        if matches!(v, Value::Map(_)) && !is_array {
            flatten(&key, v, out)?;
        } else {
            out.push((key, v));
        }
    }
    Ok(())
}

fn shape_str(shape: &[usize]) -> String {
    format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", "))
}

/// A plain list of numbers (clients without numpy), as f32.
fn number_list(value: &Value, key: &str) -> Result<Option<Vec<f32>>, String> {
    let Value::Array(items) = value else { return Ok(None) };
    items
        .iter()
        .map(|v| match v {
            Value::Int(i) => Ok(*i as f32),
            Value::Float(f) => Ok(*f as f32),
            other => Err(format!("'{key}' is a list holding {}, expected numbers", other.kind())),
        })
        .collect::<Result<Vec<_>, _>>()
        .map(Some)
}

/// The image `a` (uint8 0..=255 or float in [0, 1], CHW or HWC) as f32 CHW in [0, 1].
fn image_chw(a: &NdArray, key: &str, feature: &Feature) -> Result<Vec<f32>, String> {
    let (c, h, w) = (feature.shape[0], feature.shape[1], feature.shape[2]);
    let shape: &[usize] = if a.shape.len() == 4 && a.shape[0] == 1 { &a.shape[1..] } else { &a.shape };
    match a.dtype {
        DType::U8 | DType::F32 | DType::F64 => {}
        other => return Err(format!("'{key}' is {}; images are uint8 (0–255) or float32 in [0, 1]", other.numpy())),
    };
    let n = c * h * w;
    // uint8 through a table of v / 255: the same values as the simulator's and LeRobot's division, at a
    // lookup per pixel.
    let table: [f32; 256] = std::array::from_fn(|v| v as f32 / 255.0);
    let value = |i: usize| if a.dtype == DType::U8 { table[a.data[i] as usize] } else { a.get_f32(i) };
    if shape == [c, h, w] {
        Ok((0..n).map(value).collect())
    } else if shape == [h, w, c] {
        // The hot path (a 480×640 camera every request): one pass over the pixels per channel, writing the
        // output in order (no zero-filled buffer to overwrite).
        let mut out = Vec::with_capacity(n);
        for ch in 0..c {
            if a.dtype == DType::U8 {
                out.extend(a.data.chunks_exact(c).map(|px| table[px[ch] as usize]));
            } else {
                out.extend((0..h * w).map(|p| value(p * c + ch)));
            }
        }
        Ok(out)
    } else {
        Err(format!(
            "'{key}' has shape {}; the policy's {} needs {} or {} (the server does not resize)",
            shape_str(&a.shape),
            feature.name,
            shape_str(&[c, h, w]),
            shape_str(&[h, w, c]),
        ))
    }
}

/// Parses one request into the batch (B = 1) of exactly the features in `inputs`.
pub fn parse_request(request: &Value, inputs: &[Feature], cameras: &CameraMap) -> Result<Request, String> {
    let mut flat = Vec::new();
    flatten("", request, &mut flat)?;
    let mut found: BTreeMap<&str, (String, Tensor)> = BTreeMap::new();
    let mut reset = false;
    let mut instructions = Vec::new();
    for (key, value) in flat {
        match (key.as_str(), value) {
            ("reset", Value::Bool(b)) => {
                reset = *b;
                continue;
            }
            ("prompt", Value::Str(s)) => {
                instructions.push(s.to_string());
                continue;
            }
            ("reset" | "prompt", other) => {
                return Err(format!("'{key}' is {}, expected {}", other.kind(), if key == "reset" { "a bool" } else { "a string" }))
            }
            _ => {}
        }
        let feature = resolve(&key, inputs, cameras)
            .ok_or_else(|| format!("unknown observation key '{key}'; this policy reads {}", describe_inputs(inputs, cameras)))?;
        if let Some((other, _)) = found.get(feature.name.as_str()) {
            return Err(format!("'{key}' and '{other}' both name {}; send it once", feature.name));
        }
        let tensor = match feature.kind {
            FeatureKind::Visual => {
                let a = ndarray(value, &key)?
                    .ok_or_else(|| format!("'{key}' is {}, expected an image array (msgpack-numpy ndarray)", value.kind()))?;
                Tensor::from_vec(image_chw(&a, &key, feature)?, (1, feature.shape[0], feature.shape[1], feature.shape[2]), &Device::Cpu)
                    .map_err(|e| e.to_string())?
            }
            _ => {
                let dim: usize = feature.shape.iter().product();
                let (values, shape) = match ndarray(value, &key)? {
                    Some(a) => {
                        if a.dtype == DType::Bool {
                            return Err(format!("'{key}' is a bool array; {} is numeric", feature.name));
                        }
                        ((0..a.len()).map(|i| a.get_f32(i)).collect::<Vec<f32>>(), a.shape.clone())
                    }
                    None => {
                        let v = number_list(value, &key)?
                            .ok_or_else(|| format!("'{key}' is {}, expected an array of {dim} numbers", value.kind()))?;
                        let n = v.len();
                        (v, vec![n])
                    }
                };
                let squeezed: &[usize] = if shape.len() == feature.shape.len() + 1 && shape[0] == 1 { &shape[1..] } else { &shape };
                if squeezed != feature.shape.as_slice() {
                    return Err(format!(
                        "'{key}' has shape {}; the policy's {} needs {}",
                        shape_str(&shape),
                        feature.name,
                        shape_str(&feature.shape)
                    ));
                }
                if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                    return Err(format!("'{key}' holds a non-finite value at index {i}"));
                }
                let mut dims = vec![1];
                dims.extend(&feature.shape);
                Tensor::from_vec(values, dims, &Device::Cpu).map_err(|e| e.to_string())?
            }
        };
        found.insert(feature.name.as_str(), (key.clone(), tensor));
    }
    let missing: Vec<&Feature> =
        inputs.iter().filter(|f| f.kind != FeatureKind::Language && !found.contains_key(f.name.as_str())).collect();
    if !missing.is_empty() {
        let names: Vec<&str> = missing.iter().map(|f| f.name.as_str()).collect();
        return Err(format!("the observation lacks {names:?}; this policy reads {}", describe_inputs(inputs, cameras)));
    }
    let mut batch = Batch::new();
    for (name, (_, t)) in found {
        batch = batch.with(name.to_string(), t);
    }
    batch.instructions = instructions;
    Ok(Request { batch, reset })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features() -> Vec<Feature> {
        vec![
            Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] },
            Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 2, 4] },
        ]
    }

    fn arr<'a>(dtype: &'a str, shape: &[usize], data: &'a [u8]) -> Value<'a> {
        Value::Map(vec![
            (Value::Bin(b"__ndarray__"), Value::Bool(true)),
            (Value::Bin(b"data"), Value::Bin(data)),
            (Value::Bin(b"dtype"), Value::Str(dtype)),
            (Value::Bin(b"shape"), Value::Array(shape.iter().map(|d| Value::Int(*d as i128)).collect())),
        ])
    }

    #[test]
    fn openpi_and_lerobot_layouts_give_the_same_batch() {
        let inputs = features();
        let cams = CameraMap::default().with_defaults(&inputs).unwrap();
        let hwc: Vec<u8> = (0..24).collect();
        // The same image in CHW order.
        let chw: Vec<u8> = (0..3).flat_map(|c| (0..8).map(move |p| (p * 3 + c) as u8)).collect();
        let state: Vec<u8> = [1f32, 2., 3.].iter().flat_map(|v| v.to_le_bytes()).collect();
        let openpi = Value::Map(vec![
            (Value::Str("state"), arr("<f4", &[3], &state)),
            (Value::Str("images"), Value::Map(vec![(Value::Str("cam_high"), arr("|u1", &[2, 4, 3], &hwc))])),
            (Value::Str("prompt"), Value::Str("transfer the cube")),
        ]);
        let lerobot = Value::Map(vec![
            (Value::Str("observation.state"), Value::Array(vec![Value::Int(1), Value::Float(2.0), Value::Int(3)])),
            (Value::Str("observation.images.top"), arr("|u1", &[1, 3, 2, 4], &chw)),
            (Value::Str("reset"), Value::Bool(true)),
        ]);
        let a = parse_request(&openpi, &inputs, &cams).unwrap();
        let b = parse_request(&lerobot, &inputs, &cams).unwrap();
        assert!(!a.reset && b.reset);
        assert_eq!(a.batch.instructions, vec!["transfer the cube".to_string()]);
        for name in ["observation.state", "observation.images.top"] {
            let (x, y) = (a.batch.get(name).unwrap(), b.batch.get(name).unwrap());
            assert_eq!(x.dims(), y.dims());
            assert_eq!(x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), y.flatten_all().unwrap().to_vec1::<f32>().unwrap(), "{name}");
        }
        let img = a.batch.get("observation.images.top").unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(img[1], 3.0 / 255.0, "channel 0, pixel 1 = HWC byte 3");
    }

    #[test]
    fn errors_name_key_and_shapes() {
        let inputs = features();
        let cams = CameraMap::default().with_defaults(&inputs).unwrap();
        let state: Vec<u8> = [0f32; 3].iter().flat_map(|v| v.to_le_bytes()).collect();
        let img = vec![0u8; 3 * 5 * 5];
        let req = Value::Map(vec![
            (Value::Str("state"), arr("<f4", &[3], &state)),
            (Value::Str("images.cam_high"), arr("|u1", &[5, 5, 3], &img)),
        ]);
        let e = parse_request(&req, &inputs, &cams).unwrap_err();
        assert!(e.contains("'images.cam_high'") && e.contains("(5, 5, 3)") && e.contains("(3, 2, 4)") && e.contains("(2, 4, 3)"), "{e}");

        let req =
            Value::Map(vec![(Value::Str("state"), arr("<f4", &[3], &state)), (Value::Str("images.cam_low"), arr("|u1", &[5, 5, 3], &img))]);
        let e = parse_request(&req, &inputs, &cams).unwrap_err();
        assert!(e.contains("unknown observation key 'images.cam_low'") && e.contains("images.cam_high"), "{e}");

        let req = Value::Map(vec![(Value::Str("state"), arr("<f4", &[3], &state))]);
        let e = parse_request(&req, &inputs, &cams).unwrap_err();
        assert!(e.contains("lacks [\"observation.images.top\"]"), "{e}");

        let short: Vec<u8> = [0f32; 2].iter().flat_map(|v| v.to_le_bytes()).collect();
        let req = Value::Map(vec![(Value::Str("observation.state"), arr("<f4", &[2], &short))]);
        let e = parse_request(&req, &inputs, &cams).unwrap_err();
        assert!(e.contains("'observation.state' has shape (2)") && e.contains("needs (3)"), "{e}");

        let req =
            Value::Map(vec![(Value::Str("state"), arr("<f4", &[3], &state)), (Value::Str("observation.state"), arr("<f4", &[3], &state))]);
        assert!(parse_request(&req, &inputs, &cams).unwrap_err().contains("both name observation.state"));
        assert!(parse_request(&Value::Int(3), &inputs, &cams).unwrap_err().contains("expected a map"));
    }

    #[test]
    fn camera_maps_are_checked_against_the_policy() {
        let inputs = features();
        assert_eq!(
            CameraMap::parse_entry("images.cam_left=observation.images.top").unwrap(),
            ("cam_left".into(), "observation.images.top".into())
        );
        assert!(CameraMap::parse_entry("cam_left").is_err());
        let e = CameraMap(vec![("cam_high".into(), "observation.images.wrist".into())]).with_defaults(&inputs).unwrap_err();
        assert!(e.contains("no camera 'observation.images.wrist'"), "{e}");
        let m = CameraMap(vec![("front".into(), "observation.images.top".into())]).with_defaults(&inputs).unwrap();
        assert_eq!(m.get("front"), Some("observation.images.top"));
        assert_eq!(m.get("cam_high"), Some("observation.images.top"));
    }
}
