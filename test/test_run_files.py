"""The run folder's files: the checkpoint's learner-state encoding and the history lines."""

import json
import time

import numpy as np
import pytest

from cpi2_ros.graph.run_files import append_json_line, decode_state, encode_state, read_json_lines


def _roundtrip(state):
    return decode_state(json.loads(json.dumps(encode_state(state))))


def test_arrays_round_trip_exactly():
    rng = np.random.default_rng(3)
    state = {
        "mean": rng.normal(size=(1, 50)),
        "special": np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, np.finfo(float).max]),
        "ints": np.arange(-3, 9, dtype=np.int64).reshape(3, 4),
        "mask": np.array([True, False, True]),
        "scalar": np.array(2.5),
        "empty": np.zeros((0, 4)),
        "big_endian": np.arange(4, dtype=">f8"),
        "nested": {"list": [np.ones(2), 3, "x"], "none": None},
        "rng": np.random.default_rng(0).bit_generator.state,
    }
    back = _roundtrip(state)
    for key in ("mean", "special", "ints", "mask", "scalar", "empty"):
        assert back[key].dtype == state[key].dtype and back[key].shape == state[key].shape
        assert np.array_equal(back[key], state[key], equal_nan=True)
        assert back[key].tobytes() == state[key].tobytes()  # -0.0 and the NaN's bits too
    assert back["big_endian"].dtype.isnative and np.array_equal(back["big_endian"], np.arange(4.0))
    assert np.array_equal(back["nested"]["list"][0], np.ones(2)) and back["nested"]["list"][
        1:
    ] == [3, "x"]
    assert back["nested"]["none"] is None and back["rng"] == state["rng"]
    assert back["mean"].flags.writeable  # the learner updates it in place


def test_numeric_arrays_are_base64_and_lists_still_decode():
    enc = encode_state({"a": np.arange(3.0), "o": np.array(["x", "y"], dtype=object)})
    assert set(enc["a"]) == {"__ndarray_b64__", "dtype", "shape"} and enc["a"]["dtype"] == "<f8"
    assert enc["o"]["__ndarray__"] == ["x", "y"]
    # a checkpoint that stores its numeric arrays as lists
    old = {"a": {"__ndarray__": [[1.0, 2.0]], "dtype": "float64", "shape": [1, 2]}}
    assert np.array_equal(decode_state(old)["a"], [[1.0, 2.0]])


@pytest.mark.parametrize(
    "bad",
    [
        {"__ndarray_b64__": "not base64!", "dtype": "<f8", "shape": [1]},
        {"__ndarray_b64__": "AAAA", "dtype": "<f8", "shape": [1]},  # 3 bytes: no whole float
        {"__ndarray_b64__": "AAAAAAAAAAA=", "dtype": "<f8", "shape": [2]},  # one float, two wanted
    ],
)
def test_corrupt_arrays_raise_value_error(bad):
    with pytest.raises(ValueError):
        decode_state({"a": bad})


def test_history_lines(tmp_path):
    path = tmp_path / "history.jsonl"
    for e in range(3):
        append_json_line(path, {"epoch": e, "mean": [e, 0.5]})
    assert read_json_lines(path, 2) == [
        {"epoch": 0, "mean": [0, 0.5]},
        {"epoch": 1, "mean": [1, 0.5]},
    ]
    with path.open("a") as fh:
        fh.write('{"epoch": 3, "me')  # cut short by a crash: past what the checkpoint covers
    assert [ln["epoch"] for ln in read_json_lines(path, 3)] == [0, 1, 2]
    with pytest.raises(ValueError):
        read_json_lines(path, 5)


def test_ordered_writes_keep_order_and_raise_failures(tmp_path):
    import threading
    import time

    from cpi2_ros.graph.run_files import OrderedWrites, append_text

    files = OrderedWrites()
    main = threading.get_ident()
    threads = []

    def slow(text):
        threads.append(threading.get_ident())
        time.sleep(0.05)  # a slow disk: later writes must still come after this one
        append_text(tmp_path / "log", text)

    for i in range(5):
        files.submit(
            slow if i == 0 else append_text, *(() if i == 0 else (tmp_path / "log",)), f"{i}\n"
        )
    files.wait()
    assert (tmp_path / "log").read_text() == "0\n1\n2\n3\n4\n"
    assert threads and threads[0] != main  # off the caller's thread

    def fail():
        raise OSError("disk full")

    files.submit(fail)
    with pytest.raises(OSError, match="disk full"):
        files.wait()
    files.submit(fail)
    time.sleep(0.2)
    with pytest.raises(OSError, match="disk full"):  # the next submit reports an earlier failure
        files.submit(append_text, tmp_path / "log", "5\n")
    files.close()


def test_crash_hook_parses_only_commit_steps():
    from cpi2_ros.graph.run_files import COMMIT_STEPS, parse_crash_after

    assert parse_crash_after(None) is None and parse_crash_after("") is None
    assert [parse_crash_after(f"{s}@3") for s in COMMIT_STEPS] == [(s, 3) for s in COMMIT_STEPS]
    for bad in ("bag", "bag@", "bag@-1", "rename@2", "@2", "bag@2x"):
        with pytest.raises(ValueError, match="STEP@EPOCH"):
            parse_crash_after(bad)


def test_epoch_commit_writes_bag_history_checkpoint_in_order(tmp_path):
    from cpi2_ros.graph.run_files import CHECKPOINT, HISTORY, EpochCommit

    seen = []

    def publish():
        seen.append(("bag", (tmp_path / HISTORY).exists(), (tmp_path / CHECKPOINT).exists()))

    EpochCommit(tmp_path)(0, publish, '{"epoch": 0}\n', '{"epoch": 0}')
    assert seen == [("bag", False, False)]
    assert (tmp_path / HISTORY).read_text() == '{"epoch": 0}\n' and (
        tmp_path / CHECKPOINT
    ).read_text() == '{"epoch": 0}'
    EpochCommit(tmp_path, crash_after=("bag", 5))(
        1, None, '{"epoch": 1}\n', '{"epoch": 1}'
    )  # another epoch: no kill
    assert read_json_lines(tmp_path / HISTORY, 2) == [{"epoch": 0}, {"epoch": 1}]


def test_epochs_committed_together_leave_the_files_of_one_by_one_commits(tmp_path):
    from cpi2_ros.graph.run_files import CHECKPOINT, HISTORY, EpochCommit

    seen = []

    def publisher(folder, epoch):
        def publish(sync_dir=True):
            history = (folder / HISTORY).read_text() if (folder / HISTORY).exists() else ""
            seen.append((epoch, sync_dir, history.count("\n")))

        return publish

    def epochs(folder, n):
        return [
            (e, publisher(folder, e), f'{{"epoch": {e}}}\n', f'{{"epoch": {e}}}') for e in range(n)
        ]

    items = epochs(tmp_path, 3)
    (tmp_path / "bags").mkdir()
    EpochCommit(tmp_path).many(items)
    assert seen == [(0, False, 0), (1, False, 0), (2, False, 0)]  # every bag, then the lines
    together = (tmp_path / HISTORY).read_text(), (tmp_path / CHECKPOINT).read_text()
    assert together == ('{"epoch": 0}\n{"epoch": 1}\n{"epoch": 2}\n', '{"epoch": 2}')
    one = tmp_path / "one"
    (one / "bags").mkdir(parents=True)
    for item in epochs(one, 3):
        EpochCommit(one)(*item)
    assert ((one / HISTORY).read_text(), (one / CHECKPOINT).read_text()) == together
    seen.clear()
    hooked = tmp_path / "hooked"
    hooked.mkdir()
    EpochCommit(hooked, crash_after=("bag", 7)).many(epochs(hooked, 2))  # a hook: one by one
    assert seen == [(0, True, 0), (1, True, 1)]
    assert (hooked / CHECKPOINT).read_text() == '{"epoch": 1}'


def test_a_checkpoint_given_as_a_call_is_made_only_when_written(tmp_path):
    from cpi2_ros.graph.run_files import CHECKPOINT, HISTORY, EpochCommit

    made = []

    def checkpoint(e):
        return lambda: made.append(e) or f'{{"epoch": {e}}}'

    (tmp_path / "bags").mkdir()
    EpochCommit(tmp_path).many([(e, None, f"{e}\n", checkpoint(e)) for e in range(3)])
    assert made == [2]  # the epochs before it are covered by the last checkpoint alone
    assert (tmp_path / CHECKPOINT).read_text() == '{"epoch": 2}'
    assert (tmp_path / HISTORY).read_text() == "0\n1\n2\n"
    EpochCommit(tmp_path)(3, None, "3\n", checkpoint(3))
    assert made == [2, 3] and (tmp_path / CHECKPOINT).read_text() == '{"epoch": 3}'


def test_recover_run_folder_clears_leftovers_and_names_bags_past_the_checkpoint(tmp_path):
    from cpi2_ros.graph.run_files import finished_bags, recover_run_folder

    bags = tmp_path / "bags"
    bags.mkdir()
    for name in (
        "epoch_0000.mcap",
        "epoch_0001.mcap",
        "epoch_0002.mcap",
        "epoch_0002.mcap.partial",
        "epoch_0003.mcap.partial",
        "notes.mcap",
    ):
        (bags / name).write_bytes(b"x")
    (tmp_path / ".checkpoint.json.abc").write_text("{")
    (tmp_path / "checkpoint.json").write_text("{}")
    past, removed = recover_run_folder(tmp_path, covered=0)
    assert sorted(past) == [1, 2] and past[2] == bags / "epoch_0002.mcap"
    assert sorted(p.name for p in removed) == [
        ".checkpoint.json.abc",
        "epoch_0002.mcap.partial",
        "epoch_0003.mcap.partial",
    ]
    assert sorted(finished_bags(tmp_path)) == [0, 1, 2] and (bags / "notes.mcap").exists()
    assert (tmp_path / "checkpoint.json").exists()
    assert sorted(recover_run_folder(tmp_path, covered=-1)[0]) == [
        0,
        1,
        2,
    ]  # no checkpoint: all run again


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_writes_get_the_mode_of_any_new_file(tmp_path, umask):
    """results.json, checkpoint.json and run.json are created like the run's other files.

    0666 less the umask.
    """
    import os
    import stat

    from cpi2_ros.graph.run_files import atomic_write_json, atomic_write_text

    old = os.umask(umask)
    try:
        atomic_write_json(tmp_path / "run.json", {"a": 1})
        atomic_write_text(tmp_path / "checkpoint.json", "{}")
        atomic_write_text(tmp_path / "checkpoint.json", "{}")  # replacing keeps the mode
        (tmp_path / "other").write_text("x")
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes == {"run.json": want, "checkpoint.json": want, "other": want}


def test_the_recorder_commits_epochs_finished_together_in_order(tmp_path, monkeypatch):
    import cpi2_ros.graph.recorder as recorder
    from cpi2_ros.graph.run_files import CHECKPOINT, HISTORY, EpochCommit

    batches = []
    many = EpochCommit.many
    monkeypatch.setattr(
        EpochCommit, "many", lambda self, items: (batches.append(len(items)), many(self, items))
    )
    monkeypatch.setattr(recorder, "COMMIT_GATHER_S", 5.0)  # gathers until COMMIT_GATHER are in
    rec = recorder.EpochRecorder(tmp_path, {"algorithm": "cpi2", "seed": 0})
    told = []
    for e in range(recorder.COMMIT_GATHER + 2):
        rec.finish(
            e, [], {}, f'{{"epoch": {e}}}\n', f'{{"epoch": {e}}}', lambda e=e: told.append(e)
        )
    rec.wait()  # commits what is left at once, without gathering more
    assert sum(batches) == recorder.COMMIT_GATHER + 2 and len(batches) <= 2
    assert told == list(range(recorder.COMMIT_GATHER + 2))
    lines = read_json_lines(tmp_path / HISTORY, recorder.COMMIT_GATHER + 2)
    assert [ln["epoch"] for ln in lines] == told
    assert json.loads((tmp_path / CHECKPOINT).read_text()) == {"epoch": told[-1]}
    rec.close()


def test_the_recorder_commits_on_time_while_epochs_keep_coming(tmp_path, monkeypatch):
    """Epochs finished faster than their bags are written still commit within the gathering."""
    import cpi2_ros.graph.recorder as recorder

    written = recorder._write_early
    monkeypatch.setattr(recorder, "_write_early", lambda bag: (time.sleep(0.01), written(bag)))
    rec = recorder.EpochRecorder(tmp_path, {"algorithm": "cpi2", "seed": 0})
    told, t_end, e = [], time.monotonic() + 5.0, 0
    while not told and time.monotonic() < t_end:  # one every 2 ms: each write takes 10
        rec.finish(
            e, [], {}, f'{{"epoch": {e}}}\n', f'{{"epoch": {e}}}', lambda e=e: told.append(e)
        )
        e += 1
        time.sleep(0.002)
    committed_while_coming = bool(told)
    rec.wait()
    rec.close()
    assert committed_while_coming, f"no commit while {e} epochs were finished, one every 2 ms"
    assert told == list(range(e))
    assert [ln["epoch"] for ln in read_json_lines(tmp_path / recorder.HISTORY, e)] == told


def test_the_epoch_commit_writes_a_sealed_bag_before_it_is_finished(tmp_path, monkeypatch):
    """The ``finished`` step comes after the sealed bag's ``write``, the rename after it."""
    from cpi2_ros.bags import EpochBagWriter, bag_summary
    from cpi2_ros.graph import run_files

    (tmp_path / "bags").mkdir()
    bag = EpochBagWriter(tmp_path / "bags" / "epoch_0000.mcap", {"epoch": 0})
    bag.add_topic("/a", "std_msgs/msg/Float64")
    bag.write("/a", b"\x00\x01\x00\x00" + bytes(8), 5)
    seen = []

    def done(self, step, epoch):
        seen.append((step, sorted(p.name for p in (tmp_path / "bags").iterdir())))
        if step == "finished":
            seen.append(bag_summary(bag.partial_path)["metadata"]["cpi2_status"]["complete"])

    monkeypatch.setattr(run_files.EpochCommit, "_done", done)
    run_files.EpochCommit(tmp_path)(0, bag.seal(), '{"epoch": 0}\n', '{"epoch": 0}')
    assert seen[:3] == [
        ("finished", ["epoch_0000.mcap.partial"]),
        "true",
        ("bag", ["epoch_0000.mcap"]),
    ]


def test_a_bag_written_early_that_fails_stops_its_commit_in_order(tmp_path, monkeypatch):
    """The writer thread writes a sealed bag as it comes in; its error comes from the commit.

    Nothing of that epoch's commit after the bag is done: no history line, no checkpoint.
    """
    import cpi2_ros.graph.recorder as recorder
    from cpi2_ros.bags import EpochBagWriter
    from cpi2_ros.graph.run_files import CHECKPOINT, HISTORY

    rec = recorder.EpochRecorder(tmp_path, {"algorithm": "cpi2"})
    rec.open(0, [("/a", "std_msgs/msg/Float64", "reliable")])
    rec.write(0, [("/a", b"\x00\x01\x00\x00" + bytes(8), 5)])
    monkeypatch.setattr(
        EpochBagWriter, "_write_held", lambda self: (_ for _ in ()).throw(OSError("disk full"))
    )
    rec.finish(0, [], {}, '{"epoch": 0}\n', '{"epoch": 0}')
    with pytest.raises(OSError, match="disk full"):
        rec.wait()
    assert not (tmp_path / HISTORY).exists() and not (tmp_path / CHECKPOINT).exists()
    assert not (tmp_path / "bags" / "epoch_0000.mcap").exists()
    rec.close()


def test_state_json_is_the_text_of_json_dumps_of_encode_state():
    from cpi2_ros.graph.run_files import state_json

    rng = np.random.default_rng(5)
    state = {
        "mean": rng.normal(size=(1, 50)),
        "reuse_cost": rng.normal(size=(1, 5, 250)),
        "transposed": np.arange(12.0).reshape(3, 4).T,  # not C-contiguous
        "big_endian": np.arange(4, dtype=">i4"),
        "mask": np.array([True, False]),
        "objects": np.array(["x", None], dtype=object),
        "scalars": [1, 2.5, None, "a\"b", True, 2**70, float("nan"), np.float32(0.5)],
        "tuple": (np.uint16(3), np.zeros((0, 2))),
        1: "an int key",
        "rng": np.random.default_rng(0).bit_generator.state,
    }
    for value in (state, state["scalars"], {"nested": state}, [], {}, 3, "s"):
        assert state_json(value) == json.dumps(encode_state(value))
    assert decode_state(json.loads(state_json(state)))["reuse_cost"].tobytes() == (
        state["reuse_cost"].tobytes()
    )


def _session(epochs: int):
    from types import SimpleNamespace

    ev = SimpleNamespace(
        eval_rollouts=[5 * e for e in range(epochs)],
        noiseless_cost=[np.array([1.5 / (e + 1)]) for e in range(epochs)],
        success=[np.array([e % 2 == 0]) for e in range(epochs)],
        errors=[np.array([0.25 * e]) for e in range(epochs)],
    )
    return SimpleNamespace(
        evaluations=ev, mean_history=[np.full((1, 3), float(e)) for e in range(epochs)]
    )


def test_epoch_files_are_json_dumps_of_the_line_and_checkpoint():
    from cpi2_ros.graph.recorder import EpochTexts
    from cpi2_ros.graph.run_files import epoch_checkpoint, epoch_files

    session = _session(3)
    snapshot = {"mean": np.arange(3.0)[None], "n_updates": 2, "rng": {"state": 2**80}}
    settings = {"task": {"name": "via-points"}, "plant": {"dt": 0.01}}
    extra = {"next_rollout_id": 17, "t_floor": 99, "stats": {"steps": 4}, "settings": settings}
    texts = EpochTexts()
    line, checkpoint = epoch_files(session, 2, snapshot, extra, texts)
    ev = session.evaluations
    assert (
        line
        == json.dumps(
            {
                "epoch": 2,
                "eval_rollouts": 10,
                "noiseless_cost": [0.5],
                "success": [True],
                "errors": [0.5],
                "mean": [[2.0, 2.0, 2.0]],
            }
        )
        + "\n"
        and ev.eval_rollouts[-1] == 10
    )
    want = {
        "epoch": 2,
        "next_rollout_id": 17,
        "t_floor": 99,
        "learner": encode_state(snapshot),
        "history_lines": 3,
        "stats": {"steps": 4},
        "settings": settings,
    }
    assert checkpoint == json.dumps(want)
    assert epoch_files(session, 2, snapshot, extra)[1] == checkpoint  # without texts the same
    lazy = epoch_checkpoint(session, 2, snapshot, extra, EpochTexts())
    assert lazy() == checkpoint and lazy() is lazy()  # made once, when first asked for
    # settings changed in place: the kept text is not used
    settings["plant"]["dt"] = 0.02
    assert json.loads(epoch_files(session, 2, snapshot, extra, texts)[1])["settings"] == {
        "task": {"name": "via-points"},
        "plant": {"dt": 0.02},
    }
    with pytest.raises(ValueError, match="'epoch'"):
        epoch_files(session, 2, snapshot, {**extra, "epoch": 3}, texts)


def test_the_recorder_commits_every_epoch_finished_while_a_commit_is_queued(tmp_path):
    """Epochs finished while a commit is on its way go with it: one task, every epoch."""
    import cpi2_ros.graph.recorder as recorder
    from cpi2_ros.graph.run_files import CHECKPOINT, HISTORY

    rec = recorder.EpochRecorder(tmp_path, {"algorithm": "cpi2"})
    submitted, told = [], []
    submit = rec.files.submit
    rec.files.submit = lambda fn, *a: (submitted.append(fn), submit(fn, *a))
    for e in range(5):
        rec.finish(
            e, [], {}, f'{{"epoch": {e}}}\n', f'{{"epoch": {e}}}', lambda e=e: told.append(e)
        )
    rec.wait()
    rec.finish(5, [], {}, '{"epoch": 5}\n', '{"epoch": 5}', lambda: told.append(5))
    rec.wait()
    assert told == list(range(6)) and 2 <= len(submitted) <= 6
    assert [ln["epoch"] for ln in read_json_lines(tmp_path / HISTORY, 6)] == told
    assert json.loads((tmp_path / CHECKPOINT).read_text()) == {"epoch": 5}
    rec.close()
