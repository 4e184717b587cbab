"""benchmarks/quadruped_righting.py: the torso's upright value read from the stand reward."""

import gymnasium as gym
import numpy as np
import pytest


@pytest.fixture(scope="module")
def righting(load_benchmark):
    return load_benchmark("quadruped_righting")


def test_upright_from_the_stand_reward_is_the_torso_z_axis(righting):
    """Along a random-action episode, the value read from the stand reward equals the torso's
    z-axis z-component in the physics."""
    env = gym.make(righting.STAND)
    env.reset(seed=3)
    env.action_space.seed(3)
    rewards, zz = [], []
    for _ in range(50):
        _, reward, *_ = env.step(env.action_space.sample())
        rewards.append(reward)
        zz.append(env.unwrapped.physics.named.data.xmat["torso", "zz"])
    env.close()
    np.testing.assert_allclose(righting.upright_from_stand_reward(np.array(rewards)), zz, atol=1e-6)


def test_righting_counts_only_episodes_that_start_down_and_get_up(righting):
    episodes = [
        np.array([-1.0, -0.5, 0.95]),  # starts down, righted
        np.array([-1.0, -1.0, -1.0]),  # starts down, stays down
        np.array([0.95, 0.95, 0.95]),  # starts upright: not a righting
        np.array([0.2, 0.95, 0.95]),  # starts on its side (u >= 0): not counted as down
    ]
    stats = righting.righting_stats(episodes)
    assert stats["episodes"] == 4
    assert stats["starts_down"] == 0.5
    assert stats["righted"] == 0.5
    assert stats["upright_share"] == pytest.approx(6 / 12)
    assert stats["kept_upright"] == pytest.approx(5 / 6)  # the two episodes that do not start down


def test_kept_upright_is_undefined_when_every_episode_starts_down(righting):
    assert np.isnan(righting.righting_stats([np.array([-1.0, 0.95])])["kept_upright"])


def test_cli_on_a_dataset_and_random_actions(righting, tmp_path):
    from sb3_latent.data.collect import main as collect

    collect(
        [
            "--domain",
            "quadruped",
            "--explorer",
            "random",
            "--episodes",
            "2",
            "--episode-length",
            "20",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    out = tmp_path / "righting.md"
    righting.main(["--data", str(tmp_path / "quadruped" / "random" / "buffer"), "--out", str(out)])
    rows = [line for line in out.read_text().splitlines() if line.startswith("| dataset")]
    assert len(rows) == 1 and "| 2 |" in rows[0]
    assert len(rows[0].split("|")) == 8  # source, episodes and four shares
