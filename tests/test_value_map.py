"""benchmarks/value_map.py: the value map of the shipped model over the maze."""

import numpy as np
import pytest

from sb3_latent.bfm import load_pretrained
from sb3_latent.envs.pointmass import in_free_space, room_of


@pytest.fixture(scope="module")
def value_map(load_benchmark):
    return load_benchmark("value_map")


def test_value_is_highest_in_the_target_room_and_undefined_in_walls(value_map):
    """On the shipped model, each reach task's own value is highest in its target's room (the
    map would show nothing if it were not); grid points inside walls are NaN, the others finite."""
    bfm = load_pretrained("pointmass_maze_fb")
    for room, task in enumerate(value_map.REACH_TASKS):
        xy, value = value_map.value_grid(bfm, task, 21)
        assert np.array_equal(np.isnan(value), ~in_free_space(xy))
        room_means = [np.nanmean(np.where(room_of(xy) == r, value, np.nan)) for r in range(4)]
        assert int(np.argmax(room_means)) == room, (task, room_means)
        # psi^T w_r is on the reward's scale: a discounted return of rewards in [0, 1] (F^T z_r would be ~100x larger).
        assert 0 < room_means[room] <= 1 / (1 - bfm.config.discount), (task, room_means)


def test_cli_writes_the_png_and_the_room_table(value_map, tmp_path):
    text = value_map.main(["--grid", "9", "--out", str(tmp_path / "map.png")])
    assert (tmp_path / "map.png").stat().st_size > 0
    assert text in (tmp_path / "map.md").read_text()
    assert "| reach_bottom_right |" in text and "value_map.py --grid 9" in text
