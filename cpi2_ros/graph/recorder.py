"""A graph run's files: the epoch bags, the history and the checkpoint, in commit order.

:class:`EpochRecorder` opens each epoch's MCAP bag (:class:`~cpi2_ros.bags.EpochBagWriter`),
fills it with whole rollouts (held back and written as one chunk of several rollouts),
and seals it when the epoch's evaluation is in; then, off the event loop and epoch after epoch,
:class:`~cpi2_ros.graph.run_files.EpochCommit` writes the bag's chunks and summary and commits
the bag, the history line and the checkpoint.  It also reads a run folder back for a resume.
No ROS imports: topics come with the QoS the caller offers, messages as serialized bytes.
"""

from __future__ import annotations

import copy
import json
import os
import threading
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from ..bags import BagLayout, EpochBagWriter
from ..bags.blocks import RecordBlock, step_block
from .run_files import (
    JSON_TEXT,
    CHECKPOINT,
    HISTORY,
    EpochCommit,
    OrderedWrites,
    atomic_write_text,
    bag_name,
    decode_state,
    finished_bags,
    read_json_lines,
    recover_run_folder,
    resolve_under,
)

HISTORY_KEYS = ("eval_rollouts", "noiseless_cost", "success", "errors")
# Rollouts are held back until this many bytes, then written and flushed as one chunk: a chunk
# holds whole rollouts (a truncated .partial recovers whole rollouts), and several of them.
FLUSH_BYTES = 256 * 1024
# The chunks' zstd level: a negative ("fast") level, which every zstd decoder reads.  Against
# level 1, -2 takes about half the CPU for report-only chunks and two thirds for chunks with
# every step, for files some 5 % and 3 % larger (docs/ros_user.md, "Compression").
ZSTD_LEVEL = -2
# The writer thread waits up to this long [s] after an epoch is finished, or until this many are,
# to commit them together (one history fsync and one checkpoint for them all).
COMMIT_GATHER_S, COMMIT_GATHER = 0.05, 8


def _write_items(bag: EpochBagWriter, items: list) -> None:
    """Write records and blocks in order: runs of records with write_many, blocks whole."""
    run: list = []
    for item in items:
        if isinstance(item, RecordBlock):
            bag.write_many(run)
            run = []
            bag.write_block(item)
        else:
            run.append(item)
    bag.write_many(run)


def _write_early(publish_bag) -> None:
    """Write a sealed bag's file ahead of its commit; its commit raises an error, in order."""
    write = getattr(publish_bag, "write", None)
    if write is not None:
        try:
            write()
        except Exception:  # noqa: BLE001, S110 - BagCommit raises it again from its commit
            pass


class RunFolderError(RuntimeError):
    """A run folder this run cannot start in or resume from."""


class EpochRecorder:
    """The epoch bags, history lines and checkpoints of a run in ``out``.

    Parameters
    ----------
    out : Path
        The run folder (``bags/`` inside it).
    metadata : dict
        Written into every bag, with the epoch.
    crash_after : tuple or None
        Test hook of :class:`~cpi2_ros.graph.run_files.EpochCommit`.
    """

    def __init__(self, out: Path, metadata: dict, crash_after=None):
        self.out, self.metadata = Path(out), dict(metadata)
        (self.out / "bags").mkdir(parents=True, exist_ok=True)
        self._bags_dir = resolve_under(self.out, "bags")  # once: bag_path resolves every time
        self._layout: BagLayout | None = None  # the records the epochs' bags share
        self._topics: tuple | None = None  # the tuple of topics the layout was built from
        self.files = OrderedWrites()  # each epoch's commit, epoch after epoch
        self.commit = EpochCommit(self.out, crash_after)
        self._commits: list[tuple] = []  # finished epochs whose files are still to commit
        self._commits_ready = threading.Condition()  # guards _commits and _hurry
        self._hurry = False  # a caller waits for the commits: gather no more
        self._queued = False  # a _commit_waiting is submitted that has not taken _commits yet
        self.replace_bags: set[int] = set()  # finished bags past the checkpoint: written again
        self.bags: dict[int, EpochBagWriter] = {}
        self._held: dict[int, list] = {}  # per epoch: records not yet written
        self._held_bytes: dict[int, int] = {}  # and their bytes

    # ------------------------------------------------------------------ bags

    def open(self, epoch: int, topics: Iterable[tuple[str, str, object]]) -> None:
        """Open epoch ``epoch``'s bag with ``topics``: (name, type, QoS its publisher offers).

        A bag past the checkpoint that an interrupted run finished is replaced (os.replace)
        when this one commits: until then a reader finds the old one, never a torn file.
        A topic given again is registered once, as first given.  With the topics of the last
        epoch, the schema and channel records are its bytes (:class:`~cpi2_ros.bags.BagLayout`);
        the same tuple of topics as the last epoch's is taken as those topics, uncompared.
        """
        if topics is not self._topics:  # a tuple given again is the same topics
            listed = list(topics)
            if self._layout is None or not self._layout.matches(listed):
                self._layout = BagLayout(listed)
            self._topics = topics if type(topics) is tuple else None
        bag = EpochBagWriter(
            f"{self._bags_dir}{os.sep}{bag_name(epoch)}",
            {"epoch": epoch, **self.metadata},
            overwrite=epoch in self.replace_bags,
            layout=self._layout,
            level=ZSTD_LEVEL,
        )
        self.bags[epoch] = bag

    def write(self, epoch: int, records: Sequence[tuple[str, bytes, int]] | RecordBlock) -> None:
        """Add one rollout's ``(topic, serialized, stamp_ns)`` records to the epoch's bag, if any.

        ``records`` may be a :class:`~cpi2_ros.bags.blocks.RecordBlock` (:func:`rollout_block`).
        They reach the file with others, in one chunk, once FLUSH_BYTES are held.
        """
        bag = self.bags.get(epoch)
        if bag is None:
            return
        held = self._held.setdefault(epoch, [])
        size = self._held_bytes.get(epoch, 0)
        if isinstance(records, RecordBlock):
            held.append(records)
            size += records.data_bytes
        else:
            held.extend(records)
            size += sum(len(r[1]) for r in records)
        if size >= FLUSH_BYTES:
            _write_items(bag, held)
            bag.flush()
            held.clear()
            size = 0
        self._held_bytes[epoch] = size

    def finish(
        self,
        epoch: int,
        records: Sequence[tuple[str, bytes, int]],
        metadata: dict,
        history_line: str,
        checkpoint: str | Callable[[], str],
        then: Callable[[], None] | None = None,
    ) -> None:
        """Close epoch ``epoch``: last records and metadata, then commit its files in order.

        The bag takes its last records now; its sort, chunks' compression and summary, its
        fsync and rename, the history line and the checkpoint follow on the writer thread
        (EpochCommit's order), then ``then``; ``checkpoint`` may be a call that returns its text
        (:class:`~cpi2_ros.graph.run_files.CheckpointText`), made there only if it is written.  The
        epochs finished within COMMIT_GATHER_S of each other commit together
        (:meth:`~cpi2_ros.graph.run_files.EpochCommit.many`: one history fsync and one
        checkpoint for them all).
        """
        bag = self.bags.pop(epoch, None)
        publish_bag = None
        if bag is not None:
            self._held_bytes.pop(epoch, None)
            _write_items(bag, [*self._held.pop(epoch, ()), *records])
            bag.update_metadata(metadata)
            publish_bag = bag.seal()  # written, compressed and published on the writer thread
        with self._commits_ready:
            self._commits.append(((epoch, publish_bag, history_line, checkpoint), then))
            self._commits_ready.notify()
            queued, self._queued = self._queued, True
        if queued:  # a commit on its way takes this epoch too
            self.files.raise_failed()
        else:
            self.files.submit(self._commit_waiting)

    def _commit_waiting(self) -> None:
        """Commit the epochs finished so far (on the writer thread), then their ``then``.

        With one waiting it gathers more first (COMMIT_GATHER_S, COMMIT_GATHER); with the
        crash hook set the epochs commit one by one anyway.  Meanwhile it writes each sealed
        bag as it comes in (sort, zstd, summary: its commit's first step), rather than all of
        them at the end of the gathering.  The gathering ends on time even while bags keep
        coming: a learner that finishes epochs faster than their bags are written still
        commits every COMMIT_GATHER_S, not once at the end of the run.
        """
        gather = self.commit.crash_after is None
        end, written = time.monotonic() + COMMIT_GATHER_S, 0
        while True:
            with self._commits_ready:
                todo = self._commits[written:]
                enough = (
                    not gather
                    or self._hurry
                    or len(self._commits) >= COMMIT_GATHER
                    or time.monotonic() >= end
                )
                if (enough and written) or not self._commits:
                    break  # the bags not written early are written by their commit
                if not todo:
                    if enough:
                        break
                    self._commits_ready.wait(end - time.monotonic())
                    continue
            for (_, publish_bag, _, _), _ in todo:
                _write_early(publish_bag)
            written += len(todo)
        with self._commits_ready:
            waiting, self._commits = self._commits, []
            self._queued = False  # an epoch finished from now on needs another commit
        if waiting:
            self.commit.many([item for item, _ in waiting])
        for _, then in waiting:
            if then is not None:
                then()

    def wait(self) -> None:
        """Return when every submitted commit is on disk (raise if one failed)."""
        self._hurried(self.files.wait)

    def close(self) -> None:
        """Finish the commits still on their way."""
        self._hurried(self.files.close)

    def _hurried(self, call: Callable[[], None]) -> None:
        """Run ``call`` with the writer thread committing at once, gathering nothing."""
        with self._commits_ready:
            self._hurry = True
            self._commits_ready.notify_all()
        try:
            call()
        finally:
            with self._commits_ready:
                self._hurry = False

    # ------------------------------------------------------------------ run folder

    def refuse_old_run(self) -> None:
        """Raise RunFolderError if ``out`` holds another run's bags or checkpoint."""
        bags, ck = finished_bags(self.out), (self.out / CHECKPOINT).exists()
        if bags or ck:
            what = ", ".join(
                ([CHECKPOINT] if ck else []) + ([f"{len(bags)} finished bag(s)"] if bags else [])
            )
            raise RunFolderError(
                f"{self.out} holds a run ({what}); resume:=true continues it, or choose another "
                "out_dir"
            )

    def recover(self, covered: int) -> tuple[dict[int, Path], list[Path]]:
        """Clear what an interrupted commit left (run_files.recover_run_folder) before a resume."""
        past, removed = recover_run_folder(self.out, covered)
        self.replace_bags = set(past)
        return past, removed

    def load_checkpoint(self, settings: dict) -> tuple[dict, list[dict]] | None:
        """Read the checkpoint and the history lines it covers; None if there is none.

        The history file is rewritten to exactly those lines (a line past the checkpoint goes:
        that epoch runs again).  Raises RunFolderError if they are unusable or were written
        with other settings.
        """
        path = self.out / CHECKPOINT
        if not path.exists():
            return None
        try:
            ck = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise RunFolderError(f"cannot read checkpoint {path}: {exc}") from None
        if ck.get("settings") != json.loads(json.dumps(settings)):
            raise RunFolderError(
                f"checkpoint {path} was written with other settings; refusing to resume"
            )
        try:
            ck["learner"] = decode_state(ck["learner"])
        except (KeyError, TypeError, ValueError) as exc:  # binascii.Error is a ValueError
            raise RunFolderError(
                f"checkpoint {path} holds no usable learner state: {exc!r}"
            ) from None
        lines = self._history_lines(ck, path)
        atomic_write_text(self.out / HISTORY, "".join(json.dumps(ln) + "\n" for ln in lines))
        return ck, lines

    def _history_lines(self, ck: dict, path: Path) -> list[dict]:
        if "mean_history" in ck:  # an older layout: the history inside the checkpoint
            ev, means = ck["evaluations"], ck["mean_history"]
            return [
                {"epoch": e, **{k: ev[k][e] for k in HISTORY_KEYS}, "mean": means[e]}
                for e in range(len(means))
            ]
        try:
            lines = read_json_lines(self.out / HISTORY, int(ck["history_lines"]))
        except (OSError, ValueError, KeyError) as exc:
            raise RunFolderError(
                f"cannot read the run's history for checkpoint {path}: {exc}"
            ) from None
        if [ln["epoch"] for ln in lines] != list(range(len(lines))):
            raise RunFolderError(
                f"{self.out / HISTORY} does not hold epochs 0 .. {len(lines) - 1} in order"
            )
        return lines

    def forget_history(self) -> None:
        """Remove the history of an earlier run in this folder (a fresh start)."""
        (self.out / HISTORY).unlink(missing_ok=True)


def restore_history(session, lines: list[dict]) -> None:
    """Put the evaluations and means of history ``lines`` back into a core Session."""
    ev = session.evaluations
    ev.eval_rollouts = [ln["eval_rollouts"] for ln in lines]
    ev.noiseless_cost = [np.array(ln["noiseless_cost"]) for ln in lines]
    ev.success = [np.array(ln["success"], bool) for ln in lines]
    ev.errors = [np.array(ln["errors"]) for ln in lines]
    session.mean_history = [np.array(ln["mean"]) for ln in lines]


class EpochTexts:
    """What :func:`~cpi2_ros.graph.run_files.epoch_files` keeps: the settings' JSON text.

    Every checkpoint holds the run's settings, the same dict each epoch: its text is made
    again only when another dict comes, or this one differs from the copy taken with the
    text (a change in place is seen).
    """

    def __init__(self):
        self._value = self._copy = self._text = None

    def text(self, value) -> str:
        """Return ``json.dumps(value)``, kept while the same, unchanged ``value`` comes."""
        if value is not self._value or value != self._copy:
            self._text = JSON_TEXT(value)
            self._value, self._copy = value, copy.deepcopy(value)
        return self._text


def rollout_records(
    head: Sequence[tuple[str, bytes]],
    stamps: Sequence[int],
    steps: Sequence[tuple[str, Sequence[bytes]]],
    clocks: Sequence[tuple[int, bytes]],
    clock_topic: str,
    tail: tuple[str, bytes],
    dt_ns: int,
) -> list[tuple[str, bytes, int]]:
    """One rollout's bag records in time order, as one batch.

    ``head`` (policy, start) at the first stamp; per step i each ``steps`` topic's message i
    at ``stamps[i]``, with the clock messages (sorted (stamp, bytes)) up to it before; ``tail``
    (the report) one period after the last step.
    """
    t0, t_end = stamps[0], stamps[-1] + dt_ns
    out = [(topic, data, t0) for topic, data in head]
    ci = 0
    if steps or clocks:
        for i, ti in enumerate(stamps):
            while ci < len(clocks) and clocks[ci][0] <= ti:
                out.append((clock_topic, clocks[ci][1], clocks[ci][0]))
                ci += 1
            out.extend((topic, msgs[i], ti) for topic, msgs in steps)
        out.extend((clock_topic, b, ts) for ts, b in clocks[ci:])
    out.append((tail[0], tail[1], t_end))
    return out


def rollout_block(
    head: Sequence[tuple[str, bytes]],
    stamps: Sequence[int],
    steps: Sequence[tuple[str, np.ndarray]],
    clocks: Sequence[tuple[int, bytes]],
    clock_topic: str,
    tail: tuple[str, bytes],
    dt_ns: int,
) -> RecordBlock:
    """Return :func:`rollout_records` as one block, each ``steps`` topic's N messages as rows.

    ``steps`` holds (topic, (N, L) uint8 array, or rows that write themselves such as
    :class:`~cpi2_ros.ros.step_records.TemplateRows`): message i is row i.  The records and
    their order are those of :func:`rollout_records`; the rows are written into the bag's
    chunks with the epoch's others (:func:`~cpi2_ros.bags.blocks.add_held`).
    """
    return step_block(head, stamps, steps, clocks, clock_topic, tail, dt_ns)
