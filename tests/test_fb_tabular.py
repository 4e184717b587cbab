"""FB's loss against a tabular MDP whose successor measure is known in closed form."""

import numpy as np
import torch

from sb3_latent.bfm.fb import combine_twin_heads, fb_loss_terms, orthonormality_loss


def test_fb_loss_recovers_the_tabular_successor_measure():
    # A 5-state Markov chain (one fixed policy). One-hot states make F and B free tables.
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    n_states, gamma = 5, 0.5
    transition = rng.dirichlet(np.ones(n_states), size=n_states)
    # True successor measure of the chain: M = sum_t gamma^t P^{t+1} = (I - gamma P)^{-1} P.
    true_m = np.linalg.solve(np.eye(n_states) - gamma * transition, transition)
    rho_next = transition.mean(0)  # s uniform, so next states follow the mean row

    forward = torch.nn.Parameter(0.1 * torch.randn(n_states, n_states))
    backward = torch.nn.Parameter(0.1 * torch.randn(n_states, n_states))
    optimizer = torch.optim.Adam([forward, backward], lr=0.02)
    # Decay the step size so that the estimate settles instead of jittering with the batches.
    schedule = torch.optim.lr_scheduler.LinearLR(optimizer, 1.0, 0.05, total_iters=3000)
    cumulative = np.cumsum(transition, axis=1)
    batch = 256
    for _ in range(3000):
        s = rng.integers(n_states, size=batch)
        s_next = (rng.random((batch, 1)) > cumulative[s]).sum(1).clip(max=n_states - 1)
        f, b = forward[s][None], backward[s_next]
        with torch.no_grad():  # target = the current estimate at (s', s'_j): F(s')^T B(s'_j)
            target = forward[s_next] @ backward[s_next].T
        offdiag, diag = fb_loss_terms(f, b, target, torch.full((batch,), gamma))
        optimizer.zero_grad()
        (offdiag + diag).backward()
        optimizer.step()
        schedule.step()

    learned_m = (forward @ backward.T).detach().numpy() * rho_next[None, :]
    np.testing.assert_allclose(learned_m, true_m, atol=0.025)


def test_orthonormality_loss_is_minimal_for_orthonormal_features():
    torch.manual_seed(0)
    n, d = 4096, 8
    orthonormal = torch.randn(n, d)
    orthonormal = orthonormal @ torch.linalg.inv(torch.linalg.cholesky(orthonormal.T @ orthonormal / n)).T
    skewed = orthonormal * torch.linspace(0.3, 2.0, d)
    assert orthonormality_loss(orthonormal) < orthonormality_loss(skewed) - 0.1
    assert orthonormality_loss(orthonormal) < orthonormality_loss(1.2 * orthonormal)


def test_target_pessimism_spans_min_to_mean_of_the_twin_heads():
    heads = torch.randn(2, 5, 5)
    torch.testing.assert_close(combine_twin_heads(heads, 1.0), heads.min(0).values)
    torch.testing.assert_close(combine_twin_heads(heads, 0.0), heads.mean(0))
    half = combine_twin_heads(heads, 0.5)
    assert (half <= heads.mean(0)).all() and (half >= heads.min(0).values).all()
