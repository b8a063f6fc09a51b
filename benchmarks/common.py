"""Timing, memory and table helpers shared by every benchmark."""
from __future__ import annotations

import json
import resource
import statistics
import time
from dataclasses import asdict, dataclass, field
from typing import Callable


@dataclass
class Metric:
    """One figure: the median over runs after warm-up, with min and max."""

    name: str
    value: float
    unit: str
    target: str | None = None
    paper: str | None = None
    min: float | None = None
    max: float | None = None
    runs: int = 1
    note: str = ""
    extra: dict = field(default_factory=dict)


def time_runs(fn: Callable[[], object], repeat: int = 5, warmup: int = 1) -> list[float]:
    """Wall-clock seconds of ``repeat`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def timed_metric(name: str, fn: Callable[[], object], unit: str = "ms", repeat: int = 5, warmup: int = 1,
                 scale: float = 1e3, **kw) -> Metric:
    runs = [t * scale for t in time_runs(fn, repeat, warmup)]
    return Metric(name, statistics.median(runs), unit, min=min(runs), max=max(runs), runs=len(runs), **kw)


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def format_table(metrics: list[Metric]) -> str:
    rows = [("metric", "median", "min..max", "unit", "target", "paper")]
    for m in metrics:
        rng = f"{m.min:.4g}..{m.max:.4g}" if m.min is not None and m.max is not None else ""
        rows.append((m.name, f"{m.value:.4g}", rng, m.unit, m.target or "", m.paper or ""))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows)


def write_json(path, metrics: list[Metric], meta: dict) -> None:
    with open(path, "w") as f:
        json.dump({"meta": meta, "metrics": [asdict(m) for m in metrics]}, f, indent=1)


def main_for(collect: Callable[[bool], list[Metric]]) -> None:
    """Entry point for running one benchmark module on its own."""
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    ms = collect(a.quick)
    print(format_table(ms), flush=True)
    if a.json:
        write_json(a.json, ms, {})
