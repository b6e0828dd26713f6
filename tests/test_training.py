"""Trainer, schedule, checkpoints, resume, crash safety, DDP and logging, on real files.

A tiny MLP (with dropout, so that the global torch RNG matters) regresses a fixed linear map
from TensorDict batches drawn with the trainer's generator.

Run as a script (``torchrun ... tests/test_training.py ddp OUT``) this file is the DDP worker
launched by ``test_ddp_two_gloo_ranks_keep_identical_parameters``.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from tensordict import TensorDict
from torch import nn

from recat_rl.training import (
    CheckpointError,
    TrainConfig,
    Trainer,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    save_checkpoint,
)
from recat_rl.training.loggers import read_csv

D = 4
W_TRUE = torch.tensor([[1.0], [-2.0], [0.5], [3.0]])


class Tiny(nn.Module):
    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.net = nn.Sequential(nn.Linear(D, 16), nn.Tanh(), nn.Dropout(0.1), nn.Linear(16, 1))
        self.register_buffer("scale", torch.ones(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x) * self.scale


def batches(step: int, gen: torch.Generator) -> TensorDict:
    x = torch.randn(16, D, generator=gen)
    y = x @ W_TRUE + 0.01 * torch.randn(16, 1, generator=gen)
    return TensorDict({"x": x, "y": y}, [16])


def make_trainer(out_dir, seed: int = 0, fail_at: int | None = None, **overrides) -> Trainer:
    model = Tiny(seed)

    def loss_fn(td):
        return (model(td["x"]) - td["y"]).pow(2).mean()

    def draw(step, gen):
        if step == fail_at:
            raise KeyboardInterrupt(f"injected interruption before step {step + 1}")
        return batches(step, gen)

    options = dict(steps=6, lr=1e-2, warmup_steps=2, log_every=1, checkpoint_every=3, ema_decay=0.9)
    options.update(overrides)
    cfg = TrainConfig(out_dir=str(out_dir), device="cpu", **options)
    return Trainer(model, loss_fn, draw, cfg, model_config={"d": D, "hidden": 16})


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_loss_decreases_on_regression(tmp_path):
    summary = make_trainer(
        tmp_path, steps=150, lr=3e-2, warmup_steps=10, log_every=10, checkpoint_every=150
    ).fit()
    losses = [v for _, v in read_csv(tmp_path, "loss")]
    assert len(losses) == 15
    assert losses[-1] < 0.05 * losses[0], losses
    assert summary["loss"] == pytest.approx(losses[-1])


def test_schedule_warmup_then_cosine_to_floor(tmp_path):
    lr, warmup, steps, floor = 1e-2, 3, 11, 0.2
    make_trainer(tmp_path, steps=steps, lr=lr, warmup_steps=warmup, min_lr_ratio=floor).fit()
    rates = dict(read_csv(tmp_path, "lr"))
    assert sorted(rates) == list(range(1, steps + 1))
    assert rates[1] == pytest.approx(lr / 3)
    assert rates[2] == pytest.approx(2 * lr / 3)
    assert rates[3] == pytest.approx(lr)
    assert rates[7] == pytest.approx(lr * (floor + (1 - floor) * 0.5))  # half way down
    assert rates[5] == pytest.approx(lr * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi / 4))))
    assert rates[steps] == pytest.approx(lr * floor)
    decay = [rates[n] for n in range(warmup, steps + 1)]
    assert all(a > b for a, b in itertools.pairwise(decay))


def test_csv_logger_writes_logged_scalars(tmp_path):
    summary = make_trainer(tmp_path, steps=5, log_every=2, checkpoint_every=5).fit()
    folder = tmp_path / "logs" / "scalars"
    names = {"loss", "lr", "grad_norm", "steps_per_s"}
    assert {p.stem for p in folder.glob("*.csv")} == names
    for name in names:
        rows = read_csv(tmp_path, name)
        assert [s for s, _ in rows] == [2, 4, 5], name
        assert all(math.isfinite(v) and v > 0 for _, v in rows), name
        assert rows[-1][1] == pytest.approx(summary[name])


def test_resume_is_bit_identical_to_uninterrupted(tmp_path):
    full = make_trainer(tmp_path / "full")
    full.fit()
    full_rng = torch.get_rng_state()
    # interrupted while drawing the batch of step 5: steps 1-4 are logged, step 3 is saved
    part = make_trainer(tmp_path / "part", fail_at=4)
    with pytest.raises(KeyboardInterrupt):
        part.fit()
    assert latest_checkpoint(tmp_path / "part").name == "step_3"
    assert [s for s, _ in read_csv(tmp_path / "part", "loss")] == [1, 2, 3, 4]
    resumed = make_trainer(tmp_path / "part", seed=123)  # other init: everything comes from disk
    assert not torch.equal(resumed.model.net[0].weight, full.model.net[0].weight)
    summary = resumed.fit(resume=True)
    assert summary["step"] == 6
    for (name, a), b in zip(
        full.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    for (name, a), b in zip(
        full.ema_model.state_dict().items(), resumed.ema_model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), f"ema {name}"
    assert not torch.equal(full.ema_model.net[0].weight, full.model.net[0].weight)
    assert torch.equal(full.generator.get_state(), resumed.generator.get_state())
    assert torch.equal(torch.get_rng_state(), full_rng)  # dropout drew the same numbers
    assert read_csv(tmp_path / "part", "loss") == read_csv(tmp_path / "full", "loss")
    for name in ("model.safetensors", "ema.safetensors"):
        a = load_file(tmp_path / "full" / "checkpoints" / "step_6" / name)
        b = load_file(tmp_path / "part" / "checkpoints" / "step_6" / name)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    assert [p.name for p in list_checkpoints(tmp_path / "part")] == ["step_3", "step_6"]


def test_checkpoint_contents_and_keep_last(tmp_path):
    trainer = make_trainer(tmp_path, steps=4, checkpoint_every=1, keep_last=2)
    trainer.fit()
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_3", "step_4"]
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == "step_4"
    state_dict, config, state = load_checkpoint(tmp_path)
    assert config == {"d": D, "hidden": 16}
    assert state["step"] == 4 and state["world_size"] == 1
    assert state["train_config"] == TrainConfig.from_dict(state["train_config"]).to_dict()
    assert state["train_config"]["amp"] == "off" and state["train_config"]["device"] == "cpu"
    rebuilt = Tiny(seed=5)
    rebuilt.load_state_dict(state_dict)
    assert all(
        torch.equal(a, b)
        for a, b in zip(rebuilt.parameters(), trainer.model.parameters(), strict=True)
    )
    assert state["ema"].keys() == state_dict.keys()
    resolved = TrainConfig.from_dict(json.loads((tmp_path / "train_config.json").read_text()))
    assert resolved == trainer.config


def test_tied_weights_save_and_load(tmp_path):
    shared = torch.randn(3, 3)
    state = {"a.weight": shared, "b.weight": shared, "c": shared[0]}
    save_checkpoint(
        tmp_path, 1, model_state=state, model_config={}, train_config={}, trainer_state={}
    )
    loaded, _, _ = load_checkpoint(tmp_path)
    assert all(torch.equal(loaded[k], v) for k, v in state.items())
    stored = load_file(tmp_path / "checkpoints" / "step_1" / "model.safetensors")
    assert sorted(stored) == ["a.weight", "c"]  # the tied name once, the overlapping view a copy


SAVER = """
import os, sys, time, torch
from recat_rl.training.checkpoint import save_checkpoint
run = sys.argv[1]
weights = torch.arange(2_000_000, dtype=torch.float32)
common = dict(model_config={"n": 1}, train_config={}, trainer_state={})
save_checkpoint(run, 1, model_state={"w": weights}, **common)

def hang(tmp):
    open(os.path.join(run, "ready"), "w").write(str(tmp))
    time.sleep(60)

save_checkpoint(run, 2, model_state={"w": weights + 1}, before_publish=hang, **common)
"""


def test_sigkill_during_save_keeps_previous_checkpoint(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", SAVER, str(tmp_path)])
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "ready").exists():
            assert proc.poll() is None, "saver exited early"
            assert time.monotonic() < deadline, "saver never reached the publish point"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    half = tmp_path / "checkpoints" / ".tmp-step_2"
    assert (half / "model.safetensors").is_file()  # the new checkpoint was fully written ...
    assert (tmp_path / "checkpoints" / "latest").read_text().strip() == "step_1"  # ... not used
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_1"]
    state_dict, config, state = load_checkpoint(tmp_path)
    assert torch.equal(state_dict["w"], torch.arange(2_000_000, dtype=torch.float32))
    assert config == {"n": 1} and state["step"] == 1
    save_checkpoint(
        tmp_path,
        2,
        model_state={"w": torch.ones(1)},
        model_config={},
        train_config={},
        trainer_state={},
    )
    assert not half.exists()
    assert latest_checkpoint(tmp_path).name == "step_2"


def test_crash_before_publish_in_process(tmp_path):
    common = dict(model_config={}, train_config={}, trainer_state={})
    save_checkpoint(tmp_path, 1, model_state={"w": torch.zeros(2)}, **common)
    before = snapshot(tmp_path / "checkpoints" / "step_1")

    def crash(tmp):
        raise OSError("disk full (injected)")

    with pytest.raises(OSError, match="injected"):
        save_checkpoint(
            tmp_path, 2, model_state={"w": torch.ones(2)}, before_publish=crash, **common
        )
    assert latest_checkpoint(tmp_path).name == "step_1"
    assert snapshot(tmp_path / "checkpoints" / "step_1") == before
    assert torch.equal(load_checkpoint(tmp_path).state_dict["w"], torch.zeros(2))


def test_corrupt_or_missing_checkpoint_raises_and_overwrites_nothing(tmp_path):
    make_trainer(tmp_path, steps=2, checkpoint_every=1).fit()
    step = tmp_path / "checkpoints" / "step_2"
    model_file = step / "model.safetensors"
    good = model_file.read_bytes()
    model_file.write_bytes(good[:-7])
    before = snapshot(tmp_path)
    with pytest.raises(
        CheckpointError, match=r"step_2/model\.safetensors: not a readable safetensors"
    ):
        load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match=r"step_2/model\.safetensors"):
        make_trainer(tmp_path, steps=4).fit(resume=True)
    with pytest.raises(ValueError, match="already holds checkpoint"):
        make_trainer(tmp_path, steps=4).fit()
    assert snapshot(tmp_path) == before

    model_file.write_bytes(good)
    (step / "config.json").unlink()
    with pytest.raises(CheckpointError, match=r"step_2/config\.json: missing"):
        load_checkpoint(step)
    (tmp_path / "checkpoints" / "step_1" / "trainer_state.pt").write_bytes(b"not a pickle")
    with pytest.raises(CheckpointError, match=r"step_1/trainer_state\.pt: unreadable"):
        load_checkpoint(tmp_path / "checkpoints" / "step_1")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")
    (tmp_path / "fresh" / "checkpoints").mkdir(parents=True)
    with pytest.raises(CheckpointError, match=r"latest: missing"):
        make_trainer(tmp_path / "fresh").fit(resume=True)


def test_resume_rejects_changed_config(tmp_path):
    make_trainer(tmp_path, steps=3).fit()
    with pytest.raises(ValueError, match=r"lr: 0\.01 -> 0\.02"):
        make_trainer(tmp_path, steps=6, lr=2e-2).fit(resume=True)
    with pytest.raises(ValueError, match="beyond steps=2"):
        make_trainer(tmp_path, steps=2).fit(resume=True)


def test_bad_input(tmp_path):
    model = Tiny()
    cfg = TrainConfig(steps=2, warmup_steps=1, out_dir=str(tmp_path), device="cpu")
    with pytest.raises(ValueError, match="loss_fn: expected a scalar"):
        Trainer(model, lambda td: model(td["x"]), batches, cfg).fit()
    with pytest.raises(ValueError, match="batches: expected"):
        Trainer(model, lambda td: model(td["x"]).mean(), lambda s, g: {"x": 1}, cfg).fit()
    with pytest.raises(ValueError, match="does not depend"):
        Trainer(model, lambda td: td["y"].mean(), batches, cfg).fit()
    with pytest.raises(ValueError, match="outside model"):
        Trainer(model, nn.Linear(1, 1), batches, cfg)
    with pytest.raises(FloatingPointError, match="step 1: gradient norm is nan"):
        Trainer(model, lambda td: model(td["x"]).mean() * math.nan, batches, cfg).fit()
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            Trainer(model, lambda td: model(td["x"]).mean(), batches, replace(cfg, device="cuda"))
    with pytest.raises(ValueError, match="warmup_steps: expected at most steps=2"):
        TrainConfig(steps=2, warmup_steps=3)
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)
    with pytest.raises(ValueError, match="did you mean 'lr'"):
        TrainConfig.from_dict({"lrr": 1.0})
    with pytest.raises(ValueError, match="logger"):
        TrainConfig(logger="mlflow")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_ddp_two_gloo_ranks_keep_identical_parameters(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--master_addr=127.0.0.1",
        f"--master_port={_free_port()}",
        __file__,
        "ddp",
        str(tmp_path),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RECAT_RL_NO_PROGRESS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=100)
    assert proc.returncode == 0, proc.stderr[-3000:]
    params = [(tmp_path / f"params_{r}.txt").read_text() for r in (0, 1)]
    first_batch = [(tmp_path / f"batch_{r}.txt").read_text() for r in (0, 1)]
    assert params[0] == params[1]
    assert first_batch[0] != first_batch[1]  # the ranks trained on different data
    assert (tmp_path / "run_0" / "checkpoints" / "latest").read_text().strip() == "step_4"
    assert (tmp_path / "run_0" / "logs" / "scalars" / "loss.csv").is_file()
    assert (tmp_path / "run_0" / "train_config.json").is_file()
    assert not (tmp_path / "run_1").exists()  # rank 1 wrote nothing
    state = load_checkpoint(tmp_path / "run_0").trainer_state
    assert state["world_size"] == 2 and len(state["rng"]) == 2


def _digest(tensors) -> str:
    return hashlib.sha256(b"".join(t.detach().numpy().tobytes() for t in tensors)).hexdigest()


def _ddp_worker(out: Path) -> None:
    """One rank: train 4 steps; ``out_dir`` is per rank only to observe that rank 1 writes nothing."""
    rank = int(os.environ["RANK"])
    seen = {}

    def draw(step, gen):
        td = batches(step, gen)
        seen.setdefault("first", _digest([td["x"]]))
        return td

    model = Tiny(seed=rank)  # different inits: DDP broadcasts rank 0's weights
    cfg = TrainConfig(
        steps=4,
        warmup_steps=1,
        lr=1e-2,
        log_every=2,
        checkpoint_every=2,
        out_dir=str(out / f"run_{rank}"),
        device="cpu",
    )
    trainer = Trainer(model, lambda td: (model(td["x"]) - td["y"]).pow(2).mean(), draw, cfg)
    trainer.fit()
    (out / f"params_{rank}.txt").write_text(_digest(model.state_dict().values()))
    (out / f"batch_{rank}.txt").write_text(seen["first"])


if __name__ == "__main__" and sys.argv[1:2] == ["ddp"]:
    _ddp_worker(Path(sys.argv[2]))
