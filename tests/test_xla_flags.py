"""`prefer_fast_compilation` sets its XLA flag only where that is safe: never over a
choice already in XLA_FLAGS, never on a jaxlib it was not measured on, and never
once the backend exists; and a process given the flag runs with it."""

import os
import subprocess
import sys

from diffmuscle import _xla_flags
from diffmuscle._xla_flags import FAST_COMPILE_FLAG, prefer_fast_compilation


def test_the_flag_is_added_once_beside_other_flags(monkeypatch):
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 10))
    monkeypatch.setattr(_xla_flags, "_backend_started", lambda: False)
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert prefer_fast_compilation(env)
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2", FAST_COMPILE_FLAG]
    assert prefer_fast_compilation(env) and env["XLA_FLAGS"].count("fusion_emitters") == 1
    empty = {}
    assert prefer_fast_compilation(empty) and empty["XLA_FLAGS"] == FAST_COMPILE_FLAG


def test_a_users_choice_another_jaxlib_or_a_started_backend_is_left_alone(monkeypatch):
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 10))
    monkeypatch.setattr(_xla_flags, "_backend_started", lambda: False)
    mine = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
    assert not prefer_fast_compilation(mine) and mine["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 11))
    later = {}
    assert not prefer_fast_compilation(later) and "XLA_FLAGS" not in later
    monkeypatch.setattr(_xla_flags, "_jaxlib_release", lambda: (0, 10))
    monkeypatch.setattr(_xla_flags, "_backend_started", lambda: True)
    started = {}
    assert not prefer_fast_compilation(started) and "XLA_FLAGS" not in started


def test_a_fresh_process_runs_with_the_flag_and_computes():
    code = (
        "import os, jax.numpy as jnp\n"
        "from diffmuscle._xla_flags import prefer_fast_compilation\n"
        "print(prefer_fast_compilation(), os.environ.get('XLA_FLAGS', ''), float(jnp.sum(jnp.arange(4.0) ** 2)))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
    # on the jaxlib releases it was measured on the flag is set, and XLA accepts it
    assert out[0] == str(_xla_flags._jaxlib_release() in _xla_flags._MEASURED_ON)
    assert (FAST_COMPILE_FLAG in out) == (out[0] == "True")
    assert float(out[-1]) == 14.0


def test_only_the_compile_bound_commands_ask_for_the_flag(monkeypatch, tmp_path, capsys):
    from diffmuscle import cli

    asked = []
    monkeypatch.setattr(cli, "prefer_fast_compilation", lambda: asked.append(True) or True)
    missing = tmp_path / "no-such-experiment"
    assert cli.main(["fit", str(missing), "--out", str(tmp_path / "fit")]) == 2
    assert asked == [True]
    p = tmp_path / "no-such-params.json"
    assert cli.main(["simulate", "--params", str(p), "--experiment", str(missing), "--out", str(tmp_path / "sim")]) == 2
    assert asked == [True]  # a simulation keeps XLA's default emitters, which run faster
    assert "no-such" in capsys.readouterr().err
