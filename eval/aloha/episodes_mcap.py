"""Writes episodes as the MCAP episode files `maq data info` / `maq train` read (data/src/mcap_file.rs).

The layout `maq` expects:
- schemas in `ros2msg`, messages in CDR (little-endian XCDR1: header `00 01 00 00`, each primitive aligned
  to its size counted from the end of that header);
- one channel per feature, the name with dots as slashes (`observation.state` → `/observation/state`):
  vector features as `sensor_msgs/msg/JointState` (`position` holds the values), cameras as
  `sensor_msgs/msg/CompressedImage` (png); the instruction as `std_msgs/msg/String` on `/task`;
- a `maq.dataset` metadata record: `fps`, `features` (JSON list of `{name, kind, shape}`, kind one of
  STATE / ENV / VISUAL / ACTION, images as [3, H, W]) and `episodes` (JSON list of [first log time ns, frames]);
- frame k of an episode at log time t0 + k·period; one period of silence between episodes.
"""

import io
import json
import os
import struct
import tempfile

from mcap.writer import Writer

_SEP = "=" * 80 + "\n"
_HEADER_DEF = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_TIME_DEF = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_SCHEMAS = {
    "sensor_msgs/msg/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n" + _SEP + _HEADER_DEF + _SEP + _TIME_DEF,
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n" + _SEP + _HEADER_DEF + _SEP + _TIME_DEF,
    "std_msgs/msg/String": "string data\n",
}


class _Cdr:
    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def _align(self, n):
        self.buf += b"\x00" * ((-(len(self.buf) - 4)) % n)

    def u32(self, v):
        self._align(4)
        self.buf += struct.pack("<I", v)

    def i32(self, v):
        self._align(4)
        self.buf += struct.pack("<i", v)

    def string(self, s):
        data = s.encode()
        self.u32(len(data) + 1)
        self.buf += data + b"\x00"

    def f64s(self, values):
        self.u32(len(values))
        if len(values):
            self._align(8)
            self.buf += struct.pack(f"<{len(values)}d", *values)

    def octets(self, data):
        self.u32(len(data))
        self.buf += data

    def header(self, t_ns):
        self.i32(t_ns // 1_000_000_000)
        self.u32(t_ns % 1_000_000_000)
        self.string("")


def joint_state(t_ns, values):
    w = _Cdr()
    w.header(t_ns)
    w.u32(0)  # name[]
    w.f64s([float(v) for v in values])
    w.u32(0)  # velocity[]
    w.u32(0)  # effort[]
    return bytes(w.buf)


def compressed_png(t_ns, hwc_uint8):
    from PIL import Image

    png = io.BytesIO()
    Image.fromarray(hwc_uint8).save(png, format="png", compress_level=1)
    w = _Cdr()
    w.header(t_ns)
    w.string("png")
    w.octets(png.getvalue())
    return bytes(w.buf)


def string_msg(s):
    w = _Cdr()
    w.string(s)
    return bytes(w.buf)


def write_episodes(path, features, episodes, fps):
    """Writes `episodes` to `path` atomically (a temporary file in the same directory, then a rename).

    features: list of (name, kind, shape) with kind STATE / ENV / VISUAL / ACTION (VISUAL shape [3, H, W]).
    episodes: iterable of dicts {"task": str, "frames": {name: array (T, ...)}}; cameras as (T, H, W, 3) uint8.
    Returns the number of episodes written.
    """
    period = round(1e9 / fps)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".episodes-", suffix=".mcap.tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            writer = Writer(f)
            writer.start(profile="ros2", library="maq eval/aloha")
            schema_ids = {name: writer.register_schema(name=name, encoding="ros2msg", data=text.encode()) for name, text in _SCHEMAS.items()}
            channels = {}
            for name, kind, _ in features:
                schema = "sensor_msgs/msg/CompressedImage" if kind == "VISUAL" else "sensor_msgs/msg/JointState"
                channels[name] = writer.register_channel(topic="/" + name.replace(".", "/"), message_encoding="cdr", schema_id=schema_ids[schema])
            task_channel = writer.register_channel(topic="/task", message_encoding="cdr", schema_id=schema_ids["std_msgs/msg/String"])
            boundaries, t0, sequence = [], 0, 0
            for ep in episodes:
                frames = ep["frames"]
                n = len(frames[features[0][0]])
                for name, kind, shape in features:
                    if name not in frames:
                        raise ValueError(f"episode {len(boundaries)}: no frames for feature '{name}'")
                    got = tuple(frames[name].shape)
                    want = (n, shape[1], shape[2], 3) if kind == "VISUAL" else (n, *shape)
                    if got != want:
                        raise ValueError(f"episode {len(boundaries)}: feature '{name}' has frames of shape {got}, expected {want}")
                boundaries.append([t0, n])
                sequence += 1
                writer.add_message(task_channel, log_time=t0, publish_time=t0, data=string_msg(ep["task"]), sequence=sequence)
                for k in range(n):
                    t = t0 + k * period
                    for name, kind, _ in features:
                        data = compressed_png(t, frames[name][k]) if kind == "VISUAL" else joint_state(t, frames[name][k])
                        sequence += 1
                        writer.add_message(channels[name], log_time=t, publish_time=t, data=data, sequence=sequence)
                t0 += (n + 1) * period
            meta_features = [{"name": name, "kind": kind, "shape": list(shape)} for name, kind, shape in features]
            writer.add_metadata("maq.dataset", {"fps": f"{fps:g}", "features": json.dumps(meta_features), "episodes": json.dumps(boundaries)})
            writer.finish()
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a dataset is meant to be shared
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return len(boundaries)
