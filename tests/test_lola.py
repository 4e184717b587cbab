import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.logger import configure

import sb3_latent  # noqa: F401
from sb3_latent import BFMLatentEnv, LoLA
from sb3_latent.bfm.nn import project_to_sphere
from sb3_latent.bfm.pretrained import PRETRAINED_DIR
from sb3_latent.envs import DMCVectorEnv
from sb3_latent.lola import LatentGaussianPolicy, rloo_advantages, rloo_gradient
from sb3_latent.lola.lola import batched_policy

LATENT = "sb3_latent/pointmass_maze-reach_top_left-latent-v0"
SHIPPED = (PRETRAINED_DIR / "pointmass_maze_fb" / "config.json").is_file()
# Tiny updates: 2 start states x 2 latents x 10 steps = 40 env steps.
TINY = {"n_trajectories": 4, "n_latents_per_state": 2, "lookahead_horizon": 10}


@pytest.fixture
def env(tiny_fb_path):
    return gym.make(LATENT, bfm=tiny_fb_path)


def test_rloo_advantages():
    returns = torch.tensor([[1.0, 2.0, 6.0], [0.0, 0.0, 3.0]])
    expected = torch.tensor([[1 - 4.0, 2 - 3.5, 6 - 1.5], [-1.5, -1.5, 3.0]])
    torch.testing.assert_close(rloo_advantages(returns), expected)
    with pytest.raises(ValueError, match="at least 2"):
        rloo_advantages(torch.ones(3, 1))


def test_rloo_gradient_is_unbiased():
    """For R(z) = -||z - z*||^2 and z ~ N(mu, sigma^2): E[R] = -||mu - z*||^2 - sum sigma^2, so the
    exact gradients are -2 (mu - z*) for mu and -2 sigma^2 for log sigma."""
    torch.manual_seed(0)
    d, m, k = 3, 100_000, 5
    mean, target = torch.tensor([0.5, -1.0, 2.0]), torch.tensor([1.0, 0.0, 1.5])
    log_std = torch.log(torch.tensor([0.3, 0.5, 1.0]))
    latents = mean + log_std.exp() * torch.randn(m, k, d, dtype=torch.float64)
    returns = -(latents - target).square().sum(-1)
    exact_mean, exact_log_std = -2 * (mean - target), -2 * log_std.exp().square()
    # One estimate per start-state group (m = 1), to get their spread.
    groups = [rloo_gradient(returns[b : b + 1], latents[b : b + 1], mean, log_std) for b in range(0, m, 1000)]
    estimate_mean, estimate_log_std = rloo_gradient(returns, latents, mean, log_std)
    for estimate, exact, index in ((estimate_mean, exact_mean, 0), (estimate_log_std, exact_log_std, 1)):
        spread = torch.stack([g[index] for g in groups]).std(0)
        standard_error = spread / math.sqrt(m)
        assert torch.all((estimate - exact).abs() < 4 * standard_error), (estimate, exact, standard_error)


def test_update_loop_converges_to_the_optimum(env):
    """LoLA's update (sample, RLOO, Adam, projection) on a toy return with a known optimum z* on the sphere."""
    model = LoLA("BFMPolicy", env, learning_rate=0.05, seed=0)
    target = project_to_sphere(torch.tensor([1.0, -1.0, 0.5, 0.0, 2.0, -0.5, 0.0, 1.0]))
    assert torch.dot(model.policy.mu.detach(), target) / 8 < 0.9
    for _ in range(400):
        latents = model.policy.sample_latents(2, 5)
        assert model.update_from_returns(latents, -(project_to_sphere(latents) - target).square().sum(-1))
        np.testing.assert_allclose(model.policy.mu.norm().item(), math.sqrt(8), rtol=1e-5)
    assert torch.dot(model.policy.mu.detach(), target) / 8 > 0.99


def test_learn_counts_every_rollout_step_and_logs(env, tmp_path):
    model = LoLA("BFMPolicy", env, seed=0, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    mu_before = model.policy.mu.detach().clone()
    model.learn(100)
    assert model.num_timesteps == 120  # 3 updates of 4 x 10 steps
    assert model._n_updates == 3
    assert model._task.visited.size == 3 * 4
    assert not torch.equal(model.policy.mu.detach(), mu_before)
    np.testing.assert_allclose(model.policy.mu.norm().item(), math.sqrt(8), rtol=1e-5)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in (
        "adaptation/cos_sim_zr",
        "adaptation/z_norm",
        "lola/lookahead_return_mean",
        "lola/rloo_advantage_std",
        "lola/skipped_updates",
        "time/fps",
        "time/total_timesteps",
    ):
        assert key in header


def test_lookahead_returns_match_a_manual_rollout(env):
    """R = sum_{t<n} gamma^t r_{t+1} + gamma^n psi(s_n, pi_z(s_n), z)^T w_r, from a restored state."""
    model = LoLA("BFMPolicy", env, gamma=0.9, seed=0, **TINY)
    latent_env = env.unwrapped
    bfm = latent_env.bfm
    task = gym.make(latent_env.task_id)
    task.reset(seed=5)
    for _ in range(7):
        task.step(task.action_space.sample())
    start = task.unwrapped.get_state()
    latents = model.policy.sample_latents(2, 2)
    returns = model.collect_lookahead_returns(np.stack([start, start]), latents, _NoCallback())
    for model_return, z in zip(returns.reshape(-1), bfm.project_z(latents.reshape(4, 8)), strict=True):
        obs, _ = task.reset(options={"state": start})
        expected = 0.0
        for t in range(10):
            obs, reward, *_ = task.step(bfm.act(obs[None], z)[0].numpy())
            expected += 0.9**t * reward
        expected += 0.9**10 * bfm.q_value(obs[None], bfm.act(obs[None], z), z, latent_env.w_r).item()
        np.testing.assert_allclose(model_return.item(), expected, rtol=1e-4, atol=1e-6)
    no_bootstrap = LoLA("BFMPolicy", env, gamma=0.9, bootstrap=False, seed=0, **TINY)
    plain = no_bootstrap.collect_lookahead_returns(np.stack([start, start]), latents, _NoCallback())
    assert not torch.allclose(plain, returns)


def test_batched_policy_matches_the_bfm_policy(make_tiny_fb):
    bfm = make_tiny_fb()
    act = batched_policy(bfm, 6)
    obs, z = torch.randn(6, bfm.obs_dim), bfm.sample_z(6)
    assert isinstance(act, torch.jit.ScriptModule)  # the fast path, not the eager fallback
    torch.testing.assert_close(act(obs, z), bfm.act(obs, z, deterministic=True), rtol=1e-5, atol=1e-5)


class _NoCallback:
    def on_step(self) -> bool:
        return True


def test_save_load_round_trip(env, tmp_path):
    model = LoLA("BFMPolicy", env, seed=0, policy_kwargs={"learn_std": True}, **TINY)
    model.learn(80)
    assert set(model.policy.state_dict()) == {"mu", "log_std"}
    model.save(tmp_path / "lola")
    obs = env.reset(seed=0)[0]
    expected = model.predict(obs, deterministic=True)[0]
    alone = LoLA.load(tmp_path / "lola")
    np.testing.assert_array_equal(alone.predict(obs, deterministic=True)[0], expected)
    with pytest.raises(ValueError, match="no env"):
        alone.learn(40)
    loaded = LoLA.load(tmp_path / "lola", env=env)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    assert loaded.lookahead_horizon == 10 and loaded.policy.learn_std
    torch.testing.assert_close(loaded.policy.log_std, model.policy.log_std)
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 120


def test_another_bfm_is_refused(env, tmp_path, make_tiny_fb):
    """A saved mean latent belongs to one BFM's latent space: loading it, or setting an env,
    on another model fails with a clear error, and set_env leaves the model as it was."""
    model = LoLA("BFMPolicy", env, seed=0, **TINY)
    model.save(tmp_path / "lola")
    other_path = tmp_path / "other_bfm"
    make_tiny_fb(seed=1).save(other_path)
    other_env = gym.make(LATENT, bfm=other_path)
    with pytest.raises(ValueError, match="not the one this model was adapted on"):
        LoLA.load(tmp_path / "lola", env=other_env)
    with pytest.raises(ValueError, match="Action spaces do not match"):
        LoLA.load(tmp_path / "lola", env=LATENT)  # an id works as env (here: the shipped model, d = 50, not 8)
    before = model.env
    with pytest.raises(ValueError, match="not the one this model was adapted on"):
        model.set_env(other_env)
    assert model.env is before
    model.set_env(gym.make(LATENT, bfm=env.unwrapped.bfm_path))  # the same weights, another env: fine
    model.learn(40)


def test_non_finite_returns_skip_the_step(env, tmp_path):
    model = LoLA("BFMPolicy", env, seed=0, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    collect = model.collect_lookahead_returns

    def poisoned(*args):
        returns = collect(*args)
        returns[0, 1] = float("nan")
        return returns

    model.collect_lookahead_returns = poisoned
    mu_before = model.policy.mu.detach().clone()
    model.learn(40)
    torch.testing.assert_close(model.policy.mu.detach(), mu_before, rtol=0, atol=0)
    assert model.skipped_updates == 1 and model._n_updates == 0
    rows = (tmp_path / "progress.csv").read_text().splitlines()
    assert rows[1].split(",")[rows[0].split(",").index("lola/skipped_updates")] == "1"
    model.collect_lookahead_returns = collect
    model.learn(40)
    assert model._n_updates == 1 and not torch.equal(model.policy.mu.detach(), mu_before)


def test_seeding_is_reproducible(env):
    def run(seed):
        model = LoLA("BFMPolicy", env, seed=seed, reset_prob=0.5, **TINY)
        model.learn(120)
        return model.policy.mu.detach().clone()

    torch.testing.assert_close(run(1), run(1), rtol=0, atol=0)
    assert not torch.equal(run(1), run(2))


def test_eval_callback_and_progress_bar(env, tiny_fb_path):
    eval_env = gym.make(LATENT, bfm=tiny_fb_path)
    callback = EvalCallback(eval_env, eval_freq=60, n_eval_episodes=1, warn=False)
    model = LoLA("BFMPolicy", env, seed=0, **TINY)
    model.learn(80, callback=callback, progress_bar=True)
    assert callback.n_calls == 80 and np.isfinite(callback.last_mean_reward)


def test_ablations(env):
    zero_shot = torch.as_tensor(env.unwrapped.z_r)
    random_init = LoLA("BFMPolicy", env, z_init="random", seed=0, **TINY)
    assert torch.cosine_similarity(random_init.policy.mu.detach(), zero_shot, dim=0) < 0.99
    np.testing.assert_allclose(random_init.policy.mu.norm().item(), math.sqrt(8), rtol=1e-5)
    learned = LoLA("BFMPolicy", env, seed=0, policy_kwargs={"learn_std": True, "log_std_init": 0.0}, **TINY)
    learned.learn(40)
    assert not torch.equal(learned.policy.log_std.detach(), torch.zeros(8))
    fixed = LoLA("BFMPolicy", env, seed=0, policy_kwargs={"optimizer_class": torch.optim.SGD}, **TINY)
    assert isinstance(fixed.policy.optimizer, torch.optim.SGD)
    fixed.learn(40)
    torch.testing.assert_close(fixed.policy.std, torch.full((8,), 0.5))


@pytest.mark.parametrize("learn_std", [False, True])
def test_update_is_a_gradient_ascent_step(env, learn_std):
    """With SGD, one update is mu <- project(mu + lr * g_mu) and, if sigma is learned,
    log sigma <- log sigma + lr * g_sigma, with (g_mu, g_sigma) the RLOO estimate: ascent on
    the return, not descent."""
    lr = 0.05
    policy_kwargs = {"optimizer_class": torch.optim.SGD, "learn_std": learn_std}
    model = LoLA("BFMPolicy", env, seed=0, learning_rate=lr, policy_kwargs=policy_kwargs, **TINY)
    policy = model.policy
    mu, log_std = policy.mu.detach().clone(), policy.log_std.detach().clone()
    latents = policy.sample_latents(2, 2)
    returns = -(latents - 1.0).square().sum(-1)
    grad_mean, grad_log_std = rloo_gradient(returns, latents, mu, log_std)
    assert model.update_from_returns(latents, returns)
    torch.testing.assert_close(policy.mu.detach(), project_to_sphere(mu + lr * grad_mean))
    torch.testing.assert_close(policy.log_std.detach(), log_std + lr * grad_log_std if learn_std else log_std)


def test_start_states_come_from_nu(env):
    """reset_prob = 0: every start state after the first update is a visited state; reset_prob = 1: none is."""
    for reset_prob in (0.0, 1.0):
        model = LoLA("BFMPolicy", env, seed=0, reset_prob=reset_prob, **TINY)
        model.learn(80)
        visited = model._task.visited.states[: model._task.visited.size]
        assert len(visited) > 0
        starts = np.concatenate([model._sample_start_states(2) for _ in range(20)])
        in_visited = (np.abs(starts[:, None, :] - visited[None]).max(-1) == 0).any(-1)
        assert in_visited.all() if reset_prob == 0 else not in_visited.any()


def test_clear_errors(env, monkeypatch):
    with pytest.raises(ValueError, match="needs a BFMLatentEnv"):
        LoLA("BFMPolicy", gym.make("Pendulum-v1"))
    with pytest.raises(ValueError, match="at least 2"):
        LoLA("BFMPolicy", env, n_latents_per_state=1)
    with pytest.raises(ValueError, match="multiple"):
        LoLA("BFMPolicy", env, n_trajectories=7, n_latents_per_state=5)
    with pytest.raises(ValueError, match="lookahead_horizon"):
        LoLA("BFMPolicy", env, lookahead_horizon=0)
    with pytest.raises(ValueError, match="z_init"):
        LoLA("BFMPolicy", env, z_init="zeros")
    with pytest.raises(ValueError, match="buffer_size must be at least 1"):
        LoLA("BFMPolicy", env, buffer_size=0)
    with pytest.raises(TypeError, match="lookahead_horizon must be an int, got 3.5"):
        LoLA("BFMPolicy", env, lookahead_horizon=3.5)
    with pytest.raises(TypeError, match="LoLA: bootstrap must be a bool .* got 'false'"):
        LoLA("BFMPolicy", env, bootstrap="false")  # truthy: it would bootstrap
    with pytest.raises(ValueError, match="needs a latent env"):
        LoLA("BFMPolicy", None)
    monkeypatch.delattr(DMCVectorEnv, "get_state")
    with pytest.raises(ValueError, match="cannot get_state"):
        LoLA("BFMPolicy", env)


def test_policy_actions_are_latents_in_the_box(env):
    model = LoLA("BFMPolicy", env, seed=0)
    assert isinstance(model.policy, LatentGaussianPolicy)
    obs = np.stack([env.reset(seed=0)[0]] * 3)
    deterministic, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(env.unwrapped.bfm.project_z(deterministic[0]).numpy(), env.unwrapped.z_r, rtol=1e-5, atol=1e-5)
    sampled, _ = model.predict(obs, deterministic=False)
    assert sampled.shape == (3, 8) and np.all(np.abs(sampled) <= 1) and not np.allclose(sampled[0], sampled[1])


@pytest.mark.skipif(not SHIPPED, reason="needs the shipped model sb3_latent/pretrained/pointmass_maze_fb")
def test_lola_from_the_id_alone():
    model = LoLA("BFMPolicy", LATENT, seed=0, **TINY)
    assert isinstance(model.get_env().get_attr("unwrapped")[0], BFMLatentEnv)
    model.learn(40)


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED, reason="needs the shipped model sb3_latent/pretrained/pointmass_maze_fb")
def test_lola_beats_zero_shot_on_the_shipped_model():
    """The main claim on the shipped FB: 20 episodes of interaction (LoLA's defaults, rollouts
    counted) improve on the zero-shot return of reach_top_left by at least the paper's 10%,
    on average over three seeds (the benchmark grid measured 512 -> 752-833)."""
    from sb3_latent.bfm import evaluate_latents

    env = gym.make(LATENT)
    bfm, task = env.unwrapped.bfm, env.unwrapped.task_id
    zero_shot = evaluate_latents(bfm, task, env.unwrapped.z_r, n_episodes=10, seed=100).mean()
    adapted = [
        evaluate_latents(bfm, task, LoLA("BFMPolicy", env, seed=seed).learn(20_000).policy.mu.detach(), 10, seed=100).mean()
        for seed in range(3)
    ]
    assert np.mean(adapted) > 1.1 * zero_shot, f"adapted {adapted} vs zero-shot {zero_shot:.1f}"


def test_gamma_schedule_and_stopping_callback(env):
    """gamma=None is the BFM's discount; a learning-rate schedule sets each update's step; a
    callback that returns False stops learn() at once, with the steps taken so far counted."""
    model = LoLA("BFMPolicy", env, seed=0, **TINY)
    assert model._task.gamma == env.unwrapped.bfm.config.discount
    assert LoLA("BFMPolicy", env, gamma=0.9, seed=0, **TINY)._task.gamma == 0.9

    schedule = LoLA("BFMPolicy", env, seed=0, learning_rate=lambda progress: 0.1 * progress, **TINY)
    schedule.learn(80)  # two updates: progress 1.0 then 0.5
    assert schedule.policy.optimizer.param_groups[0]["lr"] == pytest.approx(0.05)

    class StopAfter(BaseCallback):
        def _on_step(self) -> bool:
            return self.n_calls < 25

    stopped = LoLA("BFMPolicy", env, seed=0, **TINY)
    stopped.learn(400, callback=StopAfter())
    assert stopped.num_timesteps <= 40 and stopped._n_updates == 0
