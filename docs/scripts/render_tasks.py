"""Render a picture of each simulated task offscreen into ``docs/images/<task>.png``.

    MUJOCO_GL=egl python docs/scripts/render_tasks.py [--size 256]

Each picture is the ``agentview`` camera at the first state of the episode of seed 0.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from PIL import Image

from manipagents.envs import TASKS

IMAGES = Path(__file__).resolve().parents[1] / "images"


def render(task: str, size: int) -> Image.Image:
    """The ``agentview`` image of ``task`` after ``reset(seed=0)``."""
    env = TASKS[task](obs_mode="image", image_size=size)
    try:
        obs, _ = env.reset(seed=0)
        return Image.fromarray(obs["agentview_image"])
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=256, help="image height and width in pixels")
    args = parser.parse_args()
    IMAGES.mkdir(parents=True, exist_ok=True)
    for task in TASKS:
        path = IMAGES / f"{task.lower()}.png"
        render(task, args.size).save(path, optimize=True)
        print(f"{path} ({path.stat().st_size // 1024} kB)")


if __name__ == "__main__":
    main()
