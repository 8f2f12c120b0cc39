"""Prometheus text exposition (format 0.0.4) of the API's counters, gauges and histograms."""

from __future__ import annotations

import bisect
import threading

# Seconds; from a fast SQLite commit to a stalled disk.
LATENCY_BUCKETS_S = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)


class Histogram:
    """Cumulative-bucket histogram, thread-safe."""

    def __init__(self, buckets: tuple[float, ...] = LATENCY_BUCKETS_S):
        self.buckets = buckets
        self._counts = [0] * (len(buckets) + 1)
        self._sum = 0.0
        self._lock = threading.Lock()

    def observe(self, value: float) -> None:
        with self._lock:
            self._counts[bisect.bisect_left(self.buckets, value)] += 1
            self._sum += value

    def lines(self, name: str, help_text: str) -> list[str]:
        with self._lock:
            counts, total = list(self._counts), self._sum
        out = [f"# HELP {name} {help_text}", f"# TYPE {name} histogram"]
        running = 0
        for bound, n in zip(self.buckets, counts):
            running += n
            out.append(f'{name}_bucket{{le="{bound}"}} {running}')
        running += counts[-1]
        out += [f'{name}_bucket{{le="+Inf"}} {running}', f"{name}_sum {total}", f"{name}_count {running}"]
        return out


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def family(name: str, kind: str, help_text: str, samples: dict[str, float], label: str | None = None) -> list[str]:
    """One metric family; ``samples`` maps a label value (or ``""`` without label) to a value."""
    return labelled(name, kind, help_text, {((label, v),) if label else (): x for v, x in samples.items()})


def labelled(name: str, kind: str, help_text: str, samples: dict[tuple[tuple[str, str], ...], float]) -> list[str]:
    """One metric family; ``samples`` maps ``((label, value), ...)`` to a value."""
    out = [f"# HELP {name} {help_text}", f"# TYPE {name} {kind}"]
    for labels, value in sorted(samples.items()):
        text = ",".join(f'{k}="{_escape(str(v))}"' for k, v in labels)
        out.append(f"{name}{{{text}}} {value}" if text else f"{name} {value}")
    return out
