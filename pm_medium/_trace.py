"""Python's garbage collector paused while Dr.Jit traces a kernel (our integrators' ``sample``,
our media's methods inside Mitsuba's integrators).

Dr.Jit 1.5 dispatches a virtual call (``Emitter::eval``, ...) to the instances registered in its
domain when the call is traced. If a collection frees Mitsuba objects of an earlier scene (kept
in a reference cycle until then) between two call sites of one kernel, the two sites see
different instance sets; a callable then registered both as a direct and as an indirect one is
emitted twice under one name, LLVM refuses the kernel ("invalid redefinition of function") and
Dr.Jit aborts the process. Reproduced: tests/test_lowalbedo.py
(``test_collection_mid_trace_does_not_abort``); it had killed two full test runs. With
automatic collections paused, the instance set cannot change within a trace; garbage is
collected after it.
"""

from __future__ import annotations

import functools
import gc


def gc_paused(method):
    """Decorator: run ``method`` with Python's automatic garbage collection paused (restored
    after, whatever it was)."""

    @functools.wraps(method)
    def run(*args, **kwargs):
        was = gc.isenabled()
        gc.disable()
        try:
            return method(*args, **kwargs)
        finally:
            if was:
                gc.enable()

    return run
