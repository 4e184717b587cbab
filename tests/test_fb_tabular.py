"""FB's loss against a tabular MDP whose successor measure is known in closed form."""

import numpy as np
import pytest
import torch

from sb3_latent.bfm.fb import combine_twin_heads, fb_loss_terms, orthonormality_loss


@pytest.mark.slow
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


def _loss_terms_by_the_n_by_n_measure(forward, backward, target_m, discount):
    """The FB loss written literally: form M_k = F_k B^T and mask its diagonal."""
    n = backward.shape[0]
    diff = forward @ backward.T - discount.reshape(-1, 1) * target_m
    off_diagonal = ~torch.eye(n, dtype=torch.bool)
    return 0.5 * diff[:, off_diagonal].pow(2).mean(-1).sum(), -torch.diagonal(diff, dim1=1, dim2=2).mean(-1).sum()


def _orthonormality_by_the_n_by_n_covariance(backward):
    n = backward.shape[0]
    cov = backward @ backward.T
    return -cov.diagonal().mean() + 0.5 * cov[~torch.eye(n, dtype=torch.bool)].pow(2).mean()


def test_gram_forms_of_the_losses_match_the_n_by_n_forms():
    """fb_loss_terms and orthonormality_loss never form the n x n matrices: their values and
    gradients must still be those of the literal n x n formulas."""
    torch.manual_seed(0)
    heads, n, d = 2, 64, 8
    forward = torch.randn(heads, n, d, dtype=torch.float64, requires_grad=True)
    backward = torch.randn(n, d, dtype=torch.float64, requires_grad=True)
    target_m, discount = torch.randn(n, n, dtype=torch.float64), torch.rand(n, dtype=torch.float64)
    for fast, literal in (
        (
            fb_loss_terms(forward, backward, target_m, discount),
            _loss_terms_by_the_n_by_n_measure(forward, backward, target_m, discount),
        ),
        ((orthonormality_loss(backward),), (_orthonormality_by_the_n_by_n_covariance(backward),)),
    ):
        for a, b in zip(fast, literal, strict=False):
            torch.testing.assert_close(a, b)
            for grad_a, grad_b in zip(
                torch.autograd.grad(a, (forward, backward), retain_graph=True, allow_unused=True),
                torch.autograd.grad(b, (forward, backward), retain_graph=True, allow_unused=True),
                strict=False,
            ):
                if grad_a is None:
                    assert grad_b is None
                else:
                    torch.testing.assert_close(grad_a, grad_b)


def test_gram_form_gradients_stay_accurate_in_fp32_when_the_td_residual_is_small():
    """The Gram form subtracts terms of the size of ||M||^2: near the fixed point (target close
    to M) its fp32 gradients must still match float64 to well under the minibatch noise."""
    torch.manual_seed(0)
    n, d = 512, 50
    backward = torch.nn.functional.normalize(torch.randn(n, d, dtype=torch.float64), dim=-1) * d**0.5
    forward = 3 * torch.randn(1, n, d, dtype=torch.float64).expand(2, n, d) + 1e-3 * torch.randn(2, n, d, dtype=torch.float64)
    target_m = (forward[0] + 0.03 * torch.randn(n, d, dtype=torch.float64)) @ backward.T
    discount = torch.ones(n, dtype=torch.float64)

    def offdiag_gradients(dtype):
        f, b = forward.to(dtype).clone().requires_grad_(), backward.to(dtype).clone().requires_grad_()
        offdiag, _ = fb_loss_terms(f, b, target_m.to(dtype), discount.to(dtype))
        return [g.double() for g in torch.autograd.grad(offdiag, (f, b))]

    for exact, fp32 in zip(offdiag_gradients(torch.float64), offdiag_gradients(torch.float32), strict=False):
        assert ((fp32 - exact).norm() / exact.norm()).item() < 1e-3
