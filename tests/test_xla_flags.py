"""`prefer_fast_compilation` and `prefer_fast_execution` set their XLA flags only
where that is safe: never over a choice already in XLA_FLAGS, never on a jaxlib
they were not measured on, and never once the backend exists; and a process
given a flag runs with it."""

import os
import subprocess
import sys

import pytest

from diffmuscle import _xla_flags
from diffmuscle._xla_flags import FAST_COMPILE_FLAG, FAST_RUN_FLAG, prefer_fast_compilation, prefer_fast_execution

# (the function, its flag, a user's own choice of the same option)
PREFERENCES = [
    (prefer_fast_compilation, FAST_COMPILE_FLAG, "--xla_cpu_use_fusion_emitters=true"),
    (prefer_fast_execution, FAST_RUN_FLAG, "--xla_backend_extra_options=xla_cpu_enable_fast_min_max"),
]


@pytest.mark.parametrize("prefer, flag, _", PREFERENCES)
def test_the_flag_is_added_once_beside_other_flags(monkeypatch, prefer, flag, _):
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 10))
    monkeypatch.setattr(_xla_flags, "_backend_started", lambda: False)
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert prefer(env)
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2", flag]
    assert prefer(env) and env["XLA_FLAGS"].count(flag.split("=")[0]) == 1
    empty = {}
    assert prefer(empty) and empty["XLA_FLAGS"] == flag


def test_both_flags_go_together(monkeypatch):
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 10))
    monkeypatch.setattr(_xla_flags, "_backend_started", lambda: False)
    env = {}
    assert prefer_fast_compilation(env) and prefer_fast_execution(env)
    assert env["XLA_FLAGS"].split() == [FAST_COMPILE_FLAG, FAST_RUN_FLAG]


@pytest.mark.parametrize("prefer, flag, users", PREFERENCES)
def test_a_users_choice_another_jaxlib_or_a_started_backend_is_left_alone(monkeypatch, prefer, flag, users):
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 10))
    monkeypatch.setattr(_xla_flags, "_backend_started", lambda: False)
    mine = {"XLA_FLAGS": users}
    assert not prefer(mine) and mine["XLA_FLAGS"] == users
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 11))
    later = {}
    assert not prefer(later) and "XLA_FLAGS" not in later
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 10))
    monkeypatch.setattr(_xla_flags, "_backend_started", lambda: True)
    started = {}
    assert not prefer(started) and "XLA_FLAGS" not in started


@pytest.mark.parametrize("prefer, flag, _", PREFERENCES)
def test_a_fresh_process_runs_with_the_flag_and_computes(prefer, flag, _):
    code = (
        "import os, jax.numpy as jnp\n"
        f"from diffmuscle._xla_flags import {prefer.__name__}\n"
        f"print({prefer.__name__}(), os.environ.get('XLA_FLAGS', ''), float(jnp.sum(jnp.arange(4.0) ** 2)))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    # on the jaxlib releases it was measured on the flag is set, and XLA accepts it
    assert out[0] == str(_xla_flags._jaxlib_release() in _xla_flags._MEASURED_ON)
    assert (flag in out) == (out[0] == "True")
    assert float(out[-1]) == 14.0


@pytest.mark.parametrize(
    "argv, bound",
    [
        (["fit", "x", "--out", "o"], "compile"),
        (["reproduce", "--quick"], "compile"),
        (["study", "c.json"], "run"),
        (["bench", "study"], "run"),
        (["bench", "sim"], None),  # the library's kernels as a notebook runs them
        (["simulate", "--params", "p", "--experiment", "e", "--out", "o"], None),
        (["control", "--model", "m", "--load", "l", "--controller", "pid"], None),
    ],
)
def test_which_commands_ask_for_which_flag(argv, bound):
    from diffmuscle import cli

    assert cli.command_bound(cli.build_parser().parse_args(argv)) == bound


def test_main_asks_for_the_commands_flag(monkeypatch, tmp_path, capsys):
    from diffmuscle import cli

    asked = []
    monkeypatch.setattr(cli, "prefer_fast_compilation", lambda: asked.append("compile") or True)
    monkeypatch.setattr(cli, "prefer_fast_execution", lambda: asked.append("run") or True)
    missing = tmp_path / "no-such-experiment"
    assert cli.main(["fit", str(missing), "--out", str(tmp_path / "fit")]) == 2
    assert asked == ["compile"]
    p = tmp_path / "no-such-params.json"
    assert cli.main(["simulate", "--params", str(p), "--experiment", str(missing), "--out", str(tmp_path / "sim")]) == 2
    assert asked == ["compile"]  # a simulation keeps XLA's defaults
    assert cli.main(["study", str(tmp_path / "no-such-config.json"), "--out", str(tmp_path / "st")]) == 2
    assert asked == ["compile", "run"]
    assert "no-such" in capsys.readouterr().err


def test_brief_options_only_on_the_measured_jaxlib(monkeypatch):
    options = _xla_flags.brief_options()
    assert options == {"xla_backend_optimization_level": 0}
    options["xla_backend_optimization_level"] = 3  # a copy: a caller cannot change the next program's
    assert _xla_flags.brief_options() == {"xla_backend_optimization_level": 0}
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 11))
    assert _xla_flags.brief_options() is None


def test_a_brief_program_computes_what_the_plain_one_does():
    """LLVM's lowest level changes the code, not the arithmetic's meaning:
    the errors-in-variables Hessian of a noisy fit's start, brief against
    XLA's default level, agrees to rounding."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from diffmuscle.identify import eiv

    x = jnp.linspace(-2.0, 3.0, 64, dtype=jnp.float64)

    def f(p):
        def body(c, xk):
            c = 0.9 * c + jnp.tanh(p[0] * xk + p[1] * c) * p[2]
            return c, c * c

        return jnp.sum(jax.lax.scan(body, jnp.zeros((), p.dtype), x)[1])

    p = jnp.asarray([0.7, -0.3, 1.2])
    brief = jax.jit(jax.hessian(f), compiler_options=_xla_flags.brief_options())(p)
    plain = jax.jit(jax.hessian(f))(p)
    np.testing.assert_allclose(np.asarray(brief), np.asarray(plain), rtol=1e-12, atol=1e-13)
    assert eiv.eiv_gradient_hessian.compiler_options == _xla_flags.brief_options()
    assert eiv._newton_path_jit.compiler_options is None  # a loop: XLA's level
