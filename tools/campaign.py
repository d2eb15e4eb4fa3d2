"""Monte Carlo campaigns on Dask distributed: every filter on the same flights, a laptop or a cluster.

``run_campaign(spec, out, ...)`` expands the spec (tools/campaign_spec.py) into tasks, one per
(scenario, overrides, seed), and submits each to Dask: a ``LocalCluster`` (processes, one thread each,
K workers, K = CPUs by default) or an existing scheduler (``scheduler="tcp://HOST:8786"``; the same
code path). A task runs the plant once and every (filter, dtype) on its recorded stream
(tools/campaign_task.py). Results are collected as they finish (``distributed.as_completed``) and
stored at once (tools/campaign_store.py), so Ctrl-C loses no finished run and ``resume`` skips them.
A task that dies (a worker lost) records each of its runs as failed; the others complete. At the end
the rows of every run of the spec go to runs.parquet, and campaign.json, campaign.md and the PNGs are
made from them (tools/campaign_summary.py, tools/campaign_plots.py).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from pathlib import Path

from links.atomic_file import write_text
from tools.campaign_spec import CampaignSpec, code_version, expand
from tools.campaign_store import ResultStore, write_parquet
from tools.progress import bar_enabled

WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}


class CampaignError(RuntimeError):
    """The campaign cannot start (no scheduler at the address, ...); ``str`` is one line."""


class _Progress:
    """The campaign's bar (tools/progress.py): runs done / total, done, failed and remaining, ETA, and the
    real-time factor of the campaign so far (simulated seconds of the finished runs per wall second)."""

    def __init__(self, total: int, done: int, enabled: bool):
        from tools.progress import ProgressBar

        self.done, self.failed, self.total, self.sim_s = done, 0, total, 0.0
        self._bar = ProgressBar("campaign", total, enabled=enabled, unit="runs")

    def __enter__(self) -> _Progress:
        self._bar.__enter__()
        self._bar.update(self.done, sim_s=0.0, note=self._note())
        return self

    def __exit__(self, *exc) -> None:
        self._bar.__exit__(*exc)

    def _note(self) -> str:
        return f"{self.done} done, {self.failed} failed, {self.total - self.done - self.failed} remaining"

    def add(self, ok: bool, sim_s: float) -> None:
        self.done += ok
        self.failed += not ok
        self.sim_s += sim_s
        self._bar.update(self.done + self.failed, sim_s=self.sim_s, note=self._note())


def _client(workers: int | None, scheduler: str | None):
    """(client, cluster or None): the given scheduler, else a LocalCluster of processes, 1 thread each."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as e:
            raise CampaignError(f"--scheduler {scheduler}: cannot connect ({type(e).__name__}: "
                                f"{(str(e).splitlines() or [''])[0]})") from None
    cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                           dashboard_address=":0", memory_limit=0, silence_logs=logging.CRITICAL, env=WORKER_ENV)
    return Client(cluster), cluster


def _failed_rows(task, err: str) -> list[dict]:
    from tools.campaign_task import _identity

    return [{"row": {**_identity(task, f, dt, key), "ok": False, "error": err, "error_traceback": None,
                     "plant_shared": False, "wall_s": None, "cpu_s": None}, "series": None}
            for f, dt, key in task.runs]


def _store_results(fut, task, store: ResultStore, progress: _Progress) -> None:
    if fut.status == "finished":
        results = fut.result()
    else:                                   # the task itself died (a worker lost, ...): each of its runs failed
        exc = fut.exception()
        results = _failed_rows(task, f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0]}")
    for r in results:
        store.put(r["row"], r["series"])
        progress.add(bool(r["row"]["ok"]), float(r["row"].get("duration_s") or 0.0))   # a failed row has none
    fut.release()


def _submit_and_collect(client, todo: list, store: ResultStore, progress: _Progress) -> None:
    """Submit every task and store each result as it arrives.

    Ctrl-C while collecting is taken as a request (tools/interrupt.StopOnCtrlC, checked between results, so
    it never lands inside Dask's client calls): the results in hand are stored, then KeyboardInterrupt is
    raised; a second Ctrl-C aborts at once.
    """
    from distributed import as_completed

    from tools.campaign_task import run_task
    from tools.interrupt import StopOnCtrlC

    futures = {client.submit(run_task, t, key=f"kfsitl-campaign-{t.runs[0][2]}", pure=False): t for t in todo}
    ac = as_completed(futures)
    try:
        with StopOnCtrlC() as ctrl_c:
            while not ac.is_empty():
                if ctrl_c.requested():
                    raise KeyboardInterrupt
                batch = ac.next_batch(block=False)
                if not batch:
                    time.sleep(0.1)
                for fut in batch:
                    _store_results(fut, futures[fut], store, progress)
    finally:
        for fut in futures:
            if not fut.done():
                fut.cancel()


def _warm_local(spec: CampaignSpec, quiet: bool) -> None:
    """Compile (or load) every (filter, dtype) once here, so local workers load from numba's cache."""
    from tools.compile_notice import warm_kernels

    for f in spec.filters:
        for dt in spec.dtypes:
            warm_kernels(f, dt, quiet=quiet)


def run_campaign(spec: CampaignSpec, out: Path, workers: int | None = None, scheduler: str | None = None,
                 resume: bool = False, quiet: bool = False) -> dict:
    """Run (or finish, with ``resume``) the campaign into ``out``; returns campaign.json's content.

    KeyboardInterrupt is re-raised after the finished runs are stored and the cluster is closed.
    """
    from tools.campaign_plots import write_figures
    from tools.campaign_summary import summarise, write_markdown

    wall0 = time.perf_counter()
    code = code_version()
    tasks = expand(spec, code)
    runs_wall_s = 0.0
    # an existing cluster is joined first: a bad address fails before the out folder is touched
    client, cluster = _client(workers, scheduler) if scheduler is not None else (None, None)
    try:
        store = ResultStore(out)
        store.prepare(resume)
        done = store.done_keys() if resume else set()
        todo = [dataclasses.replace(t, runs=tuple(r for r in t.runs if r[2] not in done)) for t in tasks]
        todo = [t for t in todo if t.runs]
        total = spec.n_runs()
        skipped = sum(1 for t in tasks for r in t.runs if r[2] in done)
        if not quiet:
            where = scheduler or f"a local cluster of {workers or os.cpu_count()} worker processes"
            print(f"kfsitl campaign: {spec.name}: {total} runs ({len(todo)} plant runs to do), "
                  f"{skipped} done already, on {where}, out {out}", flush=True)
        if todo:
            if client is None:
                _warm_local(spec, quiet)
                client, cluster = _client(workers, None)
            t_runs = time.perf_counter()
            with _Progress(total, skipped, enabled=bar_enabled(quiet)) as progress:
                _submit_and_collect(client, todo, store, progress)
            runs_wall_s = time.perf_counter() - t_runs
    finally:
        if client is not None:
            client.close(timeout=10)
        if cluster is not None:
            cluster.close(timeout=10)
    rows = [store.row(key) for t in tasks for _, _, key in t.runs]
    rows = [r for r in rows if r is not None]
    write_parquet(rows, Path(out) / "runs.parquet")
    doc = summarise(spec, rows, store, code, wall_s=time.perf_counter() - wall0, resumed=skipped,
                    runs_wall_s=runs_wall_s)
    write_markdown(doc, Path(out) / "campaign.md")
    doc["figures"] = write_figures(spec, rows, store, Path(out))
    from tools.report import _clean

    write_text(Path(out) / "campaign.json", json.dumps(_clean(doc), indent=1, allow_nan=False) + "\n")
    return doc
