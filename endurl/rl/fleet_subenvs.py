"""The bottleneck fleet's sub-envs for :class:`endurl.rl.fleet_runner.FleetEnvRunner`: one
:class:`endurl.envs.bottleneck_agents.BottleneckFleet` in the runner's process, or each in a
process of its own (forked, ``ENDURL_SUBENV_CONTEXT`` may say ``spawn``), spoken to through a
pipe with the same calls: ``send("reset" | "step", arg)``, then ``receive()``."""
from __future__ import annotations

import multiprocessing as mp
import os
import traceback


def fleet_env_kwargs(env_config: dict) -> tuple[dict, float]:
    """``(BottleneckFleet kwargs, reward scale)`` from the train spec's env config."""
    cfg = dict(env_config)
    cfg.pop("kind", None)
    scale = float(cfg.pop("reward_scale", 1.0))
    return cfg, scale


class _LocalFleet:
    """A fleet in this process, with the call shape of :class:`_FleetProcess`."""

    def __init__(self, kwargs: dict) -> None:
        from endurl.envs.bottleneck_agents import BottleneckFleet

        self.fleet = BottleneckFleet(**kwargs)

    def send(self, cmd: str, arg=None) -> None:
        self._pending = (cmd, arg)

    def receive(self):
        cmd, arg = self._pending
        return self.fleet.reset(arg) if cmd == "reset" else self.fleet.step(arg)

    def close(self) -> None:
        self.fleet.close()


def _serve_fleet(conn, kwargs: dict) -> None:
    """A sub-env process: build the fleet, then answer reset / step / close until told to stop."""
    fleet = None
    try:
        from endurl.envs.bottleneck_agents import BottleneckFleet

        fleet = BottleneckFleet(**kwargs)
        while True:
            cmd, arg = conn.recv()
            if cmd == "close":
                break
            try:
                conn.send(("ok", fleet.reset(arg) if cmd == "reset" else fleet.step(arg)))
            except Exception:  # noqa: BLE001 - the runner re-raises it with the sub-env's traceback
                conn.send(("error", traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        if fleet is not None:
            fleet.close()
        conn.close()


class _FleetProcess:
    """A fleet in a process of its own (forked), spoken to through a pipe."""

    def __init__(self, kwargs: dict, context: str) -> None:
        ctx = mp.get_context(context)
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve_fleet, args=(child, kwargs), daemon=True)
        self.process.start()
        child.close()

    def send(self, cmd: str, arg=None) -> None:
        self.conn.send((cmd, arg))

    def receive(self):
        status, out = self.conn.recv()
        if status == "error":
            raise RuntimeError(f"a bottleneck sub-env failed:\n{out}")
        return out

    def close(self) -> None:
        try:
            self.conn.send(("close", None))
        except (BrokenPipeError, OSError):
            pass
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.kill()


def make_subenvs(kwargs: dict, n: int) -> list:
    """``n`` fleets of ``kwargs``: one in this process, or (more than one) a process each."""
    context = os.environ.get("ENDURL_SUBENV_CONTEXT", "fork")
    return [_LocalFleet(kwargs)] if n == 1 else [_FleetProcess(kwargs, context) for _ in range(n)]
