"""Flow-matching helpers: tau sampling, the noisy interpolant, its target, the loss, Euler sampling.

Convention (docs/design.md, the paper's "Observation and memory conditioned Action Generation"):
noise ``X_0 ~ N(0, I)``, data ``A`` (a normalized action chunk ``[B, K, d_a]``), flow time
``tau in [0, 1]``,

    X_tau = (1 - tau) * X_0 + tau * A,        target velocity  dX_tau / dtau = A - X_0,

and the loss is ``|v(X_tau, tau) - (A - X_0)|^2`` averaged over the valid (unpadded) elements.
Sampling integrates ``dX/dtau = v(X, tau)`` from ``tau = 0`` (noise) to ``tau = 1`` (actions).
Every function is stateless; randomness comes only from the ``generator`` passed in.

Examples:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> actions = torch.randn(2, 16, 8, generator=g)
    >>> noise = torch.randn(2, 16, 8, generator=g)
    >>> tau = sample_tau(2, generator=g)
    >>> x = interpolate(noise, actions, tau)
    >>> float(flow_matching_loss(target_velocity(noise, actions), noise, actions))
    0.0
    >>> # the exact velocity field of one chunk carries the noise onto it in one Euler step
    >>> out = euler_sample(lambda x, tau: actions - noise, noise, num_steps=1)
    >>> torch.allclose(out, actions)
    True
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from recat_rl.ops._checks import check_shape

TAU_DISTRIBUTIONS = ("uniform", "beta")


def _gamma(
    concentration: float, n: int, generator: torch.Generator | None, device, dtype
) -> torch.Tensor:
    """``n`` samples of Gamma(concentration, 1) drawn from ``generator`` (Marsaglia-Tsang).

    ``torch.distributions`` cannot take a generator, so this draws normals and uniforms itself:
    for shape ``a >= 1`` with ``d = a - 1/3``, ``c = 1 / sqrt(9 d)``, accept ``d v`` where
    ``v = (1 + c x)^3 > 0`` and ``log u < x^2 / 2 + d - d v + d log v`` (``x ~ N(0, 1)``,
    ``u ~ U(0, 1)``; acceptance above 95%); for ``a < 1``, ``Gamma(a) = Gamma(a + 1) u^(1/a)``.
    """
    boost = concentration < 1
    a = concentration + 1 if boost else concentration
    d = a - 1 / 3
    c = 1 / (9 * d) ** 0.5
    out = torch.empty(n, device=device, dtype=torch.float64)
    todo = torch.ones(n, dtype=torch.bool, device=device)
    while bool(todo.any()):
        m = int(todo.sum())
        x = torch.randn(m, generator=generator, device=device, dtype=torch.float64)
        u = torch.rand(m, generator=generator, device=device, dtype=torch.float64)
        v = (1 + c * x) ** 3
        ok = (v > 0) & (u.log() < 0.5 * x**2 + d - d * v + d * v.clamp_min(1e-300).log())
        idx = todo.nonzero().squeeze(1)
        out[idx[ok]] = d * v[ok]
        todo[idx[ok]] = False
    if boost:
        u = torch.rand(n, generator=generator, device=device, dtype=torch.float64)
        out = out * u ** (1 / concentration)
    return out.to(dtype)


def sample_tau(
    batch: int,
    *,
    distribution: str = "uniform",
    alpha: float = 1.5,
    beta: float = 1.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Flow times ``tau [batch]`` for training.

    - ``"uniform"``: ``tau ~ U[0, 1)`` (the paper's choice).
    - ``"beta"``: pi0's schedule in this module's convention: ``tau = 1 - u`` with
      ``u ~ Beta(alpha, beta)``. pi0 runs time the other way (its ``t = 1`` is noise), so its
      ``t ~ Beta(1.5, 1)`` becomes ``1 - tau ~ Beta(alpha, beta)`` here; the defaults put more
      mass near ``tau = 0``, the noisy end, where denoising is hardest. Mean
      ``E[tau] = beta / (alpha + beta)`` (0.4 with the defaults); density of tau
      ``proportional to (1 - tau)^(alpha - 1) tau^(beta - 1)``. ``alpha, beta > 0``.

    Samples come from ``generator`` (the global generator when ``None``).

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> tau = sample_tau(100_000, distribution="beta", generator=g)
        >>> round(float(tau.mean()), 2), bool(((tau >= 0) & (tau <= 1)).all())
        (0.4, True)
    """
    if batch < 0:
        raise ValueError(f"batch: expected a non-negative int, got {batch}")
    dtype = dtype or torch.get_default_dtype()
    if distribution == "uniform":
        return torch.rand(batch, generator=generator, device=device, dtype=dtype)
    if distribution == "beta":
        if not (alpha > 0 and beta > 0):
            raise ValueError(f"alpha, beta: expected both > 0, got alpha={alpha}, beta={beta}")
        x = _gamma(alpha, batch, generator, device, torch.float64)
        y = _gamma(beta, batch, generator, device, torch.float64)
        return (y / (x + y)).to(dtype)  # 1 - x / (x + y), with x / (x + y) ~ Beta(alpha, beta)
    raise ValueError(
        f"distribution: unknown tau distribution {distribution!r}; expected one of "
        f"{list(TAU_DISTRIBUTIONS)}"
    )


def _check_pair(noise: torch.Tensor, actions: torch.Tensor) -> None:
    check_shape("actions", actions, (None, None, None), ("B", "K", "d_a"))
    check_shape("noise", noise, tuple(actions.shape), ("B", "K", "d_a"))


def interpolate(noise: torch.Tensor, actions: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """``X_tau = (1 - tau) * noise + tau * actions`` for ``noise, actions [B, K, d_a]``, ``tau [B]``.

    Examples:
        >>> import torch
        >>> x = interpolate(torch.zeros(1, 2, 1), torch.ones(1, 2, 1), torch.tensor([0.25]))
        >>> x.flatten().tolist()
        [0.25, 0.25]
    """
    _check_pair(noise, actions)
    check_shape("tau", tau, (actions.shape[0],), ("B",))
    t = tau.to(actions.dtype)[:, None, None]
    return (1 - t) * noise + t * actions


def target_velocity(noise: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """The regression target ``dX_tau / dtau = actions - noise`` (independent of tau)."""
    _check_pair(noise, actions)
    return actions - noise


def flow_matching_loss(
    velocity: torch.Tensor,
    noise: torch.Tensor,
    actions: torch.Tensor,
    pad_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean squared error ``|velocity - (actions - noise)|^2`` over the valid elements.

    ``velocity, noise, actions [B, K, d_a]``; ``pad_mask [B, K]`` bool, ``True`` where a chunk
    step is padding (it runs past the episode end). The mean is taken over all valid elements of
    the batch together (``sum / (valid steps * d_a)``); padded elements are selected out, so
    whatever they hold (even NaN) does not reach the loss or its gradient. A batch whose steps
    are all padded has no valid element: its loss is defined as ``0`` (with a zero gradient), not
    NaN.

    Examples:
        >>> import torch
        >>> v, a = torch.zeros(1, 2, 1), torch.tensor([[[1.0], [float("nan")]]])
        >>> float(flow_matching_loss(v, torch.zeros_like(a), a, torch.tensor([[False, True]])))
        1.0
        >>> float(flow_matching_loss(v, torch.zeros_like(a), a, torch.tensor([[True, True]])))
        0.0
    """
    _check_pair(noise, actions)
    check_shape("velocity", velocity, tuple(actions.shape), ("B", "K", "d_a"))
    err = (velocity - target_velocity(noise, actions)).pow(2)
    if pad_mask is None:
        return err.mean()
    check_shape("pad_mask", pad_mask, tuple(actions.shape[:2]), ("B", "K"))
    if pad_mask.dtype != torch.bool:
        raise ValueError(f"pad_mask: expected dtype torch.bool, got {pad_mask.dtype}")
    valid = ~pad_mask[..., None].expand_as(err)
    total = torch.where(valid, err, torch.zeros_like(err)).sum()
    return total / valid.sum().clamp_min(1)


def euler_sample(
    velocity_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    noise: torch.Tensor,
    num_steps: int,
) -> torch.Tensor:
    """Integrate ``dX/dtau = velocity_fn(X, tau)`` from ``X_0 = noise`` at ``tau = 0`` to ``tau = 1``.

    ``num_steps`` Euler steps of size ``dt = 1 / num_steps``:
    ``X_{i+1} = X_i + dt * velocity_fn(X_i, tau_i)`` with ``tau_i = i / num_steps`` given as a
    ``[B]`` tensor (``B = noise.shape[0]``). Returns ``X_1``, the same shape as ``noise``.

    Examples:
        >>> import torch
        >>> euler_sample(lambda x, tau: torch.ones_like(x), torch.zeros(2, 3), 4).tolist()
        [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]
    """
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps: expected an int >= 1, got {num_steps!r}")
    x = noise
    dt = 1.0 / num_steps
    for i in range(num_steps):
        tau = torch.full((x.shape[0],), i * dt, device=x.device, dtype=x.dtype)
        x = x + dt * velocity_fn(x, tau)
    return x
