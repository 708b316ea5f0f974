"""Benchmark records: one JSON layout for every ``tools/bench_*.py``, and the table made from them.

A record is what one benchmark measured in one process, with the machine it ran on::

    {"benchmark": "actor", "machine": machine_info(), "args": {...},
     "results": [{"what": "sampling trajectories/s", "value": 372.0, "unit": "traj/s"}, ...],
     "details": {...}}                       # anything benchmark-specific, free form

Ratios are results too (unit ``"x"``), always against a baseline measured in the same run, so a figure never has
to be compared with one taken on another machine or day. ``tools/bench_all.py`` runs every benchmark in a fresh
process, writes the records and prints :func:`results_table`; :func:`replace_block` puts that table into the
README between ``<!-- bench:begin -->`` and ``<!-- bench:end -->``.

Timing: the benchmarks time whole pipeline steps (a GRPO iteration, a rollout of K scenes: 0.1–10 s) a few times,
after a warm-up, interleaving the variants compared so that noise from shared cores falls on all of them alike.
``torch.utils.benchmark.Timer`` is built for microbenchmarks repeated many times and runs them at its own
``num_threads`` (1 by default), not at the thread count the recipes use; ``tools/bench_device.py`` synchronises
the device before and after each timed stretch of calls itself.

Memory on CPU: :class:`PeakRSS` samples the process's resident set while a block runs (Linux ``/proc``), so a
benchmark reports the peak of one step less the resident set before it.
"""

from __future__ import annotations

import json
import math
import resource
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def current_rss_mib() -> float:
    """This process's resident set now, MiB (Linux ``/proc``; elsewhere its peak so far)."""
    status = Path("/proc/self/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class PeakRSS:
    """The largest resident set (MiB, ``.peak``) seen while the ``with`` block runs, sampled every 2 ms."""

    def __enter__(self) -> PeakRSS:
        self.peak, self._stop = current_rss_mib(), threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        return self

    def _poll(self) -> None:
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, current_rss_mib())

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, current_rss_mib())


def result(what: str, value: float, unit: str) -> dict[str, Any]:
    """One figure of a record; ``value`` must be a finite number."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"benchmark figure {what!r} is not finite: {value}")
    return {"what": what, "value": value, "unit": unit}


def make_record(
    name: str, results: Iterable[Mapping[str, Any]], args: Mapping[str, Any] | None = None, details: Any = None
) -> dict[str, Any]:
    """A record of ``results`` (from :func:`result`) measured on this machine, now."""
    from dial_trl.runtime.machine import machine_info  # torch loads here, not when a runner imports this module

    rec = {"benchmark": name, "machine": machine_info(), "args": dict(args or {}), "results": list(results)}
    if details is not None:
        rec["details"] = details
    return rec


def write_record(path: str | Path, record: Mapping[str, Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path


def read_record(path: str | Path) -> dict[str, Any]:
    """A record from disk, checked for the fields :func:`results_table` needs."""
    rec = json.loads(Path(path).read_text())
    missing = [k for k in ("benchmark", "machine", "results") if k not in rec]
    if missing:
        raise ValueError(f"{path} is not a benchmark record (missing {', '.join(missing)})")
    return rec


def _number(v: float) -> str:
    a = abs(v)
    if a >= 1000:
        return f"{v:,.0f}"
    if a >= 100:
        return f"{v:.1f}"
    if a >= 1:
        return f"{v:.2f}"
    return f"{v:.3f}"


def results_table(records: Iterable[Mapping[str, Any]]) -> str:
    """A Markdown table of every record's figures and the machine it ran on: one line under the table when all
    records share a machine, else a machine column whose letters the lines under the table resolve."""
    from dial_trl.runtime.machine import describe_machine

    records = list(records)
    if not records:
        return "No benchmark record."
    machines: list[str] = []
    for rec in records:
        if (m := describe_machine(rec["machine"])) not in machines:
            machines.append(m)
    several = len(machines) > 1
    lines = ["| benchmark | figure | value | unit |" + (" machine |" if several else ""), "|---|---|---|---|"]
    lines[1] += "---|" if several else ""
    for rec in records:
        tag = f" {chr(ord('A') + machines.index(describe_machine(rec['machine'])))} |" if several else ""
        for r in rec["results"]:
            lines.append(f"| {rec['benchmark']} | {r['what']} | {_number(r['value'])} | {r['unit']} |{tag}")
    lines.append("")
    if several:
        lines += [f"Machine {chr(ord('A') + i)}: {m}." for i, m in enumerate(machines)]
    else:
        lines.append(f"Machine: {machines[0]}.")
    return "\n".join(lines)


def replace_block(text: str, block: str) -> str:
    """``text`` with what lies between :data:`BEGIN` and :data:`END` replaced by ``block`` (markers kept)."""
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise ValueError(f"the text needs exactly one {BEGIN} and one {END} marker")
    head, rest = text.split(BEGIN)
    if END not in rest:
        raise ValueError(f"{END} comes before {BEGIN}")
    _, tail = rest.split(END)
    return f"{head}{BEGIN}\n{block.strip()}\n{END}{tail}"
