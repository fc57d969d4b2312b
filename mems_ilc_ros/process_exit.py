"""The end of a `mems-ilc` process and of a node's, once its run is written and closed.

After the last line of a graph run, the interpreter's own teardown (every module and object
freed, about 0.08 s here) and the C++ static destructors still run. One of these, Fast DDS's
DomainParticipantFactory (libfastrtps 2.14), sleeps a fixed 100 ms even when no participant is
left: rmw deletes a context's participant with its last node, and its peers are told then.
exit_process() does what the normal exit does that matters: a garbage collection (a node left in a
reference cycle is destroyed, and with the last one the participant, so that peers see it leave
now rather than after its 20-s lease), the atexit functions (which flush and close the logging
handlers), the flush of stdout and stderr, Python's and C's; then it ends the process with
os._exit. Log lines still queued in Fast DDS's own logging thread go with it. Where a thread that
is not a daemon or a child process of multiprocessing still runs, it exits the normal way, which
waits for them.
"""
from __future__ import annotations

import atexit
import gc
import os
import signal
import sys
import threading


def _others_running() -> bool:
    main = threading.main_thread()
    if any(t is not main and t.is_alive() and not t.daemon for t in threading.enumerate()):
        return True
    mp = sys.modules.get("multiprocessing")  # never imported: no child of it
    return mp is not None and bool(mp.active_children())


def exit_process(code) -> None:
    """Exit with code (an int, None for 0, or text printed to stderr and 1, as sys.exit takes it)."""
    if not isinstance(code, int):
        if code is not None and sys.stderr is not None:
            print(code, file=sys.stderr)
        code = 0 if code is None else 1
    if _others_running():
        sys.exit(code)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):  # the run is written: a late Ctrl-C changes nothing now
            signal.signal(sig, signal.SIG_IGN)
    gc.collect()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:  # None: the descriptor was closed before Python started
                stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
            pass
    try:
        import ctypes
        ctypes.CDLL(None).fflush(None)  # what C code wrote to stdio (a node's log file in processes mode)
    except (OSError, AttributeError):
        pass
    os._exit(code)
