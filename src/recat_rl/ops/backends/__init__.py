"""One dispatch seam for the update-rule kernels: the same signature, a backend per call.

Every kernel of ``recat_rl.ops`` (``ssd_*``, ``mamba3_*``, ``gated_delta_rule*_*``) takes
``backend=`` and runs one of:

* ``"torch"``: this package's pure-PyTorch kernels. Always available, on every device; the
  ground truth the others are tested against.
* ``"fla"``: flash-linear-attention's Triton kernels (``mamba2`` through ``chunk_simple_gla``,
  ``gated_deltanet``, ``gated_deltanet2`` through ``chunk_gdn2``), CUDA only.
* ``"mamba_ssm"``: state-spaces/mamba's kernels (``mamba2``: ``mamba_chunk_scan_combined`` /
  ``selective_state_update``; ``mamba3``: ``mamba3_siso_combined`` / ``mamba3_siso_step``), CUDA.
* ``"sdpa"``: registered for the ``attention`` rule (``torch.nn.functional`` attention); its
  kernel lives in :mod:`recat_rl.ops.causal_attention`, which resolves it here.

The choice, per call: the ``backend`` argument if given, else the environment variable
``RECAT_RL_BACKEND``, else ``"auto"``. ``"auto"`` takes, for a CUDA tensor, the first installed
backend of the rule's :data:`PREFERENCE`, and ``"torch"`` otherwise. The variable holds one name
for every rule or ``rule=name`` pairs: ``RECAT_RL_BACKEND="auto,gated_deltanet=torch"``. A
choice that cannot run (unknown name, no kernel for the rule, package not installed, not a CUDA
tensor) raises :class:`BackendUnavailableError` saying why and what can run: nothing falls back
silently. The adapters (:mod:`~recat_rl.ops.backends.fla`, :mod:`~recat_rl.ops.backends.mamba_ssm`)
convert the state layouts and pass resets to the fast kernels (fla's ``cu_seqlens`` varlen path,
mamba_ssm's ``seq_idx`` or ``cu_seqlens``); the modules never see a library's layout.

Examples:
    >>> import torch
    >>> resolve_backend("mamba2", None, torch.zeros(1))  # auto on a CPU tensor
    'torch'
    >>> resolve_backend("mamba3", "fla", torch.zeros(1))
    Traceback (most recent call last):
    ...
    recat_rl.ops.backends.BackendUnavailableError: backend 'fla' has no kernel for mamba3; mamba3 runs on: torch, mamba_ssm
"""

from __future__ import annotations

import functools
import importlib
import os

import torch

ENV_VAR = "RECAT_RL_BACKEND"
BACKENDS = ("torch", "fla", "mamba_ssm", "sdpa")
#: backends with a kernel for each rule, in the order ``"auto"`` tries them on CUDA
PREFERENCE: dict[str, tuple[str, ...]] = {
    "mamba2": ("mamba_ssm", "fla", "torch"),
    "mamba3": ("mamba_ssm", "torch"),
    "gated_deltanet": ("fla", "torch"),
    "gated_deltanet2": ("fla", "torch"),
    "attention": ("sdpa", "torch"),
}
#: what a backend needs importable, per rule (module, attribute)
REQUIREMENTS: dict[tuple[str, str], tuple[tuple[str, str], ...]] = {
    ("fla", "mamba2"): (
        ("fla.ops.simple_gla", "chunk_simple_gla"),
        ("fla.ops.simple_gla", "fused_recurrent_simple_gla"),
    ),
    ("fla", "gated_deltanet"): (
        ("fla.ops.gated_delta_rule", "chunk_gated_delta_rule"),
        ("fla.ops.gated_delta_rule", "fused_recurrent_gated_delta_rule"),
    ),
    ("fla", "gated_deltanet2"): (
        ("fla.ops.gdn2", "chunk_gdn2"),
        ("fla.ops.gdn2", "fused_recurrent_gdn2"),
    ),
    ("mamba_ssm", "mamba2"): (
        ("mamba_ssm.ops.triton.ssd_combined", "mamba_chunk_scan_combined"),
        ("mamba_ssm.ops.triton.selective_state_update", "selective_state_update"),
    ),
    ("mamba_ssm", "mamba3"): (
        ("mamba_ssm.ops.triton.mamba3.mamba3_siso_combined", "mamba3_siso_combined"),
        ("mamba_ssm.ops.triton.mamba3.mamba3_siso_step", "mamba3_siso_step"),
    ),
    ("sdpa", "attention"): (("torch.nn.functional", "scaled_dot_product_attention"),),
}
PACKAGES = {"fla": "flash-linear-attention>=0.5.1", "mamba_ssm": "mamba-ssm>=2.3.2"}
CUDA_ONLY = ("fla", "mamba_ssm")


class BackendUnavailableError(ValueError):
    """A backend was asked for that cannot run this kernel here."""


@functools.cache
def missing(backend: str, rule: str) -> str | None:
    """Why ``backend`` cannot provide ``rule``'s kernels in this environment (``None``: it can)."""
    if backend == "torch":
        return None
    for module, attr in REQUIREMENTS[(backend, rule)]:
        try:
            getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as e:  # also broken CUDA builds of the package
            hint = f" (pip install '{PACKAGES[backend]}')" if backend in PACKAGES else ""
            return f"{module}.{attr} cannot be imported: {e}{hint}"
    return None


def _requested(rule: str, backend: str | None) -> str:
    if backend is not None:
        return backend
    spec = os.environ.get(ENV_VAR, "").strip()
    choice = "auto"
    for item in filter(None, (s.strip() for s in spec.split(","))):
        name, sep, value = item.partition("=")
        if not sep:
            choice = name
        elif name not in PREFERENCE:
            raise BackendUnavailableError(
                f"{ENV_VAR}={spec!r}: unknown rule {name!r}; expected one of {sorted(PREFERENCE)}"
            )
        elif name == rule:
            return value
    return choice


def resolve_backend(rule: str, backend: str | None, like: torch.Tensor) -> str:
    """The backend that runs ``rule``'s kernel on tensors like ``like`` (see the module doc)."""
    if rule not in PREFERENCE:
        raise ValueError(f"rule: expected one of {sorted(PREFERENCE)}, got {rule!r}")
    name = _requested(rule, backend)
    on_cuda = like.device.type == "cuda"
    if name == "auto":
        usable = [b for b in PREFERENCE[rule] if b == "torch" or (on_cuda and not missing(b, rule))]
        return usable[0]
    if name not in BACKENDS:
        raise BackendUnavailableError(
            f"backend {name!r} is unknown; expected 'auto' or one of {', '.join(BACKENDS)}"
        )
    if name not in PREFERENCE[rule]:
        runs_on = ", ".join(b for b in BACKENDS if b in PREFERENCE[rule])
        raise BackendUnavailableError(
            f"backend {name!r} has no kernel for {rule}; {rule} runs on: {runs_on}"
        )
    reason = missing(name, rule)
    if reason is None and name in CUDA_ONLY and not on_cuda:
        reason = f"it runs on CUDA tensors only, got a {like.device.type} tensor"
    if reason is not None:
        raise BackendUnavailableError(
            f"backend {name!r} cannot run {rule} here: {reason}; 'torch' always can"
        )
    return name


def fast_kernel(rule: str, form: str, backend: str | None, like: torch.Tensor):
    """The adapter of the resolved backend for ``rule``'s ``form`` (``"chunked"`` / ``"step"``),
    or ``None`` when the resolved backend is ``"torch"`` (the caller runs its own code)."""
    name = resolve_backend(rule, backend, like)
    if name == "torch":
        return None
    module = importlib.import_module(f"recat_rl.ops.backends.{name}")
    return getattr(module, f"{rule}_{form}")


def backend_report(device: torch.device | str = "cpu") -> dict[str, str]:
    """For each rule, the backend its kernels run on for tensors on ``device`` (with the current
    environment), or the error an explicit choice gives.

    Examples:
        >>> backend_report("cpu")["gated_deltanet"]
        'torch'
    """
    like = torch.empty(0, device=device)
    report = {}
    for rule in PREFERENCE:
        try:
            report[rule] = resolve_backend(rule, None, like)
        except BackendUnavailableError as e:
            report[rule] = f"error: {e}"
    return report
