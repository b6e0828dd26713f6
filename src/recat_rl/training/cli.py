"""``recat-rl train``: imitation of a demonstration dataset (see :mod:`.imitation`).

    recat-rl train --data demos/count --train.steps 2000 --train.out-dir runs/count
    recat-rl train --data demos/count --policy.memory none --train.out-dir runs/count_nomem
    recat-rl train --train.out-dir runs/count --resume True     # continue a run

Every option is a typed, documented field (``recat-rl train --help``); the resolved
configuration is saved as ``run_config.json`` and ``train_config.json`` in the run folder, and
the dataset's identity (task, manifest hash) in ``dataset.json``. Everything is checked before
anything is written (:func:`~recat_rl.training.run_checks.check_run`): a refused command leaves
the run folder as it was. ``--resume`` on another dataset than the run's is refused unless
``--allow-other-data``; resuming a finished run trains nothing and says so.
"""

from __future__ import annotations

import tyro

from recat_rl.training.imitation import ImitationConfig, train
from recat_rl.training.run_checks import check_run, record_dataset


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(ImitationConfig, args=argv, prog="recat-rl train", description=__doc__)
    identity = check_run(config, allow_other_data=config.allow_other_data)
    record_dataset(config.train.out_dir, identity)
    summary = train(config)
    if summary["loss"] is None:  # resumed at train.steps: no step ran
        print(f"nothing to train: {summary['checkpoint']} is at step {summary['step']} already")
    else:
        loss = summary["loss"]
        print(f"trained {summary['step']} steps, loss {loss:.4f}: {summary['checkpoint']}")
    return 0
