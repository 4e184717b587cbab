"""
Env throughput per domain: single env, restore-then-step, and the batched env.

Usage: ``python benchmarks/env_speed.py [--steps 1000] [--domains walker cheetah]``
"""

import argparse
import time

import gymnasium as gym
import numpy as np

import sb3_latent  # noqa: F401  (registers the ids)
from sb3_latent.cli import ArgumentParser, run_cli
from sb3_latent.envs import TASKS, env_id

# One representative task per domain: every task of a domain shares its physics.
_TASK = {"pointmass_maze": "reach_top_left", "walker": "walk", "cheetah": "run", "quadruped": "walk"}
_BATCH_SIZES = (1, 10, 50)


def single_env_rate(id: str, steps: int, rng: np.random.Generator) -> float:
    """Env steps/s of one env under uniform random actions."""
    env = gym.make(id).unwrapped
    env.reset(seed=0)
    actions = rng.uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
    start = time.perf_counter()
    for action in actions:
        _, _, _, truncated, _ = env.step(action)
        if truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def restore_step_rate(id: str, steps: int, rng: np.random.Generator) -> float:
    """(restore a stored state + one step)/s, cycling over states of a random trajectory."""
    env = gym.make(id).unwrapped
    env.reset(seed=0)
    states = []
    for _ in range(100):
        env.step(env.action_space.sample())
        states.append(env.get_state())
    actions = rng.uniform(-1, 1, (steps, *env.action_space.shape)).astype(np.float32)
    start = time.perf_counter()
    for i, action in enumerate(actions):
        env.reset(options={"state": states[i % len(states)]})
        env.step(action)
    return steps / (time.perf_counter() - start)


def batched_rate(id: str, num_envs: int, steps: int, rng: np.random.Generator) -> float:
    """Env steps/s (summed over copies) of the batched env with ``num_envs`` copies."""
    envs = gym.make_vec(id, num_envs=num_envs)
    envs.reset(seed=0)
    batch_steps = max(1, steps // num_envs)
    actions = rng.uniform(-1, 1, (batch_steps, *envs.action_space.shape)).astype(np.float32)
    start = time.perf_counter()
    for action in actions:
        envs.step(action)
    rate = batch_steps * num_envs / (time.perf_counter() - start)
    envs.close()
    return rate


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="env steps per measurement")
    parser.add_argument("--domains", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    header = ["domain", "single", "restore+step"] + [f"batched n={n}" for n in _BATCH_SIZES]
    print(f"env steps/s, {args.steps} steps per cell")
    print("".join(f"{name:>16}" for name in header))
    for domain in args.domains:
        id = env_id(domain, _TASK[domain])
        row = [single_env_rate(id, args.steps, rng), restore_step_rate(id, args.steps, rng)]
        row += [batched_rate(id, n, args.steps, rng) for n in _BATCH_SIZES]
        print(f"{domain:>16}" + "".join(f"{rate:>16,.0f}" for rate in row), flush=True)


if __name__ == "__main__":
    run_cli(main)
