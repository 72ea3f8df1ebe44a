#!/usr/bin/env python3
"""Two hosts on one machine: the learner in one Linux network namespace, the workers in another.

    sudo python scripts/two_hosts.py [--workers 1 2] [--rollouts 100] [--seed 3] [--compose]

Two network namespaces joined by a veth pair (10.231.0.1/24 and 10.231.0.2/24) stand for two
hosts on one subnet.  Every process gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (rmw_fastrtps
then keeps Fast DDS's own discovery: SPDP multicast on 239.255.0.1, hence a multicast route on
each veth) and ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``, so that nothing goes through shared memory,
which a namespace does not separate (``/dev/shm`` is the machine's).  With ``--static-peers``
each side also lists the other's address in ``ROS_STATIC_PEERS`` (unicast discovery, for
networks without multicast).  The workers are hand-started as on a second host (README, Several
workers and hosts), a simulator and a controller per ``/worker_i`` (``--compose``: one
``worker`` process each), and the learner lists them.  ``tc netem`` adds 1 ms of delay each
way where the kernel has it; where it does not, the run goes without and the report says so.

For each worker count it prints one JSON line: the learner's steps/s (``results.json``: steps
over the learning wall time), the bytes that crossed the veth each way, whether the noiseless
costs equal the in-process run's (relative 1e-9), and whether netem was on.  Needs root (or
CAP_SYS_ADMIN and CAP_NET_ADMIN).  The namespaces are named after this process and deleted
at the end, whatever happens.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

BIN = Path(sys.executable).parent
SUBNET = "10.231.0"


class NamespaceError(RuntimeError):
    """Network namespaces cannot be created here (not root, no ``ip``, a kernel without them)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    try:
        p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    except FileNotFoundError:
        raise NamespaceError("the `ip` command (iproute2) is not installed") from None
    if check and p.returncode != 0:
        raise NamespaceError(f"`ip {' '.join(args)}` failed: {p.stderr.strip()}")
    return p


@contextmanager
def two_namespaces(tag: str | None = None, delay_ms: float = 1.0):
    """``(learner_ns, worker_ns, info)``: two namespaces joined by a veth pair, deleted on exit.

    ``info`` holds the addresses, the veth names and ``netem``: True if ``tc netem`` delays
    each direction by ``delay_ms``, else the reason it could not.
    """
    tag = tag or f"{os.getpid() % 100000}{secrets.token_hex(2)}"
    a, b = f"cpi2-{tag}-a", f"cpi2-{tag}-b"
    va, vb = f"c2{tag}a"[:15], f"c2{tag}b"[:15]
    made = []
    try:
        for ns in (a, b):
            _ip("netns", "add", ns)
            made.append(ns)
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        _ip("link", "set", va, "netns", a)
        _ip("link", "set", vb, "netns", b)
        for ns, dev, host in ((a, va, 1), (b, vb, 2)):
            _ip("-n", ns, "addr", "add", f"{SUBNET}.{host}/24", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")
            _ip(
                "-n", ns, "route", "add", "224.0.0.0/4", "dev", dev
            )  # SPDP multicast goes out on the veth
        netem: bool | str = True
        for ns, dev in ((a, va), (b, vb)):
            p = subprocess.run(
                [
                    "ip",
                    "netns",
                    "exec",
                    ns,
                    "tc",
                    "qdisc",
                    "add",
                    "dev",
                    dev,
                    "root",
                    "netem",
                    "delay",
                    f"{delay_ms}ms",
                ],
                capture_output=True,
                text=True,
                timeout=30,
            )
            if p.returncode != 0:
                netem = f"no netem here: {p.stderr.strip() or 'tc failed'}"
                break
        yield (
            a,
            b,
            {
                "learner_ns": a,
                "worker_ns": b,
                "learner_addr": f"{SUBNET}.1",
                "worker_addr": f"{SUBNET}.2",
                "veth": (va, vb),
                "netem": netem,
            },
        )
    finally:
        for ns in reversed(made):
            _ip("netns", "del", ns, check=False)  # deletes the veth pair with it


def veth_bytes(ns: str, dev: str) -> dict:
    """Bytes received and sent by ``dev`` inside namespace ``ns``."""
    out = {}
    for key in ("rx_bytes", "tx_bytes"):
        p = subprocess.run(
            ["ip", "netns", "exec", ns, "cat", f"/sys/class/net/{dev}/statistics/{key}"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        out[key] = int(p.stdout.strip() or 0)
    return out


def host_env(domain: int, peer: str | None = None) -> dict:
    env = dict(
        os.environ,
        ROS_DOMAIN_ID=str(domain),
        ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
        FASTDDS_BUILTIN_TRANSPORTS="UDPv4",
        PYTHONUNBUFFERED="1",
    )
    env.pop("ROS_STATIC_PEERS", None)
    if peer:
        env["ROS_STATIC_PEERS"] = peer
    return env


def reference_costs(rollouts: int, seed: int) -> list[float]:
    from cpi2_ros.core.experiment import one_seed

    return one_seed("via-points", "cpi2", rollouts, seed)["noiseless_cost"][0]


def run_two_hosts(
    out: Path,
    workers: int = 2,
    rollouts: int = 40,
    seed: int = 3,
    domain: int = 42,
    composed: bool = False,
    static_peers: bool = False,
    stall_s: float = 300.0,
) -> dict:
    """One learning run with the learner in one namespace and ``workers`` workers in the other.

    Returns the learner's status and output tail, ``results.json``'s figures, the veth traffic
    and the set-up.  Gives up (status None) after ``stall_s`` without a line from the learner.
    """
    from cpi2_ros.bench.processes import reap

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    token = secrets.randbits(47) + 1
    namespaces = [f"/worker_{i}" for i in range(workers)]
    with two_namespaces() as (ns_a, ns_b, info):
        env_a = host_env(domain, info["worker_addr"] if static_peers else None)
        env_b = host_env(domain, info["learner_addr"] if static_peers else None)
        procs: list[subprocess.Popen] = []
        logs: list = []
        try:
            _start_workers(ns_b, env_b, namespaces, composed, token, out, procs, logs)
            before = veth_bytes(ns_a, info["veth"][0])
            learner = subprocess.Popen(
                _learner_argv(ns_a, rollouts, seed, namespaces, out / "run", token),
                env=env_a,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            procs.append(learner)
            status, lines, reader = _follow(learner, stall_s)
            after = veth_bytes(ns_a, info["veth"][0])
        finally:
            reap(procs[::-1], timeout=10.0)
            for log in logs:
                log.close()
        reader.join(5)
    res: dict = {
        "workers": workers,
        "composed": composed,
        "static_peers": static_peers,
        "status": status,
        "netem": info["netem"],
        "learner_ns": ns_a,
        "worker_ns": ns_b,
        "veth_bytes_into_learner_ns": after["rx_bytes"] - before["rx_bytes"],
        "veth_bytes_out_of_learner_ns": after["tx_bytes"] - before["tx_bytes"],
        "tail": lines[-15:],
    }
    res.update(_run_figures(out / "run", namespaces))
    return res


def _start_workers(
    ns: str,
    env: dict,
    namespaces: list[str],
    composed: bool,
    token: int,
    out: Path,
    procs: list,
    logs: list,
) -> None:
    """Start each worker's processes in network namespace ``ns``, as on a second host.

    They go into ``procs`` (and their log files into ``logs``) as they start, so that the
    caller reaps what started even if a later one fails.
    """
    from cpi2_ros.core.settings import load_settings
    from cpi2_ros.ros.launcher import worker_commands

    settings = load_settings("via-points")
    for w in namespaces:
        for name, argv in worker_commands(settings, w, True, composed=composed):
            log = open(out / f"{name}.log", "wb")  # noqa: SIM115 - closed by the caller
            logs.append(log)
            procs.append(
                subprocess.Popen(
                    ["ip", "netns", "exec", ns, *argv, "-p", f"run_token:={token}"],
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )


def _learner_argv(
    ns: str, rollouts: int, seed: int, namespaces: list[str], run: Path, token: int
) -> list[str]:
    """Return the learner's command line in namespace ``ns``, listing the hand-started workers."""
    return [
        "ip",
        "netns",
        "exec",
        ns,
        str(BIN / "learner_node"),
        "--ros-args",
        "-p",
        f"rollouts:={rollouts}",
        "-p",
        f"seed:={seed}",
        "-p",
        f"workers:={json.dumps(namespaces)}",
        "-p",
        f"out_dir:={run}",
        "-p",
        f"run_token:={token}",
        "-p",
        "write_figures:=false",
    ]


def _follow(learner: subprocess.Popen, stall_s: float):
    """Wait for the learner to exit, or for ``stall_s`` without a line from it.

    Returns its status (None: stalled), the lines so far and the thread that reads them.
    """
    import threading

    lines: list[str] = []
    last = [time.monotonic()]

    def read():
        for line in learner.stdout:
            lines.append(line.rstrip("\n"))
            last[0] = time.monotonic()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while learner.poll() is None and time.monotonic() - last[0] < stall_s:
        time.sleep(0.1)
    return learner.poll(), lines, reader


def _run_figures(run: Path, namespaces: list[str]) -> dict:
    """Speed, re-runs, noiseless cost and rollouts per worker of the run in ``run`` ({}: none)."""
    try:
        r = json.loads((run / "results.json").read_text())
    except (OSError, ValueError):
        return {}
    from cpi2_ros.bags import bag_summary

    g = r["graph"]
    done = {w: 0 for w in namespaces}
    for bag in sorted((run / "bags").glob("*.mcap")):
        counts = bag_summary(bag)["counts"]
        for w in namespaces:
            done[w] += counts.get(f"{w}/rollout/done", 0)
    return dict(
        steps=g["steps"],
        wall_s=g["wall_s"],
        steps_per_s=g["steps"] / g["wall_s"],
        reruns=g["reruns"],
        noiseless_cost=r["algorithms"]["cpi2"]["noiseless_cost"][0],
        rollouts_per_worker=done,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=1, help="runs per worker count")
    ap.add_argument("--domain-id", type=int, default=42)
    ap.add_argument(
        "--compose",
        action="store_true",
        help="one worker process per worker (simulator + controller)",
    )
    ap.add_argument(
        "--static-peers", action="store_true", help="also set ROS_STATIC_PEERS to the other side"
    )
    a = ap.parse_args(argv)
    import numpy as np

    ref = reference_costs(a.rollouts, a.seed)
    try:
        with tempfile.TemporaryDirectory(prefix="cpi2_two_hosts_") as tmp:
            for i in range(a.rounds):
                for n in a.workers:
                    r = run_two_hosts(
                        Path(tmp) / f"w{n}_{i}",
                        n,
                        a.rollouts,
                        a.seed,
                        a.domain_id,
                        a.compose,
                        a.static_peers,
                    )
                    cost = r.pop("noiseless_cost", None)
                    r["same_results"] = cost is not None and bool(
                        np.allclose(cost, ref, rtol=1e-9, atol=0)
                    )
                    if r["status"] == 0:
                        r.pop("tail")
                    print(json.dumps({"round": i, **r}), flush=True)
    except NamespaceError as exc:
        print(f"two_hosts: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
