"""The end of a `mems-ilc` process, once its run is written and closed.

After the last line of a graph run, the interpreter's own teardown (every module and object
freed, about 0.08 s here) and the C++ static destructors still run. One of these,
Fast DDS's DomainParticipantFactory (libfastrtps 2.14), sleeps a fixed 100 ms, although every
participant of the process is gone by then: rmw deletes it with the context's last node, so
its peers have already been told. exit_process() runs what Python runs first at an exit (the
atexit functions, which flush and close the logging handlers) and flushes stdout and stderr,
then ends the process with os._exit, skipping the rest. Where a thread that is not a daemon or a
child process of multiprocessing still runs, it exits the normal way, which waits for them.
"""
from __future__ import annotations

import atexit
import os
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
        if code is not None:
            print(code, file=sys.stderr)
        code = 0 if code is None else 1
    if _others_running():
        sys.exit(code)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
            pass
    os._exit(code)
