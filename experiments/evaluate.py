"""Evaluate a saved run's policies on fresh episodes.

    python -m experiments.evaluate runs/npg                  # the final checkpoint, 100 episodes per seed
    python -m experiments.evaluate runs/npg --checkpoint 40 --episodes 20

Loads the newest checkpoint of the run folder (or ``--checkpoint N``; the
steps are the folder names under ``checkpoints/``), runs ``--episodes``
fresh episodes per seed with the sampled and with the greedy policy, prints
a table and writes ``evaluation.json`` into the folder. ``--video FILE``
records one greedy episode per seed (``sottac_jax.runs.video``; an env without a
renderer here is said so, and the evaluation still stands). Bad input exits 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# MuJoCo's renderer picks its OpenGL layer when first imported: EGL works without a display.
os.environ.setdefault("MUJOCO_GL", "egl")

from experiments import cli
from experiments.cli import Parser
from sottac_jax.runs.evaluation import evaluate_run, load_saved
from sottac_jax.runs.video import FORMATS, VideoError, record

PROG = "python -m experiments.evaluate"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("run", metavar="DIR", help="a run folder written by experiments.train or experiments.sweep")
    parser.add_argument("--checkpoint", type=int, default=None, metavar="N", help="checkpoint step (default: newest)")
    parser.add_argument("--episodes", type=int, default=100, help="fresh episodes per seed and mode (default 100)")
    parser.add_argument("--video", default=None, metavar="FILE",
                        help="also record one greedy episode per seed into FILE (.gif or .mp4)")
    cli.add_compile_cache_flag(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not Path(args.run, "config.json").exists():
        parser.error(f"{args.run} is not a run folder (it has no config.json)")
    if args.video is not None and Path(args.video).suffix not in FORMATS:
        parser.error(f"--video {args.video}: the file must end in {' or '.join(FORMATS)}")
    cli.use_compile_cache(args)
    try:
        result = evaluate_run(args.run, step=args.checkpoint, episodes=args.episodes)
    except ValueError as err:
        parser.error(str(err))
    video = None
    if args.video is not None:
        try:
            video = record(load_saved(args.run, result["checkpoint"]), args.video)
        except VideoError as err:
            print(f"no video: {err}", file=sys.stderr)
    state = "final" if result["complete"] else "not final"
    print(f"{result['env']} / {result['method']}: checkpoint {result['checkpoint']} ({state}, "
          f"{result['env_steps_per_seed']:,} env steps per seed), {result['episodes']} episodes per seed")
    names = result["swept"]
    header = "".join(f"{n:>14}" for n in names) + f"{'seed':>8}{'sampled':>22}{'greedy':>22}"
    print(header)
    for lane in result["lanes"]:
        cells = "".join(f"{lane[n]!s:>14}" for n in names)
        sam, gre = lane["sampled"], lane["greedy"]
        print(f"{cells}{lane['seed']:>8}{sam['mean']:>14.1f} ± {sam['std']:<5.1f}{gre['mean']:>14.1f} ± {gre['std']:<5.1f}")
    print(f"wrote {Path(args.run) / 'evaluation.json'}")
    if video is not None:
        merged = (f" ({video['drawn']} drawn, identical consecutive ones merged)"
                  if video["drawn"] != video["frames"] else "")
        print(f"wrote {video['file']}: {video['frames']} frames{merged}, one greedy episode per seed "
              f"({', '.join(map(str, video['episode_frames']))} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
