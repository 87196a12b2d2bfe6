"""Terminal progress of a sweep phase: done / running / failed and an ETA (docs/sweeps.md).

Pure bookkeeping (the clock is passed in), so it is unit-tested without Ray. The ETA assumes
the remaining trials take as long as the finished ones did on average and run
``concurrency`` at a time: ``ceil(remaining / concurrency) · mean duration`` minus the time
the running ones have already spent (never below zero).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


def format_duration(seconds: float | None) -> str:
    """``75`` → ``1m15s``, ``3700`` → ``1h01m``; ``None`` → ``?``."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    s = int(round(max(0.0, seconds)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


@dataclass
class Progress:
    """Counts of one phase. ``previous`` trials were finished by an earlier run (resume)."""

    label: str
    total: int
    concurrency: int = 1
    previous: int = 0
    done: int = 0
    failed: int = 0
    started_at: dict[str, float] = field(default_factory=dict)
    durations: list[float] = field(default_factory=list)

    def start(self, key: str, now: float) -> None:
        self.started_at[key] = now

    def finish(self, key: str, now: float, ok: bool) -> None:
        t0 = self.started_at.pop(key, None)
        if t0 is not None:
            self.durations.append(now - t0)
        if ok:
            self.done += 1
        else:
            self.failed += 1

    @property
    def running(self) -> int:
        return len(self.started_at)

    @property
    def remaining(self) -> int:
        return self.total - self.previous - self.done - self.failed

    def eta_s(self, now: float) -> float | None:
        if self.remaining <= 0:
            return 0.0
        if not self.durations:
            return None
        mean = sum(self.durations) / len(self.durations)
        waves = math.ceil(self.remaining / max(1, self.concurrency))
        spent = sum(now - t for t in self.started_at.values()) / max(1, self.concurrency)
        return max(0.0, waves * mean - spent)

    def line(self, now: float) -> str:
        finished = self.previous + self.done
        prev = f" ({self.previous} from an earlier run)" if self.previous else ""
        return (f"[{self.label}] {finished}/{self.total} done{prev}, {self.running} running, "
                f"{self.failed} failed, ETA {format_duration(self.eta_s(now))}")
