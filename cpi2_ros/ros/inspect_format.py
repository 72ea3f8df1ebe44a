"""``cpi2 inspect``'s text.

:func:`format_report` renders an :func:`~cpi2_ros.ros.inspect_bag.inspect_bag` report.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..graph.protocol import NS

__all__ = ['format_report']


def _fmt_time(ns) -> str:
    return '-' if ns is None else f'{ns / NS:.3f} s'


def _fmt_cost(c) -> str:
    return '-' if c is None else f'{c:.12g}'


def format_report(report: Mapping[str, Any]) -> str:
    """Render :func:`inspect_bag` output as text for a terminal."""
    r = report
    out = [f"bag:       {r['path']}"]
    size = r.get('size_bytes')
    out.append(
        f"status:    {r.get('status', '?')}"
        + (f" ({r['reason']})" if r.get('reason') else '')
        + (f", {size} bytes" if size is not None else '')
    )
    out.append(
        f"messages:  {r.get('message_count', 0)}, time {_fmt_time(r.get('start_time_ns'))} .. "
        f"{_fmt_time(r.get('end_time_ns'))}"
        + (f" ({r['duration_s']:.3f} s)" if r.get('duration_s') is not None else '')
    )
    ep = r.get('epoch') or {}
    out.append(
        'epoch:     '
        + ', '.join(
            f'{k} {ep.get(k) if ep.get(k) is not None else "?"}'
            for k in ('epoch', 'algorithm', 'task', 'seed', 'rollouts_used')
        )
    )
    out.append(f"settings:  {r.get('settings_source', '?')}")
    topics = r.get('topics') or []
    if topics:
        w = max(len(t['name']) for t in topics)
        wt = max(len(t['type']) for t in topics)
        out.append('topics:')
        for t in topics:
            q = t.get('qos') or {}
            qs = (
                (
                    f"{q.get('reliability', '?')}/{q.get('durability', '?')}/"
                    f"{q.get('history', '?')} {q.get('depth', '?')}"
                )
                if q
                else 'qos ?'
            )
            out.append(f"  {t['name']:<{w}}  {t['type']:<{wt}}  {t['count']:>7}  {qs}")
    else:
        out.append('topics:    none')
    pol = r.get('policy')
    if pol is not None:
        st = pol['structure']
        out.append(
            f"policy:    {pol['kind']}, {st.get('n_basis')} basis functions, {st.get('n_steps')} "
            "steps of "
            f"{st.get('dt')} s, kappa_v {st.get('kappa_v')}, {pol['dim']} parameters"
        )
        for name, val in pol['params'].items():
            a = np.asarray(val)
            flat = ' (row-major per basis function)' if a.ndim > 2 else ''
            out.append(
                f"  {name} {a.shape}{flat}: "
                + np.array2string(
                    a.reshape(a.shape[0], -1), precision=4, max_line_width=100, threshold=80
                ).replace('\n', '\n    ')
            )
    elif r.get('policy_error'):
        out.append(f"policy:    rejected: {r['policy_error']}")
    else:
        out.append('policy:    not recorded')
    ev = r.get('reevaluation')
    out.append(f"noiseless cost (recorded):     {_fmt_cost(r.get('recorded_noiseless_cost'))}")
    if ev is not None:
        out.append(
            f"noiseless cost (re-evaluated): {_fmt_cost(ev['cost'])}  -> {ev.get('verdict')}"
        )
    else:
        out.append('noiseless cost (re-evaluated): not possible')
    er = r.get('evaluation_rollout')
    if er is not None:
        out.append(
            f"evaluation rollout {er['rollout_id']} (rebuilt from messages): "
            f"{_fmt_cost(er['cost'])} "
            f"({'agrees' if er['agrees'] else 'DISAGREES'}, relative difference "
            f"{er['rel_diff']:.3g})"
        )
    rows = r.get('rollouts') or []
    rc = r.get('rollout_costs') or {}
    out.append(f"rollouts:  {len(rows)} recorded")
    pairs = {p[0]: p for p in rc.get('pairs') or []}
    recorded = rc.get('recorded') or []
    k = 0
    for row in rows:
        line = (
            f"  #{row['rollout_id']:<5} {row['role']:<12} {row['steps']:>4} steps  "
            f"cost {_fmt_cost(row['cost'])}"
        )
        if row['cost'] is not None and row['role'].startswith('exploration'):
            pr = pairs.get(k)
            k += 1
            if pr is not None and pr[1] is not None:
                line += f"  = recorded[{pr[1]}] (rel diff {pr[2]:.2g})"
            elif recorded:
                line += '  NO MATCH'
        if row.get('error'):
            line += f"  ({row['error']})"
        out.append(line)
    if rc.get('recorded') is not None:
        out.append(
            f"rollout costs: {rc.get('matched', 0)} of {len(recorded)} recorded costs reproduced"
            + (' -> ALL MATCH' if rc.get('all_match') else ' -> MISMATCH')
        )
    probs = r.get('problems') or []
    if probs:
        out.append('problems:')
        out.extend(f'  - {p}' for p in probs)
    else:
        out.append('problems:  none')
    return '\n'.join(out)
