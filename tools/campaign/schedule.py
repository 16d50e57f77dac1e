"""Running a campaign's cases on Dask: a ``LocalCluster`` of ``--workers`` processes on this
host's loopback by default, or an existing cluster (``--scheduler tcp://host:8786``) with no other
change. Each case is one task (tools/campaign/cases.py: ``run_case``); Dask runs again a task whose
worker died, and the client takes each case's result once, as it finishes, so a case is neither
lost nor counted twice. Rows go to ``results.jsonl`` as they come: a campaign stopped (Ctrl-C, a
kill) keeps them, and ``--resume`` runs only the cases without one.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from pathlib import Path

from bus.errors import ConfigError
from bus.proc import stop_on_signals
from tools.campaign.cases import run_case
from tools.campaign.results import ROWS, plot, print_summary, read_rows, summarize, write_tables
from tools.campaign.spec import Campaign


class Progress:
    """Cases done, failed, and the time left, on one line (a line per tenth when not a terminal)."""

    def __init__(self, total: int, already: int) -> None:
        self.total, self.done, self.failed = total, already, 0
        self.start, self.first = time.monotonic(), already
        self.tty = sys.stderr.isatty()
        self._next_line = already

    def step(self, ok: bool) -> None:
        self.done += 1
        self.failed += 0 if ok else 1
        ran = self.done - self.first
        rate = ran / max(1e-9, time.monotonic() - self.start)
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        text = (f"campaign: {self.done}/{self.total} cases, {self.failed} not ok, "
                f"{time.monotonic() - self.start:.0f} s, ~{left:.0f} s left")
        if self.tty:
            print("\r" + text.ljust(72), end="", file=sys.stderr, flush=True)
        elif self.done >= self._next_line or self.done == self.total:
            print(text, file=sys.stderr, flush=True)
            self._next_line = self.done + max(1, self.total // 10)

    def close(self) -> None:
        if self.tty:
            print(file=sys.stderr, flush=True)


def prepare(campaign: Campaign, out_dir: Path, resume: bool) -> dict[str, dict]:
    """The output directory, checked: its rows when resuming the same campaign."""
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = out_dir / "campaign.json"
    rows = read_rows(out_dir)
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if resume and old.get("digest") != campaign.digest():
            raise ConfigError(f"--resume: {out_dir} holds another campaign's cases ({old.get('name')}, digest "
                              f"{old.get('digest')} against {campaign.digest()}); give another --out")
    if rows and not resume:
        raise ConfigError(f"--out {out_dir}: it holds {len(rows)} rows of a campaign: --resume to go on with it, "
                          f"or another --out")
    if not resume and (out_dir / ROWS).exists():
        (out_dir / ROWS).unlink()
    manifest.write_text(json.dumps({**campaign.to_json(), "digest": campaign.digest()}, indent=1, default=str))
    return rows if resume else {}


def _take(fut, case, entries: dict[str, dict], reports: Path, rows_file, progress: Progress) -> None:
    """A finished case's row: to results.jsonl (flushed: a kill keeps it), its report. Dask hands
    each future's result once, whichever worker ran it last."""
    try:
        result = fut.result()
        entry = {"row": result["row"], "wall_s": result["wall_s"]}
        (reports / f"{case.id}.json").write_text(json.dumps(result["report"], indent=1, default=str))
    except Exception as exc:  # the case's own error (a bug, a worker lost too often): its row says so
        entry = {"row": {"case": case.id, "index": case.index, "seed": case.seed, **case.values,
                         "ok": False, "error": f"{type(exc).__name__}: {exc}"}, "wall_s": None}
    entries[case.id] = entry
    rows_file.write(json.dumps(entry, default=str) + "\n")
    rows_file.flush()
    progress.step(bool(entry["row"].get("ok")))


def _client(workers: int, scheduler: str | None):
    from dask.distributed import Client, LocalCluster
    if scheduler:
        return Client(scheduler, timeout="30s"), None, f"the cluster at {scheduler}"
    # loopback only, no dashboard: nothing of a campaign listens beyond this host
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.ERROR)
    return Client(cluster), cluster, f"{workers} local worker process{'es' if workers != 1 else ''}"


def run_campaign(campaign: Campaign, out_dir: Path, workers: int = 2, scheduler: str | None = None,
                 resume: bool = False) -> tuple[dict, int]:
    """Run the cases that have no row yet; write the tables, the summary and the plots. Returns
    the summary and the exit code: 0 when every case ran (ok or not: that is the campaign's
    data), 1 when a case could not run (an error row), 130 when interrupted."""
    entries = prepare(campaign, out_dir, resume)
    todo = [c for c in campaign.cases if c.id not in entries]
    reports = out_dir / "cases"
    reports.mkdir(exist_ok=True)
    progress = Progress(len(campaign.cases), len(entries))
    interrupted = False
    t0 = time.monotonic()
    client = cluster = None
    where = f"{workers} local worker processes"
    stop = threading.Event()
    restore_signals = stop_on_signals(stop.set)  # Ctrl-C: keep the rows, close the cluster
    try:
        if todo:
            from dask.distributed import wait
            client, cluster, where = _client(workers, scheduler)
            keys = [f"opspace-case-{campaign.digest()}-{c.id}" for c in todo]
            pending = set(client.map(run_case, [c.to_json() for c in todo], key=keys, pure=False))
            by_key = {k: c for k, c in zip(keys, todo)}
            with open(out_dir / ROWS, "a") as rows_file:
                while pending and not stop.is_set():
                    try:
                        done, pending = wait(pending, timeout=0.25, return_when="FIRST_COMPLETED")
                    except TimeoutError:
                        continue  # none finished: look at the stop flag again
                    for fut in sorted(done, key=lambda f: by_key[f.key].index):
                        _take(fut, by_key[fut.key], entries, reports, rows_file, progress)
            interrupted = stop.is_set()
    except KeyboardInterrupt:  # a second Ctrl-C while the cluster starts or closes
        interrupted = True
    finally:
        restore_signals()
        progress.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    rows = [e["row"] for e in entries.values()]
    axes = [a.path for a in campaign.axes]
    summary = summarize(campaign.name, campaign.digest(), axes, len(campaign.cases), rows, time.monotonic() - t0,
                        where)
    summary["interrupted"] = interrupted
    if rows:
        write_tables(out_dir, rows, axes)
        summary["plots"] = [str(p.relative_to(out_dir)) for p in plot(out_dir, rows, axes)]
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    print_summary(summary)
    print(f"results: {out_dir}/results.csv, results.parquet, summary.json, plots/", flush=True)
    if interrupted:
        print(f"campaign interrupted: {len(rows)} rows kept; go on with --resume --out {out_dir}", flush=True)
        return summary, 130
    return summary, 1 if summary["errors"] or summary["done"] < summary["cases"] else 0


def rerun(out_dir: Path, case_id: str) -> tuple[dict, int]:
    """One case of a campaign's output run again alone, here: its row against the stored one."""
    manifest = out_dir / "campaign.json"
    if not manifest.exists():
        raise ConfigError(f"--rerun: {out_dir} has no campaign.json (not a campaign's output)")
    cases = {c["id"]: c for c in json.loads(manifest.read_text())["cases"]}
    if case_id not in cases:
        raise ConfigError(f"--rerun: no case {case_id!r} in {out_dir} (cases {min(cases)} to {max(cases)})")
    result = run_case(cases[case_id])
    stored = read_rows(out_dir).get(case_id)
    same = stored is not None and stored["row"] == json.loads(json.dumps(result["row"], default=str))
    print(json.dumps(result["row"], indent=1, default=str))
    if stored is None:
        print(f"case {case_id}: no stored row to compare with", flush=True)
    else:
        print(f"case {case_id}: {'the same row as' if same else 'a different row from'} the campaign's", flush=True)
    return result, 0 if same else 1
