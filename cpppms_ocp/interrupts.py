"""Ctrl-C that works inside solver calls.

CasADi polls for interrupts inside its evaluations and its solvers' callbacks: it
runs Python's SIGINT handler there, catches the ``KeyboardInterrupt`` that handler
raises and turns it into a failed solve (a warning and a return status), so a loop
of solves runs on after Ctrl-C (three SIGINTs into a loop of infeasible realtime
allocations were all swallowed). This module keeps the interrupt:

- :func:`install` chains a handler in front of Python's default one (in the main
  thread, when the default is in place): it records the interrupt in a flag that
  CasADi cannot clear, then raises ``KeyboardInterrupt`` as before. It is installed
  when this module is imported, so the Python API behaves the same way.
- :func:`check` raises ``KeyboardInterrupt`` when the flag is set: the toolkit's
  solver wrappers call it after every evaluation (``BufferedFunction``, the
  allocator, the NMPC's solvers, the estimators), so an interrupt swallowed by a
  solver surfaces as soon as it returns.
- :func:`deadline` (the CLI's): after a SIGINT, the process ends within ``grace``
  seconds even if a C call holds it, with ``cpppms: interrupted`` and exit code 130
  (results are written atomically, so an unfinished write leaves no partial file).
"""

from __future__ import annotations

import _thread
import atexit
import contextlib
import os
import signal
import sys
import threading
import time

__all__ = [
    "announce",
    "call",
    "check",
    "clear",
    "deadline",
    "exit_interrupted",
    "install",
    "interrupted",
]

_state = {
    "tripped": False,
    "grace": None,
    "timer": None,
    "message": "",
    "announced": False,
    "first": None,
    "again": None,
}

#: seconds an interrupt may be deferred out of CasADi's argument conversion: after
#: that it is raised wherever it lands (the wrappers and the CLI turn the conversion
#: error it may cause into a KeyboardInterrupt), so a loop whose Python time is mostly
#: conversion cannot defer it forever
_DEFER = 0.05
_lock = threading.RLock()  # the SIGINT handler may run while the main thread holds it


#: CasADi's Python module: an interrupt raised while its wrappers convert arguments
#: (SWIG's overload checks) comes out as a "Wrong number or type of arguments" error
_CASADI = os.sep + "casadi" + os.sep
#: the import machinery: an interrupt raised in its module locks' weakref callbacks is
#: printed as "Exception ignored in ..." with a traceback, and lost
_IMPORTLIB = "<frozen importlib"
#: weakref callbacks anywhere (a WeakSet's ``_remove``, seen in 1 of 20 interrupted
#: ``cpppms compare`` runs): the same "Exception ignored in ..." and loss. Raising
#: there is never of use, so an interrupt landing there is always deferred (a
#: teardown runs many of them in a row, past ``_DEFER``); the CLI's deadline still
#: ends the process in time, and :func:`check` raises it at the next evaluation
_WEAKREF = (os.sep + "_weakrefset.py", os.sep + "weakref.py")


def _handler(signum, frame):
    if _state["announced"]:  # the command is ending: nothing more to interrupt
        return
    _state["tripped"] = True
    now = time.monotonic()
    if _state["first"] is None:
        _state["first"] = now
    grace = _state["grace"]
    if grace is not None and _state["timer"] is None:
        timer = threading.Timer(grace, _hard_exit)
        timer.daemon = True
        _state["timer"] = timer
        timer.start()
    code = frame.f_code if frame is not None else None
    deferrable = now - _state["first"] < _DEFER
    in_casadi = code is not None and _CASADI in code.co_filename and code.co_name != "call"
    in_import = code is not None and code.co_filename.startswith(_IMPORTLIB)
    in_weakref = code is not None and code.co_filename.endswith(_WEAKREF)
    if (deferrable and (in_casadi or in_import)) or in_weakref:
        # inside CasADi's argument conversion, the import machinery or a weakref
        # callback (where a raised interrupt is printed and lost): deliver it
        # again in 5 ms, once that is over (an evaluation, "call", is interrupted at
        # once: CasADi stops the solver and check() raises when it returns)
        _cancel_redelivery()
        again = threading.Timer(0.005, _redeliver)
        again.daemon = True
        _state["again"] = again
        again.start()
        return
    _cancel_redelivery()
    raise KeyboardInterrupt


def _redeliver() -> None:
    """The deferred interrupt, unless it was raised meanwhile (a pending one must not
    fire into an interpreter that is ending: that aborted the process)."""
    with _lock:
        if _state["again"] is None or _state["announced"] or _exiting:
            return
        _state["again"] = None
    _thread.interrupt_main(signal.SIGINT)


def _cancel_redelivery() -> None:
    """Forget a deferred interrupt that has not fired (it is being raised now)."""
    with _lock:
        again, _state["again"] = _state["again"], None
    if again is not None:
        again.cancel()


_exiting = False


@atexit.register
def _at_exit() -> None:
    global _exiting
    _exiting = True
    _cancel_redelivery()


def _hard_exit() -> None:
    """The process did not end within the grace period: end it."""
    announce()
    exit_interrupted()


def exit_interrupted(code: int = 130) -> None:
    """End the process now with ``code``: worker processes terminated, the standard
    streams flushed, and no interpreter finalisation (the console script's way out
    of an interrupted command: in 1 of 20 interrupted ``cpppms compare`` runs the
    teardown of CasADi's objects aborted with "Fatal Python error: PyThreadState_Get"
    after the command had ended).

    Parameters
    ----------
    code : int
        The exit code.
    """
    import multiprocessing

    for child in multiprocessing.active_children():
        with contextlib.suppress(Exception):
            child.terminate()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def announce() -> None:
    """Write the deadline's message on stderr, once (the main thread when it unwinds
    in time, else the deadline's timer); from then on the process is ending, and a
    further Ctrl-C is ignored (no traceback while it shuts down)."""
    _cancel_redelivery()
    with _lock:
        if _state["announced"] or not _state["message"]:
            return
        _state["announced"] = True
    with contextlib.suppress(ValueError):  # not the main thread: the timer's exit
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(Exception):
        sys.stderr.write(_state["message"] + "\n")
        sys.stderr.flush()


def install() -> bool:
    """Chain the flag-keeping SIGINT handler in front of Python's default one.

    Only in the main thread and when Python's default handler is in place (a
    handler the user or another library set is left alone).

    Returns
    -------
    bool
        Whether the handler is (now) installed.
    """
    if threading.current_thread() is not threading.main_thread():
        return False
    current = signal.getsignal(signal.SIGINT)
    if current is _handler:
        return True
    if current is not signal.default_int_handler:
        return False
    signal.signal(signal.SIGINT, _handler)
    return True


def interrupted() -> bool:
    """Whether a SIGINT arrived since the last :func:`clear`."""
    return _state["tripped"]


def clear() -> None:
    """Forget a handled interrupt (after its ``KeyboardInterrupt`` was handled)."""
    _state["tripped"] = False
    _state["first"] = None


def check() -> None:
    """Raise ``KeyboardInterrupt`` if a SIGINT arrived (and was swallowed by a solver)
    since the last :func:`clear`."""
    if _state["tripped"]:
        _cancel_redelivery()
        raise KeyboardInterrupt


def call(fn, *args, **arguments):
    """``fn(*args, **arguments)`` (a CasADi Function or solver) with a Ctrl-C kept: an
    interrupt the call swallowed, or turned into another error (CasADi raises a
    ``RuntimeError`` naming ``KeyboardInterrupt``), raises ``KeyboardInterrupt``.

    Parameters
    ----------
    fn : callable
        The call.
    *args, **arguments
        Its arguments.

    Returns
    -------
    object
        What ``fn`` returns.
    """
    try:
        out = fn(*args, **arguments)
    except Exception:
        if _state["tripped"]:
            _cancel_redelivery()
            raise KeyboardInterrupt from None
        raise
    if _state["tripped"]:
        _cancel_redelivery()
        raise KeyboardInterrupt
    return out


@contextlib.contextmanager
def deadline(grace: float = 0.5, message: str = "cpppms: interrupted"):
    """Within the block, a SIGINT ends the process within ``grace`` seconds even if
    a C call holds it (``message`` on stderr, exit code 130); the usual
    ``KeyboardInterrupt`` unwinds it first when it can.

    Parameters
    ----------
    grace : float
        Seconds the interpreter has to unwind after the first SIGINT.
    message : str
        The line written before the hard exit.
    """
    installed = install()
    _state["grace"], _state["message"] = (grace if installed else None), message
    _state["announced"] = False
    clear()
    try:
        yield
    finally:
        # after an interrupt the timer runs on: the process still ends in time if
        # its unwinding blocks (worker pools, a C call)
        _state["grace"] = None
        timer = _state["timer"]
        if timer is not None and not _state["tripped"]:
            timer.cancel()
            _state["timer"] = None


install()
