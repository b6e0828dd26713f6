"""Reproducible imitation runs: with one thread, the same ``train`` config gives bit-identical
losses and weights whatever ran before it in the process, and the seed is what decides them;
and a run's output is the progress bar only (no TorchRL INFO line).

Real parts: a dataset collected by ``recat-rl collect`` (PyBullet ``count``, 32 px), the real
``train`` (EpisodeBatches, ReCATPolicy, Trainer, CSV logger, safetensors checkpoints).
"""

from __future__ import annotations

import logging
import shutil

import pytest
import torch
from safetensors.torch import load_file

from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.episodes import merged_storage
from recat_rl.modules.configuration import PolicyConfig
from recat_rl.training.checkpoint import latest_checkpoint
from recat_rl.training.config import TrainConfig
from recat_rl.training.imitation import ImitationConfig, train
from recat_rl.training.loggers import read_csv


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(
        CollectConfig(
            task="count", episodes=2, out=str(out), image_size=32, layout_seed=0, progress=False
        )
    )
    return out


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def run(
    demos, out, seed: int = 0, memory: str = "recat", steps: int = 3
) -> tuple[dict, list[float]]:
    """``steps`` training steps; the final weights and the logged per-step losses."""
    train(
        ImitationConfig(
            data=str(demos),
            policy=PolicyConfig(preset="tiny").override(
                {"memory.kind": memory, "decoder.decoder_steps": 8}
            ),
            train=TrainConfig(
                steps=steps,
                batch_size=2,
                lr=1e-3,
                warmup_steps=1,
                log_every=1,
                checkpoint_every=steps,
                out_dir=str(out),
                seed=seed,
                device="cpu",
            ),
        )
    )
    weights = load_file(latest_checkpoint(out) / "model.safetensors")
    losses = [value for _, value in read_csv(out, "loss")]
    return weights, losses


def assert_identical(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"weights differ: {different[:3]}"


@pytest.mark.parametrize("memory", ["recat", "none"])
def test_same_seed_is_bit_identical_whatever_ran_before(demos, tmp_path, one_thread, memory):
    first, first_losses = run(demos, tmp_path / "a", memory=memory)
    torch.rand(1000)  # the global stream moves, as collection or another run would move it
    second, second_losses = run(demos, tmp_path / "b", memory=memory)
    assert len(first_losses) == 3
    assert first_losses == second_losses
    assert_identical(first, second)


def test_the_seed_decides_the_initial_weights(demos, tmp_path, one_thread):
    a, losses_a = run(demos, tmp_path / "a", seed=0)
    b, losses_b = run(demos, tmp_path / "b", seed=1)
    assert losses_a != losses_b
    key = next(k for k in a if k.endswith("text_type"))  # set at build, barely trained
    assert not torch.equal(a[key], b[key])


class Records(logging.Handler):
    """Collects the records of the logger it is attached to."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_train_emits_no_torchrl_info_line(demos, tmp_path):
    """Rebuilding a dataset's merged buffer makes TorchRL log an INFO line per storage (checked
    here first, so that the handler is known to see them); ``train`` holds them back (they
    would break the progress bar)."""
    logger, handler = logging.getLogger("torchrl"), Records()
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)  # whatever an earlier test in this process left
    try:
        control = tmp_path / "control"
        shutil.copytree(demos, control)
        shutil.rmtree(control / "buffer")
        merged_storage(control)
        assert any(r.levelno == logging.INFO for r in handler.records)
        handler.records.clear()
        data = tmp_path / "demos"
        shutil.copytree(demos, data)
        shutil.rmtree(data / "buffer")  # train rebuilds it
        run(data, tmp_path / "run", steps=1)
        assert (data / "buffer").is_dir()
        assert [r.getMessage() for r in handler.records if r.levelno < logging.WARNING] == []
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
