"""ilc_node's state file: written atomically after every step of the trial cycle, read on start-up.

It is never written over a file that is not a state file of this version: a state_file that names
someone else's file (or an older state file) is refused with the reason, and the file is left as it was.
"""
from __future__ import annotations

import json
import os

from .trial_cycle import STATE_KIND, STATE_VERSION


class StateFileError(ValueError):
    """A state_file that cannot be used; the message says why and what to do."""


class StateFile:
    def __init__(self, path: str):
        self.path = path
        directory = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(directory):
            raise StateFileError(f"state_file {path}: directory {directory} does not exist")
        if self.exists():
            self.load()  # refuses, before anything is written, a file that is not ours

    def exists(self) -> bool:
        return os.path.lexists(self.path)

    def load(self) -> dict:
        if os.path.islink(self.path) or not os.path.isfile(self.path):
            raise StateFileError(f"state_file {self.path} is not a regular file: it is never read or written over")
        try:
            with open(self.path) as fh:
                st = json.load(fh)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise StateFileError(f"state_file {self.path} is not a state file of ilc_node ({exc}): it is never "
                                 "written over; choose another path or move it away") from None
        if not isinstance(st, dict) or st.get("kind") != STATE_KIND or st.get("version") != STATE_VERSION:
            found = st.get("version") if isinstance(st, dict) else None
            raise StateFileError(f"state file {self.path} has version {found} ({st.get('kind') if isinstance(st, dict) else '-'}), "
                                 f"this ilc_node reads version {STATE_VERSION}: move it away to start afresh")
        return st

    def save(self, state: dict):
        tmp = f"{self.path}.{os.getpid()}.tmp"  # new each time (O_EXCL): no other file is written over
        if os.path.isfile(tmp) and not os.path.islink(tmp):
            os.unlink(tmp)  # this process's own, left by a save that failed half-way
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "w") as fh:
            json.dump(state, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)  # atomic: a crash leaves the old state or the new one, never half of one
