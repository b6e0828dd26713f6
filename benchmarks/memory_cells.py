"""Memory cells against TorchRL's GRUModule / LSTMModule and a bare ``nn.GRUCell``.

Every rule is built with its class's example options at the width
(:meth:`~recat_rl.nn.mixers.base.Mixer.example_options_at`: Mamba heads of 16 at width 64,
where heads of 32 cannot get within 5%, and of 64 at 256; attention's cache set to ``--T``),
its width option matched to GRUModule's parameter count (``param_budget``). Measured per width
(64, 256) and batch (1, 16), on CPU without gradients:

* ``step_us_t10`` / ``step_us_t4000``: one sequential-mode call with the tensordict in and out
  (input, ``is_init`` and the state read from it; the output and ``("next", state)`` written)
  at episode step ``t`` (the state after ``t`` steps); for the bare ``nn.GRUCell`` the same
  step on plain tensors;
* ``recurrent_ms``: one recurrent-mode call over a ``[B, 1024]`` tensordict (one episode per
  row), ``("next", state)`` grids included (TorchRL's contract); ``recurrent_ms_no_grid``: the
  same with ``next_state=False`` (MemoryCell only), which shows what the grid costs;
* ``<rule> compiled`` (``--compiled``, default on): the same cell with ``compile_step=True``
  (its mixer step through ``torch.compile``; compiled in the warm-up round), step only, since
  recurrent mode is not compiled.

Timings are medians over rounds; in each round every module of a (width, batch) group runs
once in turn, so load on a shared machine hits all alike. Writes
``benchmarks/results/memory_cells.json`` and prints a table, then the issue's targets as ratios
to GRUModule measured in the same run: SSM step <= GRUModule's (Mamba-2: <= half), SSM
recurrent <= GRUModule's, attention recurrent <= 3x GRUModule's, SSM step at t=4000 within
10% of t=10, parameters within 5%.

    python benchmarks/memory_cells.py                         # the full table
    python benchmarks/memory_cells.py --widths 256 --batches 1 --rounds 30
"""

from __future__ import annotations

import argparse
import copy
import math
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from _common import write_results
from recat_rl.modules import MemoryCell, make_memory_cell
from recat_rl.nn import count_parameters, mixer_class

RULES = ("mamba2", "mamba3", "gated_deltanet", "gated_deltanet2", "attention")


def grid_gb(cell, batch: int, T: int) -> float:
    """Size of the ``("next", state)`` grids of a ``[batch, T]`` recurrent call, in GB."""
    if not isinstance(cell, MemoryCell):
        return 0.0
    per_step = sum(math.prod(shape) * 4 for shape, _ in cell._state_specs.values())
    return batch * T * per_step / 1e9


SSM = ("mamba2", "mamba3", "gated_deltanet", "gated_deltanet2")
KEYS = dict(in_key="x", out_key="y", state_key_prefix=("mem",))


def interleaved_medians(fns: dict[str, Callable], rounds: int, calls: int) -> dict[str, float]:
    """Seconds per call of each function: median over ``rounds`` of ``calls`` calls, the
    functions taking turns within every round (after one warm-up round)."""
    times = {k: [] for k in fns}
    for r in range(rounds + 1):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            if r:
                times[k].append((time.perf_counter() - t0) / calls)
    return {k: statistics.median(v) for k, v in times.items()}


def width_of(cell) -> int:
    rnn = getattr(cell, "gru", None) or getattr(cell, "lstm", None)
    return rnn.input_size if rnn is not None else cell.d_model


def sequence(batch: int, T: int, width: int) -> TensorDict:
    td = TensorDict(
        {"x": torch.randn(batch, T, width), "is_init": torch.zeros(batch, T, 1, dtype=torch.bool)},
        [batch, T],
    )
    td["is_init"][:, 0] = True
    return td


def step_input(cell, batch: int, t: int) -> TensorDict:
    """A one-step tensordict holding the cell's state after ``t`` random steps."""
    width = width_of(cell)
    td = TensorDict(
        {"x": torch.randn(batch, width), "is_init": torch.zeros(batch, 1, dtype=torch.bool)},
        [batch],
    )
    if isinstance(cell, MemoryCell):  # the mixer's final state: no [B, t] grid needed
        _, state = cell.mixer(torch.randn(batch, t, width))
        td.update({k: state[m] for k, m in cell._mixer_keys.items()})
    else:
        with set_recurrent_mode(True):
            seq = cell(sequence(batch, t, width))
        td.update({k[1:]: seq[k][:, -1] for k in cell.out_keys[1:]})
    return td


def recurrent_call(cell, seq: TensorDict, next_state: bool = True) -> Callable:
    def call():
        if isinstance(cell, MemoryCell):
            cell.next_state = next_state
        with set_recurrent_mode(True):
            cell(seq.copy())
        if isinstance(cell, MemoryCell):
            cell.next_state = True

    return call


def compiled_twins(cells: dict) -> dict:
    """``"<rule> compiled"``: a copy of every MemoryCell with ``compile_step`` (same weights)."""
    twins = {}
    for name, cell in cells.items():
        if isinstance(cell, MemoryCell):
            twins[f"{name} compiled"] = copy.deepcopy(cell)
            twins[f"{name} compiled"].compile_step = True
    return twins


def measure_group(cells: dict, width: int, batch: int, args) -> list[dict]:
    bare = torch.nn.GRUCell(width, width)
    x, h = torch.randn(batch, width), torch.randn(batch, width)
    steps = {"nn.GRUCell": lambda: bare(x, h)}
    stepped = {**cells, **(compiled_twins(cells) if args.compiled else {})}
    for t in (10, args.long_t):
        for name, cell in stepped.items():
            td = step_input(cell, batch, t)
            steps[f"{name}@{t}"] = lambda cell=cell, td=td: cell(td)
    step = interleaved_medians(steps, args.rounds, args.calls)
    seq = sequence(batch, args.T, width)
    too_big = {n for n, c in cells.items() if grid_gb(c, batch, args.T) > args.max_grid_gb}
    rec = {name: recurrent_call(c, seq) for name, c in cells.items() if name not in too_big}
    rec |= {
        f"{name}@no_grid": recurrent_call(c, seq, next_state=False)
        for name, c in cells.items()
        if isinstance(c, MemoryCell)
    }
    recurrent = interleaved_medians(rec, max(3, args.rounds // 5), 1)
    rows = [
        dict(
            module="nn.GRUCell",
            width=width,
            batch=batch,
            params=count_parameters(bare),
            step_us_t10=1e6 * step["nn.GRUCell"],
        )
    ]
    for name, cell in stepped.items():
        row = dict(module=name, width=width, batch=batch, params=count_parameters(cell))
        for t in (10, args.long_t):
            row[f"step_us_t{t}"] = 1e6 * step[f"{name}@{t}"]
        if name not in cells:  # a compiled twin: recurrent mode is the eager cell's
            rows.append(row)
            continue
        if name in too_big:
            row["recurrent_skipped"] = f"next-state grid of {grid_gb(cell, batch, args.T):.1f} GB"
        else:
            row["recurrent_ms"] = 1e3 * recurrent[name]
        if f"{name}@no_grid" in recurrent:
            row["recurrent_ms_no_grid"] = 1e3 * recurrent[f"{name}@no_grid"]
        rows.append(row)
    return rows


def cell_text(row: dict, key: str, fmt: str) -> str:
    return format(row[key], fmt) if key in row else "-"


def check_targets(rows: list[dict], long_t: int) -> list[dict]:
    """The issue's targets, as ratios to GRUModule measured in the same run."""
    out = []
    for width, batch in sorted({(r["width"], r["batch"]) for r in rows}):
        group = {r["module"]: r for r in rows if (r["width"], r["batch"]) == (width, batch)}
        gru, at = group["GRUModule"], f"W={width} B={batch}"

        def add(target: str, value: float, bound: float, at: str = at) -> None:
            out.append(dict(target=f"{target}, {at}", value=value, bound=bound, met=value <= bound))

        for rule in SSM:
            twin = group.get(f"{rule} compiled")
            if twin is not None:
                add(f"{rule} compiled step / GRUModule", twin["step_us_t10"] / gru["step_us_t10"],
                    0.5 if rule == "mamba2" else 1.0)  # fmt: skip
            if rule in group:
                r = group[rule]
                add(f"{rule} step / GRUModule", r["step_us_t10"] / gru["step_us_t10"],
                    0.5 if rule == "mamba2" else 1.0)  # fmt: skip
                for key in ("recurrent_ms", "recurrent_ms_no_grid"):
                    if key in r:
                        add(f"{rule} {key} / GRUModule", r[key] / gru["recurrent_ms"], 1.0)
                add(f"{rule} step t={long_t} / t=10",
                    r[f"step_us_t{long_t}"] / r["step_us_t10"], 1.1)  # fmt: skip
                add(f"{rule} |params / GRUModule - 1|", abs(r["params"] / gru["params"] - 1), 0.05)
        if "attention" in group:
            r = group["attention"]
            for key in ("recurrent_ms", "recurrent_ms_no_grid"):
                if key in r:
                    add(f"attention {key} / GRUModule", r[key] / gru["recurrent_ms"], 3.0)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--widths", default="64,256")
    p.add_argument("--batches", default="1,16")
    p.add_argument("--rules", default=",".join(RULES))
    p.add_argument("--max-grid-gb", type=float, default=1.0, help="skip bigger next-state grids")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--calls", type=int, default=10, help="step calls per round")
    p.add_argument("--long-t", type=int, default=4000)
    p.add_argument("--T", type=int, default=1024)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--compiled",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also step every rule with compile_step (rows '<rule> compiled')",
    )
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    print(
        f"{'module':<26}{'W':>5}{'B':>4}{'params':>9}{'step us':>9}{'t=' + str(args.long_t):>9}"
        f"{'T=' + str(args.T) + ' ms':>11}{'no grid':>9}"
    )
    with torch.no_grad():
        for width in map(int, args.widths.split(",")):
            gru = make_memory_cell("gru", width, **KEYS)
            budget = count_parameters(gru)
            cells = {"GRUModule": gru, "LSTMModule": make_memory_cell("lstm", width, **KEYS)}
            for rule in args.rules.split(","):
                options = mixer_class(rule).example_options_at(width)
                if "max_context" in options:  # attention's cache holds the recurrent call's T
                    options["max_context"] = args.T
                cells[rule] = make_memory_cell(rule, width, param_budget=budget, **options, **KEYS)
            for batch in map(int, args.batches.split(",")):
                group = measure_group(cells, width, batch, args)
                rows += group
                for r in group:
                    print(
                        f"{r['module']:<26}{width:>5}{batch:>4}{r['params']:>9,}"
                        f"{cell_text(r, 'step_us_t10', '>9.0f'):>9}"
                        f"{cell_text(r, f'step_us_t{args.long_t}', '>9.0f'):>9}"
                        f"{cell_text(r, 'recurrent_ms', '>11.1f'):>11}"
                        f"{cell_text(r, 'recurrent_ms_no_grid', '>9.1f'):>9}",
                        flush=True,
                    )
    targets = check_targets(rows, args.long_t)
    for t in targets:
        print(f"{'met ' if t['met'] else 'MISS'} {t['target']}: {t['value']:.2f} (<= {t['bound']})")
    path = write_results("memory_cells", dict(args=vars(args), rows=rows, targets=targets))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
