"""Unicycle dynamics, integrated in closed form, and the linearised position covariance.

State ``[..., 4] = (x, y, heading, speed)`` (m, m, rad, m/s); control ``[..., 2] =
(heading_rate, acceleration)`` (rad/s, m/s^2), held constant over each step of ``dt`` seconds.
Over one step the heading and speed are linear in time, so

    p(dt) = p0 + int_0^dt (v0 + a t) (cos(psi0 + w t), sin(psi0 + w t)) dt

is exact. With theta = w dt and the complex moments ``M_n(theta) = int_0^1 u^n e^{i theta u} du``
the displacement is ``e^{i psi0} dt (v0 M_0 + a dt M_1)``; ``M_n`` is evaluated by its power
series for ``|theta| <= 1`` and by the recursion ``M_n = (e^{i theta} - n M_{n-1}) / (i theta)``
otherwise, so the step is accurate and differentiable at ``w = 0``.

Everything is vectorised over leading dims and over time: headings and speeds are cumulative
sums of the controls, displacements a closed-form function of them, positions their cumsum.
"""
from __future__ import annotations

import torch
from torch import Tensor

_SERIES_MAX_THETA = 1.0
_SERIES_TERMS = 12


def _moments(theta: Tensor, order: int) -> list[tuple[Tensor, Tensor]]:
    """``[(Re M_n, Im M_n) for n in 0..order]``, each shaped like ``theta``."""
    small = theta.abs() <= _SERIES_MAX_THETA
    th_s = torch.where(small, theta, torch.zeros_like(theta))
    th_l = torch.where(small, torch.full_like(theta, 2.0 * _SERIES_MAX_THETA), theta)

    # series: M_n = sum_k (i theta)^k / (k! (n + k + 1))
    powers = [torch.ones_like(th_s)]
    for k in range(1, _SERIES_TERMS):
        powers.append(powers[-1] * th_s / k)  # theta^k / k!
    series = []
    for n in range(order + 1):
        re = torch.zeros_like(th_s)
        im = torch.zeros_like(th_s)
        for k, pk in enumerate(powers):
            term = pk / (n + k + 1)
            sign = -1.0 if (k // 2) % 2 else 1.0  # i^k = 1, i, -1, -i, ...
            if k % 2 == 0:
                re = re + sign * term
            else:
                im = im + sign * term
        series.append((re, im))

    # recursion: M_0 = (e^{i th} - 1) / (i th), M_n = (e^{i th} - n M_{n-1}) / (i th)
    c, s = torch.cos(th_l), torch.sin(th_l)
    exact = []
    prev_re, prev_im = None, None
    for n in range(order + 1):
        num_re = c - (1.0 if n == 0 else n * prev_re)
        num_im = s - (0.0 if n == 0 else n * prev_im)
        re, im = num_im / th_l, -num_re / th_l  # (a + ib) / (i th) = (b - ia) / th
        exact.append((re, im))
        prev_re, prev_im = re, im
    return [(torch.where(small, sr, er), torch.where(small, si, ei)) for (sr, si), (er, ei) in zip(series, exact)]


def _rotate(re: Tensor, im: Tensor, c: Tensor, s: Tensor) -> Tensor:
    """``e^{i psi} (re + i im)`` with ``c, s = cos psi, sin psi`` -> ``[..., 2]``."""
    return torch.stack((c * re - s * im, s * re + c * im), -1)


def unicycle_step(state: Tensor, control: Tensor, dt: float) -> Tensor:
    """One exact step: ``state [..., 4]``, ``control [..., 2]`` -> next state ``[..., 4]``."""
    return unicycle_rollout(state, control.unsqueeze(-2), dt).squeeze(-2)


def _start_of_step(state0: Tensor, controls: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Heading and speed at the start of each step ``[..., T]`` (exclusive cumsums)."""
    cum = torch.cumsum(controls, dim=-2) * dt  # [..., T, 2] inclusive
    excl = cum - controls * dt
    return state0[..., None, 2] + excl[..., 0], state0[..., None, 3] + excl[..., 1]


def _displacements(heading: Tensor, speed: Tensor, controls: Tensor, dt: float, order: int = 1):
    """Per-step displacement ``[..., T, 2]`` plus ``cos, sin`` of the start heading and the moments."""
    c, s = torch.cos(heading), torch.sin(heading)
    m = _moments(controls[..., 0] * dt, order)
    a = controls[..., 1]
    re = dt * (speed * m[0][0] + a * dt * m[1][0])
    im = dt * (speed * m[0][1] + a * dt * m[1][1])
    return _rotate(re, im, c, s), c, s, m


def unicycle_rollout(state0: Tensor, controls: Tensor, dt: float) -> Tensor:
    """Integrate ``controls [..., T, 2]`` from ``state0 [..., 4]``: states after each step
    ``[..., T, 4]`` (heading not wrapped). Leading dims of ``state0`` broadcast against those
    of ``controls``."""
    state0 = state0.expand(*controls.shape[:-2], 4)
    heading, speed = _start_of_step(state0, controls, dt)
    disp, _, _, _ = _displacements(heading, speed, controls, dt)
    xy = state0[..., None, :2] + torch.cumsum(disp, dim=-2)
    next_heading = heading + controls[..., 0] * dt
    next_speed = speed + controls[..., 1] * dt
    return torch.cat((xy, next_heading[..., None], next_speed[..., None]), -1)


def _jacobian_columns(state0: Tensor, controls: Tensor, dt: float) -> tuple[Tensor, Tensor, Tensor]:
    """States ``[..., T, 4]`` and the position Jacobian columns ``d p_k / d rate_s`` and
    ``d p_k / d accel_s``, each ``[..., T(k), T(s), 2]`` (zero for ``s > k``)."""
    state0 = state0.expand(*controls.shape[:-2], 4)
    T = controls.shape[-2]
    heading, speed = _start_of_step(state0, controls, dt)
    disp, c, s, m = _displacements(heading, speed, controls, dt, order=2)
    a = controls[..., 1]
    xy = state0[..., None, :2] + torch.cumsum(disp, dim=-2)  # [..., T, 2] position after step k
    states = torch.cat((xy, (heading + controls[..., 0] * dt)[..., None], (speed + a * dt)[..., None]), -1)

    # own-step derivatives [..., T(s), 2]
    d_disp_dw = _rotate(dt * dt * (speed * m[1][0] + a * dt * m[2][0]), dt * dt * (speed * m[1][1] + a * dt * m[2][1]), c, s)
    d_disp_dw = torch.stack((-d_disp_dw[..., 1], d_disp_dw[..., 0]), -1)  # times i
    d_disp_da = _rotate(dt * dt * m[1][0], dt * dt * m[1][1], c, s)
    g_speed = _rotate(dt * m[0][0], dt * m[0][1], c, s)  # d disp_r / d speed_r
    cum_g_speed = torch.cumsum(g_speed, dim=-2)

    # later-step effects [..., T(k), T(s), 2]
    rel = xy[..., :, None, :] - xy[..., None, :, :]  # p_k - p_s
    later_w = dt * torch.stack((-rel[..., 1], rel[..., 0]), -1)
    later_a = dt * (cum_g_speed[..., :, None, :] - cum_g_speed[..., None, :, :])
    causal = torch.ones(T, T, dtype=controls.dtype, device=controls.device).tril()[:, :, None]
    jw = (d_disp_dw[..., None, :, :] + later_w) * causal
    ja = (d_disp_da[..., None, :, :] + later_a) * causal
    return states, jw, ja


def unicycle_position_jacobian(state0: Tensor, controls: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Rollout and the Jacobian of positions w.r.t. controls.

    Returns ``states [..., T, 4]`` and ``jac [..., T, T, 2, 2]`` with ``jac[..., k, s, :, j] =
    d position_k / d control_s[j]`` (zero for ``s > k``). Exact derivatives of the closed-form
    step: a heading change at step ``s`` rotates the remaining path about the position where
    step ``s`` ends; a speed change adds ``dt M_0``-weighted displacement to every later step.
    """
    states, jw, ja = _jacobian_columns(state0, controls, dt)
    return states, torch.stack((jw, ja), -1)


def _covariance_from_columns(jw: Tensor, ja: Tensor, control_scale_tril: Tensor) -> Tensor:
    l00 = control_scale_tril[..., None, :, 0, 0, None]  # [..., 1, T(s), 1]
    l10 = control_scale_tril[..., None, :, 1, 0, None]
    l11 = control_scale_tril[..., None, :, 1, 1, None]
    f0 = jw * l00 + ja * l10  # columns of J L, [..., T(k), T(s), 2]
    f1 = ja * l11
    pxx = (f0[..., 0] * f0[..., 0] + f1[..., 0] * f1[..., 0]).sum(-1)
    pyy = (f0[..., 1] * f0[..., 1] + f1[..., 1] * f1[..., 1]).sum(-1)
    pxy = (f0[..., 0] * f0[..., 1] + f1[..., 0] * f1[..., 1]).sum(-1)
    return torch.stack((torch.stack((pxx, pxy), -1), torch.stack((pxy, pyy), -1)), -2)


def linearised_position_covariance(jac: Tensor, control_scale_tril: Tensor) -> Tensor:
    """Per-step position covariance ``[..., T, 2, 2]`` of ``positions(controls)`` linearised at
    the mean controls, with independent control noise per step ``N(0, L_s L_s^T)``:
    ``P_k = sum_{s <= k} J_ks L_s L_s^T J_ks^T``. ``jac [..., T, T, 2, 2]`` from
    :func:`unicycle_position_jacobian`, ``control_scale_tril [..., T, 2, 2]`` (lower)."""
    return _covariance_from_columns(jac[..., 0], jac[..., 1], control_scale_tril)


def _joint_covariance_from_columns(jw: Tensor, ja: Tensor, control_scale_tril: Tensor) -> Tensor:
    """``A A^T [..., 2T, 2T]`` with ``A = J L`` the Jacobian of the positions with respect to
    the standard-normal control noise, time-major (row ``2k + d``: coordinate ``d`` of the
    position after step ``k``; column ``2s + c``: noise ``c`` of step ``s``)."""
    l00 = control_scale_tril[..., None, :, 0, 0, None]
    l10 = control_scale_tril[..., None, :, 1, 0, None]
    l11 = control_scale_tril[..., None, :, 1, 1, None]
    f0 = jw * l00 + ja * l10  # [..., T(k), T(s), 2(d)]
    f1 = ja * l11
    T = f0.shape[-2]
    a = torch.stack((f0, f1), -1).transpose(-3, -2).reshape(*f0.shape[:-3], 2 * T, 2 * T)  # [..., (k, d), (s, c)]
    a = a.to(torch.promote_types(a.dtype, torch.float64))  # its smallest eigenvalues are the floor's: keep them
    return a @ a.transpose(-1, -2)


def unicycle_position_gaussian(state0: Tensor, control_mean: Tensor, control_scale_tril: Tensor, dt: float,
                               joint: bool = False) -> tuple[Tensor, ...]:
    """Mean rollout ``states [..., T, 4]`` and linearised position covariance ``[..., T, 2, 2]``
    for controls ``N(control_mean [..., T, 2], L L^T)``, ``L = control_scale_tril [..., T, 2, 2]``
    (the same as :func:`unicycle_position_jacobian` + :func:`linearised_position_covariance`,
    without materialising the 2 x 2 Jacobian blocks). With ``joint`` also the joint covariance
    of all the positions ``[..., 2T, 2T]`` (time-major; ``Cov(p_k, p_j) = sum_{s <= min(k, j)}
    J_ks L_s L_s^T J_js^T``; its diagonal blocks are the per-step covariances), in float64: a
    float32 rounding of its entries would move its smallest eigenvalues, the independent
    per-step floor a predictor adds, by a tenth)."""
    states, jw, ja = _jacobian_columns(state0, control_mean, dt)
    cov = _covariance_from_columns(jw, ja, control_scale_tril)
    if joint:
        return states, cov, _joint_covariance_from_columns(jw, ja, control_scale_tril)
    return states, cov


def scale_tril_2d(log_sigma: Tensor, rho: Tensor) -> Tensor:
    """Lower Cholesky factor ``[..., 2, 2]`` of a 2-D Gaussian with std ``exp(log_sigma
    [..., 2])`` and correlation ``rho [...]``."""
    s = log_sigma.exp()
    zero = torch.zeros_like(rho)
    row0 = torch.stack((s[..., 0], zero), -1)
    row1 = torch.stack((rho * s[..., 1], torch.sqrt(1.0 - rho * rho) * s[..., 1]), -1)
    return torch.stack((row0, row1), -2)


__all__ = [
    "unicycle_step",
    "unicycle_rollout",
    "unicycle_position_jacobian",
    "scale_tril_2d",
    "linearised_position_covariance",
    "unicycle_position_gaussian",
]
