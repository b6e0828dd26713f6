"""Linear probes of what a policy's memory holds: record ``z_t`` and ``m_t`` in rollouts, then
fit held-out probes of the task's hidden state.

**Recording** (:func:`record_rollouts`). The policy runs through
:func:`~recat_rl.evaluation.rollout.run_episodes` on one env (``num_envs=1``: one episode at a
time, in order, so every call belongs to the episode that ``"is_init"`` last started), wrapped
in a :class:`ProbeRecorder` that keeps, at every control step ``t`` of every episode, the
policy's input stage fields (the task's state after action ``t - 1``) and these features:

- ``"z"``: the frame feature ``("recat", "z")``, the memoryless control (what the policy sees
  at ``t``);
- ``"block<i>"``: the residual stream after block ``i`` of a :class:`RecurrentMemory` (for the
  stack of :mod:`recat_rl.nn.mixers.stack`, the input of block ``i + 1``'s pre-norm, or of the
  final norm for the last block), read with forward pre-hooks on those norms;
- ``"m"``: the memory readout ``("recat", "m")`` (``RMSNorm`` of the last block's stream).

**Targets** (:data:`TARGETS`), from the stage fields at ``t``; a step where a target is
undefined (the timer before / after the wait) is left out of that target's probe:

- ``count``: ``"count"`` = scoops so far (discrete); ``"stage"`` = 0 scooping (fewer than N),
  1 putting the scoop down, 2 scoop down, 3 flower planted;
- ``timer``: ``"timer"`` = seconds since the wait started (continuous), only while waiting
  (pot on the stove, not yet left); ``"stage"`` = 0 placing the pot, 1 waiting, 2 adding the
  pepper, 3 pepper in the pot;
- ``recall``: ``"recall"`` = the cue's start position, the task's ``cue_positions`` read from
  the task env after each reset (continuous, ``[x, y]`` m); ``"stage"`` = 0 to the plate,
  1 on the plate, 2 returned.

**Probes** (:func:`fit_probe`): standardised features, then scikit-learn's
``LogisticRegression`` (discrete targets, score: accuracy) or ``Ridge`` (continuous, score:
R², averaged over outputs), cross-fitted by episode (``GroupKFold``: the steps of an episode are
predicted only by the probe fitted on the other folds' episodes; no episode is in both sides of
a split). ``chance`` is the same protocol with the majority class / the training mean
(``DummyClassifier`` / ``DummyRegressor``). :func:`progress_curve` gives the held-out score over
the episode (bins of ``t / length``), :func:`lag_curve` that of a discrete probe by the steps
since the target last changed.

Examples:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> episodes = np.repeat(np.arange(8), 20)
    >>> y = np.tile(np.repeat([0, 1], 10), 8)            # a hidden bit, half of every episode
    >>> seen = np.c_[y + 0.1 * rng.standard_normal(160), rng.standard_normal(160)]
    >>> hidden = rng.standard_normal((160, 2))            # features that do not carry it
    >>> fit_probe(seen, y, episodes, "discrete").score
    1.0
    >>> fit_probe(hidden, y, episodes, "discrete").score < 0.7
    True
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from sklearn.dummy import DummyClassifier, DummyRegressor
from sklearn.linear_model import LogisticRegression, Ridge
from sklearn.metrics import accuracy_score, r2_score
from sklearn.model_selection import GroupKFold
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from tensordict import TensorDictBase

from recat_rl import keys
from recat_rl.envs import base_task
from recat_rl.evaluation.rollout import EpisodeResult, run_episodes, stage_fields
from recat_rl.modules.memory import RecurrentMemory

Kind = Literal["discrete", "continuous"]
Stages = Mapping[str, Any]


@dataclass(frozen=True)
class Target:
    """One probe target: ``value(stages, cue)`` is its value at a step (``None``: undefined there;
    ``cue`` is the episode's cue positions), ``kind`` picks the probe."""

    kind: Kind
    value: Callable[[Stages, Mapping[str, np.ndarray]], float | np.ndarray | None]
    doc: str


def _count_stage(s: Stages, cue) -> int:
    if s["flower_planted"]:
        return 3
    if s["tool_down"]:
        return 2
    return int(s["scoops"] >= s["count_target"])


def _waiting(s: Stages) -> bool:
    return bool(s["pot_on_stove"] and not s["left_wait"])


def _timer_stage(s: Stages, cue) -> int:
    if s["pepper_in_pot"] or s.get("pot_taken_off", False):
        return 3
    if s["left_wait"]:
        return 2
    return int(bool(s["pot_on_stove"]))


def _recall_stage(s: Stages, cue) -> int:
    return 2 if s["returned"] else int(bool(s["on_plate"]))


def _cue(s: Stages, cue: Mapping[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(cue[k], dtype=np.float64).reshape(-1) for k in sorted(cue)])


TARGETS: dict[str, dict[str, Target]] = {
    "count": {
        "count": Target("discrete", lambda s, cue: int(s["scoops"]), "scoops so far"),
        "stage": Target("discrete", _count_stage, "0 scoop, 1 put down, 2 down, 3 flower"),
    },
    "timer": {
        "timer": Target(
            "continuous",
            lambda s, cue: float(s["wait_s"]) if _waiting(s) else None,
            "seconds since the wait started (while waiting)",
        ),
        "stage": Target(
            "discrete", _timer_stage, "0 pot, 1 wait, 2 wait left, 3 pepper in pot or pot off"
        ),
    },
    "recall": {
        "recall": Target("continuous", _cue, "the cue's start position [x, y] (m)"),
        "stage": Target("discrete", _recall_stage, "0 to the plate, 1 on the plate, 2 returned"),
    },
}
"""The probe targets of each task (see the module docstring)."""


def task_targets(task: str) -> dict[str, Target]:
    """The probe targets of ``task`` (:data:`TARGETS`); a clear error for a task without any.

    Examples:
        >>> sorted(task_targets("count"))
        ['count', 'stage']
        >>> task_targets("pick_place")
        Traceback (most recent call last):
        ...
        ValueError: tasks: no probe targets for 'pick_place'; expected one of ['count', 'timer', 'recall']
    """
    if task not in TARGETS:
        raise ValueError(f"tasks: no probe targets for {task!r}; expected one of {list(TARGETS)}")
    return TARGETS[task]


class _BlockReadout:
    """Forward pre-hooks that keep the residual stream after every block of a memory stack."""

    def __init__(self, memory: RecurrentMemory) -> None:
        stack = memory.mixer
        inputs = [*list(stack.norms)[1:], stack.final_norm]  # block i's output enters these
        self.latest: dict[str, torch.Tensor] = {}
        self.handles = [
            norm.register_forward_pre_hook(self._keep(f"block{i}")) for i, norm in enumerate(inputs)
        ]

    def _keep(self, name: str):
        def hook(module, args):
            self.latest[name] = args[0].detach()

        return hook

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


class ProbeRecorder:
    """A policy wrapper for :func:`run_episodes` on one env that records, per call, the
    features (module docstring) and the stage fields of the input tensordict; ``episodes`` is
    one list of steps per episode, in order. Use it as a context manager (the block hooks are
    removed on exit).

    Examples:
        >>> import torch
        >>> from recat_rl.modules.configuration import EncoderConfig, PolicyConfig
        >>> policy = PolicyConfig(preset="tiny", encoder=EncoderConfig(image_size=32), action_dim=8,
        ...                       state_dim=8, cameras=("side", "wrist")).build()
        >>> policy.set_normalization({"mean": torch.zeros(8), "std": torch.ones(8)})
        >>> with ProbeRecorder(policy, "count") as rec:
        ...     _ = run_episodes(rec, "count", episodes=1, num_envs=1, max_steps=3,
        ...                      env_options={"image_size": 32})
        >>> steps = rec.episodes[0]
        >>> len(steps), sorted(steps[0]["features"])[:2], steps[0]["features"]["m"].shape
        (3, ['block0', 'block1'], (64,))
        >>> last = torch.from_numpy(steps[2]["features"]["block5"])  # m = RMSNorm(last block)
        >>> bool(torch.allclose(policy.memory.mixer.final_norm(last), torch.from_numpy(
        ...     steps[2]["features"]["m"]), atol=1e-5))
        True
    """

    def __init__(self, policy: Any, task: str) -> None:
        self.policy = policy
        self.fields = stage_fields(task)
        memory = getattr(policy, "memory", None)
        self.blocks = _BlockReadout(memory) if isinstance(memory, RecurrentMemory) else None
        self.episodes: list[list[dict[str, Any]]] = []
        self.cues: list[dict[str, np.ndarray]] = []
        self.env = None

    def __enter__(self) -> ProbeRecorder:
        return self

    def __exit__(self, *exc) -> None:
        if self.blocks is not None:
            self.blocks.remove()

    def make_tensordict_primer(self):
        return self.policy.make_tensordict_primer()

    def seed(self, seed: int) -> None:
        if callable(getattr(self.policy, "seed", None)):
            self.policy.seed(seed)

    def bind_env(self, env) -> None:
        """Keep the env (``run_episodes`` calls this after the first reset, before the first
        policy call) to read the task's cue positions at every episode start."""
        self.env = env

    def _cue(self) -> dict[str, np.ndarray]:
        task = base_task(self.env)
        names = getattr(task, "cue_positions", ())
        return {k: np.asarray(getattr(task, k), dtype=np.float64).copy() for k in names}

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_size != torch.Size([1]):
            raise ValueError(
                f"td: ProbeRecorder records one env (run_episodes num_envs=1); got batch "
                f"{tuple(td.batch_size)}"
            )
        if bool(td.get(keys.IS_INIT).reshape(-1)[0]):
            self.episodes.append([])
            self.cues.append(self._cue())
        out = self.policy(td)
        features = {"z": out.get(keys.Z)[0]}
        if self.blocks is not None:
            features.update({k: v[0] for k, v in self.blocks.latest.items()})
        if keys.M in out.keys(include_nested=True):
            features["m"] = out.get(keys.M)[0]
        stages = {name: kind(td.get(name).item()) for name, kind in self.fields.items()}
        self.episodes[-1].append(
            {"features": {k: v.float().cpu().numpy() for k, v in features.items()}, **stages}
        )
        return out


@dataclass
class Rollouts:
    """Recorded rollouts of one task: per step ``episode`` index, step ``t`` and ``progress``
    ``t / length``; ``features[name] [N, D]``; ``targets[name] = (rows, values)`` (the steps
    where the target is defined and its values there); ``results`` from ``run_episodes``."""

    task: str
    episode: np.ndarray
    step: np.ndarray
    progress: np.ndarray
    features: dict[str, np.ndarray]
    targets: dict[str, tuple[np.ndarray, np.ndarray]]
    results: list[EpisodeResult] = field(repr=False)


def record_rollouts(
    policy: Any,
    task: str,
    *,
    episodes: int,
    seed: int,
    env_options: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
    instructions: Sequence[str] | None = None,
) -> Rollouts:
    """Roll ``policy`` out for ``episodes`` episodes of ``task`` from reset seeds
    ``seed .. seed + episodes - 1`` (one env, :func:`run_episodes`'s protocol; episode ``i``
    gets ``instructions[i % n]`` when given) and return the recorded features and targets
    (module docstring)."""
    targets = task_targets(task)
    with ProbeRecorder(policy, task) as rec:
        results = run_episodes(
            rec,
            task,
            episodes=episodes,
            num_envs=1,
            seed=seed,
            env_options=dict(env_options or {}),
            max_steps=max_steps,
            instructions=instructions,
        )
    if [len(e) for e in rec.episodes] != [r.length for r in results]:
        raise RuntimeError("recorded steps do not match the rollouts' lengths")  # a bug
    rows = [(e, t, s) for e, steps in enumerate(rec.episodes) for t, s in enumerate(steps)]
    lengths = np.array([results[e].length for e, _, _ in rows])
    values = {name: [] for name in targets}
    for i, (e, _, s) in enumerate(rows):
        for name, target in targets.items():
            v = target.value(s, rec.cues[e])
            if v is not None:
                values[name].append((i, v))
    return Rollouts(
        task=task,
        episode=np.array([e for e, _, _ in rows]),
        step=np.array([t for _, t, _ in rows]),
        progress=np.array([t for _, t, _ in rows]) / lengths,
        features={
            k: np.stack([s["features"][k] for _, _, s in rows]) for k in rows[0][2]["features"]
        },
        targets={
            name: (
                np.array([i for i, _ in v], dtype=np.int64),
                np.array(
                    [x for _, x in v],
                    dtype=np.int64 if targets[name].kind == "discrete" else np.float64,
                ),
            )
            for name, v in values.items()
        },
        results=results,
    )


@dataclass
class ProbeResult:
    """A cross-fitted probe: pooled held-out ``score`` (accuracy or R²) and ``chance`` (the
    dummy's), per-fold scores, the held-out ``predicted`` values (in row order) and the folds as
    ``(fitted episodes, held-out episodes)``."""

    kind: Kind
    score: float
    chance: float
    fold_scores: list[float]
    predicted: np.ndarray = field(repr=False)
    chance_predicted: np.ndarray = field(repr=False)
    folds: list[tuple[list[int], list[int]]] = field(repr=False)


def held_out_score(kind: Kind, y: np.ndarray, p: np.ndarray) -> float:
    """Accuracy (discrete) or R² averaged over outputs (continuous) of predictions ``p`` of
    ``y``.

    Examples:
        >>> held_out_score("discrete", np.array([0, 1, 1]), np.array([0, 1, 0]))
        0.6666666666666666
    """
    return float(accuracy_score(y, p) if kind == "discrete" else r2_score(y, p))


def _model(kind: Kind, y_fit: np.ndarray):
    if kind == "continuous":
        return make_pipeline(StandardScaler(), Ridge(alpha=1.0))
    if np.unique(y_fit).size < 2:  # one class seen: logistic regression cannot be fitted
        return DummyClassifier(strategy="most_frequent")
    return make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000))


def fit_probe(
    features: np.ndarray, target: np.ndarray, episodes: np.ndarray, kind: Kind, folds: int = 4
) -> ProbeResult:
    """Cross-fit a linear probe of ``target [N]`` or ``[N, k]`` from ``features [N, D]`` by
    episode (``episodes [N]``: each row's episode id), ``min(folds, #episodes)`` folds.

    Every row is predicted by the probe fitted on the other folds, whose episodes are disjoint
    from its own (``GroupKFold``); ``score`` pools those held-out predictions.
    """
    features, target, episodes = np.asarray(features), np.asarray(target), np.asarray(episodes)
    if kind not in ("discrete", "continuous"):
        raise ValueError(f"kind: expected 'discrete' or 'continuous', got {kind!r}")
    if features.ndim != 2 or len(features) != len(target) or len(episodes) != len(target):
        raise ValueError(
            f"features / target / episodes: expected [N, D] / [N, ...] / [N] rows, got shapes "
            f"{features.shape} / {target.shape} / {episodes.shape}"
        )
    groups = np.unique(episodes)
    if groups.size < 2:
        raise ValueError(f"episodes: expected rows of at least 2 episodes, got {groups.size}")
    if kind == "discrete" and target.ndim != 1:
        raise ValueError(f"target: a discrete target is one label per row, got {target.shape}")
    predicted = np.zeros(target.shape, dtype=target.dtype if kind == "discrete" else np.float64)
    chance = np.zeros_like(predicted)
    splits, scores = [], []
    for fit, held in GroupKFold(n_splits=min(folds, groups.size)).split(features, target, episodes):
        model = _model(kind, target[fit]).fit(features[fit], target[fit])
        predicted[held] = model.predict(features[held])
        dummy = (
            DummyClassifier(strategy="most_frequent") if kind == "discrete" else DummyRegressor()
        )
        chance[held] = dummy.fit(features[fit], target[fit]).predict(features[held])
        splits.append((sorted(set(episodes[fit].tolist())), sorted(set(episodes[held].tolist()))))
        scores.append(held_out_score(kind, target[held], predicted[held]))
    return ProbeResult(
        kind=kind,
        score=held_out_score(kind, target, predicted),
        chance=held_out_score(kind, target, chance),
        fold_scores=scores,
        predicted=predicted,
        chance_predicted=chance,
        folds=splits,
    )


def steps_since_change(target: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """Per row, the steps since ``target`` last changed within its episode (rows in step order
    per episode; an episode's first row counts as a change).

    Examples:
        >>> steps_since_change(np.array([0, 0, 1, 1, 1, 0]), np.array([0, 0, 0, 0, 1, 1])).tolist()
        [0, 1, 0, 1, 0, 0]
    """
    target, episodes = np.asarray(target), np.asarray(episodes)
    since = np.zeros(len(target), dtype=np.int64)
    for i in range(1, len(target)):
        same = episodes[i] == episodes[i - 1] and np.array_equal(target[i], target[i - 1])
        since[i] = since[i - 1] + 1 if same else 0
    return since


def lag_curve(
    result: ProbeResult, target: np.ndarray, since: np.ndarray, longest: int = 6
) -> list[float | None]:
    """Held-out accuracy of a discrete probe by the steps since the target last changed
    (``0 .. longest - 1``, then ``>= longest``; ``None`` for no rows): how long after a scoop
    the features show it.

    Examples:
        >>> r = ProbeResult("discrete", 0.5, 0.5, [], np.array([0, 0, 1, 1]), np.zeros(4), [])
        >>> lag_curve(r, np.array([0, 1, 1, 1]), np.array([0, 0, 1, 2]), longest=2)
        [0.5, 1.0, 1.0]
    """
    if result.kind != "discrete":
        raise ValueError("result: the lag curve is for discrete targets")
    hit = result.predicted == np.asarray(target)
    lag = np.minimum(np.asarray(since), longest)
    return [float(hit[lag == k].mean()) if (lag == k).any() else None for k in range(longest + 1)]


def progress_curve(
    result: ProbeResult, target: np.ndarray, progress: np.ndarray, bins: int = 10
) -> list[float | None]:
    """The held-out score in ``bins`` equal bins of episode progress ``t / length`` (``None``
    for an empty bin): accuracy for a discrete target; for a continuous one
    ``1 - SSE_bin / SST_bin`` with ``SST`` taken about the mean of all rows (R² against the
    overall variance, so that a bin where the target barely varies is not divided by ~0).

    Examples:
        >>> import numpy as np
        >>> r = ProbeResult("discrete", 0.5, 0.5, [], np.array([0, 0, 1, 0]), np.zeros(4), [])
        >>> progress_curve(r, np.array([0, 1, 1, 0]), np.array([0.1, 0.2, 0.6, 0.9]), bins=2)
        [0.5, 1.0]
    """
    target = np.asarray(target)
    which = np.minimum((np.asarray(progress) * bins).astype(int), bins - 1)
    centred = (target - target.mean(axis=0)) ** 2
    curve: list[float | None] = []
    for b in range(bins):
        rows = which == b
        if not rows.any():
            curve.append(None)
        elif result.kind == "discrete":
            curve.append(float(np.mean(result.predicted[rows] == target[rows])))
        else:
            sse = ((result.predicted[rows] - target[rows]) ** 2).sum()
            curve.append(float(1.0 - sse / max(centred[rows].sum(), 1e-12)))
    return curve
