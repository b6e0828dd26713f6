"""``recat-rl train``: imitation of a demonstration dataset (see :mod:`.imitation`).

    recat-rl train --data demos/count --train.steps 2000 --train.out-dir runs/count
    recat-rl train --data demos/count --policy.memory.kind none --train.out-dir runs/count_nomem
    recat-rl train --train.out-dir runs/count --resume True     # continue a run
    recat-rl train --data demos/count --policy.preset tiny --policy.memory.max-context 4096 \
        --policy.memory.rule gated_deltanet2
    recat-rl train --data demos/count --policy.preset paper \
        --policy.encoder.vision-backbone models/siglip --policy.encoder.text-backbone models/t5

``--policy.preset`` is read first: its sizes become the defaults of every ``--policy.*`` option
(``--help`` after it shows them), and an option given explicitly wins over the preset's value.

Every option is a typed, documented field (``recat-rl train --help``); the resolved
configuration is saved as ``run_config.json`` and ``train_config.json`` in the run folder, and
the dataset's identity (task, manifest hash) in ``dataset.json``. Everything is checked before
anything is written (:func:`~recat_rl.training.run_checks.check_run`): a refused command leaves
the run folder as it was. ``--resume`` on another dataset than the run's is refused unless
``--allow-other-data``; resuming a finished run trains nothing and says so.
"""

from __future__ import annotations

import argparse

import tyro

from recat_rl.modules.configuration import PolicyConfig
from recat_rl.training.imitation import ImitationConfig, train
from recat_rl.training.run_checks import check_run, record_dataset


def preset_default(argv: list[str] | None) -> ImitationConfig:
    """The default configuration of ``recat-rl train argv``: the policy of the ``--policy.preset``
    that ``argv`` names (``small`` when none); tyro then applies every other option over it.

    Examples:
        >>> preset_default(["--policy.preset", "paper", "--train.steps", "3"]).policy.encoder.width
        768
        >>> preset_default(["--policy.preset=tiny"]).policy.memory.d_state
        16
    """
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--policy.preset", dest="preset", default=None)
    preset = parser.parse_known_args(argv or [])[0].preset
    if preset is None or preset == "None":
        return ImitationConfig()
    return ImitationConfig(policy=PolicyConfig(preset=preset))


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(
        ImitationConfig,
        default=preset_default(argv),
        args=argv,
        prog="recat-rl train",
        description=__doc__,
    )
    identity = check_run(config, allow_other_data=config.allow_other_data)
    record_dataset(config.train.out_dir, identity)
    summary = train(config)
    total, trainable = summary["parameters"]
    print(f"policy: {total:,} parameters, {trainable:,} trainable")
    if summary["loss"] is None:  # resumed at train.steps: no step ran
        print(f"nothing to train: {summary['checkpoint']} is at step {summary['step']} already")
    else:
        loss = summary["loss"]
        print(f"trained {summary['step']} steps, loss {loss:.4f}: {summary['checkpoint']}")
    return 0
