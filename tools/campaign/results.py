"""A campaign's results: the rows as they come (``results.jsonl``, what ``--resume`` reads), then
``results.csv``, ``results.parquet``, ``summary.json`` and the plots (``plots/``).

Rows are written in the order cases finish and sorted by case for the tables, so the tables of
two runs of a campaign are the same file.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

ROWS = "results.jsonl"
FIRST = ("case", "index", "seed")
AFTER_AXES = ("ok", "faults", "first_fault", "worst_pos_rms_mm", "error")


def read_rows(out_dir: Path) -> dict[str, dict]:
    """The rows already written, by case (a row written twice counts once: the first)."""
    rows: dict[str, dict] = {}
    path = out_dir / ROWS
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except ValueError:
            continue  # a line cut short by a kill: its case runs again
        rows.setdefault(entry["row"]["case"], entry)
    return rows


def columns(rows: list[dict], axes: list[str]) -> list[str]:
    seen = {k for r in rows for k in r}
    head = [c for c in (*FIRST, *axes, *AFTER_AXES) if c in seen]
    return head + sorted(seen - set(head))


def write_tables(out_dir: Path, rows: list[dict], axes: list[str]) -> None:
    rows = sorted(rows, key=lambda r: r["index"])
    cols = columns(rows, axes)
    with open(out_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: _cell(r.get(c)) for c in cols})
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pa.Table.from_pylist([{c: _parquet(r.get(c)) for c in cols} for r in rows])
    pq.write_table(table, out_dir / "results.parquet")


def _cell(v: Any) -> Any:
    return json.dumps(v) if isinstance(v, (list, dict)) else ("" if v is None else v)


def _parquet(v: Any) -> Any:
    return json.dumps(v) if isinstance(v, (list, dict)) else v


def summarize(name: str, digest: str, axes: list[str], total: int, rows: list[dict], wall_s: float,
              workers: str) -> dict:
    ok = [r for r in rows if r.get("ok")]
    errors = [r for r in rows if r.get("error")]
    per_axis: dict[str, list[dict]] = {}
    for a in axes:
        groups: dict[str, list[dict]] = {}
        for r in rows:
            groups.setdefault(json.dumps(r.get(a)), []).append(r)
        per_axis[a] = [{"value": json.loads(v), "cases": len(g), "ok": sum(bool(r.get("ok")) for r in g),
                        "worst_pos_rms_mm_max": _max(r.get("worst_pos_rms_mm") for r in g)}
                       for v, g in sorted(groups.items(), key=lambda kv: _order(json.loads(kv[0])))]
    return {"schema": "opspace.campaign_summary/1", "campaign": name, "digest": digest, "cases": total,
            "done": len(rows), "ok": len(ok), "not_ok": len(rows) - len(ok), "errors": len(errors),
            "wall_s": round(wall_s, 2), "cases_per_s": round(len(rows) / wall_s, 3) if wall_s > 0 else None,
            "workers": workers, "by_axis": per_axis}


def _max(values) -> float | None:
    vs = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return round(max(vs), 4) if vs else None


def _order(v: Any) -> tuple:
    return (0, v, "") if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, 0, json.dumps(v))


def print_summary(s: dict) -> None:
    print(f"campaign {s['campaign']}: {s['done']} of {s['cases']} cases, {s['ok']} ok, {s['not_ok']} not ok "
          f"({s['errors']} errors) in {s['wall_s']} s ({s['cases_per_s']} cases/s, {s['workers']})")
    for axis, groups in s["by_axis"].items():
        cells = ", ".join(f"{g['value']!r}: {g['ok']}/{g['cases']} ok (worst pos rms {g['worst_pos_rms_mm_max']} mm)"
                          for g in groups)
        print(f"  {axis}: {cells}")


def plot(out_dir: Path, rows: list[dict], axes: list[str]) -> list[Path]:
    """Pass/fail over each pair of axes (the share of ok cases, over the other axes), and the
    worst position RMS against each axis."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    d = out_dir / "plots"
    d.mkdir(exist_ok=True)
    written = []
    numeric = [a for a in axes if all(isinstance(r.get(a), (int, float)) and not isinstance(r.get(a), bool)
                                      for r in rows)]
    for i, a in enumerate(axes):
        for b in axes[i + 1:]:
            va = sorted({json.dumps(r.get(a)) for r in rows}, key=lambda v: _order(json.loads(v)))
            vb = sorted({json.dumps(r.get(b)) for r in rows}, key=lambda v: _order(json.loads(v)))
            fig, ax = plt.subplots(figsize=(5, 4))
            if len(va) <= 12 and len(vb) <= 12:
                share = np.full((len(vb), len(va)), np.nan)
                for x, ka in enumerate(va):
                    for y, kb in enumerate(vb):
                        g = [r for r in rows if json.dumps(r.get(a)) == ka and json.dumps(r.get(b)) == kb]
                        if g:
                            share[y, x] = sum(bool(r.get("ok")) for r in g) / len(g)
                im = ax.imshow(share, origin="lower", vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
                ax.set_xticks(range(len(va)), [json.loads(v) for v in va])
                ax.set_yticks(range(len(vb)), [json.loads(v) for v in vb])
                fig.colorbar(im, ax=ax, label="share of cases ok")
            else:
                ok = np.array([bool(r.get("ok")) for r in rows])
                xs = np.array([r.get(a) for r in rows], dtype=float)
                ys = np.array([r.get(b) for r in rows], dtype=float)
                ax.scatter(xs[ok], ys[ok], c="tab:green", s=12, label="ok")
                ax.scatter(xs[~ok], ys[~ok], c="tab:red", s=12, marker="x", label="not ok")
                ax.legend()
            ax.set_xlabel(a)
            ax.set_ylabel(b)
            ax.set_title("pass / fail")
            fig.tight_layout()
            path = d / f"pass-{_file(a)}-vs-{_file(b)}.png"
            fig.savefig(path, dpi=90)
            plt.close(fig)
            written.append(path)
    for a in numeric:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        xs = np.array([r[a] for r in rows], dtype=float)
        ys = np.array([r.get("worst_pos_rms_mm", np.nan) for r in rows], dtype=float)
        ok = np.array([bool(r.get("ok")) for r in rows])
        ax.scatter(xs[ok], ys[ok], c="tab:green", s=12, label="ok")
        ax.scatter(xs[~ok], ys[~ok], c="tab:red", s=12, marker="x", label="not ok")
        ax.set_xlabel(a)
        ax.set_ylabel("worst segment pos RMS (mm)")
        ax.set_yscale("symlog", linthresh=0.1)
        ax.legend()
        fig.tight_layout()
        path = d / f"error-vs-{_file(a)}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written


def _file(axis: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in axis).strip("_")
