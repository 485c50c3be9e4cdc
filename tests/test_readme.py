"""The README's API example runs as written and takes the step it says."""

from __future__ import annotations

import re
from pathlib import Path

import jax
import jax.flatten_util
import numpy as np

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
