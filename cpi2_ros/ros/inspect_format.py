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
    out = _header_lines(r)
    out += _topic_lines(r.get('topics') or [])
    out += _policy_lines(r)
    out += _cost_lines(r)
    out += _rollout_lines(r.get('rollouts') or [], r.get('rollout_costs') or {})
    probs = r.get('problems') or []
    if probs:
        out.append('problems:')
        out.extend(f'  - {p}' for p in probs)
    else:
        out.append('problems:  none')
    return '\n'.join(out)


def _header_lines(r: Mapping[str, Any]) -> list[str]:
    """Return the bag's path, status, size, time range, epoch and its settings' source."""
    size = r.get('size_bytes')
    ep = r.get('epoch') or {}
    return [
        f"bag:       {r['path']}",
        f"status:    {r.get('status', '?')}"
        + (f" ({r['reason']})" if r.get('reason') else '')
        + (f", {size} bytes" if size is not None else ''),
        f"messages:  {r.get('message_count', 0)}, time {_fmt_time(r.get('start_time_ns'))} .. "
        f"{_fmt_time(r.get('end_time_ns'))}"
        + (f" ({r['duration_s']:.3f} s)" if r.get('duration_s') is not None else ''),
        'epoch:     '
        + ', '.join(
            f'{k} {ep.get(k) if ep.get(k) is not None else "?"}'
            for k in ('epoch', 'algorithm', 'task', 'seed', 'rollouts_used')
        ),
        f"settings:  {r.get('settings_source', '?')}",
    ]


def _topic_lines(topics: list) -> list[str]:
    """Return one aligned row per topic: name, type, count and offered QoS."""
    if not topics:
        return ['topics:    none']
    w = max(len(t['name']) for t in topics)
    wt = max(len(t['type']) for t in topics)
    out = ['topics:']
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
    return out


def _policy_lines(r: Mapping[str, Any]) -> list[str]:
    """Return the learned policy's structure and parameters, or why there is none."""
    pol = r.get('policy')
    if pol is None:
        if r.get('policy_error'):
            return [f"policy:    rejected: {r['policy_error']}"]
        return ['policy:    not recorded']
    st = pol['structure']
    out = [
        f"policy:    {pol['kind']}, {st.get('n_basis')} basis functions, {st.get('n_steps')} "
        "steps of "
        f"{st.get('dt')} s, kappa_v {st.get('kappa_v')}, {pol['dim']} parameters"
    ]
    for name, val in pol['params'].items():
        a = np.asarray(val)
        flat = ' (row-major per basis function)' if a.ndim > 2 else ''
        out.append(
            f"  {name} {a.shape}{flat}: "
            + np.array2string(
                a.reshape(a.shape[0], -1), precision=4, max_line_width=100, threshold=80
            ).replace('\n', '\n    ')
        )
    return out


def _cost_lines(r: Mapping[str, Any]) -> list[str]:
    """Return the noiseless cost, recorded and re-evaluated, and the evaluation rollout's."""
    ev = r.get('reevaluation')
    out = [f"noiseless cost (recorded):     {_fmt_cost(r.get('recorded_noiseless_cost'))}"]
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
    return out


def _rollout_lines(rows: list, rc: Mapping[str, Any]) -> list[str]:
    """Return a row per recorded rollout, each exploration one with the recorded cost it matched.

    ``rc['pairs']`` pairs the exploration rollouts, in order, with the recorded costs.
    """
    out = [f"rollouts:  {len(rows)} recorded"]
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
    return out
