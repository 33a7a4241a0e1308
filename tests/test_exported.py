"""Exported programs (`diffmuscle._exported`): the same numbers as the plain
jitted function, bit for bit, from the process that exported them and from a
new one that reads them back without tracing the function; one file per
signature (a static value, a shape, a dtype, a weak type, the code);
unreadable or foreign files are exported again; a static value named by its
address is never stored; off by default; and the command line's own use:
a second ``fit`` finds every program it exports."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffmuscle import _exported

REPO = Path(__file__).resolve().parents[1]

# A module-level function, so a new process can import it: a module input
# with a static field, a static value, and a module output. TRACES counts its traces.
_SOURCE = textwrap.dedent(
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from diffmuscle import _exported

    TRACES = []


    class Box(eqx.Module):
        w: jax.Array
        b: jax.Array
        power: int = eqx.field(static=True)


    class Out(eqx.Module):
        y: jax.Array
        s: jax.Array


    @_exported.program(lambda leaves, args: Out(*leaves))
    def affine(box, x, scale):
        TRACES.append(1)

        def body(c, xk):
            c = c * box.w + xk ** box.power
            return c, c

        _, ys = jax.lax.scan(body, jnp.zeros_like(x[0]), x)
        return Out(scale * ys + box.b[None, :], jnp.sum(ys))
    """
)


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    """`_SOURCE` as an importable module (its folder on sys.path, here and
    for the subprocesses)."""
    folder = tmp_path_factory.mktemp("exported_lib")
    (folder / "exported_example.py").write_text(_SOURCE)
    sys.path.insert(0, str(folder))
    try:
        import exported_example

        yield exported_example, folder
    finally:
        sys.path.remove(str(folder))
        sys.modules.pop("exported_example", None)


@pytest.fixture
def store(tmp_path):
    _exported.enable(tmp_path / "exported")
    try:
        yield tmp_path / "exported"
    finally:
        _exported.disable()


def _args(power=2, n=7, dtype=np.float64):
    rng = np.random.default_rng(0)
    box_w = jnp.asarray(rng.uniform(0.2, 0.9, 3).astype(dtype))
    box_b = jnp.asarray(rng.normal(size=3).astype(dtype))
    x = jnp.asarray(rng.normal(size=(n, 3)).astype(dtype))
    return box_w, box_b, x, power


def _plain(mod, w, b, x, power, scale):
    """The same function under `eqx.filter_jit`, outside `_exported`."""
    return eqx.filter_jit(mod.affine.__wrapped__)(mod.Box(w, b, power), x, scale)


def test_off_by_default_is_filter_jit(lib, tmp_path):
    mod, _ = lib
    assert _exported.folder() is None
    w, b, x, p = _args()
    out = mod.affine(mod.Box(w, b, p), x, 1.5)
    ref = _plain(mod, w, b, x, p, 1.5)
    assert all(
        np.array_equal(np.asarray(u), np.asarray(v)) for u, v in zip(jax.tree.leaves(out), jax.tree.leaves(ref), strict=True)
    )
    assert not list(tmp_path.iterdir())


def test_exported_equals_plain_and_a_new_process_does_not_trace(lib, store):
    mod, folder = lib
    w, b, x, p = _args()
    out = mod.affine(mod.Box(w, b, p), x, 1.5)
    ref = _plain(mod, w, b, x, p, 1.5)
    assert isinstance(out, mod.Out)
    for got, want in zip(jax.tree.leaves(out), jax.tree.leaves(ref), strict=True):
        assert got.dtype == want.dtype and np.array_equal(np.asarray(got), np.asarray(want))
    files = sorted(store.glob("affine-*.exported"))
    assert len(files) == 1
    np.savez(store.parent / "args.npz", w=np.asarray(w), b=np.asarray(b), x=np.asarray(x))
    code = textwrap.dedent(
        f"""
        import json, sys
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np
        from diffmuscle import _exported
        import exported_example as m
        _exported.enable({str(store)!r})
        a = np.load({str(store.parent / "args.npz")!r})
        out = m.affine(m.Box(jax.numpy.asarray(a["w"]), jax.numpy.asarray(a["b"]), {p}), jax.numpy.asarray(a["x"]), 1.5)
        got = {{"traces": len(m.TRACES), "type": type(out).__name__}}
        print(json.dumps({{**got, "y": np.asarray(out.y).tolist(), "s": float(out.s)}}))
        """
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(folder), str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["traces"] == 0 and got["type"] == "Out"
    assert np.array_equal(np.asarray(got["y"]), np.asarray(ref.y)) and got["s"] == float(ref.s)


def test_one_file_per_signature(lib, store):
    mod, _ = lib
    w, b, x, p = _args()
    mod.affine(mod.Box(w, b, p), x, 1.5)
    mod.affine(mod.Box(w * 0.5, b, p), x + 1.0, 1.5)  # other array values: the same signature
    assert len(list(store.glob("affine-*"))) == 1
    mod.affine(mod.Box(w, b, p), x, 2.5)  # a static value
    mod.affine(mod.Box(w, b, 3), x, 1.5)  # a static field
    w32, b32, x32, _ = _args(dtype=np.float32)
    mod.affine(mod.Box(w32, b32, p), x32, 1.5)  # a dtype
    mod.affine(mod.Box(w, b, p), _args(n=9)[2], 1.5)  # a shape
    mod.affine(mod.Box(w, b, p), x, jnp.asarray(1.5))  # the scale an array (weakly typed), not a static float
    mod.affine(mod.Box(w, b, p), x, jnp.asarray(1.5, jnp.float64))  # strongly typed
    assert len(list(store.glob("affine-*"))) == 7


def test_a_foreign_or_broken_file_is_exported_again(lib, store):
    mod, _ = lib
    w, b, x, p = _args()
    ref = _plain(mod, w, b, x, p, 1.5)
    mod.affine(mod.Box(w, b, p), x, 1.5)
    (path,) = store.glob("affine-*.exported")
    head, _, body = path.read_bytes().partition(b"\n")
    meta = json.loads(head)
    foreign = json.dumps({**meta, "signature": meta["signature"] + "x"}).encode() + b"\n" + body
    for broken in (b"not a program", foreign, head + b"\n" + body[:100], head + b"\n" + body[:-1] + b"?"):
        path.write_bytes(broken)
        mod.affine.loaded.clear()  # a new process
        n = len(mod.TRACES)
        out = mod.affine(mod.Box(w, b, p), x, 1.5)
        assert len(mod.TRACES) == n + 1  # traced and exported again
        assert np.array_equal(np.asarray(out.y), np.asarray(ref.y))
        assert json.loads(path.read_bytes().partition(b"\n")[0])["signature"] == meta["signature"]
    assert sorted(p.name for p in store.iterdir()) == [path.name]  # no temporary file left


def test_a_static_value_named_by_its_address_is_not_stored(lib, store):
    mod, _ = lib

    @_exported.program(lambda leaves, args: leaves[0])
    def apply(f, x):
        return f(x)

    out = apply(jnp.sin, jnp.arange(3.0))
    assert np.array_equal(np.asarray(out), np.sin(np.arange(3.0)))
    assert not store.exists() or list(store.iterdir()) == []


def test_a_wrong_rebuild_is_an_error(store):
    @_exported.program(lambda leaves, args: tuple(leaves))
    def pair(x):
        return {"a": x, "b": 2 * x}

    with pytest.raises(TypeError, match="rebuild"):
        pair(jnp.arange(3.0))


def test_an_unwritable_folder_keeps_nothing_and_still_runs(lib, tmp_path):
    mod, _ = lib
    blocker = tmp_path / "a-file"
    blocker.write_text("x\n")
    _exported.enable(blocker / "exported")
    try:
        w, b, x, p = _args(n=5)
        out = mod.affine(mod.Box(w, b, p), x, 0.5)
        assert np.array_equal(np.asarray(out.y), np.asarray(_plain(mod, w, b, x, p, 0.5).y))
    finally:
        _exported.disable()


def test_the_code_is_in_the_signature(lib, store, monkeypatch):
    mod, _ = lib
    w, b, x, p = _args()
    mod.affine(mod.Box(w, b, p), x, 1.5)
    monkeypatch.setattr(_exported, "_code_version", lambda: "other code")
    mod.affine(mod.Box(w, b, p), x, 1.5)
    assert len(list(store.glob("affine-*"))) == 2


def test_the_fit_command_exports_its_programs(exp, tmp_path):
    """``python -m diffmuscle fit`` keeps its programs exported beside the
    compilation cache (the L-BFGS loop, its start state and the Jacobians
    of ``--free a``), a file per program; `main` called in-process keeps
    none (the tests' own programs stay in memory). Reading them back in a
    new process is the library test's above."""
    from diffmuscle import cli, io

    cache = tmp_path / "cache"
    env = {**os.environ, "DIFFMUSCLE_CACHE_DIR": str(cache)}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    io.write_experiment(tmp_path / "exp", exp)
    argv = ["fit", str(tmp_path / "exp"), "--free", "a", "--quiet"]
    proc = subprocess.run(
        [sys.executable, "-m", "diffmuscle", *argv, "--out", str(tmp_path / "a.json")],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name.split("-")[0] for p in cache.rglob("*.exported"))
    assert names == ["_jacobians", "_lbfgs_run", "_start_state"]
    assert cli.main([*argv, "--out", str(tmp_path / "b.json")]) == 0
    assert sorted(p.name.split("-")[0] for p in cache.rglob("*.exported")) == names
    assert _exported.folder() is None
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in "ab")
    assert a["a"] == b["a"] and a["fit"]["loss"] == b["fit"]["loss"]


def test_where_the_program_keeps_them(monkeypatch, tmp_path):
    from diffmuscle import cli

    assert cli.exported_folder(tmp_path, {}) is None  # `main` in another program (here: pytest)
    monkeypatch.setattr(cli, "_IN_PROGRAM", True)
    assert cli.exported_folder(tmp_path, {}) == tmp_path / "exported"
    assert cli.exported_folder(tmp_path, {"DIFFMUSCLE_NO_EXPORTED": "0"}) == tmp_path / "exported"
    assert cli.exported_folder(tmp_path, {"DIFFMUSCLE_NO_EXPORTED": "1"}) is None
    assert cli.exported_folder(None, {}) is None  # the cache off


def test_inside_a_trace_it_is_the_plain_function(lib, store):
    """Under vmap (or jit, grad) the program is part of the caller's trace:
    nothing is exported, and the numbers are the plain function's."""
    mod, _ = lib
    w, b, x, p = _args()
    xs = jnp.stack([x, 2.0 * x])
    out = jax.vmap(lambda xi: mod.affine(mod.Box(w, b, p), xi, 1.5))(xs)
    for i in range(2):
        ref = _plain(mod, w, b, xs[i], p, 1.5)
        np.testing.assert_allclose(np.asarray(out.y[i]), np.asarray(ref.y), rtol=1e-15, atol=0)
    assert not store.exists() or list(store.iterdir()) == []


def test_a_program_export_refuses_runs_plain(lib, store, monkeypatch):
    """Where `jax.export` refuses a program (a custom call without a
    stability guarantee on some platform), it is compiled and run as usual,
    and an error of the function itself is still the function's own."""
    mod, _ = lib

    def refuse(*a, **k):
        raise ValueError("Cannot serialize code with custom calls whose targets have no compatibility guarantees")

    monkeypatch.setattr(jax.export, "export", refuse)
    w, b, x, p = _args(n=4)
    out = mod.affine(mod.Box(w, b, p), x, 0.25)
    assert np.array_equal(np.asarray(out.y), np.asarray(_plain(mod, w, b, x, p, 0.25).y))
    assert not store.exists() or list(store.iterdir()) == []
    with pytest.raises(TypeError, match="incompatible shapes"):
        mod.affine(mod.Box(w, jnp.ones(5), p), x, 0.25)  # b of the wrong length: the function's own error


def test_a_loop_of_calls_compiles_its_program_once(lib, store):
    """A fit calls a program with its own outputs (arrays committed to a
    device) and with fresh ones (uncommitted): `jax.jit` of an exported
    call compiled once per pattern of the two, 3 times for a fit's L-BFGS
    (about 3 s each, and again in every later process); the plain jitted
    function compiles once. The arguments are committed to one device
    first, so the exported program compiles once too, and gives the same
    numbers."""
    mod, _ = lib
    w, b, x, p = _args()
    compiled = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(kw.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        scale = jnp.asarray(1.5, jnp.float64)
        first = mod.affine(mod.Box(w, b, p), x, scale)  # uncommitted arguments
        y = first.y
        again = mod.affine(mod.Box(jnp.abs(y[0]) * 0.1, y[1], p), y + x, first.s * 1e-3)  # its own outputs
        mixed = mod.affine(mod.Box(w, y[1], p), x, first.s * 1e-3)  # both kinds at once
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiled.count("jit(call)") == 1, compiled
    ref = _plain(mod, jnp.abs(y[0]) * 0.1, y[1], y + x, p, first.s * 1e-3)
    assert np.array_equal(np.asarray(again.y), np.asarray(ref.y)) and float(again.s) == float(ref.s)
    assert np.all(np.isfinite(np.asarray(mixed.y)))


def _listen(events):
    """A compile listener recording ``(fun_name, thread name)``; unregister it with its return value."""
    import threading

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append((kw.get("fun_name"), threading.current_thread().name))

    jax.monitoring.register_event_duration_secs_listener(listen)
    return listen


def _source_program(name, brief=False):
    """A fresh program (its own jit caches) of `_SOURCE`'s function."""
    import exported_example as m

    return _exported._Program(m.affine.__wrapped__, lambda leaves, args: m.Out(*leaves), brief=brief)


@pytest.mark.parametrize("exported", [False, True])
def test_a_brief_program_compiles_with_the_brief_options(lib, tmp_path, monkeypatch, exported):
    """`brief` reaches XLA on both paths: an option XLA does not know fails the
    compilation, which it can only do if the option was passed."""
    mod, _ = lib
    monkeypatch.setattr(_exported._xla_flags, "BRIEF_OPTIONS", {"xla_no_such_option_for_test": 0})
    if exported:
        _exported.enable(tmp_path / "exported")
    try:
        w, b, x, p = _args(n=5)
        plain = _source_program("plain")
        assert np.array_equal(np.asarray(plain(mod.Box(w, b, p), x, 0.5).y), np.asarray(_plain(mod, w, b, x, p, 0.5).y))
        with pytest.raises(Exception, match="xla_no_such_option_for_test"):
            _source_program("brief", brief=True)(mod.Box(w, b, p), x, 0.5)
    finally:
        _exported.disable()


@pytest.mark.parametrize("exported", [False, True])
def test_ahead_compiles_in_the_background_and_the_call_does_not_again(lib, tmp_path, exported):
    mod, _ = lib
    if exported:
        _exported.enable(tmp_path / "exported")
    events = []
    listen = _listen(events)
    try:
        prog = _source_program("ahead")
        w, b, x, p = _args(n=6)
        prog.ahead(mod.Box(w * 0, b * 0, p), x * 0, 0.75)  # only the shapes count
        (asked,) = prog.pending.values()
        asked.result(timeout=60)  # else the call may come first and compile it itself (the next test's case)
        out = prog(mod.Box(w, b, p), x, 0.75)
        other = prog(mod.Box(w, b, p), x[:5], 0.75)  # another shape: compiled by its call
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
        _exported.disable()
    name = "jit(call)" if exported else "jit(affine)"
    assert [e for e in events if e[0] == name] == [(name, "diffmuscle-ahead"), (name, "MainThread")], events
    assert not prog.pending
    assert np.array_equal(np.asarray(out.y), np.asarray(_plain(mod, w, b, x, p, 0.75).y))
    assert np.array_equal(np.asarray(other.y), np.asarray(_plain(mod, w, b, x[:5], p, 0.75).y))


def test_an_ahead_not_started_is_compiled_by_the_call_and_errors_are_the_calls(lib):
    import threading

    mod, _ = lib
    events = []
    gate = threading.Event()
    blocker = _exported._BACKGROUND.submit(gate.wait, 30.0)  # the background thread busy
    listen = _listen(events)
    try:
        prog = _source_program("queued")
        w, b, x, p = _args(n=3)
        prog.ahead(mod.Box(w, b, p), x, 2.0)
        out = prog(mod.Box(w, b, p), x, 2.0)  # its ahead has not started: cancelled, compiled here
        prog.ahead(mod.Box(w, jnp.ones(5), p), x, 2.0)  # b of the wrong length
        with pytest.raises(TypeError, match="incompatible shapes"):
            prog(mod.Box(w, jnp.ones(5), p), x, 2.0)
    finally:
        gate.set()
        jax.monitoring.unregister_event_duration_listener(listen)
    blocker.result()
    assert [e for e in events if e[0] == "jit(affine)"] == [("jit(affine)", "MainThread")], events
    assert np.array_equal(np.asarray(out.y), np.asarray(_plain(mod, w, b, x, p, 2.0).y))


def test_a_caller_waiting_on_the_background_runs_what_is_queued():
    import threading

    started, released, ran_in = threading.Event(), threading.Event(), []

    def busy_job():
        started.set()
        return released.wait(30.0)

    busy = _exported._BACKGROUND.submit(busy_job)
    assert started.wait(30.0)  # the background thread runs it, and waits

    def queued():
        ran_in.append(threading.current_thread().name)
        released.set()

    _exported._BACKGROUND.submit(queued)
    assert _exported._BACKGROUND.wait(busy) is True  # it ran `queued`, which released `busy`
    assert ran_in == ["MainThread"]


@pytest.mark.parametrize("quick_exit", [False, True])
def test_a_process_ends_with_an_ahead_never_called_for(lib, quick_exit):
    """The background thread is a daemon and drops its queue at exit: a
    process (the command line's quick exit too) ends with status 0 although
    what it asked ahead was never called for."""
    _, folder = lib
    code = textwrap.dedent(
        f"""
        import jax, jax.numpy as jnp
        jax.config.update("jax_enable_x64", True)
        import exported_example as m
        from diffmuscle import cli
        box = m.Box(jnp.ones(3), jnp.zeros(3), 2)
        for n in range(2, 6):
            m.affine.ahead(box, jnp.ones((n, 3)), 1.0)
        if {quick_exit}:
            cli._exit_quickly(0)
        """
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(folder), str(REPO)]))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_the_background_thread_ends_and_a_later_one_starts():
    """`close` (at exit) drops what has not started and ends the thread; a
    later `submit` starts a new one that runs its work."""
    import threading

    background = _exported._Background()
    started, gate = threading.Event(), threading.Event()
    running = background.submit(lambda: started.set() or gate.wait(30.0))
    assert started.wait(30.0)
    dropped = background.submit(lambda: "never")
    closer = threading.Thread(target=background.close)
    closer.start()
    gate.set()
    closer.join(30.0)
    assert not closer.is_alive() and running.result() is True and dropped.cancelled()
    assert background.submit(lambda: "again").result(timeout=30) == "again"
    background.close()
