"""Compiled programs that a new process calls without tracing them again.

JAX's persistent compilation cache saves a command's XLA compilation, not
its tracing and lowering: a warm ``diffmuscle fit`` of a noisy experiment
still traced and lowered its programs for 5-6 s of its 10-12 s (measured
2026-12-24, 2 cores), each time. A function decorated with `program` is,
where `enable` has been called (the command line does, beside the
compilation cache), exported once per signature (`jax.export`: the lowered
StableHLO, serialised into a file) and read back by later processes, which
then only look its compilation up in JAX's cache. Without `enable` (library
use, the tests) it is `eqx.filter_jit` of the function and nothing else.

A signature is what `eqx.filter_jit` would compile for: the arguments' tree
(the static fields of modules included), the values of the arguments that
are not arrays, and each array's shape, dtype and weak type; and with it the
code (a hash of this package's source), the versions of JAX, jaxlib and
equinox, the backend and the configuration that changes a trace (x64,
matmul precision, dtype promotion). A file records its signature and the
hash of its program, both checked when it is read; one that cannot be read,
or whose signature is not the call's, is written again. Writes go to a
temporary file renamed into place, and a folder that cannot be written
only means nothing is kept.

A call commits its arguments to JAX's default device first: `jax.jit` of
an exported call compiles once per pattern of committed arrays (a
program's own outputs) and uncommitted ones, where `eqx.filter_jit`
compiles once, and a fit's loop of calls had compiled its program three
times in every process.

A program may be asked for ahead (`_Program.ahead`, with arguments like
the call's): one background thread compiles it while the caller goes on
(a fit asks for its errors-in-variables programs before its thr search,
which then compiles and runs on the other core), and the call waits for
that compilation instead of starting its own. A `brief` program, one that
runs far shorter than it compiles, is compiled at LLVM's lowest level
(`_xla_flags.brief_options`).

The plain `eqx.filter_jit` serves, and nothing is stored, where a signature
names an object by its address (a function held static, say: not the same
object in another process), where `jax.export` refuses the program (a
custom call without a stability guarantee, on some platform), and inside a
trace (jit, vmap, grad), whose own program holds the call.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import functools
import hashlib
import json
import os
import queue
import re
import tempfile
import threading
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import equinox as eqx
import jax

from . import _xla_flags

__all__ = ["program", "enable", "disable", "folder"]

_FORMAT = 1
_FOLDER: Path | None = None
_PLAIN = object()  # a signature whose program could not be exported: the plain jitted function serves it
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")  # an object named by its address: not the same in another process


def enable(path: str | os.PathLike) -> None:
    """Keep exported programs in the folder `path` (created when first written)."""
    global _FOLDER
    _FOLDER = Path(path)


def disable() -> None:
    """Stop keeping (and reading) exported programs; programs still called stay in memory."""
    global _FOLDER
    _FOLDER = None


def folder() -> Path | None:
    """The folder of the exported programs, or None where they are off."""
    return _FOLDER


class _Background:
    """The one thread that compiles ahead (`_Program.ahead`): one program at
    a time, beside the caller's own work, in the order asked. A daemon, so
    that it never holds a process open (`cli.entry` waits for the others);
    at exit (`atexit`) what has not started is dropped and what has is
    waited for, so that no compilation runs while the interpreter ends."""

    def __init__(self):
        self.lock = threading.Lock()
        self.thread: threading.Thread | None = None
        self.queue: queue.SimpleQueue | None = None  # the running thread's

    def submit(self, fn: Callable, *args) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self.lock:
            if self.thread is None:
                self.queue = queue.SimpleQueue()
                self.thread = threading.Thread(target=self._run, args=(self.queue,), name="diffmuscle-ahead", daemon=True)
                self.thread.start()
                atexit.register(self.close)
            self.queue.put((future, fn, args))
        return future

    def _run(self, work: queue.SimpleQueue) -> None:
        while (item := work.get()) is not None:
            self._do(item)

    @staticmethod
    def _do(item) -> None:
        future, fn, args = item
        if future.set_running_or_notify_cancel():
            try:
                future.set_result(fn(*args))
            except BaseException as e:  # noqa: BLE001 - handed to whoever waits
                future.set_exception(e)

    def wait(self, future: concurrent.futures.Future):
        """`future`'s result; while the background thread is still busy with
        it, the caller runs what is queued next instead of idling (the
        programs asked ahead are asked in the order they are needed)."""
        work = self.queue
        while work is not None and not future.done():
            try:
                item = work.get_nowait()
            except queue.Empty:
                break
            if item is None:  # the thread is told to end: leave that to it
                work.put(None)
                break
            self._do(item)
        return future.result()

    def close(self) -> None:
        """Drop what has not started, wait for what has, end the thread (a
        later `submit` starts another)."""
        with self.lock:
            if self.thread is None:
                return
            thread, work = self.thread, self.queue
            self.thread = self.queue = None
            while True:
                try:
                    item = work.get_nowait()
                except queue.Empty:
                    break
                if item is not None:
                    item[0].cancel()
            work.put(None)
        thread.join()
        atexit.unregister(self.close)


_BACKGROUND = _Background()


@functools.cache
def _code_version() -> str:
    """A hash of every Python source file of this package and of the versions
    of what it compiles with: a program exported by other code is never read."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    for dist in ("jax", "jaxlib", "equinox"):
        try:
            h.update(f"{dist} {version(dist)}".encode())
        except PackageNotFoundError:
            h.update(f"{dist} ?".encode())
    return h.hexdigest()


def _device():
    """The device an uncommitted array lives on: JAX's default device."""
    device = jax.config.jax_default_device
    if isinstance(device, str):
        return jax.local_devices(backend=device)[0]
    return device if device is not None else jax.local_devices()[0]


def _describe(tree) -> str:
    """A tree's structure as text, node types and their static data included."""
    if tree.num_nodes == 1:
        return "*" if tree.num_leaves == 1 else "None"
    node = tree.node_data()
    head = "" if node is None else f"{node[0].__module__}.{node[0].__qualname__}{node[1]!r}"
    return head + "(" + ",".join(_describe(child) for child in tree.children()) + ")"


class _Program:
    """See `program`."""

    def __init__(self, fun: Callable, rebuild: Callable, brief: bool = False):
        self.fun = fun
        self.rebuild = rebuild
        self.compiler_options = _xla_flags.brief_options() if brief else None
        self.jitted = eqx.filter_jit(fun, compiler_options=self.compiler_options)
        self.loaded: dict[tuple[Path, str], Callable] = {}  # (folder, key): the calls of this process
        self.pending: dict[str, concurrent.futures.Future] = {}  # `ahead`'s compilations not yet called for
        functools.update_wrapper(self, fun)

    def __call__(self, *args):
        if self.pending:  # a compilation started by `ahead` for these arguments: wait for it, never compile twice
            future = self.pending.pop(self._ahead_key(args), None)
            if future is not None and not future.cancel():  # one not started yet is compiled here instead
                _BACKGROUND.wait(future)
        fn, call_args, exported = self._resolve(args)
        out = fn(*call_args)
        return self.rebuild(out, args) if exported else out

    def ahead(self, *args) -> None:
        """Compile, in a background thread, the program that a call with
        arguments like `args` runs (the same tree, static values, shapes,
        dtypes and weak types; the values are not used), and nothing more:
        the call itself, when it comes, waits for what is left of that
        compilation instead of starting its own, or compiles in its own
        thread if the background one has not begun. Errors are left to the
        call; a call under another JAX configuration (x64, precision, device)
        compiles its own program."""
        key = self._ahead_key(args)
        if key is not None and key not in self.pending:
            self.pending[key] = _BACKGROUND.submit(self._compile_ahead, key, args)

    def _compile_ahead(self, key: str, args) -> None:
        try:
            if self._ahead_key(args) != key:  # this thread's JAX configuration differs from the caller's
                return
            fn, call_args, _ = self._resolve(args)
            fn.lower(*call_args).compile()
        except Exception:  # noqa: BLE001 - the call raises its own error, in its own thread
            pass

    def _ahead_key(self, args) -> str | None:
        """What `ahead` and a call compare: the signature, the folder and the
        device; None inside a trace (that trace's program holds the call)."""
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, tree = jax.tree.flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return None
        return json.dumps([str(_FOLDER), str(_device()), self._signature(tree, static, [jax.typeof(x) for x in leaves])])

    def _signature(self, tree, static, avals) -> str:
        static_leaves, static_tree = jax.tree.flatten(static)
        return json.dumps(
            [
                _FORMAT,
                _code_version(),
                jax.default_backend(),
                bool(jax.config.jax_enable_x64),
                str(jax.config.jax_default_matmul_precision),
                str(jax.config.jax_numpy_dtype_promotion),
                f"{self.fun.__module__}.{self.fun.__qualname__}",
                _describe(tree),
                _describe(static_tree),
                [repr(x) for x in static_leaves],
                [[list(a.shape), str(a.dtype), bool(a.weak_type)] for a in avals],
            ]
        )

    def _resolve(self, args) -> tuple[Callable, tuple, bool]:
        """What a call with `args` runs: ``(function, its arguments, exported)``,
        the exported program (read or exported now) on the arguments' array
        leaves, or the plain jitted function on `args`."""
        if _FOLDER is None:
            return self.jitted, args, False
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, tree = jax.tree.flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            # called inside a trace (jit, vmap, grad): that trace's program holds this one
            return self.jitted, args, False
        avals = [jax.typeof(x) for x in leaves]
        signature = self._signature(tree, static, avals)
        if _ADDRESS.search(signature):
            return self.jitted, args, False
        key = hashlib.sha256(signature.encode()).hexdigest()[:40]
        entry = self.loaded.get((_FOLDER, key))
        if entry is None:
            entry = self._load(key, signature) or self._export(key, signature, args, tree, static, avals)
            self.loaded[(_FOLDER, key)] = entry
        if entry is _PLAIN:
            return self.jitted, args, False
        # Every argument committed to one device: `jax.jit` of an exported call compiles once per
        # pattern of committed (a program's outputs) and uncommitted arguments, where the plain jitted
        # function compiles once. A fit's loop of calls compiled its program three times (3 s each).
        return entry, tuple(jax.device_put(leaves, _device())), True

    def _path(self, key: str) -> Path:
        return _FOLDER / f"{self.fun.__name__}-{key}.exported"

    def _load(self, key: str, signature: str):
        path = self._path(key)
        try:
            blob = path.read_bytes()
            head, _, body = blob.partition(b"\n")
            meta = json.loads(head)
            if meta["signature"] != signature or meta["sha256"] != hashlib.sha256(body).hexdigest():
                return None
            exported = jax.export.deserialize(bytearray(body))
        except Exception:  # noqa: BLE001 - absent, cut short, of another format: export again
            return None
        return jax.jit(exported.call, compiler_options=self.compiler_options)

    def _export(self, key: str, signature: str, args, tree, static, avals):
        seen = {}

        def flat(*leaves):
            out = self.fun(*eqx.combine(jax.tree.unflatten(tree, leaves), static))
            out_leaves, seen["tree"] = jax.tree.flatten(out)
            return out_leaves

        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
        try:
            exported = jax.export.export(jax.jit(flat))(*specs)
            body = exported.serialize()
        except Exception:  # noqa: BLE001 - not exportable here (a custom call without a stability guarantee, an error
            # of the function itself): the plain program runs, and raises the function's own errors
            return _PLAIN
        out_tree = seen["tree"]
        rebuilt = jax.tree.structure(self.rebuild(list(range(out_tree.num_leaves)), args))
        if rebuilt != out_tree:  # a wrong `rebuild` is a bug: never a wrong tree later
            raise TypeError(f"{self.fun.__name__}: its `rebuild` makes {rebuilt}, the function returns {out_tree}")
        self._write(key, signature, body)
        return jax.jit(exported.call, compiler_options=self.compiler_options)

    def _write(self, key: str, signature: str, body: bytes) -> None:
        path = self._path(key)
        body = bytes(body)
        head = json.dumps({"signature": signature, "sha256": hashlib.sha256(body).hexdigest()}).encode()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(head + b"\n" + body)
                os.replace(tmp, path)
            except BaseException:
                os.unlink(tmp)
                raise
        except OSError:  # a folder that cannot be written: nothing kept, the program still runs
            pass


def program(rebuild: Callable, *, brief: bool = False):
    """Decorator: the function jitted as `eqx.filter_jit` does, and where
    `enable` was called exported once per signature and read back by later
    processes (module docstring).

    ``rebuild(leaves, args)`` makes the function's output from the list of
    its leaves (a new process has the leaves, not the tree) and the call's
    arguments: ``lambda leaves, args: tuple(leaves)`` for a tuple of arrays,
    ``lambda leaves, args: leaves[0]`` for one array, ``lambda leaves, args:
    NewtonResult(*leaves)`` for a module of array fields, or the tree of an
    argument for a loop that returns its carry. An export checks that
    `rebuild` gives the function's own output tree, and raises `TypeError`
    where it does not.

    `brief`: the program runs far shorter than it compiles (called once or
    a few times, no long loop), so it is compiled with
    `_xla_flags.brief_options` (LLVM's lowest level)."""

    def wrap(fun: Callable) -> _Program:
        return _Program(fun, rebuild, brief)

    return wrap
