"""The kernel dispatch seam (``recat_rl.ops.backends``) on a machine without CUDA and without
fla / mamba_ssm: ``"torch"`` runs, an explicit fast backend is refused with the reason, the
environment variable is honoured, and the varlen packing that carries resets to the fast
kernels reproduces the resets exactly (checked with the torch kernel per piece)."""

from __future__ import annotations

import itertools

import pytest
import torch

from recat_rl.ops.backends import (
    ENV_VAR,
    PREFERENCE,
    BackendUnavailableError,
    backend_report,
    missing,
    resolve_backend,
)
from recat_rl.ops.backends.varlen import Varlen
from recat_rl.ops.gated_delta_rule import gated_delta_rule_chunked
from recat_rl.ops.ssd import ssd_chunked
from test_reference_rules import make_case, max_rel, resets, run_chunked

CPU = torch.zeros(1)
FAST = [(rule, b) for rule, bs in PREFERENCE.items() for b in bs if b not in ("torch", "sdpa")]


@pytest.fixture
def env(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    return monkeypatch


def test_auto_is_torch_without_cuda(env):
    assert {resolve_backend(rule, None, CPU) for rule in PREFERENCE} == {"torch"}
    assert set(backend_report("cpu").values()) == {"torch"}


@pytest.mark.parametrize("rule,backend", FAST)
def test_an_unavailable_fast_backend_is_refused_with_the_reason(env, rule, backend):
    with pytest.raises(BackendUnavailableError, match=f"backend '{backend}' cannot run {rule}"):
        resolve_backend(rule, backend, CPU)
    reason = missing(backend, rule)
    if reason is not None:  # not installed here: the message says what to install
        assert "pip install" in reason


def test_kernels_take_the_backend_option(env):
    d = make_case("gated_deltanet", 9)[0]
    d = {k: v.float() for k, v in d.items()}
    o_torch, _ = gated_delta_rule_chunked(*d.values(), backend="torch")
    o_auto, _ = gated_delta_rule_chunked(*d.values())
    assert torch.equal(o_torch, o_auto)
    with pytest.raises(BackendUnavailableError, match="'fla' cannot run gated_deltanet"):
        gated_delta_rule_chunked(*d.values(), backend="fla")
    with pytest.raises(BackendUnavailableError, match="has no kernel for gated_deltanet"):
        gated_delta_rule_chunked(*d.values(), backend="mamba_ssm")
    with pytest.raises(BackendUnavailableError, match="unknown"):
        gated_delta_rule_chunked(*d.values(), backend="cuda")


def test_environment_variable(env):
    d, c, _ = make_case("ssd", 9)
    env.setenv(ENV_VAR, "torch")
    assert ssd_chunked(**d, **c)[0].dtype == torch.float64
    env.setenv(ENV_VAR, "mamba_ssm")
    with pytest.raises(BackendUnavailableError, match="'mamba_ssm' cannot run mamba2"):
        ssd_chunked(**d, **c)
    env.setenv(ENV_VAR, "fla, mamba2=torch")  # per-rule entries win over the default
    assert resolve_backend("mamba2", None, CPU) == "torch"
    with pytest.raises(BackendUnavailableError, match="'fla' has no kernel for mamba3"):
        resolve_backend("mamba3", None, CPU)
    assert resolve_backend("mamba3", "torch", CPU) == "torch"  # the option wins over the env
    env.setenv(ENV_VAR, "mamba9=torch")
    with pytest.raises(BackendUnavailableError, match="unknown rule 'mamba9'"):
        resolve_backend("mamba2", None, CPU)
    assert "error" in backend_report("cpu")["mamba2"]


@pytest.mark.parametrize("rule", ["ssd", "mamba3", "gated_deltanet", "gated_deltanet2"])
def test_varlen_pieces_reproduce_the_resets(rule):
    """What the fast adapters do -- cut the rows at their resets, pack the pieces into one
    batch-1 sequence, start each piece from its state, read the rows' final states -- run here
    with the torch kernel on each piece, against the chunked kernel with resets."""
    T = 40
    d, c, state = make_case(rule, T)
    reset = resets(T)
    y_ref, s_ref = run_chunked(rule, d, c, state, reset)
    vl = Varlen(reset)
    packed = {k: vl.pack(v) for k, v in d.items()}
    starts = [tuple(vl.initial(s)) for s in state]  # per state entry: a tuple of pieces
    bounds = vl.cu_seqlens.tolist()
    ys, finals = [], []
    for i, (a, b) in enumerate(itertools.pairwise(bounds)):
        piece = {k: v[:, a:b] for k, v in packed.items()}
        y, s = run_chunked(rule, piece, c, tuple(st[i][None] for st in starts), None)
        ys.append(y)
        finals.append(s)
    y = vl.unpack(torch.cat(ys, 1))
    assert max_rel(y, y_ref) <= 1e-12
    for j, s_row in enumerate(s_ref):
        per_piece = torch.cat([f[j] for f in finals])
        assert max_rel(vl.final(per_piece), s_row) <= 1e-12
