#!/usr/bin/env python3
"""The LeRobot v3.0 dataset fixture of the `maq-data` tests, written by the real lerobot, and the check that a
dataset `maq` writes loads in the real lerobot.

Generate (writes fixtures/lerobot_v3/dataset/ with LeRobotDataset.create / add_frame / save_episode /
finalize, and fixtures/lerobot_v3/expected.json with every value that went in):

    python3 -m venv .venv-ref && .venv-ref/bin/pip install lerobot==0.4.4
    .venv-ref/bin/python scripts/gen_lerobot_dataset_fixture.py

Check a dataset that `maq` wrote from the fixture (exits non-zero unless LeRobotDataset(repo_id, root=DIR)
returns exactly the fixture's frames, tasks and episode boundaries):

    cargo run -- data convert fixtures/lerobot_v3/dataset /tmp/ds.mcap
    cargo run -- data convert /tmp/ds.mcap /tmp/ds-lerobot
    .venv-ref/bin/python scripts/gen_lerobot_dataset_fixture.py check /tmp/ds-lerobot

The dataset: 3 episodes of 5, 8 and 6 frames at 10 fps, a 3-d `observation.state`, a 2-d `action` and one
8x10 RGB camera `observation.images.cam` stored as dtype image (use_videos=False), two distinct tasks.

Also fixtures/lerobot_v3/video/: the same layout with the camera (32x32, moving gradients) stored as dtype
video, as LeRobot records it by default (AV1 via libsvtav1, all episodes in one mp4), 2 episodes of 4 and 6
frames, and video_frames.u8: every frame as LeRobot itself decodes it (uint8, channels-first, frame after frame;
AV1 is lossy, so maq's ffmpeg decoding is compared with LeRobot's, within a small tolerance for the
YUV-to-RGB conversion).
"""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

from lerobot.datasets.lerobot_dataset import LeRobotDataset

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures" / "lerobot_v3"
REPO_ID = "maq/fixture"
FPS = 10
H, W = 8, 10
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
    "action": {"dtype": "float32", "shape": (2,), "names": ["vx", "vy"]},
    "observation.images.cam": {"dtype": "image", "shape": (H, W, 3), "names": ["height", "width", "channels"]},
}
EPISODES = [(5, "pick the cube"), (8, "push the cube left"), (6, "pick the cube")]


def generate():
    dataset_dir = OUT / "dataset"
    if dataset_dir.exists():
        shutil.rmtree(dataset_dir)
    OUT.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(4)
    ds = LeRobotDataset.create(REPO_ID, FPS, FEATURES, root=dataset_dir, use_videos=False)
    expected = {"fps": FPS, "episodes": []}
    for frames, task in EPISODES:
        ep = {"task": task, "frames": frames, "observation.state": [], "action": [], "observation.images.cam": []}
        for _ in range(frames):
            state = rng.normal(size=3).astype(np.float32)
            action = rng.uniform(-1, 1, size=2).astype(np.float32)
            image = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
            ds.add_frame({"observation.state": state, "action": action, "observation.images.cam": image, "task": task})
            ep["observation.state"].append(state.tolist())
            ep["action"].append(action.tolist())
            # Channels-first, as maq holds images.
            ep["observation.images.cam"].append(image.transpose(2, 0, 1).tolist())
        ds.save_episode()
        expected["episodes"].append(ep)
    ds.finalize()
    # Images are written to a scratch folder before going into the parquet files; only the dataset proper
    # is the fixture.
    shutil.rmtree(dataset_dir / "images", ignore_errors=True)
    (OUT / "expected.json").write_text(json.dumps(expected))
    print(f"wrote {dataset_dir} and {OUT / 'expected.json'}")


def generate_video():
    dataset_dir = OUT / "video"
    if dataset_dir.exists():
        shutil.rmtree(dataset_dir)
    size = 32
    features = {**FEATURES, "observation.images.cam": {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]}}
    ds = LeRobotDataset.create(REPO_ID, FPS, features, root=dataset_dir, use_videos=True)
    rng = np.random.default_rng(5)
    y, x = np.mgrid[0:size, 0:size]
    t = 0
    for frames, task in [(4, "pick the cube"), (6, "push the cube left")]:
        for _ in range(frames):
            # Smooth content that changes a lot from frame to frame: lossy coding keeps it close, and a frame
            # read from the wrong time is far off.
            image = np.stack([(x * 8 + t * 40) % 256, (y * 8 + t * 25) % 256, ((x + y) * 4 + t * 60) % 256], axis=-1).astype(np.uint8)
            ds.add_frame({
                "observation.state": rng.normal(size=3).astype(np.float32),
                "action": rng.uniform(-1, 1, size=2).astype(np.float32),
                "observation.images.cam": image,
                "task": task,
            })
            t += 1
        ds.save_episode()
    ds.finalize()
    shutil.rmtree(dataset_dir / "images", ignore_errors=True)
    loaded = LeRobotDataset(REPO_ID, root=dataset_dir)
    frames = [(loaded[i]["observation.images.cam"] * 255).round().to(torch.uint8).numpy() for i in range(len(loaded))]
    (OUT / "video_frames.u8").write_bytes(np.stack(frames).tobytes())
    print(f"wrote {dataset_dir} and {OUT / 'video_frames.u8'} ({len(frames)} frames, decoded by {loaded.video_backend})")


def check(dataset_dir):
    expected = json.loads((OUT / "expected.json").read_text())
    ds = LeRobotDataset(REPO_ID, root=dataset_dir)
    failures = []
    if ds.meta.total_episodes != len(expected["episodes"]):
        failures.append(f"{ds.meta.total_episodes} episodes, expected {len(expected['episodes'])}")
    if ds.fps != expected["fps"]:
        failures.append(f"fps {ds.fps}, expected {expected['fps']}")
    index = 0
    for e, ep in enumerate(expected["episodes"]):
        row = ds.meta.episodes[e]
        if (row["dataset_from_index"], row["dataset_to_index"]) != (index, index + ep["frames"]):
            failures.append(f"episode {e}: rows {row['dataset_from_index']}..{row['dataset_to_index']}, expected {index}..{index + ep['frames']}")
        for k in range(ep["frames"]):
            item = ds[index + k]
            where = f"episode {e} frame {k}"
            if item["task"] != ep["task"]:
                failures.append(f"{where}: task {item['task']!r}, expected {ep['task']!r}")
            if int(item["episode_index"]) != e or int(item["frame_index"]) != k:
                failures.append(f"{where}: episode_index/frame_index {int(item['episode_index'])}/{int(item['frame_index'])}")
            for key in ("observation.state", "action"):
                if not torch.equal(item[key], torch.tensor(ep[key][k], dtype=torch.float32)):
                    failures.append(f"{where}: {key} {item[key].tolist()}, expected {ep[key][k]}")
            # LeRobot returns images as float CHW in [0, 1].
            image = (item["observation.images.cam"] * 255).round().to(torch.uint8)
            if not torch.equal(image, torch.tensor(ep["observation.images.cam"][k], dtype=torch.uint8)):
                failures.append(f"{where}: observation.images.cam differs")
        index += ep["frames"]
    # Training reads action chunks across frames with delta_timestamps: they must stop at episode ends
    # (padded with the last action and flagged in action_is_pad), which tests the episode boundaries and timestamps.
    horizon = 3
    chunked = LeRobotDataset(REPO_ID, root=dataset_dir, delta_timestamps={"action": [k / FPS for k in range(horizon)]})
    index = 0
    for e, ep in enumerate(expected["episodes"]):
        for k in range(ep["frames"]):
            item = chunked[index + k]
            want = [ep["action"][min(k + j, ep["frames"] - 1)] for j in range(horizon)]
            pad = [k + j >= ep["frames"] for j in range(horizon)]
            if not torch.equal(item["action"], torch.tensor(want)) or item["action_is_pad"].tolist() != pad:
                failures.append(f"episode {e} frame {k}: action chunk {item['action'].tolist()} pad {item['action_is_pad'].tolist()}")
        index += ep["frames"]
    for key in ("observation.state", "action"):
        if key not in ds.meta.stats or "mean" not in ds.meta.stats[key]:
            failures.append(f"meta/stats.json lacks {key} mean")
    for f in failures[:20]:
        print("MISMATCH", f)
    print(f"LeRobot loaded {dataset_dir}: {index} frames and action chunks checked, {len(failures)} mismatches")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "check":
        check(Path(sys.argv[2]))
    elif len(sys.argv) == 1:
        generate()
        generate_video()
    else:
        sys.exit(__doc__)
