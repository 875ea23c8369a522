"""Pair execution back ends and the progress display."""

from __future__ import annotations

import io
import os
import sys

import numpy as np
import pytest

import morphoalign.collection.execution as execution
from morphoalign.collection.execution import PairOptions, Progress, run_pairs, solve_pair
from morphoalign.collection.pairs import all_pairs, medoid, pair_matrices, pending_pairs
from morphoalign.errors import MorphoalignError
from morphoalign.registration.pair import align_pair


def _clouds(n: int = 4, k: int = 10) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    clouds = {}
    for t in range(n):
        c = rng.normal(size=(k, 3)) * [3, 2, 1]
        c -= c.mean(axis=0)
        clouds[f"c{t}"] = c / np.linalg.norm(c)
    return clouds


def test_pairs_are_all_unordered_pairs_once():
    ids = ["b", "a", "d", "c"]
    pairs = all_pairs(ids)
    assert pairs == [("a", "b"), ("a", "c"), ("a", "d"), ("b", "c"), ("b", "d"), ("c", "d")]
    assert pending_pairs(ids, {("a", "c"), ("b", "d")}) == [("a", "b"), ("a", "d"), ("b", "c"), ("c", "d")]


def test_matrices_and_medoid():
    clouds = _clouds()
    options = PairOptions(method="local")
    pairs = {(a, b): solve_pair(clouds, a, b, options) for a, b in all_pairs(clouds)}
    m = pair_matrices(sorted(clouds), pairs)
    assert np.array_equal(m.energies, m.energies.T) and np.array_equal(m.distances, np.sqrt(m.energies))
    brute = min(sorted(clouds), key=lambda i: sum(m.distances[sorted(clouds).index(i)]))
    assert medoid(m.ids, m.distances) == brute
    with pytest.raises(MorphoalignError, match="c0-c1"):
        pair_matrices(sorted(clouds), {k: v for k, v in pairs.items() if k != ("c0", "c1")})


def test_serial_run_solves_each_pair_like_align_pair():
    clouds = _clouds()
    got = {}
    run_pairs(clouds, all_pairs(clouds), PairOptions(method="local"), lambda a, b, r: got.setdefault((a, b), r),
              workers=1)
    assert sorted(got) == all_pairs(clouds)
    for (a, b), r in got.items():
        direct = align_pair(clouds[a], clouds[b], method="local")
        assert r.energy == direct.energy and np.array_equal(r.permutation, direct.permutation)


def test_process_pool_sends_clouds_once_per_worker_and_names_per_task(monkeypatch):
    """The pool's initializer carries the clouds; each task carries two IDs only (and the seed of a pair solved
    again, none here)."""
    recorded = {"init": [], "tasks": []}
    real = execution.ProcessPoolExecutor

    class Recording(real):
        def __init__(self, *args, **kwargs):
            recorded["init"].append(kwargs["initargs"])
            assert kwargs["mp_context"].get_start_method() == "spawn"
            super().__init__(*args, **kwargs)

        def submit(self, fn, *args, **kwargs):
            recorded["tasks"].append(args)
            return super().submit(fn, *args, **kwargs)

    monkeypatch.setattr(execution, "ProcessPoolExecutor", Recording)
    clouds = _clouds()
    got = {}
    run_pairs(clouds, all_pairs(clouds), PairOptions(method="local"), lambda a, b, r: got.setdefault((a, b), r),
              workers=2)
    assert len(recorded["init"]) == 1
    sent_clouds, _ = recorded["init"][0]
    assert all(np.array_equal(sent_clouds[i], clouds[i]) for i in clouds)
    assert sorted(t[:2] for t in recorded["tasks"]) == all_pairs(clouds)
    assert all(len(t) == 3 and all(isinstance(x, str) for x in t[:2]) and t[2] is None for t in recorded["tasks"])
    for (a, b), r in got.items():
        assert r.energy == align_pair(clouds[a], clouds[b], method="local").energy


def test_a_dead_worker_is_a_clear_error(monkeypatch):
    real = execution.ProcessPoolExecutor

    class Dying(real):
        def submit(self, fn, *args, **kwargs):
            return super().submit(os._exit, 1)  # the worker dies as if killed

    monkeypatch.setattr(execution, "ProcessPoolExecutor", Dying)
    clouds = _clouds()
    with pytest.raises(MorphoalignError, match="worker process died.*run the same command again to resume"):
        run_pairs(clouds, all_pairs(clouds), PairOptions(method="local"), lambda a, b, r: None, workers=2)


def test_missing_dask_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # import now raises ImportError
    with pytest.raises(MorphoalignError, match=r"pip install 'morphoalign\[dask\]'"):
        run_pairs(_clouds(), [("c0", "c1")], PairOptions(method="local"), lambda *a: None, scheduler="tcp://x:1")


class _Terminal(io.StringIO):
    def isatty(self):
        return True


class _Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_progress_plain_lines_every_few_seconds_when_not_a_terminal():
    stream, clock = io.StringIO(), _Clock()
    progress = Progress(20, 0, stream=stream, clock=clock, interval=5.0)
    progress.start()
    for _ in range(20):
        clock.now += 1.0  # a pair a second: a line every five pairs, not every pair
        progress.advance()
    progress.close()
    lines = stream.getvalue().splitlines()
    assert lines[0] == "aligning 20 of 20 pairs"
    assert lines[-1] == "20/20 pairs  1.00 pairs/s  ETA 00:00"
    assert "5/20 pairs  1.00 pairs/s  ETA 00:15" in lines
    assert "\r" not in stream.getvalue()
    assert len(lines) == 1 + 4  # at 5, 10, 15 and 20 pairs


def test_progress_bar_with_rate_and_eta_on_a_terminal_resumes_count():
    stream, clock = _Terminal(), _Clock()
    progress = Progress(10, 4, stream=stream, clock=clock)
    progress.start()
    for _ in range(3):
        clock.now += 2.0
        progress.advance()
    text = stream.getvalue()
    assert "7/10" in text and "0.50 pairs/s" in text  # three pairs in six seconds
    assert "ETA 00:06" in text  # three left at half a pair a second
    assert "\x1b[" in text or "\r" in text  # drawn in place
    for _ in range(3):
        clock.now += 2.0
        progress.advance()
    progress.close()
    assert "10/10" in stream.getvalue()


def test_eta_waits_for_the_pairs_after_the_first_which_pays_for_compiling():
    stream, clock = io.StringIO(), _Clock()
    progress = Progress(45, 0, stream=stream, clock=clock, interval=0.0)
    progress.start()
    clock.now += 60.0  # the kernels compile while the first pair is solved
    progress.advance()
    assert progress.eta == "--:--"
    for _ in range(4):
        clock.now += 1.0
        progress.advance()
    # 4 pairs in the 4 s since the first: 40 left at a pair a second, not at 13 s per pair.
    assert progress.eta == "00:40"
    assert stream.getvalue().splitlines()[1].endswith("ETA --:--")


def test_quiet_progress_writes_nothing():
    stream = _Terminal()
    progress = Progress(3, quiet=True, stream=stream)
    progress.start()
    progress.advance(3)
    progress.close()
    assert stream.getvalue() == ""


def test_a_seeded_pair_starts_from_its_seed(monkeypatch):
    """Pairs solved again get their stored rotation as the solver's initial rotation, on every back end."""
    import morphoalign.registration.pair as pair

    seen = {}
    real = pair.align_pair

    def recording(P, Q, **kwargs):
        seen[len(seen)] = kwargs.get("initial_rotation")
        return real(P, Q, **kwargs)

    monkeypatch.setattr(pair, "align_pair", recording)
    clouds = _clouds()
    keys = all_pairs(clouds)[:2]
    seed = np.diag([1.0, -1.0, -1.0])
    run_pairs(clouds, keys, PairOptions(method="local"), lambda *a: None, workers=1, seeds={keys[1]: seed})
    assert seen[0] is None and np.array_equal(seen[1], seed)
