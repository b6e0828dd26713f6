"""Every baseline and sweep of the paper's comparisons as named :class:`PolicyConfig` overrides.

``METHODS[name]`` is a dict of ``PolicyConfig`` overrides (``"memory.kind"`` keys or nested
dicts); :func:`method_config` applies it to a
base configuration (preset, cameras, action and state dimensions stay the base's), so that one
name selects one comparison:

* baselines: ``recat`` (the paper), ``no_memory``, ``short_history`` (8 frames at stride 10,
  the paper's DP-H / X-VLA-H window), ``lstm``, ``gru``, ``attention_only``,
  ``recurrent_only``, ``gated_retrieval`` (Gated Memory Policy style);
* update rules at matched parameters: ``rule_mamba3``, ``rule_gated_deltanet``,
  ``rule_gated_deltanet2`` (``recat`` is Mamba-2);
* capacity: ``depth2`` (2 memory blocks; ``recat`` has 6), ``dstate16`` .. ``dstate256``
  (the memory's Mamba-2 state size; the presets': tiny 16, small 32, paper 128);
* memory-to-action conditioning: ``cond_late_fusion``, ``cond_adaln``, ``cond_scale``,
  ``cond_gate``, ``cond_dropout`` (memory dropout 0.3 on every-block cross-attention; ``recat``
  is every-block cross-attention);
* frame encoder: ``encoder_transformer``, ``encoder_ssm`` (``recat`` is the hybrid).

* Diffusion Policy (Chi et al.): ``diffusion_policy`` (DP) and ``diffusion_policy_h`` (DP-H,
  with the short history above).

``python -m recat_rl.training.methods [preset ...]`` prints every method's parameter counts
(total and memory; default presets ``tiny`` and ``small``).

Examples:
    >>> from recat_rl.modules.configuration import PolicyConfig
    >>> cfg = method_config("depth2", PolicyConfig(preset="tiny"))
    >>> cfg.memory.num_blocks, cfg.preset
    (2, 'tiny')
    >>> method_config("short_histroy", PolicyConfig())
    Traceback (most recent call last):
    ...
    ValueError: method: unknown 'short_histroy'; did you mean 'short_history'? (known: ...)
"""

from __future__ import annotations

import difflib
import sys

import torch

import recat_rl.baselines  # noqa: F401  (registers the baselines' memory kinds: lstm, gru, ...)
from recat_rl.modules.configuration import PolicyConfig

METHODS: dict[str, dict] = {
    "recat": {},
    "no_memory": {"memory.kind": "none"},
    "short_history": {
        "memory": {"kind": "short_history", "history_window": 8, "history_stride": 10}
    },
    "lstm": {"memory.kind": "lstm"},
    "gru": {"memory.kind": "gru"},
    "attention_only": {"memory.kind": "attention_only"},
    "recurrent_only": {"memory.kind": "recurrent_only"},
    "gated_retrieval": {"memory.kind": "gated_retrieval"},
    "rule_mamba3": {"memory.rule": "mamba3"},
    "rule_gated_deltanet": {"memory.rule": "gated_deltanet"},
    "rule_gated_deltanet2": {"memory.rule": "gated_deltanet2"},
    "depth2": {"memory.num_blocks": 2},
    **{f"dstate{n}": {"memory.d_state": n} for n in (16, 32, 64, 128, 256)},
    "cond_late_fusion": {"decoder.conditioning": "late_fusion"},
    "cond_adaln": {"decoder.conditioning": "adaln"},
    "cond_scale": {"decoder.conditioning": "scale"},
    "cond_gate": {"decoder.conditioning": "gate"},
    "cond_dropout": {"decoder.memory_dropout": 0.3},
    "encoder_transformer": {"encoder.pattern": "transformer"},
    "encoder_ssm": {"encoder.pattern": "ssm"},
    "diffusion_policy": {"policy": "diffusion", "memory.kind": "none"},
    "diffusion_policy_h": {"policy": "diffusion", "memory.kind": "short_history"},
}
"""Every method by name: overrides of :class:`PolicyConfig` fields, as ``"part.field"`` keys or
nested dicts (:meth:`PolicyConfig.override`)."""


def method_config(name: str, base: PolicyConfig | None = None) -> PolicyConfig:
    """``base`` (default ``PolicyConfig()``) with the overrides of ``METHODS[name]``; an
    unknown name is a ``ValueError`` that names the closest known one."""
    if name not in METHODS:
        close = difflib.get_close_matches(name, METHODS, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ValueError(f"method: unknown {name!r}; {hint}(known: {', '.join(METHODS)})")
    return (base or PolicyConfig()).override(METHODS[name])


def parameter_counts(preset: str = "tiny", **base) -> dict[str, dict[str, int]]:
    """``{method: {"total", "memory", "decoder"}}`` parameter counts of every method at
    ``preset`` (``base``: other ``PolicyConfig`` fields, e.g. ``cameras``)."""
    counts = {}
    for name in METHODS:
        torch.manual_seed(0)
        policy = method_config(name, PolicyConfig(preset=preset, **base)).build()
        part = getattr(policy, "memory", None)  # a DiffusionPolicy has no memory
        memory = 0 if part is None else sum(p.numel() for p in part.parameters())
        counts[name] = {
            "total": policy.num_parameters()[0],
            "memory": memory,
            "decoder": policy.decoder.num_parameters()[0],
        }
    return counts


def main(argv: list[str] | None = None) -> None:
    """``python -m recat_rl.training.methods [preset ...]``: print the parameter table."""
    presets = (argv if argv is not None else sys.argv[1:]) or ["tiny", "small"]
    tables = {p: parameter_counts(p) for p in presets}
    print("| method | " + " | ".join(f"{p} total | {p} memory" for p in presets) + " |")
    print("|---|" + "---:|" * (2 * len(presets)))
    for name in METHODS:
        cells = [f"{tables[p][name]['total']:,} | {tables[p][name]['memory']:,}" for p in presets]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
