"""A policy saves and loads itself (``save_pretrained`` / ``from_pretrained``), on real files:
bit-identical behaviour after a round trip, training checkpoints as pretrained folders, folders
of the previous format, clear errors, crash safety, and evaluation / serving without training.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch
from safetensors.torch import load_file, save_file
from tensordict import NonTensorStack, TensorDict

from recat_rl import keys
from recat_rl.baselines.diffusion_policy.policy import DiffusionPolicy
from recat_rl.envs import make_env
from recat_rl.modules.configuration import PolicyConfig
from recat_rl.modules.policy import ChunkedPolicy, ReCATPolicy
from recat_rl.modules.pretrained import (
    CONFIG,
    EMA_WEIGHTS,
    WEIGHTS,
    CheckpointError,
    read_weights,
    save_weights,
)
from recat_rl.training.config import TrainConfig
from recat_rl.training.imitation import load_policy
from recat_rl.training.trainer import Trainer

SIZE, T = 32, 6  # the tiny preset's cameras; rollout steps
STATS = {
    "mean": torch.linspace(-0.2, 0.3, 8),
    "std": torch.linspace(0.05, 0.4, 8),
    "min": torch.full((8,), -1.5),
    "max": torch.linspace(0.5, 2.0, 8),
}
CONFIGS = {
    "recat": {},
    "no_memory": {"memory.kind": "none"},
    "gated_retrieval": {"memory.kind": "gated_retrieval", "memory.retrieval_every": 2},
    "short_history": {"memory.kind": "short_history", "memory.history_stride": 2},
    "dp": {"policy": "diffusion", "memory.kind": "none"},
    "dp_h": {"policy": "diffusion", "memory.kind": "short_history", "memory.history_window": 2},
}
# the tiny recat policy's config.json as the previous format wrote it (runs/demo/count/recat)
OLD_CONFIG = {
    "policy": "recat",
    "preset": "tiny",
    "memory": "recat",
    "memory_rule": "mamba2",
    "memory_blocks": 6,
    "d_state": None,
    "conditioning": "cross_attention",
    "memory_dropout": 0.0,
    "frame_encoder": None,
    "history_window": 8,
    "history_stride": 3,
    "retrieval_capacity": 32,
    "retrieval_every": 10,
    "action_dim": 8,
    "state_dim": 8,
    "cameras": ["side", "wrist"],
    "image_size": 32,
    "execute": 4,
    "num_steps": 4,
    "decoder_steps": 32,
    "normalization": "mean_std",
}


def build(name: str, seed: int = 0) -> ChunkedPolicy:
    torch.manual_seed(seed)
    policy = PolicyConfig(preset="tiny").override(CONFIGS[name]).build()
    policy.set_normalization(STATS)
    return policy.eval()


def episodes(B: int = 2, T: int = 8) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    td = TensorDict(
        {
            **{
                keys.image(c): torch.randint(
                    0, 256, (B, T, 3, SIZE, SIZE), dtype=torch.uint8, generator=g
                )
                for c in ("side", "wrist")
            },
            keys.STATE: torch.randn(B, T, 8, generator=g),
            keys.ACTION: 0.3 * torch.randn(B, T, 8, generator=g),
            keys.IS_INIT: torch.zeros(B, T, 1, dtype=torch.bool),
        },
        batch_size=[B, T],
    )
    td[keys.IS_INIT][:, 0] = True
    td[keys.IS_INIT][1, T // 2] = True
    td["language_instruction"] = NonTensorStack.from_list([["two scoops"] * T] * B)
    return td


def rollout(policy: ChunkedPolicy, seed: int = 3) -> TensorDict:
    env = make_env("count", image_size=SIZE, max_steps=T)
    env.append_transform(policy.make_tensordict_primer())
    env.set_seed(0)
    policy.seed(seed)
    with torch.no_grad():
        out = env.rollout(T, policy)
    env.close()
    return out


def same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Bit-equal, NaN where NaN (unset statistics are NaN)."""
    return torch.equal(a.isnan(), b.isnan()) and torch.equal(a.nan_to_num(7.0), b.nan_to_num(7.0))


def assert_same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    """Same parameters and buffers (persistent or not), bit for bit, NaN where NaN."""
    for kind in ("named_parameters", "named_buffers"):
        ta, tb = dict(getattr(a, kind)()), dict(getattr(b, kind)())
        assert ta.keys() == tb.keys(), kind
        for key in ta:
            assert same(ta[key], tb[key]), key


@pytest.mark.parametrize("name", list(CONFIGS))
def test_a_saved_policy_acts_and_learns_bit_for_bit_like_the_original(name, tmp_path):
    policy = build(name)
    folder = policy.save_pretrained(tmp_path / "policy")
    assert sorted(p.name for p in folder.iterdir()) == [CONFIG, WEIGHTS]
    assert json.loads((folder / CONFIG).read_text()) == policy.config.to_dict()
    family = DiffusionPolicy if CONFIGS[name].get("policy") == "diffusion" else ReCATPolicy
    loaded = family.from_pretrained(folder)
    assert type(loaded) is family and not loaded.training
    assert loaded.config == policy.config
    assert loaded.normalizer.mode == policy.normalizer.mode and loaded.normalizer.fitted
    assert_same_state(loaded, policy)
    batch = episodes()
    losses = [p.loss(batch.clone(), torch.Generator().manual_seed(5)) for p in (policy, loaded)]
    assert torch.equal(losses[0], losses[1])
    a, b = rollout(policy), rollout(loaded)
    assert torch.equal(a[keys.ACTION], b[keys.ACTION])
    assert torch.equal(a[keys.ACTION_CHUNK], b[keys.ACTION_CHUNK])
    # saving the loaded policy writes the same files
    again = loaded.save_pretrained(tmp_path / "again")
    assert (again / CONFIG).read_bytes() == (folder / CONFIG).read_bytes()
    first, second = load_file(folder / WEIGHTS), load_file(again / WEIGHTS)
    assert first.keys() == second.keys()
    assert all(same(first[k], second[k]) for k in first)


def test_tied_tensors_are_stored_once(tmp_path):
    policy = build("recat")
    state = policy.state_dict()
    folder = policy.save_pretrained(tmp_path / "p")
    stored = load_file(folder / WEIGHTS)
    # the encoder is policy.encoder and policy.module[0]: one copy on disk
    assert "module.0.camera_embed" in stored and "encoder.camera_embed" not in stored
    distinct = {t.untyped_storage().data_ptr() for t in state.values()}
    assert len(stored) == len(distinct) < len(state)
    restored = read_weights(folder / WEIGHTS)  # every name back, tied ones as one tensor
    assert restored.keys() == state.keys()
    assert restored["encoder.camera_embed"] is restored["module.0.camera_embed"]


def test_from_pretrained_refuses_a_folder_of_another_family(tmp_path):
    dp = build("dp").save_pretrained(tmp_path / "dp")
    recat = build("recat").save_pretrained(tmp_path / "recat")
    with pytest.raises(
        CheckpointError, match=r"dp/config\.json: describes a DiffusionPolicy, not a ReCATPolicy"
    ):
        ReCATPolicy.from_pretrained(dp)
    with pytest.raises(
        CheckpointError, match=r"recat/config\.json: describes a ReCATPolicy, not a DiffusionPolicy"
    ):
        DiffusionPolicy.from_pretrained(recat)
    assert type(ChunkedPolicy.from_pretrained(dp)) is DiffusionPolicy


def test_bad_folders_are_clear_errors_naming_the_file_and_the_key(tmp_path):
    folder = build("recat").save_pretrained(tmp_path / "p")
    good = read_weights(folder / WEIGHTS)

    def fails(match: str, path=folder) -> None:
        with pytest.raises(CheckpointError, match=match):
            ReCATPolicy.from_pretrained(path)

    fails(r"nowhere: does not exist", tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    fails(r"empty/config\.json: missing \(expected a pretrained folder", tmp_path / "empty")
    key = next(k for k, v in good.items() if v.ndim == 2)
    save_weights({k: v for k, v in good.items() if k != key}, folder / WEIGHTS)
    fails(rf"p/model\.safetensors: missing tensors \['{key}'")
    save_weights({**good, "module.9.extra": torch.zeros(1)}, folder / WEIGHTS)
    fails(r"p/model\.safetensors: unexpected tensors \['module\.9\.extra'\]")
    save_weights({**good, key: torch.zeros(3, *good[key].shape)}, folder / WEIGHTS)
    fails(rf"p/model\.safetensors: tensor '{key}' is torch\.float32 \[3, .*the ReCATPolicy expects")
    save_weights({**good, key: good[key].double()}, folder / WEIGHTS)
    fails(rf"tensor '{key}' is torch\.float64")
    (folder / WEIGHTS).write_bytes((folder / WEIGHTS).read_bytes()[:1000])
    fails(r"p/model\.safetensors: not a readable safetensors file")
    (folder / WEIGHTS).unlink()
    fails(r"p/model\.safetensors: missing \(the folder has config\.json but no weights\)")
    save_weights(good, folder / WEIGHTS)
    config = json.loads((folder / CONFIG).read_text())
    (folder / CONFIG).write_text(json.dumps({**config, "colour": "red"}))
    fails(r"p/config\.json: not a policy configuration this version of recat_rl builds .*colour")
    (folder / CONFIG).write_text("{not json")
    fails(r"p/config\.json: invalid JSON")
    (folder / CONFIG).write_text(json.dumps(config))
    assert isinstance(ReCATPolicy.from_pretrained(folder), ReCATPolicy)  # repaired: loads


def test_save_replaces_a_pretrained_folder_whole_and_nothing_else(tmp_path):
    a, b = build("recat", seed=0), build("no_memory", seed=1)
    target = a.save_pretrained(tmp_path / "p")
    b.save_pretrained(target)  # a folder of another configuration is replaced whole
    assert_same_state(ChunkedPolicy.from_pretrained(target), b)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]  # no temporary left
    (target / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"p exists and is not a pretrained folder .*notes\.txt"):
        a.save_pretrained(target)
    assert (target / "notes.txt").read_text() == "mine"
    assert_same_state(ChunkedPolicy.from_pretrained(target), b)
    with pytest.raises(ValueError, match="has no .config to save; build it with PolicyConfig"):
        ReCATPolicy.from_preset("tiny", cameras=("side",)).save_pretrained(tmp_path / "q")


SAVER = """
import sys, torch
from recat_rl.modules.configuration import PolicyConfig
policies = []
for seed, execute in ((0, 4), (1, 2)):
    torch.manual_seed(seed)
    policies.append(PolicyConfig(preset="tiny").override({"decoder.execute": execute}).build())
for i in range(10**6):
    policies[i % 2].save_pretrained(sys.argv[1])
    print(i, flush=True)
"""


def test_a_save_killed_at_any_time_leaves_the_old_or_the_new_folder(tmp_path):
    target = tmp_path / "p"
    expected = {}
    for seed, execute in ((0, 4), (1, 2)):
        torch.manual_seed(seed)
        expected[execute] = (
            PolicyConfig(preset="tiny").override({"decoder.execute": execute}).build()
        )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    for kill_after, delay in ((2, 0.0), (3, 0.017)):
        proc = subprocess.Popen(
            [sys.executable, "-c", SAVER, str(target)], stdout=subprocess.PIPE, env=env
        )
        for _ in range(kill_after):
            assert proc.stdout.readline(), "the saver died"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        if target.exists():  # else killed between the two renames: the next save repairs it
            loaded = ChunkedPolicy.from_pretrained(target)
            assert_same_state(loaded, expected[loaded.config.decoder.execute])
        expected[4].save_pretrained(target)  # and a later save succeeds, cleaning up
        assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]


def write_old_run(run, policy: ChunkedPolicy, ema: ChunkedPolicy) -> None:
    """A run folder as the previous ``save_checkpoint`` wrote it: every state-dict name stored
    (tied tensors as copies), the flat ``config.json``, trainer state beside."""
    step = run / "checkpoints" / "step_3"
    step.mkdir(parents=True)
    for module, name in ((policy, WEIGHTS), (ema, EMA_WEIGHTS)):
        save_file({k: v.clone().contiguous() for k, v in module.state_dict().items()}, step / name)
    (step / CONFIG).write_text(json.dumps(OLD_CONFIG, indent=1))
    (step / "train_config.json").write_text(json.dumps({"steps": 3}))
    torch.save({"step": 3, "ema_on": True, "extra_on": False}, step / "trainer_state.pt")
    (run / "checkpoints" / "latest").write_text("step_3\n")


def test_run_folders_of_the_previous_format_still_load(tmp_path):
    torch.manual_seed(0)
    policy = PolicyConfig.from_dict(OLD_CONFIG).build()
    policy.set_normalization(STATS)
    torch.manual_seed(1)
    ema = PolicyConfig.from_dict(OLD_CONFIG).build()
    ema.set_normalization(STATS)
    write_old_run(tmp_path / "run", policy, ema)
    assert_same_state(ReCATPolicy.from_pretrained(tmp_path / "run"), policy)
    assert_same_state(ReCATPolicy.from_pretrained(tmp_path / "run", ema=True), ema)
    assert_same_state(load_policy(tmp_path / "run"), ema)  # the EMA weights when present
    assert_same_state(load_policy(tmp_path / "run" / "checkpoints" / "step_3", ema=False), policy)
    # the oldest config.json files gave memory as a bool
    config = tmp_path / "run" / "checkpoints" / "step_3" / CONFIG
    config.write_text(json.dumps({**OLD_CONFIG, "memory": True}))
    assert_same_state(load_policy(tmp_path / "run", ema=False), policy)
    (tmp_path / "run" / "checkpoints" / "latest").unlink()
    with pytest.raises(CheckpointError, match=r"run/checkpoints/latest: missing"):
        load_policy(tmp_path / "run")


def test_a_training_checkpoint_is_a_pretrained_folder_with_the_trainer_state_on_top(tmp_path):
    policy = build("recat").train()
    cfg = TrainConfig(
        steps=2, warmup_steps=1, lr=1e-2, ema_decay=0.5, out_dir=str(tmp_path), device="cpu"
    )
    batch = episodes()
    trainer = Trainer(
        policy, policy.loss, lambda step, g: batch, cfg, model_config=policy.config.to_dict()
    )
    summary = trainer.fit()
    step = tmp_path / "checkpoints" / "step_2"
    assert summary["checkpoint"] == str(step)
    assert {CONFIG, WEIGHTS, EMA_WEIGHTS} <= {p.name for p in step.iterdir()}
    assert_same_state(ReCATPolicy.from_pretrained(step), trainer.model)
    assert_same_state(ReCATPolicy.from_pretrained(tmp_path, ema=True), trainer.ema_model)
    pairs = zip(trainer.model.parameters(), trainer.ema_model.parameters(), strict=True)
    assert any(not torch.equal(a, b) for a, b in pairs)  # the EMA weights are others


def test_evaluation_and_serving_load_policies_without_importing_training():
    code = textwrap.dedent(
        """
        import sys
        import recat_rl.evaluation, recat_rl.evaluation.cli, recat_rl.evaluation.evaluate
        import recat_rl.serving, recat_rl.serving.cli, recat_rl.serving.server, recat_rl.cli
        loaded = sorted(m for m in sys.modules if m.split(".")[:2] == ["recat_rl", "training"])
        print(loaded)
        assert not loaded, loaded
        """
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_a_normalization_mode_set_after_building_is_saved(tmp_path):
    """``set_normalization(stats, mode=...)`` after ``build()`` reaches ``config.json``: the
    loaded policy un-normalizes with the same mode (not the one it was built with)."""
    policy = PolicyConfig(preset="tiny").build()
    stats = {"min": -torch.ones(8), "max": torch.ones(8), "mean": torch.zeros(8),
             "std": torch.ones(8)}  # fmt: skip
    policy.set_normalization(stats, mode="min_max")
    loaded = ChunkedPolicy.from_pretrained(policy.save_pretrained(tmp_path / "p"))
    assert loaded.normalizer.mode == "min_max" == loaded.config.normalization
