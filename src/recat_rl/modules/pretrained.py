"""A policy on disk: the pretrained folder (configuration + weights), written atomically, read
with checks.

Layout of a pretrained folder ``DIR`` (what :meth:`ChunkedPolicy.save_pretrained` writes)::

    DIR/config.json          policy.config.to_dict(): rebuilds the policy (PolicyConfig.from_dict)
    DIR/model.safetensors    policy.state_dict(): parameters and persistent buffers (the
                             normalization statistics among them); a tensor that several names
                             share (``module.0.*`` is ``encoder.*``) is stored once, under its
                             first name, the others listed in the metadata (``"tied"``)
    DIR/ema.safetensors      optional, the same keys: an average of the weights (training
                             checkpoints hold one when EMA is on)

A training run folder ``RUN`` (:mod:`recat_rl.training.checkpoint`) holds pretrained folders:
``RUN/checkpoints/latest`` names the newest ``RUN/checkpoints/step_<N>``, a pretrained folder with
the trainer's state on top. :func:`load_pretrained` takes either.

Writing: :func:`save_pretrained` writes a temporary sibling folder, fsyncs every file and the
folder, then renames it into place; an existing pretrained folder is swapped out whole (rename
aside, rename in, delete the old one), so a reader sees the old folder or the new one, never a
mix. Reading raises :class:`CheckpointError` naming the file and, for weights, the key.

Examples:
    >>> import tempfile, torch
    >>> from recat_rl.modules.configuration import PolicyConfig
    >>> policy = PolicyConfig(preset="tiny").build()
    >>> policy.set_normalization({"mean": torch.zeros(8), "std": torch.full((8,), 0.1)})
    >>> folder = save_pretrained(policy, Path(tempfile.mkdtemp()) / "policy")
    >>> sorted(p.name for p in folder.iterdir())
    ['config.json', 'model.safetensors']
    >>> loaded = load_pretrained(folder)
    >>> loaded.config == policy.config, torch.equal(loaded.normalizer.std, policy.normalizer.std)
    (True, True)
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from recat_rl.files import fsync

if TYPE_CHECKING:
    from recat_rl.modules.policy import ChunkedPolicy

    P = TypeVar("P", bound=ChunkedPolicy)

CONFIG = "config.json"
WEIGHTS = "model.safetensors"
EMA_WEIGHTS = "ema.safetensors"
CHECKPOINTS = "checkpoints"
LATEST = "latest"
STEP_PREFIX = "step_"
PRETRAINED_FILES = (CONFIG, WEIGHTS, EMA_WEIGHTS)
TIED = "tied"  # safetensors metadata: {name: stored name} of the names stored once


class CheckpointError(ValueError):
    """A saved policy or checkpoint is missing, incomplete, corrupt or not the one asked for;
    the message names the file (and the tensor key where one is wrong)."""


def _view(t: torch.Tensor) -> tuple:
    """What makes two state-dict entries the same tensor (tied weights)."""
    ptr = t.untyped_storage().data_ptr()
    return (ptr, t.storage_offset(), tuple(t.shape), t.stride(), t.dtype)


def save_weights(tensors: Mapping[str, torch.Tensor], path: str | os.PathLike) -> None:
    """Write a state dict to a safetensors file and fsync it.

    A tensor that several names share (the same view of the same storage: tied weights) is
    stored once, under its first name, the other names listed in the file's metadata
    (``"tied"``: ``{name: stored name}``, which :func:`read_weights` restores); tensors that only
    overlap are stored as copies; every tensor is made contiguous and moved to the CPU.

    Examples:
        >>> import tempfile
        >>> from safetensors.torch import load_file
        >>> w = torch.ones(2, 2)
        >>> path = Path(tempfile.mkdtemp()) / "w.safetensors"
        >>> save_weights({"a": w, "b": w, "c": w[0]}, path)
        >>> sorted(load_file(path)), sorted(read_weights(path))
        (['a', 'c'], ['a', 'b', 'c'])
    """
    out: dict[str, torch.Tensor] = {}
    stored: dict[tuple, str] = {}
    tied: dict[str, str] = {}
    storages: set[int] = set()
    for key, value in tensors.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"tensors[{key!r}]: expected a tensor, got {type(value).__name__}")
        view = _view(value)
        if value.numel() and view in stored:
            tied[key] = stored[view]
            continue
        stored[view] = key
        value = value.detach().cpu().contiguous()
        if value.numel() and value.untyped_storage().data_ptr() in storages:
            value = value.clone()  # overlaps a tensor stored already: a copy of its own
        storages.add(value.untyped_storage().data_ptr())
        out[key] = value
    save_file(out, path, metadata={TIED: json.dumps(tied)} if tied else None)
    fsync(path)


def read_weights(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file (on the CPU), tied names restored (:func:`save_weights`);
    :class:`CheckpointError` naming the file when it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    try:
        with safe_open(path, framework="pt", device="cpu") as f:
            tensors = {key: f.get_tensor(key) for key in f.keys()}
            tied = json.loads((f.metadata() or {}).get(TIED, "{}"))
    except Exception as err:
        raise CheckpointError(f"{path}: not a readable safetensors file ({err})") from err
    for name, source in tied.items():
        if source not in tensors:
            raise CheckpointError(f"{path}: {name!r} is tied to {source!r}, which is not stored")
        tensors[name] = tensors[source]
    return tensors


def read_json(path: str | os.PathLike) -> object:
    """The JSON value in ``path``; :class:`CheckpointError` naming the file when it is missing
    or not JSON."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: invalid JSON ({err})") from err


def load_weights(
    module: nn.Module, tensors: Mapping[str, torch.Tensor], source: str | os.PathLike
) -> None:
    """Load ``tensors`` into ``module`` after checking them: every entry of
    ``module.state_dict()`` present, none unknown, each of the module's shape and dtype;
    otherwise :class:`CheckpointError` names ``source`` (the file) and the keys, and nothing is
    loaded.

    Examples:
        >>> lin = nn.Linear(2, 1)
        >>> load_weights(lin, {"weight": torch.zeros(1, 2)}, "w.safetensors")
        Traceback (most recent call last):
        ...
        recat_rl.modules.pretrained.CheckpointError: w.safetensors: missing tensors ['bias'] (1 of 2) that the Linear expects
    """
    expected = module.state_dict()
    name = type(module).__name__
    unexpected = [k for k in tensors if k not in expected]
    if unexpected:
        raise CheckpointError(
            f"{source}: unexpected tensors {unexpected[:5]} ({len(unexpected)} of "
            f"{len(tensors)}) that the {name} does not have"
        )
    missing = [k for k in expected if k not in tensors]
    if missing:
        raise CheckpointError(
            f"{source}: missing tensors {missing[:5]} ({len(missing)} of {len(expected)}) that "
            f"the {name} expects"
        )
    for key, value in tensors.items():
        want = expected[key]
        if value.shape != want.shape or value.dtype != want.dtype:
            raise CheckpointError(
                f"{source}: tensor {key!r} is {value.dtype} {list(value.shape)}, the {name} "
                f"expects {want.dtype} {list(want.shape)}"
            )
    module.load_state_dict(dict(tensors))


def write_pretrained(
    folder: str | os.PathLike, config: dict, tensors: Mapping[str, torch.Tensor]
) -> None:
    """Write ``config.json`` and ``model.safetensors`` into the existing ``folder``, each
    fsynced (not atomic by itself: callers write into a temporary folder and rename it, as
    :func:`save_pretrained` and the training checkpoints do)."""
    folder = Path(folder)
    with open(folder / CONFIG, "w") as f:
        f.write(json.dumps(config, indent=1) + "\n")
        f.flush()
        os.fsync(f.fileno())
    save_weights(tensors, folder / WEIGHTS)


def save_pretrained(policy: nn.Module, directory: str | os.PathLike) -> Path:
    """Write ``policy`` as a pretrained folder at ``directory`` (module docstring) and return it.

    Needs ``policy.config`` (set by ``PolicyConfig.build``). An existing ``directory`` is
    replaced whole, and only if it is empty or a pretrained folder (no other files in it). A
    save killed between its two renames leaves no ``directory`` (the old folder and the new one
    both whole, as ``.old-*`` / ``.tmp-*`` siblings); the next save removes such leftovers.
    """
    config = getattr(policy, "config", None)
    if not hasattr(config, "to_dict"):
        raise ValueError(
            f"policy: {type(policy).__name__} has no .config to save; build it with "
            "PolicyConfig(...).build() so that from_pretrained can rebuild it"
        )
    final = Path(directory)
    if final.exists():
        others = sorted(p.name for p in final.iterdir()) if final.is_dir() else None
        if others is None or set(others) - set(PRETRAINED_FILES):
            raise ValueError(
                f"directory: {final} exists and is not a pretrained folder (it holds "
                f"{others if others is not None else 'a file'}); save_pretrained replaces a "
                "folder whole and refuses to delete anything else"
            )
    final.parent.mkdir(parents=True, exist_ok=True)
    for prefix in (".tmp-", ".old-"):  # leftovers of a save of this folder that was killed
        for leftover in final.parent.glob(f"{prefix}{glob.escape(final.name)}.*"):
            shutil.rmtree(leftover, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{final.name}.", dir=final.parent))
    try:
        os.chmod(tmp, 0o755)  # mkdtemp creates 0700
        write_pretrained(tmp, config.to_dict(), policy.state_dict())
        fsync(tmp)
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".old-{final.name}.", dir=final.parent))
            os.replace(final, old)  # onto the empty placeholder
            os.replace(tmp, final)
            shutil.rmtree(old)
        else:
            os.replace(tmp, final)
        fsync(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The step folder named by ``run_dir/checkpoints/latest``; ``None`` if there is none yet.

    A ``latest`` file that names a folder that does not exist raises :class:`CheckpointError`.
    """
    latest = Path(run_dir) / CHECKPOINTS / LATEST
    if not latest.is_file():
        return None
    name = latest.read_text().strip()
    folder = latest.parent / name
    suffix = name[len(STEP_PREFIX) :]
    if not (name.startswith(STEP_PREFIX) and suffix.isdigit()) or not folder.is_dir():
        raise CheckpointError(f"{latest}: names {name!r}, which is not a checkpoint folder")
    return folder


def find_pretrained(path: str | os.PathLike) -> Path:
    """The pretrained folder meant by ``path``: itself when it holds ``config.json``, else the
    latest checkpoint of a training run folder; :class:`CheckpointError` saying what was
    expected otherwise."""
    path = Path(path)
    if (path / CONFIG).is_file():
        return path
    run_dir = path.parent if path.name == CHECKPOINTS else path
    if (run_dir / CHECKPOINTS).is_dir():
        folder = latest_checkpoint(run_dir)
        if folder is None:
            raise CheckpointError(
                f"{run_dir / CHECKPOINTS / LATEST}: missing (no checkpoint was completed)"
            )
        return folder
    if not path.exists():
        raise CheckpointError(f"{path}: does not exist")
    raise CheckpointError(
        f"{path / CONFIG}: missing (expected a pretrained folder holding {CONFIG} and {WEIGHTS}, "
        f"written by save_pretrained, or a training run folder holding {CHECKPOINTS}/{LATEST})"
    )


def load_pretrained(
    path: str | os.PathLike, family: type[P] | None = None, *, ema: bool = False
) -> P:
    """Rebuild the policy saved at ``path`` (a pretrained folder or a run folder, see
    :func:`find_pretrained`) with ``PolicyConfig.from_dict(config.json).build()`` and load its
    weights (``ema.safetensors`` when ``ema`` and the folder has one, else
    ``model.safetensors``); returned in eval mode, on the CPU.

    ``family`` (default :class:`ChunkedPolicy`): the class the policy must be an instance of; a
    folder of another family is a :class:`CheckpointError`, as is a configuration this version
    cannot build, or weights that do not fit it.
    """
    # configuration imports policy, which imports this module: import it when first needed
    from recat_rl.modules.configuration import PolicyConfig
    from recat_rl.modules.policy import ChunkedPolicy

    family = family or ChunkedPolicy
    folder = find_pretrained(path)
    config_path = folder / CONFIG
    weights_path = folder / WEIGHTS
    if ema and (folder / EMA_WEIGHTS).is_file():
        weights_path = folder / EMA_WEIGHTS
    if not weights_path.is_file():
        raise CheckpointError(f"{weights_path}: missing (the folder has {CONFIG} but no weights)")
    data = read_json(config_path)
    if not isinstance(data, dict):
        raise CheckpointError(f"{config_path}: expected a JSON object, got {type(data).__name__}")
    try:
        policy = PolicyConfig.from_dict(data).build()
    except (ValueError, TypeError) as err:
        raise CheckpointError(
            f"{config_path}: not a policy configuration this version of recat_rl builds ({err}); "
            "if an older version wrote it, load it there and train again, or edit the "
            "fields named here"
        ) from err
    if not isinstance(policy, family):
        raise CheckpointError(
            f"{config_path}: describes a {type(policy).__name__}, not a {family.__name__}; "
            f"load it with {type(policy).__name__}.from_pretrained (or ChunkedPolicy's)"
        )
    load_weights(policy, read_weights(weights_path), weights_path)
    return policy.eval()
