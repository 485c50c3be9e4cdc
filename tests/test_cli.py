"""The command line's parsing: negative numbers as values, an unknown env or method under --help,
the rounding note."""

from __future__ import annotations

import math

import pytest

from experiments import cli
from experiments import sweep as sweep_cli
from experiments import train as train_cli
from sottac_jax.defaults import default_config

pytestmark = pytest.mark.run  # run-level: a training run, a command or a compiled rollout (README: test tiers)


def _args(argv):
    return train_cli.build_parser(argv).parse_args(argv)


@pytest.mark.parametrize("value, expected", [
    ("-1e-2", -0.01), ("-1E+2", -100.0), ("-inf", -math.inf), ("-3", -3.0), ("-.5", -0.5), ("-1_000.5", -1000.5),
])
def test_an_option_takes_any_negative_number(value, expected):
    assert _args(["--damping", value]).damping == expected


def test_negative_numbers_reach_the_config_and_other_values_are_untouched():
    argv = ["--env", "cartpole", "--method", "acgn2", "--damping", "-1e-2", "--actor-lr", "1e-3", "--seeds", "3", "4"]
    config = cli.config_from_args(_args(argv))
    assert config.damping == -0.01 and config.actor_lr == 0.001 and config.seeds == (3, 4)
    assert _args(["--seeds", "3", "-4"]).seeds == [3, -4]  # a negative int after a value: argparse's own case
    assert cli.join_negative_numbers(["--damping", "-1e-2", "--quiet", "--gamma=0.9", "-inf"]) == \
        ["--damping=-1e-2", "--quiet", "--gamma=0.9", "-inf"]  # after a --opt=value token, no join
    assert cli.join_negative_numbers(["--out", "-x", "--", "--damping", "-1e-2"]) == \
        ["--out", "-x", "--", "--damping", "-1e-2"]  # not a number; nothing after --
    grid = sweep_cli.build_parser(["--grid", "damping=-1e-2,-0.1"]).parse_args(["--grid", "damping=-1e-2,-0.1"])
    assert grid.grid == ["damping=-1e-2,-0.1"]


def test_a_value_missing_after_an_option_is_still_an_error(capsys):
    with pytest.raises(SystemExit) as exc:
        _args(["--damping", "--quiet"])
    assert exc.value.code == 2 and "--damping: expected one argument" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--env", "nope", "--help"], "unknown environment 'nope'; valid: cartpole, lunarlander, reacher, humanoid"),
    (["--env", "gymnax:Nope-v0", "--help"], "unknown gymnax environment 'Nope-v0'"),
    (["--method", "newton", "--help"], "unknown method 'newton'; valid methods: vanilla, npg"),
    (["--env", "nope"], "unknown environment 'nope'"),
])
def test_an_unknown_env_or_method_exits_2_even_under_help(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        _args(argv)
    out, err = capsys.readouterr()
    assert exc.value.code == 2 and message in err and "hyperparameters" not in out


def test_help_shows_the_defaults_of_a_known_env_and_method(capsys):
    with pytest.raises(SystemExit) as exc:
        _args(["--env", "cartpole", "--method", "acgn2", "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and "cartpole/acgn2: 0.95" in " ".join(out.split())


def test_the_rounding_note_is_said_once_and_names_a_smaller_chunk(capsys):
    # CartPole's batch is 8 envs x 256 steps = 2048 and a chunk 8 iterations (16384 steps): 20000 steps are
    # 2 chunks = 32768. The least whole number of iterations is ceil(20000 / 2048) = 10, which 5 divides:
    # --iterations-per-chunk 5 gives 10 x 2048 = 20480 in 2 chunks.
    configs = [default_config("cartpole", m, total_steps=20000) for m in ("vanilla", "npg", "acgn1", "acgn2")]
    assert {(c.batch_size, c.iterations_per_chunk) for c in configs} == {(2048, 8)}
    cli.note_rounding(*configs)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1
    assert "rounded up to 32768 env steps per seed (whole chunks of 16384)" in lines[0]
    assert "--iterations-per-chunk 5 gives 20480 in 2 chunks" in lines[0]
    assert cli.rounding_note(default_config("cartpole", "npg", total_steps=32768)) is None
    # 16384 + 1: 9 iterations at least, 3 divides 9 (and nothing from 4 to 7 does): 3 x 3 x 2048 = 18432.
    assert "--iterations-per-chunk 3 gives 18432 in 3 chunks" in cli.rounding_note(
        default_config("cartpole", "npg", total_steps=16385))
