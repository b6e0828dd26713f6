"""The one policy configuration: presets and explicit fields, validation, JSON and the flat
``config.json`` of older runs, the CLI through tyro, METHODS' nested overrides, and the paper
configuration (frozen pretrained SigLIP / T5 backbones with LoRA) trained through the CLI."""

from __future__ import annotations

import json
import re

import pytest
import torch
import tyro

from recat_rl.cli import main
from recat_rl.data.collect import CollectConfig, collect
from recat_rl.modules.configuration import (
    PRESETS,
    DecoderConfig,
    EncoderConfig,
    MemoryConfig,
    PolicyConfig,
)
from recat_rl.training.cli import preset_default
from recat_rl.training.imitation import ImitationConfig
from recat_rl.training.methods import METHODS, method_config
from test_encoder import pretrained_dirs  # noqa: F401  (the fixture: tiny SigLIP, CLIP, T5)


def cli(*argv: str) -> PolicyConfig:
    """The policy configuration ``recat-rl train argv`` resolves to."""
    args = list(argv)
    return tyro.cli(ImitationConfig, default=preset_default(args), args=args).policy


def test_a_preset_fills_every_size_and_a_given_field_wins():
    for name, preset in PRESETS.items():
        cfg = PolicyConfig(preset=name)
        assert cfg.encoder == preset.encoder and cfg.decoder == preset.decoder
        assert cfg.memory == preset.memory
    cfg = PolicyConfig(preset="paper", memory=MemoryConfig(max_context=8192, d_state=64))
    assert (cfg.memory.max_context, cfg.memory.d_state, cfg.memory.head_dim) == (8192, 64, 64)
    assert cfg.encoder.width == 768 and cfg.decoder.num_heads == 12
    with pytest.raises(ValueError, match="encoder.width: unset, and preset=None gives no value"):
        PolicyConfig(preset=None)
    tiny = PRESETS["tiny"]
    given = PolicyConfig(
        preset=None, encoder=tiny.encoder, memory=tiny.memory, decoder=tiny.decoder
    )
    assert given.to_dict() == {**PolicyConfig(preset="tiny").to_dict(), "preset": None}


def test_the_model_width_is_written_once_and_shared():
    cfg = PolicyConfig(preset="tiny", encoder=EncoderConfig(width=32), cameras=("side",))
    policy = cfg.build()
    assert policy.encoder.out_dim == policy.memory.mixer.d_model == 32
    assert policy.decoder.cond_dim == policy.decoder.memory_dim == policy.decoder.d_model == 32
    wide = PolicyConfig(preset="tiny", decoder=DecoderConfig(width=48)).build().decoder
    assert (wide.d_model, wide.cond_dim) == (48, 64)
    with pytest.raises(ValueError, match="memory.head_dim: expected a divisor of 60"):
        PolicyConfig(preset="tiny", encoder=EncoderConfig(width=30))
    with pytest.raises(ValueError, match="decoder.execute: expected at most decoder.horizon=16"):
        PolicyConfig(decoder=DecoderConfig(execute=17))


def test_max_context_reaches_the_attention_block():
    cfg = PolicyConfig(preset="tiny", memory=MemoryConfig(max_context=48), cameras=("side",))
    stack = cfg.build().memory.mixer
    attention = [
        m for m, rule in zip(stack.mixers, stack.layers, strict=True) if rule == "attention"
    ]
    assert [m.max_context for m in attention] == [48]


def test_to_dict_and_from_dict_round_trip_through_json():
    cfg = method_config("short_history", PolicyConfig(preset="tiny", cameras=("side",)))
    cfg = cfg.override({"encoder.pattern": ("mamba2", "bidirectional")})
    again = PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    with pytest.raises(ValueError, match=r"unknown fields \['memory.d_sate'\]"):
        PolicyConfig.from_dict({**cfg.to_dict(), "memory": {"d_sate": 3}})
    with pytest.raises(ValueError, match=r"unknown fields \['frobnicate'\]"):
        PolicyConfig.from_dict({"frobnicate": 1})


def test_old_flat_config_json_maps_to_the_nested_fields():
    # the config.json of runs/demo/count/recat/checkpoints/step_3000 (before the nesting)
    old = {
        "action_dim": 8, "cameras": ["side", "wrist"], "conditioning": "cross_attention",
        "d_state": None, "decoder_steps": 32, "execute": 4, "frame_encoder": None,
        "history_stride": 3, "history_window": 8, "image_size": 32, "memory": "recat",
        "memory_blocks": 6, "memory_dropout": 0.0, "memory_rule": "mamba2",
        "normalization": "mean_std", "num_steps": 4, "policy": "recat", "preset": "tiny",
        "retrieval_capacity": 32, "retrieval_every": 10, "state_dim": 8,
    }  # fmt: skip
    cfg = PolicyConfig.from_dict(old)
    assert cfg == PolicyConfig(
        preset="tiny",
        memory=MemoryConfig(history_stride=3),
        action_dim=8,
        state_dim=8,
        cameras=("side", "wrist"),
    )
    flat = {"preset": "tiny", "memory": "gru", "memory_blocks": 2, "d_state": 32, "execute": 2}
    cfg = PolicyConfig.from_dict(flat)
    assert (cfg.memory.kind, cfg.memory.num_blocks, cfg.memory.d_state) == ("gru", 2, 32)
    assert cfg.decoder.execute == 2
    new = PolicyConfig.from_dict({"preset": "tiny", "frame_encoder": "ssm", "decoder_steps": None})
    assert new.encoder.pattern == "ssm" and new.decoder.decoder_steps is None
    with pytest.raises(ValueError, match=r"unknown fields \['memory_blockz'\]"):
        PolicyConfig.from_dict({"preset": "tiny", "memory": "recat", "memory_blockz": 2})


def test_override_takes_dotted_keys_and_nested_dicts_and_names_unknown_fields():
    base = PolicyConfig(preset="tiny")
    dotted = base.override({"memory.kind": "none", "decoder.execute": 2})
    nested = base.override({"memory": {"kind": "none"}, "decoder": {"execute": 2}})
    assert dotted == nested and dotted.memory.kind == "none" and dotted.decoder.execute == 2
    with pytest.raises(ValueError, match="memory.rul: not a PolicyConfig field .*'memory.rule'"):
        base.override({"memory.rul": "mamba3"})


def test_methods_override_nested_fields():
    memory = MemoryConfig(max_context=77, history_stride=3, retrieval_every=5)
    base = PolicyConfig(preset="tiny", memory=memory, cameras=("side",))
    for name, changes in METHODS.items():
        cfg = method_config(name, base)
        for key, value in cfg.flat_dict().items():
            if key not in _dotted_keys(changes):
                assert value == base.flat_dict()[key], (name, key)
    assert method_config("depth2", base).memory.num_blocks == 2
    assert method_config("cond_adaln", base).decoder.conditioning == "adaln"


def _dotted_keys(changes: dict) -> set[str]:
    keys = set()
    for key, value in changes.items():
        keys |= {f"{key}.{k}" for k in value} if isinstance(value, dict) else {key}
    return keys


def test_cli_preset_first_then_explicit_fields_win():
    cfg = cli(
        "--policy.preset", "tiny", "--policy.memory.max-context", "4096",
        "--policy.memory.rule", "gated_deltanet2",
    )  # fmt: skip
    assert cfg.memory.max_context == 4096 and cfg.memory.rule == "gated_deltanet2"
    assert cfg.encoder.width == 64 and cfg.memory.d_state == 16
    paper = cli("--policy.encoder.num-heads", "8", "--policy.preset", "paper")
    small = cli()
    for part in ("encoder", "memory", "decoder"):  # every size is the paper's but the given one
        for key, value in getattr(PRESETS["paper"], part).__dict__.items():
            if value is not None and (part, key) != ("encoder", "num_heads"):
                assert getattr(getattr(paper, part), key) == value, (part, key)
    assert paper.encoder.num_heads == 8 and small.encoder.width == 128
    assert (
        cli("--policy.encoder.vision-backbone", "/m/siglip").encoder.vision_backbone == "/m/siglip"
    )


# -- the paper configuration: frozen pretrained backbones with LoRA, trained by the CLI --------------
SMALL_WIDTHS = [
    "--policy.encoder.width", "32", "--policy.encoder.num-heads", "2",
    "--policy.encoder.frame-layers", "2", "--policy.encoder.num-global", "4",
    "--policy.encoder.window", "2",
    "--policy.encoder.mixer-options", "mamba2", "d_state", "8", "head_dim", "16", "chunk_size", "8",
    "--policy.memory.num-blocks", "2", "--policy.memory.d-state", "8",
    "--policy.memory.head-dim", "16", "--policy.memory.num-heads", "2",
    "--policy.memory.max-context", "64",
    "--policy.decoder.num-blocks", "1", "--policy.decoder.num-heads", "2",
    "--policy.decoder.decoder-steps", "2",
]  # fmt: skip


def test_paper_preset_trains_with_frozen_pretrained_backbones_and_lora(
    pretrained_dirs,  # noqa: F811
    tmp_path,
    capsys,
):
    data, run = tmp_path / "demos", tmp_path / "run"
    cfg = CollectConfig(task="count", episodes=1, out=str(data), image_size=32, progress=False)
    collect(cfg)
    args = [
        "train", "--data", str(data), "--policy.preset", "paper",
        "--policy.encoder.vision-backbone", str(pretrained_dirs / "siglip"),
        "--policy.encoder.text-backbone", str(pretrained_dirs / "t5"),
        *SMALL_WIDTHS, "--train.steps", "2", "--train.batch-size", "1",
        "--train.warmup-steps", "1", "--train.out-dir", str(run),
    ]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    total, trainable = (int(n.replace(",", "")) for n in re.search(
        r"policy: ([\d,]+) parameters, ([\d,]+) trainable", out).groups())  # fmt: skip
    saved = json.loads((run / "run_config.json").read_text())["policy"]
    config = PolicyConfig.from_dict(saved)
    assert config.preset == "paper" and config.memory.max_context == 64
    assert config.decoder.horizon == 16 and config.encoder.vision_lora_rank == 16
    policy = config.build()
    enc = policy.encoder
    assert enc.vision_frozen and enc.text_frozen
    assert {p.shape[0] for n, p in enc.vision.named_parameters() if "lora_A" in n} == {16}
    assert {p.shape[0] for n, p in enc.text.named_parameters() if "lora_A" in n} == {8}
    backbone = [*enc.vision.named_parameters(), *enc.text.named_parameters()]
    lora = sum(p.numel() for n, p in backbone if "lora_" in n)
    frozen = sum(p.numel() for n, p in backbone if "lora_" not in n)
    rest = sum(p.numel() for p in policy.parameters()) - lora - frozen
    assert lora > 0 and frozen > lora
    assert (total, trainable) == (lora + frozen + rest, lora + rest) == policy.num_parameters()
    # what trained: the LoRA adapters moved, the frozen backbone weights did not
    from recat_rl.training.checkpoint import load_checkpoint

    weights = load_checkpoint(run).state_dict
    fresh = PolicyConfig.from_dict(saved)
    torch.manual_seed(0)
    initial = dict(fresh.build().named_parameters())
    moved = {n for n, p in initial.items() if not torch.equal(weights[n], p.detach())}
    assert any("lora_B" in n for n in moved)
    assert not any(("vision.model" in n or "text.model" in n) and "lora_" not in n for n in moved)
