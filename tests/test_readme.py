"""The README's API example runs as written and takes the step it says."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import jax
import jax.flatten_util
import numpy as np
import pytest

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)

README = Path(__file__).resolve().parent.parent / "README.md"


def test_the_api_example_runs_and_solves_the_acgn2_system(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    code = next(b for b in blocks if "curvature.acgn2" in b)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - the README's own example
    iterations, nonpositive = capsys.readouterr().out.split()
    assert nonpositive == "False" and 1 <= int(iterations) <= 10
    # The step solves the damped system: -(H2 + λI) Δ = g, checked densely.
    flat = lambda tree: jax.flatten_util.ravel_pytree(tree)[0]  # noqa: E731
    g, step, A = scope["g"], scope["step"], scope["A"]
    np.testing.assert_allclose(flat(A(step)), flat(g), rtol=1e-4, atol=1e-6)
    moved = flat(scope["new_params"]) - flat(scope["params"])
    np.testing.assert_allclose(moved, 0.5 * flat(step), rtol=1e-6)


def _commands(module: str) -> list[list[str]]:
    """The argument lists of the README's ``python -m experiments.<module>`` lines, comments dropped."""
    block = next(b for b in re.findall(r"```bash\n(.*?)```", README.read_text(), re.S) if "--resume" in b)
    prefix = f"python -m experiments.{module} "
    return [shlex.split(line.split("#")[0])[3:] for line in block.splitlines() if line.startswith(prefix)]


def test_the_readme_resumes_and_extends_runs_its_own_commands_made():
    from experiments import cli
    from experiments import train as train_cli

    made = {}
    for argv in (a for a in _commands("train") if "--help" not in a):
        args = train_cli.build_parser(argv).parse_args(argv)
        if args.resume is None:
            config = cli.config_from_args(args)
            if args.out is not None:
                made[args.out] = config
            continue
        assert args.resume in made, f"--resume {args.resume}: no README command writes that folder"
        saved = made[args.resume]
        if args.total_steps is not None:  # an extension: only a constant schedule's budget can change
            assert args.total_steps > saved.total_steps and saved.actor_schedule == "constant", argv
    assert any(a.count("--total-steps") and a.count("--resume") for a in _commands("train"))
