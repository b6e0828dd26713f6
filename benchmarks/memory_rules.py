"""Benchmark of the memory update rules on CPU: chunked scan vs step loop, and step latency.

For every rule at d_model=256 (parameters matched to Mamba-2's count):
* the chunked forward against a Python loop of ``step`` for T in {256, 1024, 4096};
* the latency of one ``step`` with t = 10, 1000 and 4000 steps already in the state (the SSM
  rules stay flat; attention grows with its KV cache);
* accuracy over a long sequence (T = 16,384, float32, batch 1, no reset, one thread): the
  chunked forward against the step loop, and both against the float64 chunked forward (the
  float64 kernels equal the plain-loop references of ``tests/test_reference_rules.py``); max
  relative error ``max |a - b| / max |b|`` of the outputs (over all steps and over the last
  1,024) and of every state entry (angles modulo 2 pi, relative to 2 pi); for Mamba-3 also of
  its states taken back to the unrotated frame (``R(-angle)`` applied to ``ssm`` and ``prev_b``:
  the frame turns with any difference in the cumulative angle, which the outputs see only
  through relative angles, see :mod:`recat_rl.ops.mamba3`; the angle is compared as the state
  carries it, ``angle + angle_lo``).
  Every rule but
  attention, which is no scan (exact softmax over its cache, nothing accumulates): its loop of
  16,384 steps over a growing cache would take longer than the rest of this benchmark;
* the kernel backend every rule ran on (:mod:`recat_rl.ops.backends`).
Writes ``benchmarks/results/memory_rules.json`` and prints tables.

    python benchmarks/memory_rules.py            # full (about 12 minutes on 2 quiet cores)
    python benchmarks/memory_rules.py --quick    # timings for T up to 1024, fewer repeats
    python benchmarks/memory_rules.py --accuracy-only   # keeps the timing rows of the last run
"""

from __future__ import annotations

import argparse
import json
import math

import torch
from tensordict import TensorDict

from _common import RESULTS, write_results
from recat_rl.nn import MIXERS, build_mixer, count_parameters, mixer_class
from recat_rl.nn.mixers.selfcheck import median_time, rule_backends, step_loop
from recat_rl.ops.mamba3 import Mamba3State, mamba3_chunked, mamba3_step, rotate_pairs

D_MODEL = 256
LONG_T = 16_384


def options(rule: str) -> dict:
    """The rule's example options at :data:`D_MODEL` (its class's ``example_options_at``)."""
    return mixer_class(rule).example_options_at(D_MODEL)


def max_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """``max |a - b| / max |b|`` in float64."""
    a, b = a.double(), b.double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def angle_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest angle difference modulo 2 pi, relative to 2 pi."""
    d = torch.remainder(a.double() - b.double() + math.pi, 2 * math.pi) - math.pi
    return float(d.abs().max() / (2 * math.pi))


def carried_angle(s) -> torch.Tensor:
    """Mamba-3's angle as its state carries it: ``angle + angle_lo`` (the float32 pair), float64."""
    return s["angle"].double() + s["angle_lo"].double()


def derotated(s):
    """Mamba-3's ``ssm`` and ``prev_b`` in the unrotated frame: ``R(-angle)`` applied to them."""
    minus = -carried_angle(s)
    return dict(
        ssm=rotate_pairs(s["ssm"].double(), minus.unsqueeze(-2)),
        prev_b=rotate_pairs(s["prev_b"].double(), minus),
    )


def state_errors(s, ref) -> dict[str, float]:
    """Max relative error of every state entry; Mamba-3's angle as the pair carries it (its
    ``angle_lo`` is compared inside ``angle``)."""
    errors = {}
    for k in s.keys(include_nested=True, leaves_only=True):
        if k == "angle_lo":
            continue
        name = "/".join(k) if isinstance(k, tuple) else k
        if k == "angle":
            errors[name] = angle_err(carried_angle(s), carried_angle(ref))
        else:
            errors[name] = max_rel(s[k], ref[k])
    return errors


def mamba3_same_inputs(mixer, x: torch.Tensor) -> dict:
    """Mamba-3's kernel alone over ``x``'s steps: :func:`~recat_rl.ops.mamba3.mamba3_chunked`
    against a loop of :func:`~recat_rl.ops.mamba3.mamba3_step` on the same float32 inputs (the
    layer's, projected once), so that the input projection's rounding, which differs between a
    ``[T, D]`` and a ``[1, D]`` product and which the cumulative angle sums up, is left out."""
    _, kin = mixer._inputs(x)
    y_c, s_c = mamba3_chunked(**kin, D=mixer.D)
    batch, heads = s_c.prev_x.shape[:2]
    state = Mamba3State.zeros(batch, heads, mixer.head_dim, mixer.d_state, mixer.num_rope_angles)
    ys = []
    for t in range(x.shape[1]):
        y_t, state = mamba3_step(**{k: v[:, t] for k, v in kin.items()}, state=state, D=mixer.D)
        ys.append(y_t)
    as_td = [dict(s._asdict()) for s in (s_c, state)]
    unrotated = [derotated(s) for s in as_td]
    return dict(
        chunked_vs_step=max_rel(y_c, torch.stack(ys, 1)),
        state_chunked_vs_step=state_errors(TensorDict(as_td[0]), TensorDict(as_td[1])),
        state_unrotated_chunked_vs_step={
            k: max_rel(unrotated[0][k], unrotated[1][k]) for k in unrotated[0]
        },
    )


@torch.inference_mode()
def long_sequence_accuracy(rule: str, T: int) -> dict:
    """Chunked vs step (float32) and both vs float64 chunked, over ``T`` steps of one row."""
    mixer = build_mixer(rule, D_MODEL, **options(rule)).eval()
    x = torch.randn(1, T, D_MODEL)
    y_c, s_c = mixer(x)
    state = mixer.init_state(1)
    ys = []
    for t in range(T):
        y_t, state = mixer.step(x[:, t], state)
        ys.append(y_t)
    y_s, s_s = torch.stack(ys, 1), state
    y_64, s_64 = mixer.double()(x.double())
    tail = slice(T - 1024, T)
    frame = {}
    if "angle" in s_c.keys():
        unrotated = [derotated(z) for z in (s_c, s_s, s_64)]
        frame = dict(
            state_unrotated_chunked_vs_step={
                k: max_rel(unrotated[0][k], unrotated[1][k]) for k in unrotated[0]
            },
            state_unrotated_chunked_vs_float64={
                k: max_rel(unrotated[0][k], unrotated[2][k]) for k in unrotated[0]
            },
            state_unrotated_step_vs_float64={
                k: max_rel(unrotated[1][k], unrotated[2][k]) for k in unrotated[0]
            },
        )
    if rule == "mamba3":  # the kernel alone: chunked and step on the very same float32 inputs
        frame["same_inputs"] = mamba3_same_inputs(mixer.float(), x)
    return dict(
        rule=rule,
        T=T,
        backend=rule_backends()[rule],
        chunked_vs_step=max_rel(y_c, y_s),
        chunked_vs_step_last_1024=max_rel(y_c[:, tail], y_s[:, tail]),
        chunked_vs_float64=max_rel(y_c, y_64),
        step_vs_float64=max_rel(y_s, y_64),
        state_chunked_vs_step=state_errors(s_c, s_s),
        state_chunked_vs_float64=state_errors(s_c, s_64),
        state_step_vs_float64=state_errors(s_s, s_64),
        **frame,
    )


@torch.inference_mode()
def step_latency_us(mixer, t: int, repeats: int) -> float:
    """Median latency of one step after ``t`` steps of history."""
    _, state = mixer(torch.randn(1, t, D_MODEL))
    x = torch.randn(1, D_MODEL)
    return median_time(lambda: mixer.step(x, state), repeats) * 1e6


@torch.inference_mode()
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="T up to 1024, fewer repeats")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--long-T", type=int, default=LONG_T, help="length of the accuracy run")
    parser.add_argument(
        "--accuracy-only",
        action="store_true",
        help="measure only the accuracy; keep the timing rows of the results file, marked so",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    lengths = (256, 1024) if args.quick else (256, 1024, 4096)
    repeats = 3 if args.quick else 5

    budget = count_parameters(build_mixer("mamba2", D_MODEL, **options("mamba2")))
    rows, timing_from, timing_options = [], "this run", None
    if args.accuracy_only:  # the timing rows' machine: the last full run's, however many since
        previous = json.loads((RESULTS / "memory_rules.json").read_text())
        timing_from = previous["timing_rows_measured_in"]
        if timing_from == "this run":
            timing_from = f"an earlier run, on {previous['machine']}"
        rows = previous["rows"]
        timing_options = previous.get("timing_rows_options", previous["options"])
    for rule in () if args.accuracy_only else MIXERS:
        opts = options(rule)
        mixer = build_mixer(rule, D_MODEL, param_budget=budget, **opts).eval()
        step_us = {t: step_latency_us(mixer, t, 50) for t in (10, 1000, 4000)}
        for T in lengths:
            x = torch.randn(1, T, D_MODEL)
            chunked = median_time(lambda x=x, m=mixer: m(x), repeats)
            loop = median_time(lambda x=x, m=mixer: step_loop(m, x), max(1, repeats // 2))
            rows.append(
                dict(
                    rule=rule,
                    backend=rule_backends()[rule],
                    params=count_parameters(mixer),
                    T=T,
                    chunked_s=chunked,
                    loop_s=loop,
                    speedup=loop / chunked,
                    step_us=step_us,
                )
            )
            r = rows[-1]
            print(
                f"{rule:<16}{r['params']:>10,}{T:>6}{chunked * 1e3:>11.1f}{loop * 1e3:>11.1f}"
                f"{r['speedup']:>8.1f}x  "
                + "  ".join(f"t={t}:{us:>7.0f}us" for t, us in step_us.items()),
                flush=True,
            )
    long_T = args.long_T
    torch.set_num_threads(1)  # the step loop is latency-bound: one thread is steadier
    print(
        f"\naccuracy at T={long_T}, float32, max relative error (states: the worst entry)\n"
        f"{'rule':<16}{'backend':<9}{'chunk/step':>11}{'chunk/f64':>11}{'step/f64':>11}"
        f"{'state c/s':>11}"
    )
    accuracy = []
    for rule in (r for r in MIXERS if r != "attention"):
        a = long_sequence_accuracy(rule, long_T)
        accuracy.append(a)
        print(
            f"{rule:<16}{a['backend']:<9}{a['chunked_vs_step']:>11.2e}"
            f"{a['chunked_vs_float64']:>11.2e}{a['step_vs_float64']:>11.2e}"
            f"{max(a['state_chunked_vs_step'].values()):>11.2e}",
            flush=True,
        )
    path = write_results(
        "memory_rules",
        {
            "d_model": D_MODEL,
            "param_budget": budget,
            "options": {rule: options(rule) for rule in MIXERS},
            "backends": rule_backends(),
            "quick": args.quick,
            "timing_rows_measured_in": timing_from,
            # the options the timing rows were measured with (they may predate today's)
            "timing_rows_options": timing_options or {rule: options(rule) for rule in MIXERS},
            "rows": rows,
            "accuracy": accuracy,
            "accuracy_note": "attention not measured at this length: no scan, see the docstring",
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    print(
        f"{'rule':<16}{'params':>10}{'T':>6}{'chunked ms':>11}{'loop ms':>11}{'speedup':>9}  step latency"
    )
    main()
