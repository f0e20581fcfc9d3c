import torch

from models.dynamics import (
    linearised_position_covariance,
    scale_tril_2d,
    unicycle_position_jacobian,
    unicycle_rollout,
    unicycle_step,
)


def _rk4_rollout(state0, controls, dt, substeps=1000):
    def f(x, u):
        return torch.stack((x[..., 3] * torch.cos(x[..., 2]), x[..., 3] * torch.sin(x[..., 2]), u[..., 0], u[..., 1]), -1)

    x, out, h = state0.clone(), [], dt / substeps
    for k in range(controls.shape[-2]):
        u = controls[..., k, :]
        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x)
    return torch.stack(out, -2)


def _cases(dtype):
    g = torch.Generator().manual_seed(0)
    state0 = torch.tensor([[1.0, -2.0, 0.3, 5.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, -2.0, 12.0], [3.0, 1.0, 1.0, 2.0]], dtype=dtype)
    controls = torch.randn(4, 6, 2, generator=g, dtype=dtype) * torch.tensor([0.8, 2.0], dtype=dtype)
    controls[1, :, 0] = 0.0  # straight line, zero heading rate (series branch at theta = 0)
    controls[2, :, 0] = torch.tensor([5.0, -4.0, 1e-5, 3.0, -1.999, 2.001], dtype=dtype)  # both branches
    return state0, controls


def test_rollout_matches_fine_rk4_integration():
    state0, controls = _cases(torch.float64)
    exact = unicycle_rollout(state0, controls, 0.5)
    reference = _rk4_rollout(state0, controls, 0.5)
    assert exact.shape == (4, 6, 4)
    torch.testing.assert_close(exact, reference, atol=1e-8, rtol=0)


def test_step_is_first_step_of_rollout_and_float32_accurate():
    state0, controls = _cases(torch.float32)
    step = unicycle_step(state0, controls[:, 0], 0.5)
    torch.testing.assert_close(step, unicycle_rollout(state0, controls[:, :1], 0.5)[:, 0])
    ref = _rk4_rollout(state0.double(), controls.double(), 0.5).float()
    torch.testing.assert_close(unicycle_rollout(state0, controls, 0.5), ref, atol=2e-4, rtol=1e-5)


def test_jacobian_matches_autograd_and_gradients_are_finite_at_zero_rate():
    state0, controls = _cases(torch.float64)
    states, jac = unicycle_position_jacobian(state0, controls, 0.5)
    torch.testing.assert_close(states, unicycle_rollout(state0, controls, 0.5))
    full = torch.func.jacrev(lambda u: unicycle_rollout(state0, u, 0.5)[..., :2])(controls)  # [B,T,2,B,T,2]
    auto = torch.stack([full[b, :, :, b] for b in range(4)]).permute(0, 1, 3, 2, 4)  # [B, k, s, 2, 2]
    torch.testing.assert_close(jac, auto, atol=1e-9, rtol=1e-7)
    assert (jac[:, 0, 1:] == 0).all()  # causal

    u = torch.zeros(1, 3, 2, requires_grad=True)
    unicycle_rollout(torch.tensor([[0.0, 0.0, 0.0, 4.0]]), u, 0.5)[..., :2].sum().backward()
    assert torch.isfinite(u.grad).all() and u.grad.abs().sum() > 0


def test_linearised_covariance_matches_monte_carlo_for_small_noise():
    torch.manual_seed(0)
    state0 = torch.tensor([[0.0, 0.0, 0.0, 8.0]], dtype=torch.float64)
    mu = torch.tensor([[[0.1, 0.5], [-0.2, 0.0], [0.05, -1.0], [0.0, 0.3]]], dtype=torch.float64)
    L = scale_tril_2d(torch.log(torch.tensor([0.02, 0.1], dtype=torch.float64)).expand(1, 4, 2), torch.full((1, 4), 0.3, dtype=torch.float64))
    _, jac = unicycle_position_jacobian(state0, mu, 0.5)
    cov = linearised_position_covariance(jac, L)
    eps = torch.randn(200_000, 1, 4, 2, 1, dtype=torch.float64)
    samples = unicycle_rollout(state0, mu + (L @ eps).squeeze(-1), 0.5)[..., :2]  # [S, 1, T, 2]
    d = samples - samples.mean(0)
    mc = torch.einsum("sbti,sbtj->btij", d, d) / samples.shape[0]
    torch.testing.assert_close(cov, mc, rtol=0.05, atol=1e-5)


def test_scale_tril_gives_the_requested_covariance():
    log_sigma = torch.log(torch.tensor([[0.5, 2.0]]))
    L = scale_tril_2d(log_sigma, torch.tensor([-0.7]))
    expected = torch.tensor([[[0.25, -0.7 * 0.5 * 2.0], [-0.7 * 0.5 * 2.0, 4.0]]])
    torch.testing.assert_close(L @ L.transpose(-1, -2), expected)
