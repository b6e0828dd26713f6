"""Imitation of demonstrations with the flow-matching loss: the glue between datasets,
``ReCATPolicy`` and the generic :class:`~recat_rl.training.trainer.Trainer`.

* :class:`~recat_rl.modules.configuration.PolicyConfig` rebuilds a policy; it is saved as the
  checkpoint's ``config.json``; :class:`~recat_rl.training.data.EpisodeBatches` draws the
  batches (TorchRL's replay buffer) and :class:`~recat_rl.training.loss.ReCATLoss` (a TorchRL
  ``LossModule``) takes the loss.
* :func:`train` runs a whole imitation run; :func:`load_policy` loads a trained policy from a
  checkpoint (EMA weights when present) with ``ChunkedPolicy.from_pretrained``.

"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import recat_rl.baselines  # noqa: F401  (registers the baselines' memory kinds and families)
from recat_rl import keys
from recat_rl.baselines import DiffusionPolicy
from recat_rl.data.dataset import dataset_stats
from recat_rl.files import write_json_atomic
from recat_rl.logs import quiet_torchrl
from recat_rl.modules.configuration import PolicyConfig
from recat_rl.modules.policy import ChunkedPolicy
from recat_rl.training.config import TrainConfig
from recat_rl.training.data import EpisodeBatches
from recat_rl.training.loss import ReCATLoss
from recat_rl.training.rng import seed_all
from recat_rl.training.trainer import Trainer


@dataclass(frozen=True)
class ImitationConfig:
    """``recat-rl train``: imitation of a demonstration dataset."""

    data: str = "demos/count"
    """dataset folder written by ``recat-rl collect``"""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(batch_size=4))
    resume: bool = False
    """continue the latest checkpoint of train.out_dir"""
    allow_other_data: bool = False
    """with resume: continue on a dataset other than the run's (another task or manifest)"""


def train(config: ImitationConfig) -> dict:
    """Run (or resume) one imitation run; returns the trainer's summary plus ``"parameters"``,
    the policy's ``(total, trainable)`` parameter counts.

    Every random stream is seeded from ``config.train.seed`` before the policy is built, so the
    initial weights, the batches, the chunk targets and the flow noise are functions of the seed:
    with one thread, two runs of the same config give bit-identical weights (several threads
    may reorder float reductions; see ``tests/test_reproducibility.py``). TorchRL's INFO lines
    (one per storage it writes, e.g. when the dataset's merged buffer is rebuilt) are held back
    during the run so that they do not break the progress bar.
    """
    with quiet_torchrl():
        batches = EpisodeBatches(config.data, config.train.batch_size)
        policy_config = config.policy.for_data(batches)
        seed_all(config.train.seed)  # the initial weights are a function of the seed alone
        policy = policy_config.build()
        policy.set_normalization(dataset_stats(config.data)[keys.ACTION])
        out = Path(config.train.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        resolved = dataclasses.replace(config, policy=policy_config)
        write_json_atomic(out / "run_config.json", _jsonable(dataclasses.asdict(resolved)))
        loss = ReCATLoss(
            policy, term="diffusion" if isinstance(policy, DiffusionPolicy) else "flow"
        )
        trainer = Trainer(policy, loss, batches, config.train, model_config=policy_config.to_dict())
        summary = trainer.fit(resume=config.resume)
        return {**summary, "parameters": policy.num_parameters()}


def load_policy(path: str | os.PathLike, *, ema: bool = True) -> ChunkedPolicy:
    """The trained policy of a checkpoint (a step folder or a run folder: its latest step), with
    its EMA weights when it has them: :meth:`ChunkedPolicy.from_pretrained`, baselines included.
    """
    return ChunkedPolicy.from_pretrained(path, ema=ema)


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=str))
