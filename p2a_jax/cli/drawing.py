"""Figures drawn in a second process while the command goes on (side effects of the CLI only).

Drawing a figure is serial Python (matplotlib) that holds the interpreter for a few tenths of a
second each; a command that writes several can hand some to a helper process and draw the others
itself. `start` launches the helper as early as possible (cli/start.py calls it for the commands
that draw, before JAX is imported, so the helper's own imports run on the other core); `draw`
submits a figure, `finish` waits for every figure submitted (raising the first error) and stops
the helper, `stop` ends it at once (a command that ended early). Where no process can be
started, `draw` draws in this one: the figures are the same either way.

The helper imports the plotting code only (no JAX: a map reaches it as plotting.Boxes, not as a
World), ignores Ctrl-C (this process cleans up) and takes its arguments by pickle: numpy arrays
and plain values.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import signal

_pool: concurrent.futures.ProcessPoolExecutor | None = None
#: (future, fn, args, kwargs) of every figure submitted and not yet waited for.
_pending: list[tuple] = []


def _ready() -> None:
    """The helper's start: Ctrl-C is for the command to handle, and the plotting code loads now
    (while the command itself is still importing), not at the first figure."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import matplotlib

    matplotlib.use("Agg")
    import p2a_jax.output.plotting  # noqa: F401


def _warm() -> None:
    """A no-op task: submitted at once, so the helper starts (and imports) now."""


def _call(fn, args, kwargs) -> None:
    """Draw one figure in the helper; the figure itself stays there (written and closed)."""
    fn(*args, **kwargs)


def start() -> None:
    """Launch the helper process (once; nothing if one is running or none can be started)."""
    global _pool
    if _pool is not None:
        return
    try:
        context = multiprocessing.get_context("spawn")
        _pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=context, initializer=_ready)
        _pending.append((_pool.submit(_warm), _warm, (), {}))
    except (OSError, RuntimeError, ValueError):
        _pool = None


def draw(fn, *args, **kwargs) -> None:
    """Draw a figure with plotting function `fn` (a module-level function whose arguments pickle)
    in the helper when it runs, else here and now."""
    if _pool is None:
        fn(*args, **kwargs)
        return
    try:
        _pending.append((_pool.submit(_call, fn, args, kwargs), fn, args, kwargs))
    except RuntimeError:  # the helper is gone (a broken pool): draw here
        fn(*args, **kwargs)


def finish(cancel: bool = False) -> None:
    """Wait for every figure submitted and stop the helper; a figure that failed raises its error
    here, and one the helper could not draw (it stopped) is drawn here. cancel: stop without
    drawing figures not yet begun (on the way out of a failed command; a figure being drawn is
    finished first, so nothing writes into a folder being removed)."""
    global _pool
    pool, pending = _pool, list(_pending)
    _pool = None
    _pending.clear()
    if pool is None:
        return
    try:
        for future, fn, args, kwargs in [] if cancel else pending:
            try:
                future.result()
            except concurrent.futures.process.BrokenProcessPool:
                fn(*args, **kwargs)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def stop() -> None:
    """Stop the helper now, drawing nothing more (a command that ended before its figures, by an
    error or a usage message, should not wait for the helper's imports)."""
    global _pool
    pool, _pool = _pool, None
    _pending.clear()
    if pool is None:
        return
    # ProcessPoolExecutor has no public terminate before Python 3.14; the helper holds no state.
    for process in list(getattr(pool, "_processes", {}).values()):
        process.terminate()
    pool.shutdown(wait=True, cancel_futures=True)  # joins what is left: no leaked locks
