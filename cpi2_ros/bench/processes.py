"""The bench's processes: their environment, their CPU time, and reaping them."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from contextlib import contextmanager


def log(msg: str) -> None:
    """Write a progress line on stderr (stdout carries the JSON)."""
    print(f"cpi2 bench: {msg}", file=sys.stderr, flush=True)


@contextmanager
def localhost_discovery():
    """run_graph copies os.environ: force localhost discovery for the processes it starts."""
    old = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = old


def ros_env(domain_id: int, **extra) -> dict:
    """Return this process's environment for a ROS process of the bench.

    It sets the bench's domain and localhost discovery.
    """
    env = dict(
        os.environ,
        ROS_DOMAIN_ID=str(domain_id),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        PYTHONUNBUFFERED="1",
    )
    env.update({k: str(v) for k, v in extra.items()})
    return env


def pinned(cpus) -> dict:
    """``subprocess.Popen`` keywords that pin the child to ``cpus`` (none for None or empty)."""
    return {"preexec_fn": (lambda: os.sched_setaffinity(0, cpus))} if cpus else {}


def reap(procs, timeout: float = 5.0) -> None:
    """SIGINT, then SIGTERM, then SIGKILL; wait for every process."""
    live = [p for p in procs if p.poll() is None]
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        for p in live:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + timeout
        while live and time.monotonic() < end:
            live = [p for p in live if p.poll() is None]
            time.sleep(0.02)
        if not live:
            break
    for p in procs:
        p.wait()


class CpuMonitor:
    """Sample the CPU time of this process's descendants.

    A role's steady-state CPU can then be read over a time window (process start-up excluded).
    """

    def __init__(self, period: float = 0.1):
        self.period = period
        self.samples: dict[int, tuple[str, list[tuple[float, float]]]] = {}
        self.system: list[tuple[float, float]] = []  # busy CPU seconds of the whole machine
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self):
        try:
            import psutil
        except ImportError:  # pragma: no cover
            return self
        me = psutil.Process()

        def loop():
            while not self._stop.is_set():
                now = time.monotonic()
                st = psutil.cpu_times()
                self.system.append(
                    (
                        now,
                        st.user
                        + st.nice
                        + st.system
                        + getattr(st, "irq", 0.0)
                        + getattr(st, "softirq", 0.0)
                        + getattr(st, "steal", 0.0),
                    )
                )
                for c in me.children(recursive=True):
                    try:
                        ct = c.cpu_times()
                        # re-read: right after fork, before exec, a child still shows our command
                        # line
                        cmd = " ".join(c.cmdline())
                        series = self.samples[c.pid][1] if c.pid in self.samples else []
                        self.samples[c.pid] = (cmd, series)
                        series.append((now, ct.user + ct.system))
                    except Exception:  # noqa: BLE001 - the process may be gone or a zombie
                        continue
                self._stop.wait(self.period)

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def cpu_in_window(self, roles: dict[str, str], t0: float, t1: float) -> dict[str, float]:
        """CPU seconds per role (a substring of the command line) between monotonic t0 and t1."""
        out = {r: 0.0 for r in roles}
        for cmd, series in self.samples.values():
            role = next((r for r, key in roles.items() if key in cmd), None)
            if role is None or not series:
                continue
            out[role] += _interp(series, t1) - _interp(series, t0)
        return out

    def machine_busy(self, t0: float, t1: float) -> float | None:
        """Cores the whole machine kept busy between t0 and t1 (ours and everybody else's)."""
        if len(self.system) < 2 or t1 <= t0:
            return None
        return (_interp(self.system, t1) - _interp(self.system, t0)) / (t1 - t0)


def _interp(series, t):
    """CPU time at t, held flat outside the sampled range."""
    if t <= series[0][0]:
        return series[0][1]
    for (ta, ca), (tb, cb) in zip(series, series[1:]):
        if ta <= t <= tb:
            return ca + (cb - ca) * (t - ta) / max(tb - ta, 1e-9)
    return series[-1][1]
