"""A LeRobot v3.0 dataset with a 480×640 video camera, recorded by lerobot itself (AV1 through its own encoder
settings), for data/examples/sampler_bench.rs: moving gradient images, a 4-dimensional state and action.

    .venv-ref/bin/python scripts/gen_video_bench_dataset.py /tmp/video_dataset 20 250   # 20 episodes of 250 frames

(.venv-ref is the venv of scripts/gen_lerobot_dataset_fixture.py; about 4 minutes for these sizes on 2 cores.)
"""

import shutil
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

HEIGHT, WIDTH = 480, 640


def main() -> None:
    root, episodes, frames = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    if root.exists():
        sys.exit(f"{root} exists")
    features = {
        "observation.images.top": {"dtype": "video", "shape": (HEIGHT, WIDTH, 3), "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/video_bench", root=root, fps=50, robot_type="sim", use_videos=True, features=features)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    for e in range(episodes):
        for k in range(frames):
            image = np.stack([(xx + 3 * k + 40 * e) % 256, (yy + 2 * k) % 256, (xx + yy + k) % 256], -1).astype(np.uint8)
            state = np.full(4, k, np.float32)
            ds.add_frame({"observation.images.top": image, "observation.state": state, "action": -state, "task": "move"})
        ds.save_episode()
    ds.finalize()
    print(f"wrote {root}: {episodes} episodes of {frames} frames")


if __name__ == "__main__":
    main()
