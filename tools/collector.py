"""Collect a stack's zenoh streams in memory (for reports, stats and tests).

Subscribes to the servo's task records and timing, the parameter level's timing, the emulator's
ground truth (debug) and bus load, and every process's events. Callbacks run on zenoh's threads
and only append decoded records; consumers read after the run (or under ``lock``).
"""

from __future__ import annotations

import json
import threading
from collections import defaultdict

import numpy as np

from bus import messages
from bus.errors import DecodeError
from bus.topics import Topics


class Collector:
    def __init__(self, session, topics: Topics, n: int = 6, truth: bool = True) -> None:
        self.n = n
        self.lock = threading.Lock()
        self.tasks: list[dict] = []
        self.timing: dict[str, list[dict]] = defaultdict(list)
        self.truth_sync: list[int] = []
        self.truth_q: list[np.ndarray] = []
        self.truth_qd: list[np.ndarray] = []
        self.truth_f_ext: list[np.ndarray] = []  # the environment's wrench on the tool, world axes
        self.truth_tau: list[np.ndarray] = []
        self.truth_t: list[float] = []
        self.truth_state: list[np.ndarray] = []
        self.bus_load: list[dict] = []
        self.events: list[dict] = []
        self.rejected: dict[str, int] = defaultdict(int)
        subs = [(topics.task_state, self._task), (topics.timing("servo"), lambda s: self._timing("servo", s)),
                (topics.timing("params"), lambda s: self._timing("params", s)), (topics.bus_load, self._load),
                (topics.servo_events, self._event), (topics.plant_events, self._event)]
        if truth:
            subs.append((topics.plant_truth, self._truth))
        self._subs = [session.declare_subscriber(key, cb) for key, cb in subs]

    def _decode(self, schema, sample) -> dict | None:
        try:
            return schema.decode(sample.payload.to_bytes())
        except DecodeError as exc:
            self.rejected[str(exc)] += 1
            return None

    def _task(self, sample) -> None:
        d = self._decode(messages.TASK_STATE, sample)
        if d is not None:
            with self.lock:
                self.tasks.append(d)

    def _timing(self, process: str, sample) -> None:
        d = self._decode(messages.TIMING, sample)
        if d is not None:
            with self.lock:
                self.timing[process].append(d)

    def _truth(self, sample) -> None:
        d = self._decode(messages.PLANT_TRUTH, sample)
        if d is not None:
            with self.lock:
                self.truth_sync.extend(int(s) for s in d["sync_count"])
                self.truth_q.extend(d["q_rad"])
                self.truth_qd.extend(d["qd_rad_s"])
                self.truth_f_ext.extend(d["f_ext_W"])
                self.truth_tau.extend(d["tau_applied_Nm"])
                self.truth_t.extend(float(t) for t in d["t_s"])
                self.truth_state.extend(d["drive_state"])

    def _load(self, sample) -> None:
        d = self._decode(messages.BUS_LOAD, sample)
        if d is not None:
            with self.lock:
                self.bus_load.append(d)

    def _event(self, sample) -> None:
        try:
            ev = json.loads(sample.payload.to_bytes())
        except ValueError:
            self.rejected["event: not JSON"] += 1
            return
        with self.lock:
            self.events.append(ev)

    # --- assembled views -----------------------------------------------------------------------

    def task_columns(self) -> dict[str, np.ndarray]:
        with self.lock:
            batches = list(self.tasks)
        if not batches:
            return {}
        keys = [k for k in batches[0] if k not in ("n", "records")]
        out = {k: np.concatenate([np.atleast_1d(b[k]) if np.ndim(b[k]) else np.array([b[k]]) for b in batches])
               for k in keys}
        order = np.argsort(out["cycle"], kind="stable")
        return {k: v[order] for k, v in out.items()}

    def timing_columns(self, process: str) -> dict[str, np.ndarray]:
        with self.lock:
            batches = list(self.timing.get(process, []))
        if not batches:
            return {}
        keys = [k for k in batches[0] if k not in ("n", "records")]
        return {k: np.concatenate([np.atleast_1d(b[k]) for b in batches]) for k in keys}

    def truth_by_sync(self) -> dict[int, int]:
        with self.lock:
            return {s: i for i, s in enumerate(self.truth_sync)}

    def load_columns(self) -> dict[str, np.ndarray]:
        with self.lock:
            batches = list(self.bus_load)
        if not batches:
            return {}
        keys = [k for k in batches[0] if k not in ("n", "records")]
        return {k: np.concatenate([np.atleast_1d(b[k]) for b in batches]) for k in keys}

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
