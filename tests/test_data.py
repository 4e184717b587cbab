"""Tests of sb3_latent.data: ExoRL read/write, explorers, the collector and the coverage report."""

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_latent.data.exorl import (
    DatasetError,
    DatasetNotFoundError,
    Episode,
    buffer_dir,
    load_transitions,
    read_episode,
    write_episode,
)
from sb3_latent.data.explorers import (
    EXPLORERS,
    EpisodeRecorder,
    HoldConfig,
    HoldExplorer,
    RNDExplorerConfig,
    make_explorer,
)


def make_episode(length: int = 5, obs_dim: int = 3, action_dim: int = 2, state_dim: int = 4, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    action = rng.uniform(-1, 1, (length + 1, action_dim)).astype(np.float32)
    action[0] = 0
    return Episode(
        observation=rng.normal(size=(length + 1, obs_dim)).astype(np.float32),
        action=action,
        reward=rng.random(length + 1).astype(np.float32),
        discount=np.ones(length + 1, dtype=np.float32),
        physics=rng.normal(size=(length + 1, state_dim)),
    )


def save_raw(path: Path, **arrays: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as file:
        np.savez(file, **arrays)
    return path


def raw_arrays(episode: Episode) -> dict[str, np.ndarray]:
    return {key: getattr(episode, key) for key in ("observation", "action", "reward", "discount", "physics")}


# ExoRL format


def test_round_trip(tmp_path: Path) -> None:
    episodes = [make_episode(length=5, seed=0), make_episode(length=7, seed=1)]
    directory = buffer_dir(tmp_path, "pointmass_maze", "hold")
    assert directory == tmp_path / "point_mass_maze" / "hold" / "buffer"
    paths = [write_episode(directory, episode, idx=idx, timestamp="20250101T000000") for idx, episode in enumerate(episodes)]
    assert [path.name for path in paths] == ["20250101T000000_0_5.npz", "20250101T000000_1_7.npz"]

    for path, episode in zip(paths, episodes, strict=False):
        read = read_episode(path)
        for key, value in raw_arrays(episode).items():
            np.testing.assert_array_equal(getattr(read, key), value)
        assert read.physics.dtype == np.float64

    transitions = load_transitions(tmp_path, domain="pointmass_maze", explorer="hold")
    same = load_transitions(directory)
    np.testing.assert_array_equal(transitions.next_physics, same.next_physics)
    assert len(transitions) == 12
    first, second = episodes
    # Transition i of an episode is (observation[i-1], action[i], observation[i], discount[i]).
    np.testing.assert_array_equal(transitions.observation[:5], first.observation[:-1])
    np.testing.assert_array_equal(transitions.action[:5], first.action[1:])
    np.testing.assert_array_equal(transitions.next_observation[:5], first.observation[1:])
    np.testing.assert_array_equal(transitions.discount[5:], second.discount[1:])
    np.testing.assert_array_equal(transitions.physics[5:], second.physics[:-1])
    np.testing.assert_array_equal(transitions.next_physics[5:], second.physics[1:])

    only_first = load_transitions(directory, max_episodes=1)
    assert len(only_first) == 5


def test_write_never_overwrites(tmp_path: Path) -> None:
    episode = make_episode()
    write_episode(tmp_path, episode, idx=0, timestamp="t")
    with pytest.raises(FileExistsError):
        write_episode(tmp_path, episode, idx=0, timestamp="t")
    assert sorted(path.name for path in tmp_path.iterdir()) == ["t_0_5.npz"]


def test_reads_exorl_column_shapes(tmp_path: Path) -> None:
    # ExoRL stores reward and discount as (T + 1, 1) columns.
    episode = make_episode()
    arrays = raw_arrays(episode)
    arrays["reward"] = arrays["reward"][:, None]
    arrays["discount"] = arrays["discount"][:, None]
    read = read_episode(save_raw(tmp_path / "20250101T000000_0_5.npz", **arrays))
    np.testing.assert_array_equal(read.reward, episode.reward)


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(DatasetNotFoundError, match="no such dataset directory"):
        load_transitions(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError):
        load_transitions(tmp_path, domain="walker", explorer="rnd")


def test_empty_directory(tmp_path: Path) -> None:
    with pytest.raises(DatasetNotFoundError, match="no '\\*.npz' episode"):
        load_transitions(tmp_path)


def test_missing_key(tmp_path: Path) -> None:
    arrays = raw_arrays(make_episode())
    del arrays["physics"]
    path = save_raw(tmp_path / "t_0_5.npz", **arrays)
    with pytest.raises(DatasetError, match=r"t_0_5\.npz: missing key\(s\) \['physics'\]"):
        load_transitions(tmp_path)
    assert str(path) in str(pytest.raises(DatasetError, read_episode, path).value)


def test_rows_do_not_line_up(tmp_path: Path) -> None:
    arrays = raw_arrays(make_episode())
    arrays["physics"] = arrays["physics"][:-1]
    save_raw(tmp_path / "t_0_5.npz", **arrays)
    with pytest.raises(DatasetError, match=r"t_0_5\.npz: the arrays do not line up.*'physics': 5"):
        load_transitions(tmp_path)


def test_name_length_disagrees(tmp_path: Path) -> None:
    save_raw(tmp_path / "t_0_6.npz", **raw_arrays(make_episode(length=5)))
    with pytest.raises(DatasetError, match=r"t_0_6\.npz: the name says 6 steps but the arrays have 6 rows"):
        load_transitions(tmp_path)


def test_bad_name(tmp_path: Path) -> None:
    save_raw(tmp_path / "episode.npz", **raw_arrays(make_episode()))
    with pytest.raises(DatasetError, match=r"episode\.npz: the name does not follow"):
        load_transitions(tmp_path)


def test_duplicate_index(tmp_path: Path) -> None:
    write_episode(tmp_path, make_episode(), idx=3, timestamp="a")
    write_episode(tmp_path, make_episode(), idx=3, timestamp="b")
    with pytest.raises(DatasetError, match="episode index 3 is also used by a_3_5.npz"):
        load_transitions(tmp_path)


def test_corrupt_file(tmp_path: Path) -> None:
    path = write_episode(tmp_path, make_episode(), idx=0, timestamp="t")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DatasetError, match=r"t_0_5\.npz: not a readable npz archive \(no zip structure: truncated"):
        load_transitions(tmp_path)
    (tmp_path / "t_1_5.npz").write_bytes(b"not a zip file")  # np.load alone would call it pickled data
    with pytest.raises(DatasetError, match=r"t_1_5\.npz: not a readable npz archive"):
        read_episode(tmp_path / "t_1_5.npz")


def test_pickled_array_refused(tmp_path: Path) -> None:
    arrays: dict[str, np.ndarray] = raw_arrays(make_episode())
    arrays["observation"] = np.array([{"a": 1}] * 6, dtype=object)
    save_raw(tmp_path / "t_0_5.npz", **arrays)
    with pytest.raises(DatasetError, match="cannot be read"):
        load_transitions(tmp_path)


def test_nonzero_first_action_and_nonfinite(tmp_path: Path) -> None:
    arrays = raw_arrays(make_episode())
    arrays["action"] = arrays["action"].copy()
    arrays["action"][0] = 1
    with pytest.raises(DatasetError, match="row 0 of 'action'"):
        read_episode(save_raw(tmp_path / "t_0_5.npz", **arrays))
    arrays = raw_arrays(make_episode())
    arrays["physics"] = arrays["physics"].copy()
    arrays["physics"][3, 1] = np.nan
    with pytest.raises(DatasetError, match=r"'physics' holds non-finite values \(first at row 3\)"):
        read_episode(save_raw(tmp_path / "t_1_5.npz", **arrays))


@pytest.mark.parametrize(("key", "value"), [("discount", 2.0), ("discount", -1.0), ("action", 5.0), ("action", -1.5)])
def test_values_outside_their_range_are_refused(tmp_path: Path, key: str, value: float) -> None:
    arrays = raw_arrays(make_episode())
    arrays[key] = arrays[key].copy()
    arrays[key][4] = value
    path = save_raw(tmp_path / "t_0_5.npz", **arrays)
    saved = path.read_bytes()
    with pytest.raises(DatasetError, match=rf"t_0_5\.npz: '{key}' row 4 .*outside"):
        read_episode(path)
    with pytest.raises(DatasetError, match=key):
        load_transitions(tmp_path)
    assert path.read_bytes() == saved


def test_widths_differ_between_episodes(tmp_path: Path) -> None:
    write_episode(tmp_path, make_episode(obs_dim=3), idx=0, timestamp="t")
    write_episode(tmp_path, make_episode(obs_dim=4), idx=1, timestamp="t")
    with pytest.raises(DatasetError, match=r"t_1_5\.npz: \(observation, action, physics\) widths"):
        load_transitions(tmp_path)


# Explorers


class PointEnv(gym.Env):
    """A 2D point on a bounded plane, with a physics state, for fast explorer tests."""

    def __init__(self, episode_length: int = 50) -> None:
        self.observation_space = spaces.Box(-1, 1, (2,), np.float32)
        self.action_space = spaces.Box(np.array([-1.0, -2.0], np.float32), np.array([1.0, 0.5], np.float32))
        self.episode_length = episode_length

    def get_state(self) -> np.ndarray:
        return np.concatenate([self.position, [self.t]])

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-0.5, 0.5, 2)
        self.t = 0
        return self.position.astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        assert self.action_space.contains(np.asarray(action, np.float32)), action
        self.position = np.clip(self.position + 0.05 * np.asarray(action), -1, 1)
        self.t += 1
        return self.position.astype(np.float32), 0.0, False, self.t >= self.episode_length, {}


@pytest.mark.parametrize("name", sorted(EXPLORERS))
def test_explorers_record_valid_episodes(name: str) -> None:
    episodes: list[Episode] = []
    env = EpisodeRecorder(PointEnv(episode_length=50), on_episode=episodes.append)
    kwargs = {"config": RNDExplorerConfig(learning_starts=50, batch_size=32)} if name == "rnd" else {}
    explorer = make_explorer(name, env, seed=0, **kwargs)
    explorer.explore(150)
    assert len(episodes) == 3
    for episode in episodes:
        assert episode.length == 50
        np.testing.assert_array_equal(episode.action[0], 0)
        assert np.all(episode.action >= env.action_space.low) and np.all(episode.action <= env.action_space.high)
        # physics[i] is the state at observation[i]
        np.testing.assert_allclose(episode.physics[:, :2], episode.observation, atol=1e-6)
        np.testing.assert_array_equal(episode.physics[:, 2], np.arange(51))
    assert not np.array_equal(episodes[0].action[1:], episodes[1].action[1:])


def test_hold_explorer_holds() -> None:
    episodes: list[Episode] = []
    env = EpisodeRecorder(PointEnv(episode_length=200), on_episode=episodes.append)
    HoldExplorer(env, seed=1, config=HoldConfig(min_steps=20, max_steps=40, bang_bang=True)).explore(200)
    actions = episodes[0].action[1:]
    changes = np.flatnonzero(np.any(actions[1:] != actions[:-1], axis=1)) + 1
    runs = np.diff(np.concatenate([[0], changes, [len(actions)]]))
    assert np.all(runs[:-1] >= 20)  # consecutive holds may draw the same corner: runs can be longer than 40
    assert set(np.unique(actions[:, 1])) <= {-2.0, 0.5}  # bang-bang: the box's bounds


def test_make_explorer_unknown() -> None:
    with pytest.raises(ValueError, match="Unknown explorer 'curious'"):
        make_explorer("curious", PointEnv())


# Collector


def test_collect_cli_resumes(tmp_path: Path) -> None:
    from sb3_latent.data.collect import main

    args = [
        "--domain",
        "pointmass_maze",
        "--explorer",
        "hold",
        "--out",
        str(tmp_path),
        "--episode-length",
        "20",
        "--no-progress",
    ]
    first = main([*args, "--episodes", "2"])
    directory = tmp_path / "point_mass_maze" / "hold" / "buffer"
    assert sorted(path.name.split("_", 1)[1] for path in directory.iterdir()) == ["0_20.npz", "1_20.npz"]
    assert first.existing == 0 and len(first.files) == 2
    contents = {path: path.read_bytes() for path in directory.iterdir()}

    transitions = load_transitions(directory)
    assert len(transitions) == 40 and transitions.observation.shape[1] == 4 and transitions.action.shape[1] == 2
    np.testing.assert_array_equal(transitions.observation[1:20], transitions.next_observation[:19])
    np.testing.assert_allclose(transitions.next_physics[:, :4], transitions.next_observation, atol=1e-6)
    assert np.all(np.abs(transitions.action) <= 1)

    resumed = main([*args, "--episodes", "3"])
    assert resumed.existing == 2 and [path.name.split("_", 1)[1] for path in resumed.files] == ["2_20.npz"]
    assert all(path.read_bytes() == data for path, data in contents.items())
    # A resumed run does not replay the first run's randomness.
    assert not np.array_equal(read_episode(resumed.files[0]).action, read_episode(first.files[0]).action)
    assert main([*args, "--episodes", "3"]).files == []
    assert len(load_transitions(directory)) == 60


def test_collect_module_entry_point(tmp_path: Path) -> None:
    import subprocess
    import sys

    command = [sys.executable, "-m", "sb3_latent.data.collect", "--domain", "pointmass_maze", "--explorer", "random"]
    command += ["--episodes", "1", "--episode-length", "10", "--out", str(tmp_path), "--start", "uniform"]
    subprocess.run(command, check=True, capture_output=True)
    assert len(load_transitions(tmp_path / "point_mass_maze" / "random_uniform" / "buffer")) == 10


@pytest.mark.parametrize(
    "domain, explorer, obs_dim, action_dim",
    [("walker", "rnd", 24, 6), ("cheetah", "random", 17, 6), ("quadruped", "hold", 78, 12)],
)
def test_collect_all_domains(tmp_path: Path, domain: str, explorer: str, obs_dim: int, action_dim: int) -> None:
    from sb3_latent.data.collect import CollectConfig, collect

    config = CollectConfig(domain=domain, explorer=explorer, episodes=2, out=tmp_path, episode_length=10)
    collect(config, progress=False)
    transitions = load_transitions(tmp_path, domain=domain, explorer=explorer)
    assert transitions.observation.shape == (20, obs_dim) and transitions.action.shape == (20, action_dim)
    assert transitions.physics.dtype == np.float64


def test_collect_batched_rnd_writes_whole_rounds_and_resumes(tmp_path: Path) -> None:
    from sb3_latent.data.collect import CollectConfig, collect

    def config(episodes: int) -> CollectConfig:
        return CollectConfig(
            domain="walker", explorer="rnd", episodes=episodes, out=tmp_path, episode_length=15, n_envs=3, train_freq=1
        )

    first = collect(config(5), progress=False)
    assert len(first.files) == 5 and first.existing == 0
    saved = {path: path.read_bytes() for path in first.files}
    episodes = [read_episode(path) for path in first.files]
    # The copies run side by side from different seeds: no two episodes are the same.
    assert len({episode.action.tobytes() for episode in episodes}) == 5
    for episode in episodes:
        assert episode.observation.shape == (16, 24) and np.all(np.abs(episode.action) <= 1)
    resumed = collect(config(7), progress=False)
    assert resumed.existing == 5 and len(resumed.files) == 2
    assert all(path.read_bytes() == data for path, data in saved.items())
    assert len(load_transitions(config(7).buffer_dir)) == 7 * 15


@pytest.mark.parametrize("key, value", [("n_envs", 4), ("train_freq", 1), ("gradient_steps", 2)])
def test_collect_batching_settings_are_rnd_only(tmp_path: Path, key: str, value: int) -> None:
    from sb3_latent.data.collect import CollectConfig

    with pytest.raises(ValueError, match=key):
        CollectConfig(domain="walker", explorer="hold", episodes=1, out=tmp_path, **{key: value})
    with pytest.raises(ValueError, match=key):
        CollectConfig(domain="walker", explorer="rnd", episodes=1, out=tmp_path, **{key: 0})


def test_collect_rejects_start_outside_pointmass(tmp_path: Path) -> None:
    from sb3_latent.data.collect import CollectConfig

    with pytest.raises(ValueError, match="only for pointmass_maze"):
        CollectConfig(domain="walker", explorer="hold", episodes=1, out=tmp_path, start="uniform")


# Coverage


def test_coverage_known_answer(tmp_path: Path) -> None:
    from sb3_latent.data.coverage import coverage_report, grid_coverage, plot_positions, room_shares

    xy = np.array([[-0.285, 0.285], [-0.284, 0.286], [0.15, 0.15], [-0.15, -0.15], [0.29, -0.29], [0.5, 0.5]])
    report = coverage_report(xy)
    # Five distinct cells (the first two share one; the last is outside, counted in the corner cell).
    assert report.steps == 6 and report.coverage == pytest.approx(5 / 400)
    np.testing.assert_allclose(report.room_shares, [2 / 6, 2 / 6, 1 / 6, 1 / 6])

    centres = (np.arange(20) + 0.5) * 0.03 - 0.3
    grid = np.stack(np.meshgrid(centres, centres), axis=-1).reshape(-1, 2)
    assert grid_coverage(grid) == 1.0
    assert grid_coverage(grid[grid[:, 0] < 0]) == 0.5
    np.testing.assert_allclose(room_shares(grid), [0.25] * 4)
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        grid_coverage(np.zeros((3, 4)))

    path = plot_positions(grid, tmp_path / "grid.png", title="grid")
    assert path.read_bytes().startswith(b"\x89PNG")
