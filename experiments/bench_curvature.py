"""Cost of the curvature operators relative to one policy gradient.

For the linear softmax policy at CartPole size and the Gaussian MLP at
Humanoid size, on random float32 batches of N samples, this times

- ``gradient``: one ``curvature.policy_gradient``;
- ``build+apply``: linearise an operator at θ and apply it once, i.e. one
  standalone Hessian-vector product;
- ``apply (linearised)``: one more application of an operator already
  linearised, i.e. what each conjugate-gradient iteration pays;

for each of ``h1``, ``h2``, ``fisher``, ``acgn1`` and ``acgn2``, and gives each
as a multiple of the gradient (the issue's targets: build+apply ≤ 2.5×,
apply < 2×).

Every quantity is the per-iteration cost of a jitted ``lax.fori_loop`` whose
iterations each consume the previous result (the unit-normalised gradient or
product nudges θ, the product becomes the next v), so XLA can neither hoist
nor skip the work. The trip count is traced, so each loop compiles once, and
the per-iteration cost is ``(t(K) - t(0)) / K`` from steady-state wall times,
which cancels dispatch and one-off work such as the single linearisation of
the ``apply`` loop. The repeats run round-robin over all quantities; a time is
the median over repeats, a ratio the median of the per-repeat ratios to the
gradient timed in the same round, which keeps it steady when other processes
load the machine. Compile time (lower + compile) is reported separately.

The figures go to ``--out`` (JSON: ``experiments.bench_pages``); ``--page``
writes the speed page's table from a record and runs nothing.

    python -m experiments.bench_curvature [--batches 2048 16384] [--quick]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from experiments import bench_pages
from sottac_jax.core import curvature
from sottac_jax.core.policies import GaussianMLP, LinearSoftmax, Policy

OPERATORS: dict[str, Callable] = {
    "h1": curvature.h1,
    "h2": curvature.h2,
    "fisher": curvature.fisher,
    "acgn1": curvature.acgn1,
    "acgn2": curvature.acgn2,
}
BUILD_APPLY_TARGET = 2.5
APPLY_TARGET = 2.0
_STEP = 1e-4  # how far θ moves along the previous result; any size keeps the dependency


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    policy: Policy


CASES = (
    Case("LinearSoftmax 4→2 (CartPole)", LinearSoftmax(obs_dim=4, num_actions=2, bias=True)),
    Case("GaussianMLP 244→64→64→17 (Humanoid)", GaussianMLP(obs_dim=244, action_dim=17, hidden=(64, 64))),
)
QUICK_CASES = (
    Case("LinearSoftmax 4→2", LinearSoftmax(obs_dim=4, num_actions=2, bias=True)),
    Case("GaussianMLP 8→8→2", GaussianMLP(obs_dim=8, action_dim=2, hidden=(8,))),
)


class Batch(NamedTuple):
    obs: jax.Array  # [N, obs_dim]
    actions: jax.Array  # [N] or [N, action_dim]
    weights: jax.Array  # [N]


class Problem(NamedTuple):
    params: curvature.Params
    v: curvature.Params  # unit-norm, shaped like params
    batch: Batch


class Settings(NamedTuple):
    inner: int | None  # K; None picks it from min_time_s
    repeats: int
    min_time_s: float


class Timing(NamedTuple):
    compile_s: float
    inner: int  # K
    samples: tuple[float, ...]  # seconds per iteration, one per repeat

    @property
    def median_s(self) -> float:
        return statistics.median(self.samples)

    def ratio(self, baseline: "Timing") -> float:
        """Median over repeats of the ratio to ``baseline`` timed in the same round."""
        return statistics.median(t / b for t, b in zip(self.samples, baseline.samples))


def make_problem(policy: Policy, n: int, key: jax.Array) -> Problem:
    """A random float32 problem with a batch of ``n`` samples."""
    k_params, k_v, k_obs, k_act, k_w = jax.random.split(key, 5)
    params = policy.init(k_params)
    if isinstance(policy, LinearSoftmax):
        # The zero init is the uniform policy; move off it so no term vanishes.
        params = jax.tree.map(lambda x: 0.5 * jax.random.normal(k_params, x.shape, x.dtype), params)
        actions = jax.random.randint(k_act, (n,), 0, policy.num_actions)
    else:
        actions = jax.random.uniform(k_act, (n, policy.action_dim), jnp.float32, -1.0, 1.0)
    v = _unit(optax.tree.random_like(k_v, params))
    obs = jax.random.normal(k_obs, (n, policy.obs_dim), jnp.float32)
    weights = jax.random.normal(k_w, (n,), jnp.float32)
    return Problem(params, v, Batch(obs, actions, weights))


def _unit(tree):
    norm = optax.tree.norm(tree)
    return jax.tree.map(lambda x: x / (norm + 1e-30), tree)


def _nudge(params, direction):
    return optax.tree.add_scale(params, _STEP, direction)


def gradient_loop(log_prob):
    """``n`` gradients, each at θ nudged along the previous one."""

    def run(n, params, v, batch):
        del v

        def body(_, p):
            return _nudge(p, _unit(curvature.policy_gradient(log_prob, p, *batch)))

        return jax.lax.fori_loop(0, n, body, params)

    return run


def build_apply_loop(log_prob, build):
    """``n`` times: linearise at θ, apply to v; θ and v are fed back."""

    def run(n, params, v, batch):
        def body(_, carry):
            p, u = carry
            hu = _unit(build(log_prob, p, *batch)(u))
            return _nudge(p, hu), hu

        return jax.lax.fori_loop(0, n, body, (params, v))

    return run


def apply_loop(log_prob, build):
    """Linearise once, then ``n`` applications by power iteration."""

    def run(n, params, v, batch):
        operator = build(log_prob, params, *batch)
        return jax.lax.fori_loop(0, n, lambda _, u: _unit(operator(u)), v)

    return run


def _wall(compiled, n: int, problem: Problem) -> float:
    start = time.perf_counter()
    jax.block_until_ready(compiled(jnp.int32(n), *problem))
    return time.perf_counter() - start


def time_loops(loops: dict[str, Callable], problem: Problem, settings: Settings) -> dict[str, Timing]:
    """Compile each loop once and time one iteration as ``(t(K) - t(0)) / K``.

    Without ``settings.inner``, each loop's K is the smallest power of two
    whose loop runs for at least ``settings.min_time_s``. The repeats go
    round-robin over the loops so that load from other processes falls on all
    of them alike.
    """
    compiled, compile_s, inner = {}, {}, {}
    for name, loop in loops.items():
        start = time.perf_counter()
        compiled[name] = jax.jit(loop).lower(jnp.int32(1), *problem).compile()
        compile_s[name] = time.perf_counter() - start
        _wall(compiled[name], 1, problem)
        k = settings.inner or 1
        while settings.inner is None and min(_wall(compiled[name], k, problem) for _ in range(2)) < settings.min_time_s:
            k *= 2
        inner[name] = k
    samples = {name: [] for name in loops}
    for _ in range(settings.repeats):
        for name, fn in compiled.items():
            k = inner[name]
            samples[name].append((_wall(fn, k, problem) - _wall(fn, 0, problem)) / k)
    return {name: Timing(compile_s[name], inner[name], tuple(samples[name])) for name in loops}


class Row(NamedTuple):
    policy: str
    n: int
    quantity: str
    build_apply: Timing  # the gradient itself on the "gradient" row
    apply: Timing | None  # None on the "gradient" row


def bench_case(case: Case, n: int, settings: Settings, key: jax.Array) -> list[Row]:
    """The gradient row, then one row per operator, for one policy and N."""
    log_prob = case.policy.log_prob
    loops = {"gradient": gradient_loop(log_prob)}
    for name, build in OPERATORS.items():
        loops[f"{name} build+apply"] = build_apply_loop(log_prob, build)
        loops[f"{name} apply"] = apply_loop(log_prob, build)
    timings = time_loops(loops, make_problem(case.policy, n, key), settings)
    rows = [Row(case.name, n, "gradient", timings["gradient"], None)]
    for name in OPERATORS:
        rows.append(Row(case.name, n, name, timings[f"{name} build+apply"], timings[f"{name} apply"]))
    return rows


def _table(header: list[str], lines: list[list[str]]) -> str:
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]

    def fmt(cells):
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"

    rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([fmt(header), rule, *map(fmt, lines)])


def with_ratios(rows: list[Row]):
    """``(row, build+apply ratio, apply ratio or None)`` per row: the ratios to the gradient of its
    policy and N (the row before its operators)."""
    for row in rows:
        if row.apply is None:
            gradient = row.build_apply
        yield row, row.build_apply.ratio(gradient), None if row.apply is None else row.apply.ratio(gradient)


def missed(row: Row, ratio: float, apply_ratio: float | None) -> list[str]:
    """The targets an operator's row misses, as ``format_results`` lists them."""
    if apply_ratio is None:
        return []
    where = f"{row.policy} N={row.n} {row.quantity}"
    return ([f"{where} build+apply {ratio:.2f}×"] if ratio > BUILD_APPLY_TARGET else []) + (
        [f"{where} apply {apply_ratio:.2f}×"] if apply_ratio >= APPLY_TARGET else [])


def targets_lines(misses: list[str]) -> list[str]:
    return [f"Targets: build+apply ≤ {BUILD_APPLY_TARGET}× gradient, "
            f"apply (linearised) < {APPLY_TARGET}× gradient.",
            "Missed: " + ("; ".join(misses) if misses else "none.")]


def format_results(rows: list[Row]) -> str:
    """The timing table, the compile-time table and the missed targets."""
    timing, compiles, misses = [], [], []
    for row, ratio, apply_ratio in with_ratios(rows):
        cells = [row.policy, str(row.n), row.quantity]
        line = cells + [f"{1e3 * row.build_apply.median_s:.3f}", f"{ratio:.2f}"]
        compile_line = cells + [f"{row.build_apply.compile_s:.2f}", str(row.build_apply.inner)]
        if row.apply is None:
            line += ["", ""]
            compile_line += ["", ""]
        else:
            line += [f"{1e3 * row.apply.median_s:.3f}", f"{apply_ratio:.2f}"]
            compile_line += [f"{row.apply.compile_s:.2f}", str(row.apply.inner)]
            misses += missed(row, ratio, apply_ratio)
        timing.append(line)
        compiles.append(compile_line)
    header = ["policy", "N", "quantity"]
    return "\n".join(
        [
            _table(
                header
                + [
                    "build+apply: median ms",
                    "ratio to gradient",
                    "apply (linearised): median ms",
                    "ratio to gradient",
                ],
                timing,
            ),
            "",
            _table(
                header + ["build+apply: compile s", "build+apply: K", "apply: compile s", "apply: K"],
                compiles,
            ),
            "",
            *targets_lines(misses),
        ]
    )


def _timing_record(timing: Timing | None) -> dict | None:
    return None if timing is None else {"compile_s": timing.compile_s, "inner": timing.inner,
                                        "samples_s": list(timing.samples)}


def _timing(record: dict | None) -> Timing | None:
    return None if record is None else Timing(record["compile_s"], record["inner"], tuple(record["samples_s"]))


def record_rows(rows: list[Row]) -> list[dict]:
    """The rows as JSON: per quantity its compile seconds, K and seconds per iteration of every repeat."""
    return [{"policy": r.policy, "n": r.n, "quantity": r.quantity, "build_apply": _timing_record(r.build_apply),
             "apply": _timing_record(r.apply)} for r in rows]


def _ms(seconds: float) -> str:
    """Milliseconds to three significant figures."""
    ms = 1e3 * seconds
    return f"{ms:.{max(0, 2 - math.floor(math.log10(ms)))}f}" if ms > 0 else f"{ms:.3f}"


def page_markdown(record: dict, record_path: str) -> str:
    """The speed page's table of a record: per policy and N the gradient's time, then per operator
    build+apply and apply as multiples of it; the targets and the misses below."""
    rows = [Row(r["policy"], r["n"], r["quantity"], _timing(r["build_apply"]), _timing(r["apply"]))
            for r in record["rows"]]
    inner = (f"K = {record['inner']}" if record["inner"] else
             f"K the smallest power of two running ≥ {record['min_time_s']} s")
    lines = [bench_pages.headline(
        record, record_path, f"jax {record['jax']} on {record['device']}, float32, median of {record['repeats']} "
        f"repeats, {inner}; each cell build+apply / apply (linearised), the medians of the per-round ratios "
        f"to the gradient"), "",
        "| policy | N | gradient ms | " + " | ".join(dict.fromkeys(r.quantity for r in rows if r.apply)) + " |",
        "|---|---|---|" + "---|" * len({r.quantity for r in rows if r.apply})]
    misses, table = [], {}
    for row, ratio, apply_ratio in with_ratios(rows):
        if apply_ratio is None:
            table[row.policy, row.n] = [row.policy, str(row.n), _ms(row.build_apply.median_s)]
        else:
            table[row.policy, row.n].append(f"{ratio:.2f}× / {apply_ratio:.2f}×")
            misses += missed(row, ratio, apply_ratio)
    lines += ["| " + " | ".join(cells) + " |" for cells in table.values()]
    return "\n".join(lines + [""] + targets_lines(misses))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_curvature", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--batches",
        type=int,
        nargs="+",
        default=[2048, 16384],
        metavar="N",
        help="batch sizes N to time (default: 2048 16384)",
    )
    parser.add_argument(
        "--repeats", type=int, default=7, help="steady-state measurements whose median is reported (default: 7)"
    )
    parser.add_argument(
        "--inner",
        type=int,
        default=None,
        metavar="K",
        help="K, loop iterations per measurement, timed as t(K) - t(0) "
        "(default: the smallest power of two running for --min-time)",
    )
    parser.add_argument(
        "--min-time",
        type=float,
        metavar="SECONDS",
        default=0.25,
        help="seconds a K-iteration loop should last when K is chosen (default: 0.25)",
    )
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the random problems (default: 0)")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke test, mostly compile time: small policies, N = 64, K = 2, 2 repeats (overrides the flags above)",
    )
    bench_pages.add_arguments(parser, "docs/results/speed/bench_curvature.json")
    args = parser.parse_args(argv)
    if bench_pages.page_only(parser, args, "bench_curvature", page_markdown):
        return
    cases = CASES
    if args.quick:
        cases, args.batches, args.inner, args.repeats = QUICK_CASES, [64], 2, 2
    if args.repeats < 1 or min(args.batches) < 1 or (args.inner is not None and args.inner < 1):
        parser.error("--batches, --repeats and --inner must be positive")
    settings = Settings(args.inner, args.repeats, args.min_time)

    record = bench_pages.new_record("bench_curvature", argv)
    start = time.perf_counter()
    device = jax.devices()[0]
    print(f"jax {jax.__version__} on {device.platform} ({device.device_kind}), median of {args.repeats} repeats\n")
    key = jax.random.key(args.seed)
    rows = [
        row
        for case in cases
        for n in args.batches
        for row in bench_case(case, n, settings, jax.random.fold_in(key, n))
    ]
    print(format_results(rows))
    total_s = time.perf_counter() - start
    print(f"\nTotal runtime: {total_s:.1f} s")
    record.update(jax=jax.__version__, device=f"{device.platform} ({device.device_kind})", quick=args.quick,
                  batches=args.batches, repeats=args.repeats, inner=args.inner, min_time_s=args.min_time,
                  seed=args.seed, targets={"build_apply": BUILD_APPLY_TARGET, "apply": APPLY_TARGET},
                  rows=record_rows(rows), total_s=total_s)
    out = bench_pages.write_record(record, args.out or "docs/results/speed/bench_curvature.json")
    print(f"record written to {out}")


if __name__ == "__main__":
    main()
