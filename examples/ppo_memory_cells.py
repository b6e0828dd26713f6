"""PPO with a swappable memory cell on a memory task, in one readable file.

Tasks (``--task``):

- ``cue_recall``: a cue at the first step, named at the last (6-10 steps); a memoryless agent
  can only guess (return ``1 / num_cues``), memory scores 1.
- any POPGym task through gymnasium (``pip install popgym``), e.g. ``CountRecallEasy`` (count the
  cards of each colour, answer the count of the queried one), ``RepeatPreviousEasy`` (name the
  card dealt four steps ago), ``AutoencodeEasy`` (watch a sequence of cards, then play it back
  in reverse). Returns lie in [-1, 1].

The memory is one argument: ``--cell lstm|gru|<rule>`` (``mamba2``, ``mamba3``,
``gated_deltanet``, ``gated_deltanet2``, ``attention``), or ``mlp`` for none. ``--layout
default`` builds TorchRL's ``GRUModule(width)`` / ``LSTMModule(width)`` and
``make_memory_cell(rule, width)`` with the library's defaults (what a user swapping cells gets);
``--layout matched`` builds every cell at the parameter count of TorchRL's LSTM of that width.

    python examples/ppo_memory_cells.py --cell mamba2 --frames 60000
    python examples/ppo_memory_cells.py --task CountRecallEasy --cell gru --frames 400000

TorchRL pieces used: ``SerialEnv`` / ``GymWrapper`` + ``InitTracker`` + the cell's primer,
``Collector``, ``ProbabilisticActor``, ``ValueOperator``, ``GAE`` and ``ClipPPOLoss``. The
memory is shared by actor and critic; the loss runs in TorchRL's recurrent mode, so each cell
replays whole ``[envs, time]`` rows with one scan (without the ``("next", state)`` grids, which
no part of PPO reads), once per minibatch for both heads (:func:`heads_loss`).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import Compose, ExplorationType, InitTracker, SerialEnv, TransformedEnv
from torchrl.envs.utils import set_exploration_type
from torchrl.modules import (
    OneHotCategorical,
    ProbabilisticActor,
    ValueOperator,
    set_recurrent_mode,
)
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from recat_rl.envs.cue_recall import CueRecallEnv
from recat_rl.modules import make_memory_cell
from recat_rl.modules.recurrent import without_next_state
from recat_rl.nn import MIXERS, count_parameters, mixer_class

CELLS = list(dict.fromkeys(["mlp", "lstm", "gru", *MIXERS]))
"""the ``--cell`` choices: no memory, TorchRL's LSTMModule and GRUModule, every update rule"""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """The agent and the PPO loop; the defaults are the cue-recall example's."""

    width: int = 32
    layout: str = "matched"
    num_envs: int = 16
    steps_per_batch: int = 40
    epochs: int = 4
    minibatches: int = 4
    lr: float = 3e-3
    gamma: float = 0.99
    lmbda: float = 0.95
    entropy_coeff: float = 0.01
    cell_options: dict = dataclasses.field(default_factory=dict)
    """options of a recat cell over its defaults (e.g. ``dict(d_state=64)``)"""
    values: str = "gae"
    """where GAE's values come from: ``"gae"``, TorchRL's GAE runs the critic in recurrent mode
    over the batch (shifted: values of t and t+1 in one pass); ``"rollout"``, the collector's
    policy writes each step's value and :func:`next_values_from_rollout` the next step's, so GAE
    only runs its recursion. The same values up to rounding; ``"rollout"`` skips GAE's copies of
    the stored state grids, which grow with the cell's state (``docs/rl.md``)."""


POPGYM = PPOConfig(width=128, layout="default", steps_per_batch=128, lr=2e-3)
"""the POPGym setting: 16 envs x 128-step rollouts, 4 epochs of 4 minibatches, width 128"""


def build_cell(kind: str, width: int, layout: str = "matched", **options):
    """The memory cell reading ``"embed"`` and writing ``"features"``: with the library's
    defaults (``layout="default"``) or at the parameter count of TorchRL's LSTM of this width
    (``"matched"``); ``options`` go to a recat cell."""
    if layout not in ("default", "matched"):
        raise ValueError(f"layout: expected 'default' or 'matched', got {layout!r}")
    keys = dict(in_key="embed", out_key="features", state_key_prefix=("memory",))
    if kind == "mlp":
        return TensorDictModule(torch.nn.Linear(width, width), ["embed"], ["features"])
    if options and kind in ("lstm", "gru"):
        raise ValueError(f"options: {sorted(options)} are for a recat cell, not {kind!r}")
    if layout == "default" or kind == "lstm":
        return make_memory_cell(kind, width, **options, **keys)
    budget = count_parameters(make_memory_cell("lstm", width))
    if kind == "gru":  # GRU has 3 gates to LSTM's 4: widen its hidden state to match
        hidden = min(
            range(width, 4 * width), key=lambda h: abs(3 * (width * h + h * h + 2 * h) - budget)
        )
        return make_memory_cell("gru", width, hidden_size=hidden, **keys)
    # the rule's example layout at this width; its width option is matched to the budget
    options = {**mixer_class(kind).example_options_at(width), **options}
    return make_memory_cell(kind, width, param_budget=budget, **options, **keys)


class FlatFloat(torch.nn.Module):
    """Flattens the observation's ``event_dims`` trailing dims and casts it to float (POPGym's
    one-hot card observations arrive as int64 ``[..., cards, colours]``)."""

    def __init__(self, event_dims: int) -> None:
        super().__init__()
        self.event_dims = event_dims

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.flatten(obs.ndim - self.event_dims).float()


def build_agent(kind: str, obs_shape: torch.Size, num_actions: int, config: PPOConfig):
    """Actor and critic sharing one memory cell; returns ``(actor, critic, cell)``."""
    width = config.width
    embed = TensorDictModule(
        torch.nn.Sequential(
            FlatFloat(len(obs_shape)), torch.nn.Linear(obs_shape.numel(), width), torch.nn.Tanh()
        ),
        ["observation"],
        ["embed"],
    )
    cell = build_cell(kind, width, config.layout, **config.cell_options)
    feat_dim = cell.gru.hidden_size if kind == "gru" else width
    if kind == "lstm":
        feat_dim = cell.lstm.hidden_size
    body = TensorDictSequential(embed, cell)
    logits = TensorDictModule(
        torch.nn.Sequential(torch.nn.Tanh(), torch.nn.Linear(feat_dim, num_actions)),
        ["features"],
        ["logits"],
    )
    actor = ProbabilisticActor(
        TensorDictSequential(body, logits),
        in_keys=["logits"],
        distribution_class=OneHotCategorical,
        return_log_prob=True,
    )
    value = ValueOperator(
        torch.nn.Sequential(torch.nn.Tanh(), torch.nn.Linear(feat_dim, 1)), in_keys=["features"]
    )
    critic = TensorDictSequential(body, value)
    return actor, critic, cell


def heads_loss(actor, critic, config: PPOConfig) -> tuple[TensorDictSequential, ClipPPOLoss]:
    """The body that :func:`build_agent`'s actor and critic share (embedding and memory) and a
    ``ClipPPOLoss`` over their heads alone.

    ``ClipPPOLoss(actor, critic)`` runs the body inside each network, so the memory's scan runs
    twice per minibatch, forward and backward. Running ``body`` once on the minibatch (with
    gradients) and this loss on its ``"features"`` gives the same loss and gradients with one
    scan; the optimizer takes the body's parameters and the loss's.
    """
    body = critic.module[0]
    if actor.module[0].module[0] is not body:
        raise ValueError("actor, critic: expected build_agent's networks, sharing one body")
    policy_head = ProbabilisticActor(
        actor.module[0].module[-1],
        in_keys=["logits"],
        distribution_class=OneHotCategorical,
        return_log_prob=True,
    )
    loss = ClipPPOLoss(
        policy_head, critic.module[-1], clip_epsilon=0.2, entropy_coeff=config.entropy_coeff
    )
    return body, loss


def make_base_env(task: str, num_envs: int, seed: int, num_cues: int = 2):
    """``num_envs`` copies of the task as one batched TorchRL env."""
    if task == "cue_recall":
        factories = [
            functools.partial(CueRecallEnv, num_cues, 6, 10, seed=seed * 1000 + i)
            for i in range(num_envs)
        ]
        return SerialEnv(num_envs, factories)
    import gymnasium as gym
    import popgym  # noqa: F401  (registers the popgym-*-v0 ids)
    from torchrl.envs import GymWrapper

    name = f"popgym-{task}-v0"
    if name not in gym.registry:
        known = sorted(k[len("popgym-") : -3] for k in gym.registry if k.startswith("popgym-"))
        raise ValueError(f"task: expected 'cue_recall' or a POPGym task {known}, got {task!r}")
    # one process, torchrl resets the done rows itself (gymnasium's autoreset disabled)
    vec = gym.vector.SyncVectorEnv(
        [lambda: gym.make(name) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.DISABLED,
    )
    env = GymWrapper(vec)
    env.set_seed(seed)
    return env


def make_env(task: str, cell, num_envs: int, seed: int, num_cues: int = 2):
    """The batched env with ``InitTracker`` and the cell's primer."""
    transforms = [InitTracker()]
    if hasattr(cell, "make_tensordict_primer"):
        transforms.append(cell.make_tensordict_primer())
    return TransformedEnv(make_base_env(task, num_envs, seed, num_cues), Compose(*transforms))


@torch.no_grad()
def evaluate_cue_recall(actor, cell, num_cues: int, episodes: int, seed: int) -> float:
    """Mean return of the greedy policy over ``episodes`` fresh cue-recall episodes."""
    env = make_env("cue_recall", cell, episodes, seed=10_000 + seed, num_cues=num_cues)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(12, actor, break_when_any_done=False)
    env.close()
    first_done = rollout["next", "done"].squeeze(-1).float().cumsum(-1).cumsum(-1) == 1
    return float((rollout["next", "reward"].squeeze(-1) * first_done).sum() / episodes)


class EpisodeReturns:
    """Sums each env's rewards across batches and records every finished episode's return."""

    def __init__(self, num_envs: int) -> None:
        self.running = torch.zeros(num_envs)
        self.finished: list[tuple[int, float]] = []  # (frames seen at the end, return)

    def add(self, batch, frames_before: int) -> None:
        reward = batch["next", "reward"].reshape(batch.shape[0], -1)
        done = batch["next", "done"].reshape(batch.shape[0], -1)
        for t in range(reward.shape[1]):
            self.running += reward[:, t]
            for env in done[:, t].nonzero().flatten().tolist():
                self.finished.append(
                    (frames_before + (t + 1) * batch.shape[0], float(self.running[env]))
                )
                self.running[env] = 0.0

    def last_fraction(self, fraction: float = 0.1) -> float:
        """Mean return of the last ``fraction`` of finished episodes (at least one)."""
        if not self.finished:
            return float("nan")
        n = max(1, round(fraction * len(self.finished)))
        return sum(r for _, r in self.finished[-n:]) / n


def without_next_states(batch, cell):
    """``batch`` without the collector's ``("next", state)`` entries of ``cell``'s primer.

    The update reads the stored state at each row's start and at its inner episode starts,
    never the next states (recurrent mode, ``without_next_state``), but every minibatch's
    ``batch[rows]`` would copy them: a recat cell's state is 16-40x GRUModule's 128 floats per
    step, so dropping them once per batch removes most of what minibatching copies."""
    if not hasattr(cell, "make_tensordict_primer"):  # no memory, no state
        return batch
    keys = cell.make_tensordict_primer().primers.keys(True, True)
    return batch.exclude(*(("next", *((k,) if isinstance(k, str) else k)) for k in keys))


def next_values_from_rollout(batch, critic, value_key: str = "state_value") -> None:
    """Set ``("next", value_key)`` of a collected ``[envs, time]`` batch from its own values.

    Inside a row the value of ``s_{t+1}`` is the value the collector's policy wrote at ``t + 1``
    (same parameters, same recurrent state). Where that step is not ``s_{t+1}`` -- the row's
    last step, whose next observation starts the next batch, and a truncated step, whose next
    observation is the final one of its episode -- the critic runs once, in sequential mode, on
    those next observations and their stored ``("next", state)``. After a termination the next
    value is never used (GAE multiplies it by ``1 - terminated``)."""
    value = batch.get(value_key)
    if value is None:
        raise KeyError(f"{value_key!r}: missing; collect with a policy that writes the value")
    following = torch.cat([value[:, 1:], value[:, -1:]], dim=1)  # the last step is set below
    truncated = batch.get(("next", "truncated"), None)  # an env may only ever terminate
    own = torch.zeros(value.shape[:2], dtype=torch.bool, device=value.device)
    if truncated is not None:
        own |= truncated.reshape(value.shape[:2])
    own[:, -1] = True
    ends = batch.get("next")[own]  # [M]: next observations, next states, is_init
    with set_recurrent_mode(False), torch.no_grad():
        following[own] = critic(ends).get(value_key)
    batch.set(("next", value_key), following)


def train(
    cell: str = "mamba2",
    frames: int = 60_000,
    seed: int = 0,
    task: str = "cue_recall",
    config: PPOConfig = PPOConfig(),
    num_cues: int = 2,
    log_every: int = 0,
) -> dict:
    """Train one agent. Returns its memory's parameter count, the mean return of the last 10%
    of training episodes, the greedy return (cue recall), frames/s with the collection and
    update seconds (``gae_s``: the part of the update spent in GAE), and the learning curve
    ``[(frames, episode return), ...]``."""
    torch.manual_seed(seed)
    probe = make_base_env(task, 1, seed, num_cues)
    obs_shape = probe.observation_spec["observation"].shape[1:]
    num_actions = probe.action_spec.shape[-1]
    if not probe.is_closed:
        probe.close()
    if config.values not in ("gae", "rollout"):
        raise ValueError(f"values: expected 'gae' or 'rollout', got {config.values!r}")
    actor, critic, memory = build_agent(cell, obs_shape, num_actions, config)
    env = make_env(task, memory, config.num_envs, seed, num_cues)
    rollout_values = config.values == "rollout"
    # "rollout": the collector's policy also writes the value (the critic's head on the features)
    policy = TensorDictSequential(actor, critic.module[-1]) if rollout_values else actor
    # return_same_td: the collector's own buffer, not a clone of it per batch (a recat cell's
    # state grids make that clone a visible share of collection); the loop reads a shallow copy
    # of it (new keys go there) and is done with it before the next batch overwrites it
    collector = Collector(
        env,
        policy,
        frames_per_batch=config.num_envs * config.steps_per_batch,
        total_frames=frames,
        return_same_td=True,
    )
    # shifted=True: values of t and t+1 in one recurrent pass over the root observations
    advantage = GAE(
        gamma=config.gamma,
        lmbda=config.lmbda,
        value_network=None if rollout_values else critic,
        average_gae=True,
        shifted=True,
    )
    body, loss_fn = heads_loss(actor, critic, config)
    params = list(dict.fromkeys([*body.parameters(), *loss_fn.parameters()]))
    optim = torch.optim.Adam(params, lr=config.lr)
    returns = EpisodeReturns(config.num_envs)
    seen, update_s, gae_s = 0, 0.0, 0.0
    start = time.perf_counter()
    for i, batch in enumerate(collector):  # batch: [num_envs, steps_per_batch]
        t0 = time.perf_counter()
        batch = batch.copy()  # new keys go to the copy: the collector's buffer keeps its own
        returns.add(batch, seen)
        seen += batch.numel()
        with without_next_state(body), set_recurrent_mode(True):
            with torch.no_grad():
                if rollout_values:
                    next_values_from_rollout(batch, critic)
                advantage(batch)
            gae_s += time.perf_counter() - t0
            batch = without_next_states(batch, memory)
            for _ in range(config.epochs):
                for rows in torch.randperm(config.num_envs).chunk(config.minibatches):
                    minibatch = body(batch[rows])  # whole rows: time stays intact
                    loss = loss_fn(minibatch)
                    total = loss["loss_objective"] + loss["loss_critic"] + loss["loss_entropy"]
                    optim.zero_grad()
                    total.backward()
                    torch.nn.utils.clip_grad_norm_(params, 1.0)
                    optim.step()
        collector.update_policy_weights_()
        update_s += time.perf_counter() - t0
        if log_every and i % log_every == 0:
            print(f"{cell:>16} frames {seen:>8}  return {returns.last_fraction():+.3f}", flush=True)
    collector.shutdown()
    elapsed = time.perf_counter() - start
    result = dict(
        cell=cell,
        task=task,
        params=count_parameters(memory),
        seed=seed,
        frames=seen,
        frames_per_s=seen / elapsed,
        collect_s=elapsed - update_s,
        update_s=update_s,
        gae_s=gae_s,
        episodes=len(returns.finished),
        final_return=returns.last_fraction(0.1),
        curve=returns.finished,
    )
    if task == "cue_recall":
        result["greedy_return"] = evaluate_cue_recall(actor, memory, num_cues, 200, seed)
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="cue_recall")
    p.add_argument("--cell", default="mamba2", choices=CELLS)
    p.add_argument("--frames", type=int, default=60_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-cues", type=int, default=2)
    p.add_argument(
        "--values", choices=["gae", "rollout"], default="gae", help="see PPOConfig.values"
    )
    args = p.parse_args()
    torch.set_num_threads(1)
    config = PPOConfig() if args.task == "cue_recall" else POPGYM
    config = dataclasses.replace(config, values=args.values)
    r = train(args.cell, args.frames, args.seed, args.task, config, args.num_cues, log_every=10)
    print(
        f"{r['task']} {r['cell']}: {r['params']:,} memory params, return of the last 10% of "
        f"episodes {r['final_return']:+.3f}, {r['frames_per_s']:.0f} frames/s "
        f"(collect {r['collect_s']:.0f} s, update {r['update_s']:.0f} s)"
    )


if __name__ == "__main__":
    main()
