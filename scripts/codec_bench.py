#!/usr/bin/env python3
"""Per-message encode/decode time of the codec's reference and fast paths.

    python scripts/codec_bench.py [--dof 2] [--repeat 7] [--steps 250]

The reference is ``rclpy.serialization.serialize_message`` / ``deserialize_message`` with the
``fill_*`` / ``parse_*`` functions; the fast path is the fixed-template codec
(:mod:`msg_helpers.codec`).  Each figure is the minimum over ``--repeat`` timings of a loop, in
microseconds per message.  It measures; it asserts nothing about speed.
"""

from __future__ import annotations

import argparse
import json
import timeit

import numpy as np


def _us(fn, number: int, repeat: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def bench(D: int, repeat: int, steps: int) -> dict[str, tuple[float, float]]:
    """Return ``{case: (reference us, fast us)}`` for dimension ``D``."""
    from geometry_msgs.msg import AccelStamped
    from rclpy.serialization import deserialize_message as des
    from rclpy.serialization import serialize_message as ser
    from std_msgs.msg import Float64MultiArray

    import msg_helpers as mh

    rng = np.random.default_rng(0)
    x, v, a, K = rng.normal(size=D), rng.normal(size=D), rng.normal(size=D), np.eye(D) * 100.0
    sd, cd, kd = mh.state_decoder(D), mh.command_decoder(D), mh.stiffness_decoder(D)
    st, cmd, stiff = mh.make_state_msg(D), mh.make_command_msg(), mh.make_stiffness_msg(D)
    xs, vs, az = x.tolist(), v.tolist(), a.tolist() + [0.0] * (6 - D)
    state_b = sd.pack(3, 17, 1.25, *xs, *vs)
    cmd_b = cd.pack(1_234_000_005, *az)
    stiff_b = kd.pack(*K.ravel().tolist())
    unpack_a = cd.unpacker(D)
    n = 5000
    out = {
        'state encode': (
            _us(lambda: ser(mh.fill_state(st, 3, 17, 1.25, x, v)), n, repeat),
            _us(lambda: sd.pack(3, 17, 1.25, *xs, *vs), n, repeat),
        ),
        'state decode': (
            _us(lambda: mh.parse_state(des(state_b, Float64MultiArray), D), n, repeat),
            _us(lambda: sd.unpack(state_b), n, repeat),
        ),
        'command encode': (
            _us(lambda: ser(mh.fill_command(cmd, 1_234_000_005, a)), n, repeat),
            _us(lambda: cd.pack(1_234_000_005, *az), n, repeat),
        ),
        'command decode (stamp, a)': (
            _us(lambda: mh.parse_command(des(cmd_b, AccelStamped), D), n, repeat),
            _us(lambda: unpack_a(cmd_b), n, repeat),
        ),
        'stiffness encode': (
            _us(lambda: ser(mh.fill_stiffness(stiff, K)), n, repeat),
            _us(lambda: kd.pack(*K.ravel().tolist()), n, repeat),
        ),
        'stiffness decode': (
            _us(lambda: mh.parse_stiffness(des(stiff_b, Float64MultiArray), D), n, repeat),
            _us(lambda: kd.unpack(stiff_b), n, repeat),
        ),
    }
    batch = [state_b] * 1000
    out['state decode, batch of 1000 (per msg): unpack loop vs decode_many'] = (
        _us(lambda: [sd.unpack(b) for b in batch], 20, repeat) / len(batch),
        _us(lambda: sd.decode_many(batch), 20, repeat) / len(batch),
    )
    dd = mh.DoneDecoder(steps, D)
    rows = rng.normal(size=(steps, 1 + 3 * D))
    done_b = ser(mh.make_done_msg(4, 0, np.r_[x, v], rows))
    out[f'done decode ({steps} steps)'] = (
        _us(lambda: mh.parse_done(des(done_b, Float64MultiArray), D), 200, repeat),
        _us(lambda: dd.decode(done_b), 200, repeat),
    )
    out[f'done encode ({steps} steps, reference only)'] = (
        _us(lambda: dd.encode(4, 0, np.r_[x, v], rows.ravel().tolist()), 200, repeat),
        float('nan'),
    )
    return out


def main(argv=None) -> int:
    """Print the table and the figures as JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--dof', type=int, nargs='+', default=[2])
    ap.add_argument('--repeat', type=int, default=7)
    ap.add_argument('--steps', type=int, default=250)
    args = ap.parse_args(argv)
    results = {}
    for D in args.dof:
        res = bench(D, args.repeat, args.steps)
        results[D] = res
        print(f'D = {D}: per message, us (min of {args.repeat})')
        for case, (ref, fast) in res.items():
            print(f'  {case:<66} reference {ref:8.2f}   fast {fast:8.2f}')
    print(json.dumps({str(D): r for D, r in results.items()}))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
