"""A run folder's files: names, epoch texts, atomic writes, paths that may not leave it."""

from __future__ import annotations

import base64
import json
import os
import re
import secrets
import signal
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .recorder import EpochTexts

RESULTS, CHECKPOINT, RUN_INFO = "results.json", "checkpoint.json", "run.json"
# One JSON line per finished epoch (its evaluation and mean), appended: the checkpoint stays
# the same size however long the run, and says how many of these lines it covers.
HISTORY = "history.jsonl"
# What the learner can record (its `record` parameter): "rollout" is each rollout's policy,
# start and rollout/done report (always recorded); "steps" is each step's state, command,
# stiffness and desired message rebuilt from the checked report (no subscription); the rest
# are per-step topics the learner subscribes to and checks against the report.
RECORDABLE = ("rollout", "steps", "state", "command", "clock", "stiffness", "desired")
PER_STEP = ("state", "command", "clock", "stiffness", "desired")
DEFAULT_RECORD = ("rollout", "steps")
# the per-step topics' QoS offers (ros/qos.py: why best effort is the default)
STEP_RELIABILITY_CHOICES = ("best_effort", "reliable")


def resolve_under(root: Path, relative: str | os.PathLike) -> Path:
    """``root / relative`` resolved, refusing anything that escapes ``root``."""
    root = Path(root).resolve()
    path = (root / relative).resolve()
    if path != root and root not in path.parents:
        raise ValueError(f"path {str(relative)!r} escapes the output folder {str(root)!r}")
    return path


def bag_name(epoch: int) -> str:
    """``epoch_NNNN.mcap``, the file name of epoch ``epoch``'s bag."""
    return f"epoch_{epoch:04d}.mcap"


def bag_path(out: Path, epoch: int) -> Path:
    """``OUT/bags/epoch_NNNN.mcap``."""
    return resolve_under(out, f"bags/{bag_name(epoch)}")


def atomic_write_json(path: Path, data: Any, indent: int | None = 1) -> None:
    """Write JSON to a temporary file in the same folder, fsync, then rename over ``path``.

    ``indent=None`` writes it on one line with the C encoder (``json.dump`` with an indent
    runs the pure-Python one, several times slower).
    """
    atomic_write_text(path, json.dumps(data, indent=indent))


def _new_temporary(path: Path) -> tuple[int, str]:
    """Return a new file ``.NAME.XXXXXXXX`` beside ``path``, opened for writing.

    ``(fd, its path)``.

    Created with mode 0666 less the umask, as ``open()`` creates files (``tempfile.mkstemp``
    makes them 0600, which the rename would hand on to ``path``).
    """
    for _ in range(100):
        tmp = os.path.join(path.parent, f".{path.name}.{secrets.token_hex(4)}")
        try:
            return os.open(
                tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666
            ), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name for {path}")


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file in the same folder, fsync, then rename over ``path``."""
    path = Path(path)
    fd, tmp = _new_temporary(path)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def encode_state(state: dict) -> dict:
    """Return a learner ``state_dict`` as JSON-able data (arrays tagged, exact round trip).

    Numeric arrays go as base64 of their little-endian bytes: printing the reused rollouts'
    costs as decimal floats took most of a checkpoint's write (0.7 ms a time).
    """

    def enc(v):
        if isinstance(v, np.ndarray):
            if v.dtype.kind in "biuf":
                le = np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("<"))
                return {
                    "__ndarray_b64__": base64.b64encode(le.tobytes()).decode("ascii"),
                    "dtype": le.dtype.str,
                    "shape": list(v.shape),
                }
            return {"__ndarray__": v.tolist(), "dtype": str(v.dtype), "shape": list(v.shape)}
        if isinstance(v, dict):
            return {k: enc(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [enc(x) for x in v]
        if isinstance(v, np.generic):
            return v.item()
        return v

    return enc(state)


JSON_TEXT = json.JSONEncoder().encode  # json.dumps' own encoder, made once
_PLAIN = frozenset((str, int, float, bool, type(None)))  # what encode_state leaves as it is


def state_json(state) -> str:
    """Return ``json.dumps(encode_state(state))``, the same text, written with less work.

    The numeric arrays' base64 goes in as it is: its characters need no escaping, and the
    encoder's scan of the reused rollouts' costs (some 10 kB) took most of the checkpoint.
    """
    kind = type(state)
    if kind in _PLAIN:
        return JSON_TEXT(state)
    if kind is np.ndarray and state.dtype.kind in "biuf":
        order = state.dtype.str  # "<f8", ">i4", "|b1": the byte order always spelled out
        if order[0] == ">" or not state.flags.c_contiguous:
            state = np.ascontiguousarray(state, dtype=state.dtype.newbyteorder("<"))
            order = state.dtype.str
        return (
            f'{{"__ndarray_b64__": "{base64.b64encode(state.tobytes()).decode("ascii")}", '
            f'"dtype": "{order}", "shape": {JSON_TEXT(list(state.shape))}}}'
        )
    if kind is dict and all(type(k) is str for k in state):
        return "{" + ", ".join(f"{JSON_TEXT(k)}: {state_json(v)}" for k, v in state.items()) + "}"
    if kind is list or kind is tuple:
        return "[" + ", ".join(state_json(v) for v in state) + "]"
    return JSON_TEXT(encode_state(state))


#: The checkpoint's first keys, in order; then the rest of ``extra``.
_CHECKPOINT_HEAD = ("epoch", "next_rollout_id", "t_floor", "learner", "history_lines")


def epoch_line(session, epoch: int) -> str:
    """Return the history line of the epoch just finalized: its evaluation and mean."""
    ev = session.evaluations
    return (
        JSON_TEXT(
            {
                "epoch": epoch,
                "eval_rollouts": ev.eval_rollouts[-1],
                "noiseless_cost": ev.noiseless_cost[-1].tolist(),
                "success": ev.success[-1].tolist(),
                "errors": ev.errors[-1].tolist(),
                "mean": session.mean_history[-1].tolist(),
            }
        )
        + "\n"
    )


class CheckpointText:
    """``ck()``: the text of the checkpoint that covers an epoch, made on the first call.

    It holds what the text is made of (the epoch's learner ``snapshot``, ``extra``, the
    count of history lines), taken when the epoch is finalized; ``extra``'s values must stay
    as they are until then (the learner's are made for the epoch, or never change).  The
    epochs that commit together write the last one's checkpoint alone
    (:meth:`~cpi2_ros.graph.run_files.EpochCommit.many`), so the others' text is never made.
    """

    __slots__ = ("_parts", "_texts", "_text")

    def __init__(self, epoch: int, snapshot: dict, history_lines: int, extra: dict, texts=None):
        for k in extra:
            if k in _CHECKPOINT_HEAD and k not in ("next_rollout_id", "t_floor"):
                raise ValueError(f"extra must not hold the checkpoint's own key {k!r}")
        self._parts, self._texts = (epoch, snapshot, history_lines, extra), texts
        self._text: str | None = None

    def __call__(self) -> str:
        if self._text is None:
            self._text = self._make()
        return self._text

    def _make(self) -> str:
        epoch, snapshot, history_lines, extra = self._parts
        texts = self._texts
        head = (epoch, extra["next_rollout_id"], extra["t_floor"])
        parts = [f'"{k}": {JSON_TEXT(v)}' for k, v in zip(_CHECKPOINT_HEAD, head)]
        parts.append(f'"learner": {state_json(snapshot)}')
        parts.append(f'"history_lines": {history_lines}')
        for k, v in extra.items():
            if k in _CHECKPOINT_HEAD:
                continue
            text = texts.text(v) if texts is not None and k == "settings" else JSON_TEXT(v)
            parts.append(f"{JSON_TEXT(k)}: {text}")
        return "{" + ", ".join(parts) + "}"


def epoch_checkpoint(
    session, epoch: int, snapshot: dict, extra: dict, texts: EpochTexts | None = None
) -> CheckpointText:
    """Return the checkpoint that covers the epoch just finalized, to be made when needed.

    ``extra`` goes into the checkpoint as it is (ids, sim-time floor, stats, settings; str
    keys).  Its text is that of ``json.dumps`` of them (tests compare them), put together from
    its parts: the learner state by :func:`~cpi2_ros.graph.run_files.state_json`, the
    settings by ``texts`` if given.  ValueError if ``extra`` holds one of its own keys.
    """
    return CheckpointText(epoch, snapshot, len(session.mean_history), extra, texts)


def epoch_files(
    session, epoch: int, snapshot: dict, extra: dict, texts: EpochTexts | None = None
) -> tuple[str, str]:
    """Return the epoch's history line and the text of the checkpoint that covers it.

    :func:`epoch_line` and :func:`epoch_checkpoint`, the checkpoint's text made at once.
    """
    return epoch_line(session, epoch), epoch_checkpoint(session, epoch, snapshot, extra, texts)()


def decode_state(data: dict) -> dict:
    """Inverse of :func:`encode_state`."""

    def dec(v):
        if isinstance(v, dict):
            if "__ndarray_b64__" in v:
                flat = np.frombuffer(
                    base64.b64decode(v["__ndarray_b64__"], validate=True),
                    dtype=np.dtype(v["dtype"]),
                )
                return flat.astype(flat.dtype.newbyteorder("="), copy=True).reshape(v["shape"])
            if "__ndarray__" in v:  # lists: object arrays, and numeric ones stored as lists
                return np.array(v["__ndarray__"], dtype=v["dtype"]).reshape(v["shape"])
            return {k: dec(x) for k, x in v.items()}
        if isinstance(v, list):
            return [dec(x) for x in v]
        return v

    return dec(data)


def append_json_line(path: Path, data: Any) -> None:
    """Append ``data`` as one JSON line to ``path`` and fsync it."""
    append_text(path, json.dumps(data) + "\n")


def append_text(path: Path, text: str) -> None:
    """Append ``text`` to ``path`` and fsync it."""
    with open(path, "a") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())


def sync_folder(path: Path) -> None:
    """Fsync the folder ``path`` (the names made in it are then on disk), where one can."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class OrderedWrites:
    """File writes run one after the other, in the order given, on one background thread.

    What they wait for is the disk (fsync, rename), which releases the GIL: the learner's
    event loop goes on handing out rollouts meanwhile (written on the loop, an epoch's files
    take it about 9 ms, during which an arriving report waits).  The order of one epoch's
    files is :class:`EpochCommit`'s; epochs commit in the order they are submitted.  A write
    that failed raises from the next :meth:`submit` or from :meth:`wait`.
    """

    def __init__(self):
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cpi2-files")
        self._pending: deque[Future] = deque()

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        self.raise_failed()
        self._pending.append(self._pool.submit(fn, *args))

    def raise_failed(self) -> None:
        """Raise the first failure of the writes done so far, if one failed."""
        while self._pending and self._pending[0].done():
            self._pending.popleft().result()

    def wait(self) -> None:
        """Block until every write so far is done; raise the first failure."""
        while self._pending:
            self._pending.popleft().result()

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self._pool.shutdown(wait=True)


def read_json_lines(path: Path, count: int) -> list:
    """Return the first ``count`` JSON lines of ``path``.

    ValueError if it holds fewer (or they do not parse).

    Lines after them (an epoch appended after the last checkpoint, perhaps cut short) are ignored.
    """
    lines = Path(path).read_text().splitlines()[:count] if count else []
    if len(lines) < count:
        raise ValueError(f"{path} holds {len(lines)} lines, the checkpoint covers {count}")
    return [json.loads(line) for line in lines]


# ---------------------------------------------------------------- the epoch commit

#: The steps of an epoch's commit, in order; each name says what is on disk once it has run.
#: ``finished``: the bag's chunks and summary are written to its ``.partial`` (not yet fsynced or
#: renamed);
#: ``bag``: the bag is fsynced and renamed to ``epoch_NNNN.mcap``; ``history``: the epoch's
#: line is appended to ``history.jsonl`` (fsync); ``checkpoint``: ``checkpoint.json``, which
#: covers the epoch, replaced atomically.  docs/robustness.md gives what a resume does after each.
COMMIT_STEPS = ("finished", "bag", "history", "checkpoint")
#: Fault injection for the tests only: ``STEP@EPOCH`` (e.g. ``bag@2``) makes the learner kill
#: itself with SIGKILL right after that commit step of that epoch.
CRASH_AFTER_ENV = "CPI2_CRASH_AFTER"
_BAG_NAME = re.compile(r"epoch_(\d{4,})\.mcap")


def parse_crash_after(text: str | None) -> tuple[str, int] | None:
    """``"bag@2"`` -> ``("bag", 2)``; None or "" -> None; ValueError for anything else."""
    if not text:
        return None
    step, _, epoch = text.partition("@")
    if step not in COMMIT_STEPS or not epoch.isdigit():
        raise ValueError(
            f"{CRASH_AFTER_ENV} must be STEP@EPOCH with STEP one of {', '.join(COMMIT_STEPS)}, "
            f"got {text!r}"
        )
    return step, int(epoch)


class EpochCommit:
    """The one place where an epoch's files go to disk, in the order of :data:`COMMIT_STEPS`.

    Called on the :class:`OrderedWrites` thread with what the event loop prepared: the bag's
    ``commit`` (:meth:`~cpi2_ros.bags.EpochBagWriter.seal`, or None without bags), the
    history line and the checkpoint text (or a call that makes it:
    :class:`CheckpointText`, whose text the epochs committed with a
    later one's checkpoint never need).  A commit with a ``write`` step (a sealed bag's:
    sort, compress and write the ``.partial``) runs it first, before ``finished``.  Whatever
    a kill leaves between two steps resumes to the same results (:func:`recover_run_folder`).

    Parameters
    ----------
    out : Path
        The run folder.
    crash_after : (str, int), optional
        Kill the process (SIGKILL) right after this step of this epoch: tests only.
    """

    def __init__(self, out: Path, crash_after: tuple[str, int] | None = None):
        self.out = Path(out)
        self.crash_after = crash_after

    def __call__(
        self,
        epoch: int,
        publish_bag: Callable[[], Any] | None,
        history_line: str,
        checkpoint_text: str | Callable[[], str],
    ) -> None:
        if publish_bag is not None:
            getattr(publish_bag, "write", _nothing)()
        self._done("finished", epoch)
        if publish_bag is not None:
            _publish(publish_bag)
        self._done("bag", epoch)
        append_text(self.out / HISTORY, history_line)
        self._done("history", epoch)
        atomic_write_text(self.out / CHECKPOINT, _text(checkpoint_text))
        self._done("checkpoint", epoch)

    def many(self, items: list[tuple[int, Callable[..., Any] | None, str, str]]) -> None:
        """Commit several epochs, each item ``(epoch, publish_bag, history_line, checkpoint)``.

        In the order of :data:`COMMIT_STEPS` for all at once: every bag fsynced and renamed
        (``publish_bag(sync_dir=False)``; a BagCommit's ``publish``, which makes no Path), then
        the folder fsynced once, the history lines appended with one fsync, and the last
        epoch's checkpoint alone (it covers the others).  A kill leaves what a kill between
        two steps of the one-epoch commit leaves for the first epoch not yet covered: its bag
        and maybe later ones renamed, maybe their history lines, a checkpoint of the epoch
        before it.  With a crash hook the epochs
        commit one by one, so that it fires where it is set.
        """
        if self.crash_after is not None or len(items) < 2:
            for item in items:
                self(*item)
            return
        bags = [publish_bag for _, publish_bag, _, _ in items if publish_bag is not None]
        for publish_bag in bags:
            _publish(publish_bag, sync_dir=False)
        if bags:
            sync_folder(self.out / "bags")
        append_text(self.out / HISTORY, "".join(line for _, _, line, _ in items))
        atomic_write_text(self.out / CHECKPOINT, _text(items[-1][3]))

    def _done(self, step: str, epoch: int) -> None:
        if self.crash_after == (step, epoch):
            os.kill(os.getpid(), signal.SIGKILL)


def _text(text: str | Callable[[], str]) -> str:
    """Return a checkpoint's text: ``text``, or what the call ``text`` returns."""
    return text if type(text) is str else text()


def _publish(publish_bag, **kwargs) -> None:
    """Publish a bag: a BagCommit's ``publish`` (it makes no Path), else the callable itself."""
    getattr(publish_bag, "publish", publish_bag)(**kwargs)


def _nothing() -> None:
    """Do nothing: the ``write`` step of a bag commit whose file is written already."""


def bag_epoch(path: Path) -> int | None:
    """Return the epoch of a finished bag's file name ``epoch_NNNN.mcap``, else None."""
    m = _BAG_NAME.fullmatch(Path(path).name)
    return int(m.group(1)) if m else None


def finished_bags(out: Path) -> dict[int, Path]:
    """``{epoch: path}`` of the finished bags in ``OUT/bags``."""
    found = {}
    for p in (Path(out) / "bags").glob("epoch_*.mcap"):
        e = bag_epoch(p)
        if e is not None:
            found[e] = p
    return found


def recover_run_folder(out: Path, covered: int) -> tuple[dict[int, Path], list[Path]]:
    """Clear what an interrupted epoch commit can leave, before a resume.

    ``covered`` is the last epoch the checkpoint covers (-1: no checkpoint).  Removes the
    ``.partial`` bags (an epoch being written, or one whose rename had linked the final name
    but not yet unlinked the ``.partial``) and the temporary files of interrupted atomic
    writes.  Returns the finished bags past ``covered``, which the resumed run writes again
    and replaces atomically (the checkpoint does not count them: its epochs run again), and
    the paths removed.  The history lines past the checkpoint are the learner's to drop.
    """
    out = Path(out)
    removed = sorted((out / "bags").glob("*.partial"))
    for name in (CHECKPOINT, HISTORY, RESULTS, RUN_INFO):
        removed += sorted(out.glob(f".{name}.*"))  # atomic_write_text's temporary files
    for p in removed:
        p.unlink(missing_ok=True)
    past = {e: p for e, p in finished_bags(out).items() if e > covered}
    return past, removed
