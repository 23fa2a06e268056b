"""Stopping on SIGINT and SIGTERM: one exception where the work is, and worker pools that end
with it.

The command line runs every command inside ``stop_on_signals``: either signal raises
``Interrupted`` in the main thread, so the clean-ups of the work run (temporary folders removed,
no output half-written) and the command exits 128 + the signal's number (130 for Ctrl-C, 143 for
SIGTERM) with one line. Without it a SIGTERM ends the process on the spot, leaving worker
processes and temporary folders behind.

Native code may swallow the exception. CasADi polls for signals during a solve; when a Python
handler raises there it throws its own ``KeyboardInterruptException``, which reaches Python as a
``RuntimeError`` whose text reads "KeyboardInterrupt" (or as a result converted to ``None``, or
only as a message its plug-in prints), and the original exception is lost. Such calls run inside
``signals_deferred``: a signal is then recorded and raised as soon as the block ends (a solve
takes milliseconds; a second signal does not wait). Without these handlers (a library user's
Ctrl-C), ``reraise_if_interrupted`` tells CasADi's rendering of a ``KeyboardInterrupt`` from a
failed solve.

Workers of a ``worker_pool`` ignore SIGINT (a Ctrl-C at a terminal reaches the whole process
group: the parent alone decides, and the workers print no tracebacks) and keep SIGTERM's default
action, so that the parent ends them at once when it stops.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM)
WORKER_EXIT_WAIT_S = 2.0
"""How long a terminated worker may take to exit before it is killed."""

_received: list[int] = []
"""Signals caught by the handlers of ``stop_on_signals`` (process-wide, as signals are)."""
_deferring = 0
"""Depth of ``signals_deferred`` blocks in the main thread."""
_MAIN_THREAD = threading.main_thread().ident


class Interrupted(BaseException):
    """The process was asked to stop by a signal (a ``BaseException``, as ``KeyboardInterrupt``:
    ``except Exception`` does not catch it)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """The shell's convention for a process ended by a signal: 128 + its number."""
        return 128 + self.signum

    @property
    def signal_name(self) -> str:
        """The signal's name, e.g. ``SIGINT``."""
        return signal.Signals(self.signum).name

    def __str__(self) -> str:
        return f"stopped by {self.signal_name}"


def _raise_interrupted(signum: int, frame: FrameType | None) -> None:
    _received.append(signum)
    if not _deferring or len(_received) > 1:
        raise Interrupted(signum)


class _Deferred:
    """Context of ``signals_deferred`` (a class: entered at every solve, it must cost little).
    Only the main thread counts: it alone runs signal handlers."""

    def __enter__(self) -> None:
        global _deferring
        if threading.get_ident() == _MAIN_THREAD:
            _deferring += 1

    def __exit__(self, *exc_info: object) -> None:
        global _deferring
        if threading.get_ident() != _MAIN_THREAD:
            return
        _deferring -= 1
        if not _deferring and _received:
            raise Interrupted(_received[-1])


_DEFERRED = _Deferred()


def signals_deferred() -> _Deferred:
    """A block that a signal does not interrupt: it is raised when the block ends.

    For native code that would swallow the exception (see the module's docstring); a second
    signal inside the block is raised at once."""
    return _DEFERRED


@contextmanager
def stop_on_signals(*, restore: bool = True) -> Iterator[None]:
    """While inside, SIGINT and SIGTERM raise ``Interrupted`` in the main thread.

    A signal ignored on entry stays ignored (a background job of a script, ``nohup``). On
    leaving, the previous handlers come back, or with ``restore=False`` (a program whose work is
    over and which is about to exit) the signals' default action: a late signal ends the process
    at once and quietly, rather than as a ``KeyboardInterrupt`` in the interpreter's shutdown.
    Outside the main thread (where Python cannot set handlers) this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = [s for s in SIGNALS if signal.getsignal(s) is not signal.SIG_IGN]
    previous = {s: signal.signal(s, _raise_interrupted) for s in caught}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if restore else signal.SIG_DFL)
        _received.clear()


def reraise_if_interrupted(error: BaseException) -> None:
    """Raise the stop again if ``error``, caught around a CasADi call, stands for one."""
    if _received:
        raise Interrupted(_received[-1]) from error
    if "KeyboardInterrupt" in str(error):
        raise KeyboardInterrupt from error


def ignore_interrupts() -> None:
    """Initializer of a worker process: SIGINT ignored, SIGTERM ends it (the default)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextmanager
def worker_pool(max_workers: int) -> Iterator[ProcessPoolExecutor]:
    """A process pool whose workers leave signals to the parent and end with it.

    On leaving normally the pool is shut down as usual (pending work waited for). On leaving by
    any exception (an interrupt, a failed job, a closed generator) pending work is cancelled and
    the workers are terminated at once rather than waited for: a ``ProcessPoolExecutor``
    otherwise finishes every running job first."""
    before = set(multiprocessing.active_children())
    pool = ProcessPoolExecutor(max_workers=max_workers, initializer=ignore_interrupts)
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        _end_processes([p for p in multiprocessing.active_children() if p not in before])
        pool.shutdown(wait=True)
        raise
    pool.shutdown(wait=True)


def _end_processes(processes: list[multiprocessing.process.BaseProcess]) -> None:
    for p in processes:
        p.terminate()
    for p in processes:
        p.join(WORKER_EXIT_WAIT_S)
        if p.is_alive():
            p.kill()
            p.join()
