"""``MUJOCO_GL=egl python -m sb3_latent.record --env sb3_latent/walker-walk-latent-v0 --zero-shot -i model.zip --out a.gif``:
render policies of a latent env side by side into one GIF.

Each panel plays one policy from the same reset state (``--seed``): ``--zero-shot`` the BFM's
zero-shot latent z_r, each ``-i`` a saved latent-space model (LoLA, TD3-z) acting
deterministically. A caption gives each panel's name and its return so far. Rendering needs a
MuJoCo GL backend chosen before mujoco is imported: ``MUJOCO_GL=egl`` renders offscreen.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image, ImageDraw

from sb3_latent.cli import ArgumentParser, int_at_least, run_cli
from sb3_latent.latent_env import BFMLatentEnv
from sb3_latent.zoo import LATENT_ACTION_ALGOS, algorithms

#: Pixels of the caption strip above each panel.
CAPTION_HEIGHT = 14


def render_episode(
    env: BFMLatentEnv, act: Callable[[np.ndarray], np.ndarray], steps: int, seed: int, every: int
) -> tuple[list[np.ndarray], list[float]]:
    """Play ``act`` (observation -> latent) for ``steps`` steps from ``reset(seed=seed)``.

    :return: one frame every ``every`` steps, and the return so far at each frame
    """
    obs, _ = env.reset(seed=seed)
    frames, returns, total = [], [], 0.0
    for step in range(steps):
        obs, reward, terminated, truncated, _ = env.step(act(obs))
        total += float(reward)
        if step % every == 0:
            frames.append(env.render())
            returns.append(total)
        if terminated or truncated:
            break
    return frames, returns


def side_by_side(panels: list[tuple[str, list[np.ndarray], list[float]]]) -> list[Image.Image]:
    """One image per frame: the panels left to right, each under a caption ``name: return``."""
    length = min(len(frames) for _, frames, _ in panels)
    height, width = panels[0][1][0].shape[:2]
    images = []
    for i in range(length):
        image = Image.new("RGB", (width * len(panels), height + CAPTION_HEIGHT), "white")
        draw = ImageDraw.Draw(image)
        for j, (name, frames, returns) in enumerate(panels):
            image.paste(Image.fromarray(frames[i]), (j * width, CAPTION_HEIGHT))
            draw.text((j * width + 3, 1), f"{name}: {returns[i]:.0f}", fill="black")
        images.append(image)
    return images


def build_parser() -> ArgumentParser:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True, help="a latent env id, sb3_latent/<domain>-<task>-latent-v0")
    parser.add_argument("--bfm", default=None, help="the BFM (a folder or a shipped name); default the domain's shipped model")
    parser.add_argument("--zero-shot", action="store_true", help="a panel for the zero-shot latent z_r")
    parser.add_argument("-i", "--model", action="append", default=[], help="a saved model's zip (repeatable)")
    parser.add_argument("--algo", default="lola", choices=sorted(LATENT_ACTION_ALGOS), help="the algorithm of the -i models")
    parser.add_argument("--name", action="append", default=[], help="the caption of each -i model (default: its algo)")
    parser.add_argument("-n", "--steps", type=int_at_least(1), default=300, help="env steps to play")
    parser.add_argument("--every", type=int_at_least(1), default=2, help="keep one frame every this many steps")
    parser.add_argument("--size", type=int_at_least(16), nargs=2, default=[200, 150], metavar=("W", "H"))
    parser.add_argument("--camera", type=int, default=0, help="the MuJoCo camera id")
    parser.add_argument("--fps", type=int_at_least(1), default=25, help="frames per second of the GIF")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="the reset seed every panel starts from")
    parser.add_argument("--out", required=True, help="the GIF to write")
    return parser


def main(argv: list[str] | None = None) -> Path:
    args = build_parser().parse_args(argv)
    if "MUJOCO_GL" not in os.environ:
        raise SystemExit("MUJOCO_GL is not set: run with MUJOCO_GL=egl (offscreen rendering) or glfw (a display)")
    if not args.env.endswith("-latent-v0"):
        raise SystemExit(f"--env {args.env}: expected a latent env id, sb3_latent/<domain>-<task>-latent-v0")
    if not args.zero_shot and not args.model:
        raise SystemExit("nothing to render: give --zero-shot and/or -i MODEL")
    if args.name and len(args.name) != len(args.model):
        raise SystemExit(f"--name: {len(args.name)} given for {len(args.model)} -i models")
    out = Path(args.out)
    if out.suffix.lower() != ".gif":
        raise SystemExit(f"--out {out}: expected a .gif file")
    width, height = args.size
    task_id = args.env.replace("-latent-v0", "-v0")
    render_kwargs = {"width": width, "height": height, "camera_id": args.camera}
    task_env = gym.make(task_id, render_mode="rgb_array", render_kwargs=render_kwargs)
    env = BFMLatentEnv(task_env, bfm=args.bfm)
    policies: list[tuple[str, Callable[[np.ndarray], np.ndarray]]] = []
    if args.zero_shot:
        policies.append(("zero-shot", lambda obs: env.z_r))
    for i, path in enumerate(args.model):
        model = algorithms()[args.algo].load(path, env=env)
        policies.append((args.name[i] if args.name else args.algo, lambda obs, m=model: m.predict(obs, deterministic=True)[0]))
    panels = [(name, *render_episode(env, act, args.steps, args.seed, args.every)) for name, act in policies]
    env.close()
    images = side_by_side(panels)
    out.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(out, save_all=True, append_images=images[1:], duration=round(1000 / args.fps), loop=0, optimize=True)
    print(f"{out}: {len(images)} frames, {out.stat().st_size / 2**20:.2f} MiB")
    return out


if __name__ == "__main__":
    run_cli(main)
