"""PPO with a swappable memory cell on the cue-recall POMDP, in one readable file.

The agent sees a cue at the first step of an episode and must name it when queried at the last
step; a memoryless agent can only guess (return ``1 / num_cues``), an agent with memory can
score 1. The memory is one argument: ``--cell lstm|gru|mamba2|mamba3|gated_deltanet|
gated_deltanet2|attention`` (or ``mlp`` for none). Cells are built at the parameter count of
TorchRL's LSTM of width ``--width`` so that they compare fairly.

    python examples/ppo_memory_cells.py --cell mamba2 --frames 60000

TorchRL pieces used: ``SerialEnv`` + ``InitTracker`` + the cell's primer, ``Collector``,
``ProbabilisticActor``, ``ValueOperator``, ``GAE`` and ``ClipPPOLoss``; the loss runs in
TorchRL's recurrent mode, so each cell replays whole [envs, time] batches with one scan.
"""

from __future__ import annotations

import argparse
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
from recat_rl.nn import MIXERS, count_parameters, mixer_class

CELLS = list(dict.fromkeys(["mlp", "lstm", "gru", *MIXERS]))
"""the ``--cell`` choices: no memory, TorchRL's LSTMModule and GRUModule, every update rule"""


def build_cell(kind: str, width: int):
    """The memory cell, at the parameter count of TorchRL's LSTM of this width."""
    budget = count_parameters(make_memory_cell("lstm", width))
    keys = dict(in_key="embed", out_key="features", state_key_prefix=("memory",))
    if kind == "mlp":
        return TensorDictModule(torch.nn.Linear(width, width), ["embed"], ["features"])
    if kind == "lstm":
        return make_memory_cell("lstm", width, **keys)
    if kind == "gru":  # GRU has 3 gates to LSTM's 4: widen its hidden state to match
        hidden = min(
            range(width, 4 * width), key=lambda h: abs(3 * (width * h + h * h + 2 * h) - budget)
        )
        return make_memory_cell("gru", width, hidden_size=hidden, **keys)
    # the rule's example layout at this width; its width option is matched to the budget
    options = mixer_class(kind).example_options_at(width)
    return make_memory_cell(kind, width, param_budget=budget, **options, **keys)


def build_agent(kind: str, width: int, num_cues: int):
    obs_dim = num_cues + 1
    embed = TensorDictModule(torch.nn.Linear(obs_dim, width), ["observation"], ["embed"])
    cell = build_cell(kind, width)
    feat_dim = cell.gru.hidden_size if kind == "gru" else width
    body = TensorDictSequential(embed, cell)
    logits = TensorDictModule(
        torch.nn.Sequential(torch.nn.Tanh(), torch.nn.Linear(feat_dim, num_cues)),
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


def make_env(cell, num_envs: int, num_cues: int, seed: int):
    factories = [
        functools.partial(CueRecallEnv, num_cues, 6, 10, seed=seed * 1000 + i)
        for i in range(num_envs)
    ]
    transforms = [InitTracker()]
    if hasattr(cell, "make_tensordict_primer"):
        transforms.append(cell.make_tensordict_primer())
    return TransformedEnv(SerialEnv(num_envs, factories), Compose(*transforms))


@torch.no_grad()
def evaluate(actor, cell, num_cues: int, episodes: int, seed: int) -> float:
    """Mean return of the greedy policy over ``episodes`` fresh episodes."""
    env = make_env(cell, episodes, num_cues, seed=10_000 + seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(12, actor, break_when_any_done=False)
    env.close()
    first_done = rollout["next", "done"].squeeze(-1).float().cumsum(-1).cumsum(-1) == 1
    return float((rollout["next", "reward"].squeeze(-1) * first_done).sum() / episodes)


def train(
    cell: str = "mamba2",
    frames: int = 60_000,
    seed: int = 0,
    width: int = 32,
    num_cues: int = 2,
    num_envs: int = 16,
    steps_per_batch: int = 40,
    epochs: int = 4,
    minibatches: int = 4,
    lr: float = 3e-3,
    log_every: int = 0,
) -> dict:
    """Train one agent; return its parameter count, greedy return, frames/s and learning curve."""
    torch.manual_seed(seed)
    actor, critic, memory = build_agent(cell, width, num_cues)
    env = make_env(memory, num_envs, num_cues, seed)
    collector = Collector(
        env, actor, frames_per_batch=num_envs * steps_per_batch, total_frames=frames
    )
    # shifted=True: values of t and t+1 in one recurrent pass over the root observations
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=True, shifted=True)
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=lr)
    curve, start, seen = [], time.perf_counter(), 0
    for i, batch in enumerate(collector):  # batch: [num_envs, steps_per_batch]
        seen += batch.numel()
        done = batch["next", "done"].squeeze(-1)
        curve.append(float(batch["next", "reward"].sum() / done.sum().clamp_min(1)))
        with torch.no_grad(), set_recurrent_mode(True):
            advantage(batch)
        for _ in range(epochs):
            for rows in torch.randperm(num_envs).chunk(minibatches):  # keep time intact
                with set_recurrent_mode(True):
                    loss = loss_fn(batch[rows])
                total = loss["loss_objective"] + loss["loss_critic"] + loss["loss_entropy"]
                optim.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), 1.0)
                optim.step()
        collector.update_policy_weights_()
        if log_every and i % log_every == 0:
            print(f"{cell:>16} frames {seen:>7}  return/episode {curve[-1]:.2f}", flush=True)
    collector.shutdown()
    elapsed = time.perf_counter() - start
    return dict(
        cell=cell,
        params=count_parameters(memory),
        seed=seed,
        frames=seen,
        frames_per_s=seen / elapsed,
        train_return_last=sum(curve[-5:]) / len(curve[-5:]),
        greedy_return=evaluate(actor, memory, num_cues, episodes=200, seed=seed),
        curve=curve,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cell", default="mamba2", choices=CELLS)
    p.add_argument("--frames", type=int, default=60_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-cues", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(1)
    r = train(args.cell, args.frames, args.seed, num_cues=args.num_cues, log_every=10)
    print(
        f"{r['cell']}: {r['params']:,} memory params, greedy return {r['greedy_return']:.2f} "
        f"(memoryless optimum {1 / args.num_cues:.2f}), {r['frames_per_s']:.0f} frames/s"
    )


if __name__ == "__main__":
    main()
