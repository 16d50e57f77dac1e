"""``opspace params``: the parameter evaluation level (low rate, over zenoh only).

Subscribes to the servo's joint state; evaluates :class:`~controller.params.quantities.Coefficients`
at ``q + qd * lookahead_s`` (where the arm will be while the servo uses them; 0: the latest q, the
paper's) with the controller's own model (which may be deliberately wrong: payload,
mass scale); publishes one coefficient message per evaluation, stamped with the cycle and time of the
q it was evaluated at (so the servo knows their age), a sequence number and the evaluation time.

* Real time: event-driven - each joint state is evaluated as soon as it arrives (the servo
  publishes them at the parameter rate), at most ``params_rate_hz`` times a second; if several
  are waiting, only the newest is evaluated (older ones are counted as skipped). So the age of
  the coefficients the servo uses is transport + evaluation + the wait for the next update, not
  an extra unsynchronised timer period.
* Lockstep: exactly one evaluation per joint state that asks for one (``evaluate = 1``), in order,
  so the servo can wait for the coefficients of cycle ``k - d`` deterministically.

Before its first joint state it publishes nothing. Malformed joint states are rejected (counted,
reported), never evaluated.
"""

from __future__ import annotations

import gc
import json
import math
import os
import queue
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from bus import messages
from bus.errors import DecodeError
from bus.proc import stop_on_signals
from bus.topics import Topics, ZenohConfig
from bus.zenoh_session import congestion, links, open_session
from controller.config import ParamsConfig
from controller.latency import LatencyWindow
from controller.params.quantities import ModelQuantities
from robots.description import RobotDescription, with_mass_scale


@dataclass(frozen=True)
class ParamsRun:
    cfg: ParamsConfig
    robot: RobotDescription
    topics: Topics
    zenoh: ZenohConfig
    lockstep: bool
    rate_hz: float
    out_dir: Path | None = None
    derivatives: bool = False  # dJ/dq, dg/dq for the servo's second-order estimator (params_derivatives)


def controller_model(robot: RobotDescription, cfg: ParamsConfig) -> RobotDescription:
    """The controller's model: the robot description with its links' masses scaled as configured
    (a deliberate error); the payload it believes in goes on with ``set_payload`` (the configured
    ``model_payload_kg`` first, then each one the servo identifies instead)."""
    return with_mass_scale(robot, cfg.model_mass_scale)


def run(r: ParamsRun, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    restore_signals = stop_on_signals(stop.set)
    try:  # whatever fails from here, the session is closed (see open_session)
        model = controller_model(r.robot, r.cfg)
        mq = ModelQuantities(model, r.cfg.frame, r.cfg.singularity)
        mq.set_payload(r.cfg.model_payload_kg)
        with open_session(r.zenoh) as session:
            return _serve(r, model, mq, session, stop)
    finally:
        restore_signals()


def _serve(r: ParamsRun, model, mq: ModelQuantities, session: zenoh.Session, stop: threading.Event) -> int:
    n = model.nq
    inbox: queue.Queue = queue.Queue()
    latest: dict = {}
    rejected: dict[str, int] = {}

    def on_joint_state(sample) -> None:
        try:
            d = messages.JOINT_STATE.decode(sample.payload.to_bytes(), expect_n=n)
        except DecodeError as exc:
            rejected[str(exc)] = rejected.get(str(exc), 0) + 1  # where (message, field) and why
            print(f"params: rejected joint state: {exc}", file=sys.stderr, flush=True)
            return
        latest["js"] = d
        if d["evaluate"]:
            inbox.put(d)

    cc = congestion(r.lockstep)
    pub = session.declare_publisher(r.topics.coefficients, congestion_control=cc)
    timing_pub = session.declare_publisher(r.topics.timing("params"), congestion_control=cc)
    sub = session.declare_subscriber(r.topics.joint_state, on_joint_state)
    token = session.liveliness().declare_token(r.topics.alive("params"))
    print(f"params ready: {'lockstep' if r.lockstep else f'realtime {r.rate_hz:g} Hz'}, model {model.name} "
          f"(payload {r.cfg.model_payload_kg} kg, mass scale {r.cfg.model_mass_scale})", flush=True)
    seq = 0
    records: list[tuple[float, ...]] = []
    stats = {"evaluations": 0, "skipped": 0}
    # seconds: one evaluation; from the joint state's SYNC to the coefficients' publication (real time)
    latency = {k: LatencyWindow() for k in ("evaluation", "published")}
    t0 = time.monotonic()

    payload_seq = 0  # the servo's identified payload the model carries (0: the configured one)

    def evaluate(js: dict, scheduled: float, woke: float, period: float) -> None:
        nonlocal seq, payload_seq
        if int(js["payload_seq"]) != payload_seq:
            payload_seq = int(js["payload_seq"])
            mq.set_payload(js["payload_kg"], js["payload_com_m"])
            print(f"params: model payload {js['payload_kg']:.4f} kg at {np.round(js['payload_com_m'], 4).tolist()} m "
                  f"(tool frame), identified by the servo ({payload_seq})", flush=True)
        q = np.asarray(js["q_rad"])
        if r.cfg.lookahead_s:  # the message carries the q evaluated at: the servo's estimator expands about it
            q = q + np.asarray(js["qd_rad_s"]) * r.cfg.lookahead_s
        seq += 1
        payload, eval_time, eval_cpu = mq.message(q, seq, int(js["cycle"]), js["t_s"], derivatives=r.derivatives)
        pub.put(payload)
        stats["evaluations"] += 1
        age = time.monotonic() - js["t_s"] if not r.lockstep else math.nan
        latency["evaluation"].append(eval_time)
        latency["published"].append(age)
        records.append((js["cycle"], scheduled - t0, woke - t0, period, eval_time, eval_cpu, math.nan, math.nan, age, 0.0))
        if len(records) >= r.cfg.timing_batch:
            flush()

    def flush() -> None:
        if not records:
            return
        cols = list(zip(*records))
        names = ("cycle", "scheduled_s", "woke_s", "period_s", "compute_s", "cpu_s", "feedback_latency_s",
                 "command_latency_s", "coeff_age_s", "deadline_missed")
        timing_pub.put(messages.TIMING.encode({k: np.array(v) for k, v in zip(names, cols)}, n, len(records)))
        records.clear()

    gc.collect()
    gc.freeze()
    try:
        if r.lockstep:
            while not stop.is_set():
                try:
                    js = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                now = time.monotonic()
                evaluate(js, now, now, 0.0)
        else:
            min_interval = 1.0 / r.rate_hz
            last_eval = -math.inf
            last_woke = math.nan
            while not stop.is_set():
                try:
                    js = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                while True:  # only the newest waiting joint state is worth evaluating
                    try:
                        js = inbox.get_nowait()
                        stats["skipped"] += 1
                    except queue.Empty:
                        break
                now = time.monotonic()
                if now - last_eval < 0.5 * min_interval:
                    stats["skipped"] += 1  # the servo publishes faster than params_rate_hz
                    continue
                evaluate(js, now, now, now - last_woke if not math.isnan(last_woke) else min_interval)
                last_eval = last_woke = now
    finally:
        flush()
        summary = {**stats, "rejected": rejected, "host": _where(), "zenoh": links(session),
                   "evaluation_ms": latency["evaluation"].summary_ms(),
                   "published_after_sync_ms": None if r.lockstep else latency["published"].summary_ms()}
        if r.out_dir:
            (r.out_dir / "params-result.json").write_text(json.dumps(summary, indent=1))
        print("params stopped: " + json.dumps(summary), flush=True)
        token.undeclare()
        sub.undeclare()
    return 0


def _where() -> dict:
    """Where this level ran (it may be another host or network namespace than the servo)."""
    try:
        netns = os.readlink("/proc/self/ns/net")
    except OSError:
        netns = None
    return {"hostname": socket.gethostname(), "pid": os.getpid(), "net_namespace": netns}
