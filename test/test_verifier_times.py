"""The verifier's time checks give one verdict per report, whichever check runs them.

A report's sim times are checked by :meth:`ReportVerifier.check_layout` (one report, with the
reason), by the batch checks of :meth:`ReportVerifier.check` and by
:meth:`ReportVerifier.match_core` (a report equal to the core's rollout).  For many time
columns on the core's rollout, each of them gives the verdict and the stamps of the rule
written out here: finite times, the first at or after 0 and the last before 2**31 s, stamps
(rounded ns) ``dt_ns`` apart.
"""

import numpy as np
import pytest

from cpi2_ros.core.engine import numba_available
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.kernels import report_checks
from cpi2_ros.core.settings import load_settings, n_steps
from cpi2_ros.graph.protocol import NS
from cpi2_ros.graph.verifier import ReportVerifier

LIMIT = 2.0**31


def reference(t: np.ndarray, dt_ns: int) -> tuple[str, np.ndarray | None]:
    """Return the verdict of the rule on one report's times and, if accepted, its stamps [ns]."""
    if not np.isfinite(t).all():
        return "non-finite", None
    if not (0.0 <= t[0] and t[-1] < LIMIT):
        return "out of range", None
    stamps = np.rint(t * NS).astype(np.int64)
    if np.any(np.diff(stamps) != dt_ns):
        return "ns apart", None
    return "ok", stamps


def time_columns(N: int, dt_ns: int) -> list[np.ndarray]:
    """Good and bad sim times of N steps: shifted, at the limits, nudged, non-finite."""
    steps = np.arange(N)
    out = []
    exact = 2**50 - (N - 1) * dt_ns  # around the first stamps whose times give their stamps back
    for t0_ns in (0, 3 * NS, 12_345_678_901, int(LIMIT * NS) - N * dt_ns, int(LIMIT * NS)):
        out.append((t0_ns + steps * dt_ns) / NS)
    for t0_ns in (exact - dt_ns, exact - 1, exact, exact + 1, 2**50, 2**53 + 2**20):
        out.append((t0_ns + steps * dt_ns) / NS)
    base = (5 * NS + steps * dt_ns) / NS
    for i, value in [
        (0, -1e-12),
        (0, -0.0),
        (-1, LIMIT),
        (-1, np.nextafter(LIMIT, 0.0)),
        (0, np.inf),
        (-1, -np.inf),
        (4, np.nan),
        (7, 1e300),
        (7, -1e300),
    ]:
        t = base.copy()
        t[i] = value
        out.append(t)
    for i, shift in [(9, 1e-6), (9, 4e-10), (9, 6e-10), (-1, 1e-9), (1, -1e-9)]:
        t = base.copy()
        t[i] += shift
        out.append(t)
    out += [np.zeros(N), base[::-1].copy(), base * 2.0, base + 1e9]
    return out


@pytest.fixture(scope="module")
def setup():
    s = load_settings("via-points", None, {"experiment": {"seeds": 1, "rollouts": 30}})
    session = Session(s, "cpi2", [0])
    dt_ns = int(round(s["plant"]["dt"] * NS))
    ver = ReportVerifier(
        session.policy, session.plant, session.x0, session.v0, n_steps(s), dt_ns, 1e5
    )
    theta = session.learner.mean[0] + 0.1 * np.random.default_rng(7).standard_normal(50)
    tr = session.run(theta[None])
    N = tr.a.shape[1]
    body = np.column_stack([tr.x[0, :N], tr.v[0, :N], tr.a[0]])
    final = np.concatenate([tr.x[0, -1], tr.v[0, -1]])
    return ver, theta, body, final


def _verdict_text(v) -> str:
    if v.ok:
        return "ok"
    return next(k for k in ("non-finite", "out of range", "ns apart") if k in str(v.error))


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:overflow encountered in multiply:RuntimeWarning")
def test_every_time_check_gives_the_rules_verdict(setup):
    ver, theta, body, final = setup
    columns = time_columns(body.shape[0], ver.dt_ns)
    rows = [np.column_stack([t, body]) for t in columns]
    want = [reference(t, ver.dt_ns) for t in columns]
    assert {w for w, _ in want} == {"ok", "non-finite", "out of range", "ns apart"}
    batch = ver.check(rows, [final] * len(rows), None, np.array([theta] * len(rows)))
    cores = ver.expect(theta[None]) if ver.rerun else None
    for r, (verdict, stamps), in_batch in zip(rows, want, batch):
        alone = ver.check_layout(r, final)
        assert _verdict_text(alone) == _verdict_text(in_batch) == verdict
        if verdict == "ok":
            assert np.array_equal(alone.stamps, stamps)
            assert np.array_equal(in_batch.stamps, stamps)
        else:
            assert alone.error.category == in_batch.error.category == "done_report"
            assert str(alone.error) == str(in_batch.error)
        if cores is not None:
            matched = ver.match_core(r, final, cores[0])
            assert (matched is not None) == (verdict == "ok")
            if matched is not None:
                assert np.array_equal(matched.stamps, stamps)
                assert matched.trajectory is cores[0].trajectory


def _on_the_core(setup, first_s: int) -> tuple:
    """Return the verifier, the core's rollout and its report from ``first_s`` seconds on."""
    ver, theta, body, final = setup
    if not ver.rerun:
        pytest.skip("needs numba (the core's rollout is then the kernel's)")
    (core,) = ver.expect(theta[None])
    t = (first_s * NS + np.arange(body.shape[0]) * ver.dt_ns) / NS
    return ver, core, np.column_stack([t, body]), final


def test_a_well_timed_report_off_the_core_is_left_to_the_checks(setup):
    ver, core, rows, final = _on_the_core(setup, 2)
    assert ver.match_core(rows, final, core) is not None
    off = rows.copy()
    off[3, 2] = np.nextafter(off[3, 2], np.inf)
    assert ver.match_core(off, final, core) is None
    moved = final.copy()
    moved[0] = np.nextafter(moved[0], np.inf)
    assert ver.match_core(rows, moved, core) is None
    assert ver.match_core(rows[:-1], final, core) is None


def _by_arrays(ver, rows, final, core) -> np.ndarray | None:
    """Return the stamps of a report equal to ``core`` by value, well timed; else None."""
    rows, final = np.asarray(rows), np.asarray(final)
    if rows.shape != (ver.n_steps, 1 + 3 * ver.D) or final.shape != (2 * ver.D,):
        return None
    if not ((final == core.final).all() and (rows[:, 1:] == core.body).all()):
        return None
    verdict, stamps = reference(rows[:, 0], ver.dt_ns)
    return stamps if verdict == "ok" else None


@pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:overflow encountered in multiply:RuntimeWarning")
def test_a_match_is_the_comparison_of_values_whatever_the_arrays(setup):
    ver, core, rows, final = _on_the_core(setup, 7)
    assert (rows[0, 1:] == 0.0).any()  # the start state: its zeros may come as -0.0
    signed = rows.copy()
    signed[0, 1:][signed[0, 1:] == 0.0] = -0.0
    nudged = rows.copy()
    nudged[-1, -1] = np.nextafter(nudged[-1, -1], np.inf)
    late = rows.copy()
    late[5, 0] = np.nextafter(late[5, 0], np.inf)  # still its stamp
    read_only = rows.copy()
    read_only.flags.writeable = False
    cases = [
        (rows, final),
        (signed, final),
        (rows, np.where(final == 0.0, -0.0, final)),
        (nudged, final),
        (late, final),
        (rows, np.nextafter(final, np.inf)),
        (np.asfortranarray(rows), final),
        (rows.astype(np.float32).astype(np.float64), final),
        (rows.astype(np.longdouble), final),
        (read_only, final),
        (rows[::-1], final),
        (rows[:-1], final),
        (rows, final[:-1]),
        (rows, final[None]),
        (rows.tolist(), final.tolist()),
    ]
    matched = 0
    for r, f in cases:
        want = _by_arrays(ver, r, f, core)
        got = ver.match_core(r, f, core)
        assert (got is None) == (want is None)
        if got is not None:
            matched += 1
            assert got.trajectory is core.trajectory and got.stamps.dtype == np.int64
            assert np.array_equal(got.stamps, want)
    assert matched == 8  # all but the changed numbers, times and shapes


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_a_rollouts_admissibility_is_the_value_checks_of_a_report():
    """The compiled admissibility of a batch: finite states, finite commands within the bound."""
    rng = np.random.default_rng(13)
    B, N, D = 9, 40, 2
    x, v = rng.standard_normal((B, N + 1, D)), rng.standard_normal((B, N + 1, D))
    a = rng.uniform(-3.0, 3.0, (B, N, D))
    specials = [np.nan, np.inf, -np.inf, 1e308, 5.0, -5.0, np.nextafter(5.0, 9.0), -0.0]
    for b in range(1, B):
        arr = (x, v, a)[b % 3]
        arr[(b, rng.integers(0, arr.shape[1]), rng.integers(0, D))] = specials[b - 1]
    for bound in (5.0, np.inf, 4.0):
        want = (
            np.isfinite(x).all(axis=(1, 2))
            & np.isfinite(v).all(axis=(1, 2))
            & np.isfinite(a).all(axis=(1, 2))
            & (np.abs(a) <= bound).all(axis=(1, 2))
        )
        assert report_checks().admissible(x, v, a, bound).tolist() == want.tolist()
        assert 0 < want.sum() < B
