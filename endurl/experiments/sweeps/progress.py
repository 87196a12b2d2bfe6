"""Terminal progress of a sweep phase: done / running / failed and an ETA (docs/sweeps.md).

Pure bookkeeping (the clock is passed in), so it is unit-tested without Ray. The ETA assumes
the remaining trials take as long as the finished ones did on average and run
``concurrency`` at a time: ``ceil(remaining / concurrency) · mean duration`` minus the time
the running ones have already spent (never below zero). A long trial may report how far it is
(:meth:`Progress.advance`, e.g. a policy's env steps of its budget); until one has finished, the
running trials' projected durations (elapsed / fraction done) stand in for the mean, and each
such trial gets a line of its own with its ETA.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


def format_duration(seconds: float | None) -> str:
    """``75`` → ``1m15s``, ``3700`` → ``1h01m``; ``None`` → ``?``."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    s = round(max(0.0, seconds))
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
    rate: bool = False  # show finished runs per minute (phases of many short trials)
    work: dict[str, tuple[float, str]] = field(default_factory=dict)  # key → (fraction done, what)
    first_start: float | None = None

    def start(self, key: str, now: float) -> None:
        self.started_at[key] = now
        if self.first_start is None:
            self.first_start = now

    def advance(self, key: str, fraction: float, what: str) -> None:
        """Running trial ``key`` is ``fraction`` (0-1) through its work, described by ``what``."""
        if key in self.started_at:
            self.work[key] = (min(1.0, max(0.0, float(fraction))), what)

    def trial_eta_s(self, key: str, now: float) -> float | None:
        """A running trial's time left from its reported fraction (``None`` before its first report)."""
        fraction = self.work.get(key, (0.0, ""))[0]
        if key not in self.started_at or fraction <= 0:
            return None
        return (now - self.started_at[key]) * (1 - fraction) / fraction

    def finish(self, key: str, now: float, ok: bool) -> None:
        t0 = self.started_at.pop(key, None)
        self.work.pop(key, None)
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
        durations = self.durations or [now - self.started_at[k] + eta for k in self.started_at
                                       if (eta := self.trial_eta_s(k, now)) is not None]
        if not durations:
            return None
        mean = sum(durations) / len(durations)
        if self.remaining <= self.running:  # the last wave: the slowest running trial
            return max(eta if (eta := self.trial_eta_s(k, now)) is not None else max(0.0, mean - (now - t))
                       for k, t in self.started_at.items())
        waves = math.ceil(self.remaining / max(1, self.concurrency))
        spent = sum(now - t for t in self.started_at.values()) / max(1, self.concurrency)
        return max(0.0, waves * mean - spent)

    def line(self, now: float) -> str:
        finished = self.previous + self.done
        prev = f" ({self.previous} from an earlier run)" if self.previous else ""
        line = (f"[{self.label}] {finished}/{self.total} done{prev}, {self.running} running, "
                f"{self.failed} failed, ETA {format_duration(self.eta_s(now))}")
        if self.rate and self.first_start is not None and now > self.first_start and self.done + self.failed:
            line += f", {60 * (self.done + self.failed) / (now - self.first_start):.1f} runs/min"
        for key in sorted(self.work):
            line += f"\n  {key}: {self.work[key][1]}, ETA {format_duration(self.trial_eta_s(key, now))}"
        return line


def _steps(n: float) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.0f}k" if n >= 1e3 else f"{n:.0f}"


def training_work(progress: dict) -> tuple[float, str]:
    """``(fraction, text)`` of a training trial's report (``endurl.rl.loop.iteration_progress``):
    env steps done of the budget."""
    budget = float(progress["env_steps_budget"])
    steps = float(progress["env_steps"])
    what = (f"iteration {progress['iterations_done']}/{progress['iterations']}, "
            f"{_steps(steps)}/{_steps(budget)} env steps")
    if progress.get("policy_key"):
        what += f" ({progress['policy_key']})"
    return (steps / budget if budget > 0 else 0.0), what
