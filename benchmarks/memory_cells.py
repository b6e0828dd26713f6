"""Memory cells against TorchRL's GRUModule / LSTMModule and a bare ``nn.GRUCell``.

Every rule is built at GRUModule's parameter count (``param_budget``). Measured, per width
(64, 256) and batch (1, 16), on CPU without gradients, as medians of repeated calls:

* ``step_us``: one sequential-mode call with the tensordict in and out (input, ``is_init``, the
  state read from the tensordict, the output and ``("next", state)`` written), at episode step
  ``t = 10`` and ``t = 4000`` (the state after that many steps); the bare ``nn.GRUCell`` is the
  same step on plain tensors;
* ``recurrent_ms``: one recurrent-mode call over a ``[B, 1024]`` tensordict (one episode per
  row), ``("next", state)`` grid included.

Writes ``benchmarks/results/memory_cells.json`` and prints a table with the issue's targets
(SSM step <= GRUModule's, Mamba-2 step <= half of it, SSM recurrent <= GRUModule's, attention
recurrent <= 3x GRUModule's, SSM step at t=4000 within 10% of t=10).

    python benchmarks/memory_cells.py                # widths 64, 256; batches 1, 16
    python benchmarks/memory_cells.py --widths 256 --batches 1 --reps 50
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from _common import write_results
from recat_rl.modules import make_memory_cell
from recat_rl.nn import count_parameters

RULES = {  # layouts; the width option is matched to GRUModule's parameter count
    "mamba2": dict(d_state=32, head_dim=32),
    "mamba3": dict(d_state=32, head_dim=32),
    "gated_deltanet": dict(num_heads=4),
    "gated_deltanet2": dict(num_heads=4),
    "attention": dict(num_heads=4, max_context=1024),
}
SSM = ("mamba2", "mamba3", "gated_deltanet", "gated_deltanet2")
KEYS = dict(in_key="x", out_key="y", state_key_prefix=("mem",))


def median_time(fn, reps: int) -> float:
    """Median wall time of ``fn()`` in seconds (after two warm-up calls)."""
    fn(), fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def state_after(cell, batch: int, t: int) -> dict:
    """The cell's state entries after ``t`` random steps (from its own recurrent pass)."""
    width = cell.in_keys[0] and cell_width(cell)
    td = TensorDict(
        {"x": torch.randn(batch, t, width), "is_init": torch.zeros(batch, t, 1, dtype=torch.bool)},
        [batch, t],
    )
    td["is_init"][:, 0] = True
    with set_recurrent_mode(True):
        cell(td)
    keys = [k for k in cell.out_keys[1:]]
    return {k[1:]: td[k][:, -1] for k in keys}


def cell_width(cell) -> int:
    return cell.gru.input_size if hasattr(cell, "gru") else (
        cell.lstm.input_size if hasattr(cell, "lstm") else cell.d_model
    )


def step_td(cell, batch: int, t: int) -> TensorDict:
    width = cell_width(cell)
    td = TensorDict(
        {"x": torch.randn(batch, width), "is_init": torch.zeros(batch, 1, dtype=torch.bool)},
        [batch],
    )
    td.update(state_after(cell, batch, t))
    return td


def measure(name: str, cell, width: int, batch: int, reps: int, long_t: int, T: int) -> dict:
    row = dict(module=name, width=width, batch=batch, params=count_parameters(cell))
    for t in (10, long_t):
        td = step_td(cell, batch, t)
        row[f"step_us_t{t}"] = 1e6 * median_time(lambda td=td: cell(td), reps)
    seq = TensorDict(
        {"x": torch.randn(batch, T, width), "is_init": torch.zeros(batch, T, 1, dtype=torch.bool)},
        [batch, T],
    )
    seq["is_init"][:, 0] = True

    def recurrent():
        with set_recurrent_mode(True):
            cell(seq.copy())

    row["recurrent_ms"] = 1e3 * median_time(recurrent, max(3, reps // 20))
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--widths", default="64,256")
    p.add_argument("--batches", default="1,16")
    p.add_argument("--rules", default=",".join(RULES))
    p.add_argument("--reps", type=int, default=100)
    p.add_argument("--long-t", type=int, default=4000)
    p.add_argument("--T", type=int, default=1024)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    head = f"{'module':<22}{'W':>5}{'B':>4}{'params':>9}{'step us':>9}{'t=4000':>9}{'T=1024 ms':>11}"
    print(head)
    with torch.no_grad():
        for width in map(int, args.widths.split(",")):
            gru = make_memory_cell("gru", width, **KEYS)
            budget = count_parameters(gru)
            cells = {"GRUModule": gru, "LSTMModule": make_memory_cell("lstm", width, **KEYS)}
            for rule in args.rules.split(","):
                cells[rule] = make_memory_cell(
                    rule, width, param_budget=budget, **RULES[rule], **KEYS
                )
            for batch in map(int, args.batches.split(",")):
                bare = torch.nn.GRUCell(width, width)
                x, h = torch.randn(batch, width), torch.randn(batch, width)
                rows.append(
                    dict(
                        module="nn.GRUCell",
                        width=width,
                        batch=batch,
                        params=count_parameters(bare),
                        step_us_t10=1e6 * median_time(lambda: bare(x, h), args.reps),
                    )
                )
                for name, cell in cells.items():
                    rows.append(measure(name, cell, width, batch, args.reps, args.long_t, args.T))
                for r in rows[-len(cells) - 1 :]:
                    s = lambda k: f"{r[k]:>9.0f}" if k in r else f"{'-':>9}"  # noqa: E731
                    rec = f"{r['recurrent_ms']:>11.1f}" if "recurrent_ms" in r else f"{'-':>11}"
                    print(
                        f"{r['module']:<22}{width:>5}{batch:>4}{r['params']:>9,}"
                        f"{s('step_us_t10')}{s(f'step_us_t{args.long_t}')}{rec}",
                        flush=True,
                    )
    targets = check_targets(rows, args.long_t)
    for t in targets:
        print(f"{'met ' if t['met'] else 'MISS'} {t['target']}: {t['value']:.2f} (<= {t['bound']})")
    path = write_results(
        "memory_cells",
        dict(reps=args.reps, T=args.T, long_t=args.long_t, rows=rows, targets=targets),
    )
    print(f"wrote {path}")


def check_targets(rows: list[dict], long_t: int) -> list[dict]:
    """The issue's targets, as ratios to GRUModule measured in the same run."""
    out = []
    for width, batch in sorted({(r["width"], r["batch"]) for r in rows}):
        group = {r["module"]: r for r in rows if (r["width"], r["batch"]) == (width, batch)}
        gru = group["GRUModule"]
        at = f"W={width} B={batch}"
        for rule in SSM:
            if rule not in group:
                continue
            r = group[rule]
            bound = 0.5 if rule == "mamba2" else 1.0
            out.append(ratio(f"{rule} step / GRUModule step, {at}", r["step_us_t10"], gru["step_us_t10"], bound))
            out.append(ratio(f"{rule} recurrent / GRUModule recurrent, {at}", r["recurrent_ms"], gru["recurrent_ms"], 1.0))
            out.append(ratio(f"{rule} step t={long_t} / t=10, {at}", r[f"step_us_t{long_t}"], r["step_us_t10"], 1.1))
            out.append(ratio(f"{rule} params / GRUModule params, {at}", r["params"], gru["params"], 1.05))
        if "attention" in group:
            r = group["attention"]
            out.append(ratio(f"attention recurrent / GRUModule recurrent, {at}", r["recurrent_ms"], gru["recurrent_ms"], 3.0))
    return out


def ratio(target: str, value: float, reference: float, bound: float) -> dict:
    v = value / reference
    return dict(target=target, value=v, bound=bound, met=v <= bound)


if __name__ == "__main__":
    main()
