"""The wrist force/torque sensor: what a strain-gauge F/T transducer reports (pure logic).

Input: the true wrench the tool exerts on the sensor, in the sensor frame S (``F_S`` [N],
``T_S`` [N m], about the sensor origin). Output: per sample, 16-bit counts at the calibration
of the DBC (50 counts/N, 1000 counts/N m), with

* a gauge offset (``offset_W``) that a bias command (0x04) tares away, as ATI sensors do;
* white noise (seeded, so lockstep runs repeat) and an optional first-order low-pass;
* saturation at the 16-bit range, flagged in the status word (bit 0), "biased" in bit 1;
* a sample counter that wraps at 16 bits.

Before the first sample the sensor reports nothing; after boot it is unbiased. A bias command
that arrives before the first sample (a master tares the sensor at start-up, before the first
SYNC) takes the first sample as the bias: a real transducer samples continuously and tares its
current reading, which the emulator only computes at a SYNC.
"""

from __future__ import annotations

import math

import numpy as np

from bus import codec
from plant_emulator.config import FtSensorConfig


class FtSensor:
    def __init__(self, cfg: FtSensorConfig, seed: int) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.offset = np.asarray(cfg.offset_W, dtype=float)
        self.noise = np.array([cfg.noise_N] * 3 + [cfg.noise_Nm] * 3)
        self.bias = np.zeros(6)
        self.biased = False
        self.bias_pending = False  # a bias command before the first sample: tare that sample
        self.sampled = False
        self.filtered: np.ndarray | None = None
        self.sample = 0
        self.last_raw = np.zeros(6)
        self.last_counts: tuple[int, ...] = (0,) * 6
        self.status = 0

    def measure(self, wrench_S: np.ndarray, dt_s: float) -> tuple[tuple[int, ...], int, int]:
        """One sample: ``(counts Fx..Tz, status, sample number)``."""
        raw = wrench_S + self.offset + self.noise * self.rng.standard_normal(6)
        if self.cfg.cutoff_hz > 0.0 and dt_s > 0.0:
            a = 1.0 - math.exp(-2.0 * math.pi * self.cfg.cutoff_hz * dt_s)
            self.filtered = raw if self.filtered is None else self.filtered + a * (raw - self.filtered)
            raw = self.filtered
        self.last_raw = raw
        self.sampled = True
        if self.bias_pending:
            self.bias, self.biased, self.bias_pending = raw.copy(), True, False
        counts, saturated = codec.wrench_counts(raw - self.bias)
        self.status = (codec.FT_STATUS_SATURATED if saturated else 0) | (codec.FT_STATUS_BIASED if self.biased else 0)
        self.sample = (self.sample + 1) & 0xFFFF
        self.last_counts = counts
        return counts, self.status, self.sample

    def command(self, cmd: int) -> bool:
        """Handle an F/T command byte; False for an unknown command."""
        if cmd == codec.FT_CMD_BIAS:
            if not self.sampled:
                self.bias_pending = True  # nothing sampled yet: tare the first sample
            else:
                self.bias = self.last_raw.copy()
                self.biased = True
        elif cmd == codec.FT_CMD_CLEAR_BIAS:
            self.bias = np.zeros(6)
            self.biased = self.bias_pending = False
        elif cmd != codec.FT_CMD_REQUEST_SAMPLE:
            return False
        return True
