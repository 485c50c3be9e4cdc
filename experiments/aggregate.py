"""Methods compared across tasks: normalised scores, rliable's aggregates, a results page.

    python -m experiments.aggregate --measure-random humanoid Hopper-v5 HalfCheetah-v5 Walker2d-v5 Ant-v5 \\
        --reference docs/results/aggregate/reference.json
    python -m experiments.aggregate --envs humanoid Hopper-v5 HalfCheetah-v5 Walker2d-v5 Ant-v5 \\
        --methods acgn2 trpo ppo --page docs/results/aggregate.md

The first measures a uniformly random policy's return on each task (100 fresh episodes, seeded)
and writes it with the best published figure (``sottac_jax.analysis.aggregate.PUBLISHED``) to the
reference file. The second reads the run records (``--records``, default
``docs/results/run-records``), normalises each task's final returns to 0 (random) and 1 (best
published), and writes the page's generated block, its figure of performance profiles and the
numbers (``aggregate.json``) beside the page, in a folder named after it; and each method not in
``--baselines`` (default trpo ppo) against each baseline, task by task: one-sided Mann–Whitney on
the seeds both records have, Holm-adjusted over the tasks × baselines, and whether that method is
ahead of every baseline on two tasks with its probability of improvement over PPO above 0.5.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from experiments.cli import Parser

PROG = "python -m experiments.aggregate"
RECORDS = Path("docs/results/run-records")
REFERENCE = Path("docs/results/aggregate/reference.json")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--measure-random", nargs="+", default=None, metavar="ENV",
                        help="measure a random policy's return on these tasks and write the reference file")
    parser.add_argument("--episodes", type=int, default=100, help="fresh episodes per task (default 100)")
    parser.add_argument("--reference", default=str(REFERENCE), help=f"the reference file (default {REFERENCE})")
    parser.add_argument("--envs", nargs="+", default=None, help="the tasks of the aggregate")
    parser.add_argument("--methods", nargs="+", default=None, help="the methods compared")
    parser.add_argument("--baselines", nargs="*", default=["trpo", "ppo"],
                        help="each other method of --methods is tested against these, task by task (one-sided "
                             "Mann–Whitney, Holm over tasks × baselines; default trpo ppo; none: no tests)")
    parser.add_argument("--records", default=str(RECORDS), help=f"run records, <env>/<method>/ (default {RECORDS})")
    parser.add_argument("--page", default=None, help="the results page whose generated block is written")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from sottac_jax.analysis import aggregate
    from sottac_jax.analysis.results_table import replace_block
    from sottac_jax.runs import run_folder

    try:
        if args.measure_random:
            unknown = [e for e in args.measure_random if e not in aggregate.PUBLISHED]
            if unknown:
                raise ValueError(f"no published figure for {', '.join(unknown)}; known: {', '.join(aggregate.PUBLISHED)}")
            if args.episodes < 2:
                raise ValueError(f"--episodes must be at least 2, got {args.episodes}")
        else:
            if not (args.envs and args.methods and args.page):
                raise ValueError("give --envs, --methods and --page (or --measure-random ENV...)")
            reference = json.loads(Path(args.reference).read_text())
            scores = aggregate.normalised_scores(Path(args.records), args.envs, args.methods, reference)
            missing = [b for b in args.baselines if b not in args.methods]
            if missing:
                raise ValueError(f"--baselines {' '.join(missing)}: not among --methods {' '.join(args.methods)}")
            ahead = aggregate.ahead_of_baselines(Path(args.records), args.envs, args.methods, args.baselines)
            if not Path(args.page).exists():
                raise ValueError(f"{args.page} does not exist; start the page with its title")
    except (ValueError, OSError) as err:
        parser.error(str(err))
    if args.measure_random:
        path = Path(args.reference)
        body = json.loads(path.read_text()) if path.exists() else {}
        for env in args.measure_random:
            measured = aggregate.random_return(env, args.episodes)
            published, source = aggregate.PUBLISHED[env]
            body[env] = {"random": measured["mean"], "random_std": measured["std"], "episodes": measured["episodes"],
                         "seed": measured["seed"], "physics": measured["physics"], "published": published,
                         "published_source": source}
            print(f"{env}: random {measured['mean']:,.1f} ± {measured['std']:,.1f} over {args.episodes} episodes; "
                  f"published {published:,.0f}")
        path.parent.mkdir(parents=True, exist_ok=True)
        run_folder.write_json(path, body)
        return 0
    result = aggregate.aggregates(scores)
    result["ahead"] = aggregate.with_improvement(ahead, result["improvement"])
    page = Path(args.page)
    folder = page.with_suffix("")
    folder.mkdir(parents=True, exist_ok=True)
    aggregate.plot_profiles(folder / "profiles.png", result)
    run_folder.write_json(folder / "aggregate.json", {**result, "reference": reference, "records": args.records})
    command = " ".join([PROG, "--envs", *args.envs, "--methods", *args.methods, "--baselines", *args.baselines,
                        "--records", args.records,
                        "--reference", args.reference, "--page", args.page])
    body = aggregate.markdown(result, scores, reference, f"{folder.name}/profiles.png")
    run_folder.write_text(page, replace_block(page.read_text(), shlex.join(shlex.split(command)), body))
    print(f"wrote {page}, {folder / 'profiles.png'}, {folder / 'aggregate.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
