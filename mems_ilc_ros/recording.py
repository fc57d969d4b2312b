"""What the trial recorder needs beside its node: which trials are wholly in the bag, and the
messages of a bag that a killed recorder left unfinished.

A trial is confirmed only when everything ilc_node learnt from it is in the bag and on disk:
ilc/metrics says how many frames, ground-truth and applied-voltage samples, estimates and
beta messages it used (record_* keys), and the ledger counts what the recorder wrote for the
same (run, trial, attempt). ilc_node does not go on to the next trial before the recorder
confirms this one, so a recorder killed at any moment loses at most the trial under way, which
ilc_node then plays again.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

from . import wire

from .core.trial_cycle import USED_KEYS as NEEDS

SERIES = {"stage/ground_truth": "truth", "stage/applied_voltage": "applied"}
ONCE = {"estimator/estimate": "estimates", "estimator/beta": "betas"}


class TrialLedger:
    """Per (run, trial, attempt): what has been written, what ilc_node used, and what is complete."""

    def __init__(self, key: bytes | None = None):
        self.key = key        # the run's key: a message without its tag belongs to no trial
        self._have = {}       # key -> {"frames": set, "truth": {start: m}, "applied": {start: m}, ...}
        self._need = {}       # key -> {need: count} once its ilc/metrics arrived
        self.complete = []    # keys wholly in the bag, in the order they became so
        self._completed = set()  # the same keys, for the look-up at each trial's metrics

    def _entry(self, key):
        if key not in self._have:
            self._have[key] = {"frames": set(), "truth": {}, "applied": {}, "estimates": 0, "betas": 0}
        return self._have[key]

    def add(self, topic: str, msg) -> None:
        """File one written message (decoded); messages that name no trial are ignored."""
        try:
            if topic == "camera/measurement":
                meta, _t, _x, _s = wire.parse_measurement(msg, key=self.key)
                self._entry(wire.trial_key(meta))["frames"].add(wire.meta_int(meta, "frame"))
            elif topic in SERIES:
                meta, values = wire.parse_series(msg, key=self.key)
                self._entry(wire.trial_key(meta))[SERIES[topic]][wire.meta_int(meta, "start")] = values.shape[1]
            elif topic in ONCE:
                meta, _v = wire.parse_series(msg, key=self.key)
                self._entry(wire.trial_key(meta))[ONCE[topic]] += 1
            elif topic == "ilc/metrics":
                v = wire.status_values(msg, key=self.key)
                key = wire.metrics_key(v)
                if key not in self._need and key not in self._completed:
                    self._need[key] = {k: int(v.get(f"record_{k}", 0)) for k in NEEDS}
        except (wire.WireError, ValueError, KeyError):
            pass  # malformed (say, an injected bad feedforward's copy): it belongs to no trial

    def counts(self, key) -> dict:
        h = self._have.get(key)
        if h is None:
            return {k: 0 for k in NEEDS}
        return {"frames": len(h["frames"]), "truth": sum(h["truth"].values()), "applied": sum(h["applied"].values()),
                "estimates": h["estimates"], "betas": h["betas"]}

    def ready(self) -> list:
        """Keys that became complete since the last call (their counts are then forgotten)."""
        out = []
        for key, need in list(self._need.items()):
            have = self.counts(key)
            if all(have[k] >= need[k] for k in NEEDS):
                out.append(key)
                del self._need[key]
                self._have.pop(key, None)
                self.complete.append(key)
                self._completed.add(key)
        return out

    def waiting(self) -> dict:
        """Keys whose metrics arrived but whose data is not all written yet, with what is missing."""
        out = {}
        for key, need in self._need.items():
            have = self.counts(key)
            out[key] = {k: need[k] - have[k] for k in NEEDS if have[k] < need[k]}
        return out


def unfinished_bag(path: str) -> bool:
    """A bag directory without metadata.yaml: what a recorder killed with SIGKILL leaves."""
    p = Path(path)
    return p.is_dir() and not (p / "metadata.yaml").exists()


def read_unfinished(path: str) -> tuple[list, str]:
    """Every message in the complete chunks of the MCAP files of an unfinished bag.

    Returns ([(topic, log_time_ns, raw bytes)], note). A chunk cut short by the kill ends the
    reading of its file; nothing after it was on disk.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    out = []
    notes = []
    files = sorted(f for f in os.listdir(path) if f.endswith(".mcap"))
    for name in files:
        channels = {}
        count = 0
        with open(os.path.join(path, name), "rb") as fh:
            try:
                for rec in StreamReader(fh, record_size_limit=1 << 30).records:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec.topic
                    elif isinstance(rec, Message) and rec.channel_id in channels:
                        out.append((channels[rec.channel_id], rec.log_time, bytes(rec.data)))
                        count += 1
            except (McapError, EOFError, ValueError, OSError, IndexError, struct.error) as exc:  # the cut end
                notes.append(f"{name}: {count} messages, then {type(exc).__name__}")
                continue
        notes.append(f"{name}: {count} messages")
    out.sort(key=lambda m: m[1])
    return out, "; ".join(notes) if notes else "no MCAP file"
