"""A campaign file: a base scenario and axes of variation, resolved into cases before anything runs.

::

    [campaign]
    name = "circle-matrix"
    scenario = "../circle.toml"   # relative to this file
    mode = "grid"                  # every combination; "random": `samples` seeded draws
    seed = 1                       # each case's seed (stack.plant.seed) derives from it

    [base]                         # merged into the scenario's tables before the axes
    stack.plant.faults = [{kind = "drop", frame = "any", probability = 0.0}]

    [axes]                         # a dotted path into the scenario (or its [stack]) = its values
    "stack.plant.payload_kg" = [0.0, 1.0, 2.0]
    "stack.plant.faults[0].probability" = [0.0, 0.01]
    "stack.plant.payload_com_m[2]" = {uniform = [0.0, 0.1]}   # random mode only

Every case is resolved as its run would resolve it (the scenario, the stack with lockstep forced,
the controller's tables, the wire budget) when the campaign is loaded: an unknown path, a value of
the wrong type or out of range is a :class:`ConfigError` naming the axis and the value.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import random
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus.errors import ConfigError
from bus.settings import from_mapping, merge
from controller.servo.tasks import Scenario, read_scenario, scenario_of
from tools.config import StackConfig, merged_data
from tools.runner import check_stack

SCHEMA = "opspace.campaign/1"
_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")
SEED_KEY = "stack.plant.seed"


@dataclass(frozen=True)
class Axis:
    path: str
    values: tuple[Any, ...] = ()  # a list: the grid's values, or random mode's choices
    uniform: tuple[float, float] | None = None  # random mode: a draw in [lo, hi]

    def draw(self, rng: random.Random) -> Any:
        if self.uniform is not None:
            return rng.uniform(*self.uniform)
        return self.values[rng.randrange(len(self.values))]


@dataclass(frozen=True)
class Case:
    id: str
    index: int
    seed: int
    values: dict[str, Any]  # axis path -> value
    scenario: dict[str, Any]  # the scenario's tables with the values set (what runs)
    base_dir: str  # relative paths in the scenario resolve against this

    def to_json(self) -> dict:
        return {"id": self.id, "index": self.index, "seed": self.seed, "values": self.values,
                "scenario": self.scenario, "base_dir": self.base_dir}

    @staticmethod
    def from_json(d: dict) -> Case:
        return Case(d["id"], d["index"], d["seed"], d["values"], d["scenario"], d["base_dir"])


@dataclass(frozen=True)
class Campaign:
    name: str
    source: str  # the campaign file
    scenario_path: str
    mode: str
    seed: int
    axes: tuple[Axis, ...]
    cases: tuple[Case, ...]

    def to_json(self) -> dict:
        return {"schema": SCHEMA, "name": self.name, "source": self.source, "scenario": self.scenario_path,
                "mode": self.mode, "seed": self.seed, "axes": [a.path for a in self.axes],
                "cases": [c.to_json() for c in self.cases]}

    def digest(self) -> str:
        """What identifies the campaign's cases (a resumed campaign must be the same one)."""
        cases = json.dumps([c.to_json() for c in self.cases], sort_keys=True, default=str)
        return hashlib.sha256(cases.encode()).hexdigest()[:16]


def parse_path(path: str) -> list[str | int]:
    """``stack.plant.faults[0].probability`` -> ``["stack", "plant", "faults", 0, "probability"]``."""
    steps: list[str | int] = []
    for part in path.split("."):
        m = _STEP.match(part)
        if not m:
            raise ConfigError(f"axis {path!r}: {part!r} is not a key (letters, digits, _) with optional [index]")
        steps.append(m.group(1))
        steps += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return steps


def set_path(data: dict, path: str, value: Any) -> None:
    """Set ``path`` in ``data``: missing tables are created, a list index must exist."""
    steps = parse_path(path)
    node: Any = data
    for i, step in enumerate(steps):
        last = i == len(steps) - 1
        where = _shown(steps[:i + 1])
        if isinstance(step, int):
            if not isinstance(node, list):
                raise ConfigError(f"axis {path!r}: {_shown(steps[:i])} is not a list in the scenario")
            if step >= len(node):
                raise ConfigError(f"axis {path!r}: {where} does not exist (the list has {len(node)}; "
                                  f"give the entry in the scenario or the campaign's [base])")
            if last:
                node[step] = value
            else:
                node = node[step]
            continue
        if not isinstance(node, dict):
            raise ConfigError(f"axis {path!r}: {_shown(steps[:i])} is not a table in the scenario")
        if last:
            node[step] = value
        else:
            if step not in node:
                node[step] = [] if isinstance(steps[i + 1], int) else {}
            node = node[step]


def _shown(steps: list[str | int]) -> str:
    out = ""
    for s in steps:
        out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else s)
    return out


def _axis(path: str, spec: Any, mode: str) -> Axis:
    parse_path(path)
    if isinstance(spec, list):
        if not spec:
            raise ConfigError(f"axis {path!r}: no values")
        return Axis(path, tuple(spec))
    if isinstance(spec, dict) and set(spec) == {"uniform"}:
        lo_hi = spec["uniform"]
        if not (isinstance(lo_hi, list) and len(lo_hi) == 2 and all(isinstance(v, (int, float)) for v in lo_hi)
                and lo_hi[0] <= lo_hi[1]):
            raise ConfigError(f"axis {path!r}: uniform = [lo, hi] with lo <= hi, got {lo_hi!r}")
        if mode != "random":
            raise ConfigError(f"axis {path!r}: a uniform draw needs mode = \"random\" (a grid takes a list)")
        return Axis(path, uniform=(float(lo_hi[0]), float(lo_hi[1])))
    raise ConfigError(f"axis {path!r}: give a list of values or {{uniform = [lo, hi]}}, got {spec!r}")


def resolve_case(scenario: dict, base_dir: str, name: str, where: str = "case") -> tuple[Scenario, StackConfig]:
    """The scenario and the stack a case runs with: as ``opspace run --lockstep`` resolves them
    (the scenario's [stack] and initial_q over the defaults), and checked as it checks them."""
    sc = scenario_of(scenario, name, where)
    overrides: dict[str, Any] = dict(sc.stack)
    if sc.initial_q:
        overrides = merge(overrides, {"plant": {"initial_q": sc.initial_q}})
    data = merged_data(None, merge(overrides, {"mode": "lockstep"}))
    data.setdefault("base_dir", base_dir)
    stack = from_mapping(StackConfig, data)
    check_stack(stack)  # the runner's own check
    return sc, stack


def load_campaign(path: Path) -> Campaign:
    path = Path(path).resolve()
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"campaign: cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"campaign: {path} is not valid TOML: {exc}") from exc
    unknown = set(data) - {"campaign", "base", "axes"}
    if unknown:
        raise ConfigError(f"campaign {path}: unknown table(s) {', '.join(sorted(unknown))}; allowed: campaign, base, axes")
    head = dict(data.get("campaign", {}))
    known = {"name", "scenario", "mode", "seed", "samples"}
    if set(head) - known:
        raise ConfigError(f"campaign.{sorted(set(head) - known)[0]}: unknown key; allowed: {', '.join(sorted(known))}")
    if "scenario" not in head or not isinstance(head["scenario"], str):
        raise ConfigError("campaign.scenario: the base scenario's file (relative to the campaign file)")
    mode = head.get("mode", "grid")
    if mode not in ("grid", "random"):
        raise ConfigError(f"campaign.mode: {mode!r}; allowed: 'grid', 'random'")
    seed = head.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"campaign.seed: a non-negative integer, got {seed!r}")
    samples = head.get("samples")
    if mode == "random" and (isinstance(samples, bool) or not isinstance(samples, int) or samples < 1):
        raise ConfigError(f"campaign.samples: random mode draws this many cases (an integer >= 1), got {samples!r}")
    if mode == "grid" and samples is not None:
        raise ConfigError("campaign.samples: only for mode = \"random\" (a grid runs every combination)")
    scenario_path = (path.parent / head["scenario"]).resolve()
    base = merge(read_scenario(scenario_path), copy.deepcopy(data.get("base", {})))
    axes = tuple(_axis(p, v, mode) for p, v in data.get("axes", {}).items())
    if not axes:
        raise ConfigError(f"campaign {path}: [axes] is empty (give at least one path = [values])")
    name = head.get("name", path.stem)
    base_dir = str(scenario_path.parent)

    stem = scenario_path.stem
    for a in axes:  # each value alone first, so that an error names its axis
        for v in (a.uniform if a.uniform is not None else a.values):
            one = copy.deepcopy(base)
            set_path(one, a.path, v)
            try:
                resolve_case(one, base_dir, stem, f"axis {a.path}")
            except ConfigError as exc:
                raise ConfigError(f"campaign {path.name}: axis {a.path} = {v!r}: {exc}") from exc
    if mode == "grid":
        combos = [dict(zip((a.path for a in axes), vs)) for vs in itertools.product(*(a.values for a in axes))]
    else:
        rng = random.Random(seed)
        combos = [{a.path: a.draw(rng) for a in axes} for _ in range(samples)]
    width = len(str(len(combos) - 1))
    cases = []
    for i, values in enumerate(combos):
        case_seed = seed * 1_000_003 + i
        scenario = copy.deepcopy(base)
        if SEED_KEY not in values:
            set_path(scenario, SEED_KEY, case_seed)
        for p, v in values.items():
            set_path(scenario, p, v)
        shown = ", ".join(f"{p} = {v!r}" for p, v in values.items())
        try:
            resolve_case(scenario, base_dir, stem, f"case {i} ({shown})")
        except ConfigError as exc:
            raise ConfigError(f"campaign {path.name}: case {i} ({shown}): {exc}") from exc
        cases.append(Case(f"c{i:0{width}d}", i, values.get(SEED_KEY, case_seed), values, scenario, base_dir))
    return Campaign(name, str(path), str(scenario_path), mode, seed, axes, tuple(cases))
