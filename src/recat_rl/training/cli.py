"""``recat-rl train``: imitation of a demonstration dataset (see :mod:`.imitation`).

    recat-rl train --data demos/count --train.steps 2000 --train.out-dir runs/count
    recat-rl train --data demos/count --policy.memory none --train.out-dir runs/count_nomem
    recat-rl train --train.out-dir runs/count --resume True     # continue a run

Every option is a typed, documented field (``recat-rl train --help``); the resolved
configuration is saved as ``run_config.json`` and ``train_config.json`` in the run folder.
"""

from __future__ import annotations

import sys

import tyro

from recat_rl.training.imitation import ImitationConfig, train


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(ImitationConfig, args=argv, prog="recat-rl train", description=__doc__)
    try:
        summary = train(config)
    except (ValueError, FileNotFoundError) as err:
        print(f"recat-rl train: {err}", file=sys.stderr)
        return 2
    print(f"trained {summary['step']} steps, loss {summary['loss']:.4f}: {summary['checkpoint']}")
    return 0
