"""The adaptation protocol benchmark: a tiny grid on local Ray, resumed without redoing runs."""

import csv
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "adaptation.py"


@pytest.fixture(scope="module")
def bfm_path(tmp_path_factory, make_tiny_fb):
    path = tmp_path_factory.mktemp("bfm") / "checkpoint"
    make_tiny_fb(start="uniform").save(path)  # every task has reward somewhere in its buffer
    return path


def run(out: Path, bfm: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [
        sys.executable,
        str(SCRIPT),
        "--bfm",
        str(bfm),
        "--algos",
        "lola,rela",
        "--tasks",
        "reach_top_left,loop",
        "--seeds",
        "1",
        "--episodes",
        "1",
        "--eval-every",
        "1",
        "--eval-episodes",
        "2",
        "--out",
        str(out),
        *extra,
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_tiny_grid_on_local_ray_then_resume(bfm_path, tmp_path, load_benchmark):
    out = tmp_path / "grid"
    result = run(out, bfm_path, "--ray")
    assert result.returncode == 0, result.stderr[-3000:]
    with (out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    # 2 tasks x 1 seed x 2 algorithms, each evaluated at 0 and 1 episodes.
    assert len(rows) == 8
    assert {(r["algo"], r["task"].split("-")[1]) for r in rows} == {
        (a, t) for a in ("lola", "rela") for t in ("reach_top_left", "loop")
    }
    lola = [r for r in rows if r["algo"] == "lola" and r["episodes"] == "1"]
    assert len(lola) == 2 and all(int(r["env_steps"]) >= 1000 for r in lola)  # rollouts count as interaction
    for name in ("adaptation.md", "improvement.png", "cos_sim_zr.png", "trajectories_lola.png", "latents.npz"):
        assert (out / name).is_file()
    assert "| lola | 0 |" in (out / "adaptation.md").read_text()

    report = out / "adaptation.md"
    generated = report.read_text()
    assert generated.endswith(
        load_benchmark("adaptation_report").HAND_WRITTEN_MARKER + "\n"
    )  # a report is born with the marker
    report.write_text(generated + "\n## Reading\nnotes written by hand\n")
    result = run(out, bfm_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "4 of 4 runs already in" in result.stdout
    with (out / "runs.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 8
    # The rewritten report keeps what was written by hand after the marker, once.
    assert report.read_text().count("notes written by hand") == 1 and "| lola | 0 |" in report.read_text()
    assert not list(out.glob("adaptation.earlier*"))

    # A report edited by hand without the marker is kept beside the new one, not overwritten.
    report.write_text("edited by hand\n")
    load_benchmark("adaptation_report").write_report(out / "runs.csv", "python benchmarks/adaptation.py ...")
    assert (out / "adaptation.earlier.md").read_text() == "edited by hand\n"
    assert "| lola | 0 |" in report.read_text()


def test_a_finished_run_is_saved_under_the_folders_lock(tmp_path, load_benchmark):
    """Two commands may write one ``--out``: a run finishing while another command holds the lock
    waits for it, then appends its rows and adds its latent to those already stored."""
    import fcntl
    import threading

    import numpy as np

    adaptation = load_benchmark("adaptation")
    csv_path = tmp_path / "runs.csv"
    spec = adaptation.RunSpec("tiny_fb", "sb3_latent/pointmass_maze-loop-v0", "lola", 0, 1, 1, 1)
    row = {field: 0 for field in adaptation.FIELDS} | {"algo": "lola", "task": spec.task, "bfm": "tiny_fb"}
    np.savez(tmp_path / "latents.npz", earlier=np.zeros(2))
    with (tmp_path / "runs.lock").open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        saver = threading.Thread(target=adaptation.save_result, args=(csv_path, spec, ([row], np.ones(2))))
        saver.start()
        saver.join(timeout=0.5)
        assert saver.is_alive() and not csv_path.exists()  # waiting for the lock
        fcntl.flock(lock, fcntl.LOCK_UN)
    saver.join(timeout=30)
    assert not saver.is_alive()
    with csv_path.open() as f:
        assert [r["algo"] for r in csv.DictReader(f)] == ["lola"]
    latents = np.load(tmp_path / "latents.npz")
    assert sorted(latents) == sorted(["earlier", adaptation.latent_key(spec)])
    np.testing.assert_array_equal(latents[adaptation.latent_key(spec)], np.ones(2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latents.npz", "runs.csv", "runs.lock"]  # no temporary left


def test_a_failed_run_is_reported_and_the_others_saved(bfm_path, tmp_path, monkeypatch, capsys, load_benchmark):
    adaptation = load_benchmark("adaptation")

    def run_one(spec, gym_packages):
        if "loop" in spec.task:
            raise FloatingPointError("the return is NaN")
        row = {field: 0 for field in adaptation.FIELDS} | {"task": spec.task, "algo": spec.name, "bfm": spec.bfm}
        return [row | {"episodes": e, "return_mean": 10.0 + e, "zero_shot": 10.0} for e in (0, 1)], None

    monkeypatch.setattr(adaptation, "run_one", run_one)
    flags = ["--bfm", str(bfm_path), "--algos", "td3_init", "--tasks", "loop,square", "--seeds", "1", "--episodes", "1"]
    with pytest.raises(SystemExit) as exit_:
        adaptation.main([*flags, "--eval-every", "1", "--out", str(tmp_path)])
    assert exit_.value.code == 1
    failures = capsys.readouterr().err.split("the same command retries them):")[-1]
    assert "td3_init on sb3_latent/pointmass_maze-loop-v0, seed 0: FloatingPointError: the return is NaN" in failures
    with (tmp_path / "runs.csv").open() as f:
        assert {r["task"] for r in csv.DictReader(f)} == {"sb3_latent/pointmass_maze-square-v0"}
    assert (tmp_path / "adaptation.md").is_file()  # the report of the runs that finished


def test_a_run_in_the_csv_with_other_evaluation_points_is_refused(tmp_path, load_benchmark):
    """Resuming a folder with another budget or evaluation step would redo or skip a run and mix
    two protocols in its curve: the command is refused, naming the run and both protocols."""
    adaptation = load_benchmark("adaptation")
    spec = adaptation.RunSpec("tiny_fb", "sb3_latent/pointmass_maze-loop-v0", "lola", 0, 4, 2, 1)
    csv_path = tmp_path / "runs.csv"
    base = {field: 0 for field in adaptation.FIELDS} | {"bfm": "tiny_fb", "task": spec.task, "algo": "lola"}
    adaptation.append_rows(csv_path, [base | {"episodes": e} for e in (0, 2, 4)])
    assert adaptation.finished_runs(csv_path, [spec]) == {spec}
    other_seed = dataclasses.replace(spec, seed=1)
    assert adaptation.finished_runs(csv_path, [other_seed]) == set()
    for episodes, eval_every in ((4, 1), (8, 2)):
        with pytest.raises(ValueError, match=r"at episodes \[0, 2, 4\].*--episodes " + str(episodes)):
            adaptation.finished_runs(csv_path, [dataclasses.replace(spec, episodes=episodes, eval_every=eval_every)])


def test_set_sweeps_the_grid_of_its_axes(load_benchmark):
    adaptation = load_benchmark("adaptation")
    points = adaptation.parse_sweep(["learning_rate=0.05,0.1", "lookahead_horizon=50,250"])
    assert points == [
        (("learning_rate", 0.05), ("lookahead_horizon", 50)),
        (("learning_rate", 0.05), ("lookahead_horizon", 250)),
        (("learning_rate", 0.1), ("lookahead_horizon", 50)),
        (("learning_rate", 0.1), ("lookahead_horizon", 250)),
    ]
    assert adaptation.parse_sweep([]) == [()]
    spec = adaptation.RunSpec("m", "t", "lola", 0, 2, 1, 2, overrides=points[1])
    assert spec.name == "lola[learning_rate=0.05,lookahead_horizon=250]"
    assert adaptation.RunSpec("m", "t", "lola", 0, 2, 1, 2).name == "lola"
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        adaptation.parse_sweep(["learning_rate"])


def test_a_dotted_key_sweeps_one_entry_of_a_dict_hyperparameter(load_benchmark):
    import math

    adaptation = load_benchmark("adaptation")
    points = adaptation.parse_sweep(["policy_kwargs.log_std_init=-2.3,-0.69"])
    assert points == [(("policy_kwargs.log_std_init", -2.3),), (("policy_kwargs.log_std_init", -0.69),)]
    spec = adaptation.RunSpec(
        "pointmass_maze_fb", "sb3_latent/pointmass_maze-square-v0", "lola", 0, 1, 1, 1, overrides=points[0]
    )
    model, _ = adaptation.build_model(spec)
    assert math.isclose(model.policy.log_std_init, -2.3)
    assert model.policy.log_std.detach().exp().allclose(model.policy.log_std.new_tensor(math.exp(-2.3)))
    with pytest.raises(SystemExit, match="KEY.SUBKEY"):
        adaptation.parse_sweep(["policy_kwargs={log_std_init: -2.3}"])
    not_a_dict = adaptation.RunSpec(spec.bfm, spec.task, "lola", 0, 1, 1, 1, overrides=(("learning_rate.x", 1.0),))
    with pytest.raises(ValueError, match="'learning_rate' is 0.15, not a dict"):
        adaptation.build_model(not_a_dict)


@pytest.mark.parametrize("algo", ["lola", "rela", "rela_a", "td3_init", "td3_warm_start", "td3_warm_start_residual", "td3_z"])
def test_every_zoo_algorithm_builds_from_its_yaml(algo, bfm_path, load_benchmark):
    """The grid reads the same YAML files as the zoo CLI, TD3-z's 2x1024 networks included."""
    from sb3_latent.zoo import algorithms

    adaptation = load_benchmark("adaptation")
    model, _ = adaptation.build_model(adaptation.RunSpec(str(bfm_path), "sb3_latent/pointmass_maze-loop-v0", algo, 0, 1, 1, 1))
    assert type(model) is algorithms()[algo]
    if algo == "td3_z":
        assert model.policy.net_args["net_arch"] == [1024, 1024]


def test_the_grid_reads_the_yaml_as_the_cli_does(tmp_path, monkeypatch):
    from sb3_latent.zoo import zoo_hyperparams

    marker = tmp_path / "marker"
    payload = f"__import__('os').system('touch {marker}')"
    config = f'default:\n  policy_kwargs: "dict(net_arch=[64])"\nbad:\n  policy_kwargs: "{payload}"\n'
    (tmp_path / "td3_z.yml").write_text(config)
    monkeypatch.setattr("sb3_latent.zoo.ZOO_HYPERPARAMS_DIR", tmp_path)
    assert zoo_hyperparams("td3_z", "sb3_latent/pointmass_maze-loop-latent-v0")["policy_kwargs"] == {"net_arch": [64]}
    with pytest.raises(ValueError, match="td3_z.yml, bad: policy_kwargs"):
        zoo_hyperparams("td3_z", "bad")
    assert not marker.exists()


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--episodes", "5", "--eval-every", "2"], "--episodes 5 is not a multiple of --eval-every 2"),
        (["--episodes", "0"], "--episodes 0: expected >= 1"),
        (["--eval-every", "0"], "--eval-every 0: expected >= 1"),
    ],
)
def test_budgets_that_the_grid_cannot_honour_are_refused(flags, message, tmp_path, capsys, load_benchmark):
    adaptation = load_benchmark("adaptation")
    with pytest.raises(SystemExit):
        adaptation.main([*flags, "--out", str(tmp_path / "grid")])
    assert message in capsys.readouterr().err
    assert not (tmp_path / "grid").exists()


def test_variants_on_part_of_the_grid_are_reported_apart(load_benchmark):
    adaptation = load_benchmark("adaptation_report")
    rows = [{"algo": algo, "task": task, "seed": seed} for algo in ("lola", "rela") for task in "abc" for seed in (0, 1)]
    rows += [{"algo": "rela[trust_region_min_cos=0.99]", "task": "a", "seed": seed} for seed in (0, 1)]
    assert adaptation.split_variants(rows) == (["lola", "rela"], ["rela[trust_region_min_cos=0.99]"])
    assert adaptation.split_variants(rows[:12]) == (["lola", "rela"], [])
    one_seed = [row for row in rows[:12] if row["algo"] == "lola" or row["seed"] == 0]
    assert adaptation.split_variants(one_seed) == (["lola", "rela"], [])


@pytest.mark.slow
def test_the_summary_aggregates_each_domain_and_all_tasks_at_each_runs_budget(tmp_path, load_benchmark):
    report = load_benchmark("adaptation_report")
    rows = []
    # walker: lola gains +10% on both tasks; pointmass: lola +30%, rela -20% (evaluated at 0, half and all of the budget).
    for domain, task, algo, gain, last in [
        ("walker", "walk", "lola", 10.0, 20),
        ("walker", "run", "lola", 10.0, 20),
        ("pointmass_maze", "loop", "lola", 30.0, 20),
        ("pointmass_maze", "loop", "rela", -20.0, 5),
    ]:
        for seed in (0, 1):
            for episodes in (0, last // 2, last):
                pct = gain if episodes == last else 0.0
                rows.append(
                    {
                        "bfm": f"{domain}_fb",
                        "task": f"sb3_latent/{domain}-{task}-v0",
                        "algo": algo,
                        "seed": seed,
                        "episodes": episodes,
                        "env_steps": 1000 * episodes,
                        "return_mean": 100.0 + pct,
                        "return_std": 1.0,
                        "zero_shot": 100.0,
                        "improvement_pct": pct,
                        "cos_sim_zr": 1.0,
                        "wall_s": 1.0,
                    }
                )
    for domain in ("walker", "pointmass_maze"):
        grid = tmp_path / domain
        grid.mkdir()
        with (grid / "runs.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=report.FIELDS)
            writer.writeheader()
            writer.writerows(r for r in rows if r["bfm"] == f"{domain}_fb")
    out = tmp_path / "summary" / "summary.md"
    report.write_summary([tmp_path / "walker", tmp_path / "pointmass_maze"], out, "cmd")
    table = {
        tuple(c.strip() for c in line.split("|")[1:4]): line.split("|")[4:]
        for line in out.read_text().splitlines()
        if line.startswith("| ") and "IQM" not in line
    }
    assert table[("walker (`walker_fb`)", "lola", "20")][-2].strip() == "+10.0 [+10.0, +10.0]"
    assert table[("pointmass_maze (`pointmass_maze_fb`)", "rela", "5")][-2].strip() == "-20.0 (2 runs: no interval)"
    # Over all tasks: lola's 6 runs at their final budget (4 at +10, 2 at +30); the IQM trims one run at each end.
    all_lola = table[("all", "lola", "20")]
    assert [c.strip() for c in all_lola[:2]] == ["3", "6"] and all_lola[-2].strip().startswith("+15.0 [")
    assert (out.with_suffix(".png")).is_file()
    out.write_text(out.read_text() + "hand-written reading\n")
    report.write_summary([tmp_path / "walker"], out, "cmd")
    assert "hand-written reading" in out.read_text() and "pointmass_maze (" not in out.read_text()
    with pytest.raises(FileNotFoundError, match="runs.csv"):
        report.write_summary([tmp_path / "nowhere"], out, "cmd")


@pytest.mark.slow
def test_the_summary_counts_the_runs_below_zero_shot_and_cuts_runs_at_a_budget(tmp_path, load_benchmark):
    report = load_benchmark("adaptation_report")
    # Zero-shot 100 +- 10. Seed 0 dips to 85 at 10 episodes (below 90) and ends at 150; seed 1 dips to 95 (within the
    # spread) and ends at 150; seed 2 is at 80 at 20 episodes only (below, after the budget of 10).
    path = {0: (85.0, 150.0), 1: (95.0, 150.0), 2: (120.0, 80.0)}
    rows = [
        {
            "bfm": "walker_fb",
            "task": "sb3_latent/walker-walk-v0",
            "algo": algo,
            "seed": seed,
            "episodes": episodes,
            "env_steps": 1000 * episodes,
            "return_mean": ret,
            "return_std": 10.0,
            "zero_shot": 100.0,
            "improvement_pct": ret - 100.0,
            "cos_sim_zr": 1.0,
            "wall_s": 1.0,
        }
        for algo in ("rela", "lola")
        for seed in (0, 1, 2)
        for episodes, ret in zip((0, 10, 20), (100.0, *path[seed]), strict=True)
    ]
    (tmp_path / "walker").mkdir()
    with (tmp_path / "walker" / "runs.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=report.FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    assert report.runs_below_zero_shot(rows[:9]) == {("walker_fb", "sb3_latent/walker-walk-v0", "rela", s) for s in (0, 2)}
    tiny = [
        {**row, "return_mean": row["return_mean"] * 1e-3, "return_std": 1e-5, "improvement_pct": float("nan")}
        for row in rows[:9]
    ]
    assert report.runs_below_zero_shot(tiny) == set()  # zero-shot 0.1: no defined % (NaN in the CSV), never counted

    def table(**kwargs) -> dict[tuple, list[str]]:
        out = tmp_path / "summary.md"
        report.write_summary([tmp_path / "walker"], out, "cmd", **kwargs)
        lines = [line for line in out.read_text().splitlines() if line.startswith("| all |")]
        return {tuple(c.strip() for c in line.split("|")[2:4]): [c.strip() for c in line.split("|")[4:-1]] for line in lines}

    full = table()
    assert set(full) == {("lola", "20"), ("rela", "20")} and full[("rela", "20")][4] == "2"
    cut = table(budget=10, algos=["rela"])
    assert set(cut) == {("rela", "10")}
    assert cut[("rela", "10")][2:5] == ["100.0", f"{(85 + 95 + 120) / 3:.1f}", "1"]
    # A second grid repeating seed 0 of rela without its dip (200 after zero-shot) and adding seed 3 (130): a run in
    # both grids is taken from the first one listed.
    (tmp_path / "walker_long").mkdir()
    more = [{**row, "return_mean": 200.0, "improvement_pct": 100.0} if row["episodes"] else row for row in rows[:3]]
    more += [{**row, "seed": 3, "return_mean": 130.0, "improvement_pct": 30.0} for row in rows[1:3]]
    with (tmp_path / "walker_long" / "runs.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=report.FIELDS)
        writer.writeheader()
        writer.writerows([*more, {**rows[0], "seed": 3}])

    def merged(*grids: str) -> list[str]:
        out = tmp_path / "merged.md"
        report.write_summary([tmp_path / g for g in grids], out, "cmd", algos=["rela"])
        line = next(line for line in out.read_text().splitlines() if line.startswith("| all | rela |"))
        return [c.strip() for c in line.split("|")[5:9]]

    assert merged("walker", "walker_long") == ["4", "100.0", f"{(150 + 150 + 80 + 130) / 4:.1f}", "2"]
    assert merged("walker_long", "walker") == ["4", "100.0", f"{(200 + 150 + 80 + 130) / 4:.1f}", "1"]
    with pytest.raises(ValueError, match=r"rela\[trust"):
        table(algos=["rela[trust_region_min_cos=0.99]"])
    with pytest.raises(ValueError, match="budget"):
        table(budget=0)


def test_block_steppers_overshoot_each_budget_point_by_less_than_a_block(monkeypatch, load_benchmark):
    """LoLA learns in blocks (one update = k x m x n env steps): an evaluation point must be
    labelled with its budget and the overshoot must not accumulate over the points."""
    import numpy as np

    adaptation = load_benchmark("adaptation")

    class BlockStepper:
        block = 2500  # LoLA's default update: 10 trajectories x 250 steps

        def __init__(self):
            self.num_timesteps = 0

        def learn(self, total_timesteps, reset_num_timesteps=True):
            target = self.num_timesteps + total_timesteps
            while self.num_timesteps < target:
                self.num_timesteps += self.block
            return self

    monkeypatch.setattr(adaptation, "build_model", lambda spec: (BlockStepper(), None))
    monkeypatch.setattr(adaptation, "evaluate", lambda model, env, n, seed: (np.ones(n), 1.0))
    monkeypatch.setattr(adaptation, "final_latent", lambda model, env: None)
    rows, _ = adaptation.run_one(adaptation.RunSpec("m", "t", "lola", 0, 20, 2, 2))
    assert [r["episodes"] for r in rows] == list(range(0, 21, 2))
    for row in rows:
        budget = row["episodes"] * adaptation.EPISODE_STEPS
        assert budget <= row["env_steps"] < budget + BlockStepper.block
    assert rows[-1]["env_steps"] == 20_000


def test_rank_sweep_orders_variants_by_their_mean_final_gain(tmp_path, load_benchmark):
    rank_sweep = load_benchmark("rank_sweep")
    fields = ["bfm", "task", "algo", "seed", "episodes", "return_mean", "zero_shot"]
    rows = [
        # lr 0.05 gains +10 on a and +10 on b; lr 0.15 gains +50 on a but loses 40 on b; its
        # episode-0 rows must not count.
        ("m", "x-a-v0", "lola[learning_rate=0.05]", 0, 10, 110, 100),
        ("m", "x-b-v0", "lola[learning_rate=0.05]", 0, 10, 60, 50),
        ("m", "x-a-v0", "lola[learning_rate=0.15]", 0, 0, 100, 100),
        ("m", "x-a-v0", "lola[learning_rate=0.15]", 0, 10, 150, 100),
        ("m", "x-b-v0", "lola[learning_rate=0.15]", 0, 10, 10, 50),
    ]
    path = tmp_path / "runs.csv"
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(fields)
        writer.writerows(rows)
    table = rank_sweep.rank_table(path).splitlines()
    assert table[0] == "zero-shot: a 100.0, b 50.0"
    assert table[4] == "| 1 | 0.05 | +10.0 | 110 | 60 |"
    assert table[5] == "| 2 | 0.15 | +5.0 | 150 | 10 |"
    assert rank_sweep.parse_label("td3_init") == ("td3_init", {})


def test_latent_landscape_at_sigma_zero_reproduces_the_zero_shot_returns(load_benchmark):
    """Latent i runs from the same start as z_r's episode i, so sigma = 0 gives z_r's returns."""
    from sb3_latent.bfm import load_pretrained

    zero_shot_row, perturbed_row = load_benchmark("latent_landscape").landscape_rows(
        load_pretrained(), "pointmass_maze", ["loop"], [0.0], 2, 0
    )
    zero_shot_cells, perturbed_cells = zero_shot_row.split("|"), perturbed_row.split("|")
    assert perturbed_cells[3].strip() == "1.000"
    assert perturbed_cells[4:6] == zero_shot_cells[4:6]
    assert perturbed_cells[6].strip() == "0%"


def test_goal_latents_of_the_start_room_reach_its_target(load_benchmark):
    """project(B(g)) for the best-rewarded buffer states of reach_top_left is the shipped
    model's own goal policy for that room: from the task's starts, in that room, it reaches."""
    from sb3_latent.bfm import load_pretrained

    (row,) = load_benchmark("goal_latents").goal_rows(load_pretrained(), "pointmass_maze", ["reach_top_left"], 2)
    cells = [cell.strip() for cell in row.split("|")]
    assert cells[1] == "reach_top_left" and cells[6] == "2 / 2"
    assert float(cells[4]) > 100


def test_goal_latents_refuses_a_model_without_goal_latents(capsys, load_benchmark):
    with pytest.raises(SystemExit):
        load_benchmark("goal_latents").main(["--bfm", "pointmass_maze_hilp"])
    assert "need FB's backward network B; this checkpoint holds a HILPModel" in capsys.readouterr().err


def test_ab_compare_refuses_a_folder_that_is_not_a_checkout(tmp_path, capsys, load_benchmark):
    with pytest.raises(SystemExit):
        load_benchmark("ab_compare").main(["--base", str(tmp_path), "--workload", "fb"])
    assert f"--base {tmp_path.resolve()}: not a checkout of this package" in capsys.readouterr().err
