"""Running the pairwise alignments: in-process, on local worker processes, or on a Dask cluster.

Every back end sends the clouds to each worker once (a process-pool
initializer, or one broadcast scatter on Dask) and then only pair names per
task, and hands each finished pair to a callback in the calling process, which
commits it to the results store. Results do not depend on the back end: each
pair is solved by the same deterministic :func:`align_pair` call on the same
arrays.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterable, Mapping, TextIO

import numpy as np

from morphoalign.errors import MorphoalignError, ParameterError
from morphoalign.registration.result import PairAlignment

ResultCallback = Callable[[str, str, PairAlignment], None]


@dataclass(frozen=True)
class PairOptions:
    """Keyword arguments of :func:`morphoalign.registration.pair.align_pair` for every pair."""

    method: str = "qbnb"
    bound: str = "tight"
    rtol: float = 1e-4
    atol: float | None = None
    reflection: bool = True
    time_limit: float | None = None
    #: Fraction of the points matched (``align_pair``'s ``overlap``); 1 is the bijective problem.
    overlap: float = 1.0
    #: ``align_pair``'s ``correspondence``: searched with the rotation, or given by the points' order.
    correspondence: str = "search"

    def kwargs(self) -> dict[str, Any]:
        return asdict(self)


def solve_pair(clouds: Mapping[str, np.ndarray], a: str, b: str, options: PairOptions,
               seed: np.ndarray | None = None) -> PairAlignment:
    """Align ``clouds[a]`` onto ``clouds[b]`` single-threaded, from the rotation ``seed`` when given (a stored
    result being continued under a tighter request; the partial searches start afresh)."""
    from morphoalign.registration.pair import align_pair

    if options.overlap < 1.0 or options.method == "rpm-htb":
        seed = None
    return align_pair(clouds[a], clouds[b], workers=1, initial_rotation=seed, **options.kwargs())


def default_workers() -> int:
    """All cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# -- progress -----------------------------------------------------------------


#: Seconds between two plain progress lines when the output is not a terminal (a log).
PLAIN_INTERVAL = 5.0


#: Pairs that must finish after the first before the time left is estimated (see :attr:`Progress.eta`).
ETA_AFTER = 2


class Progress:
    """Pairs done, rate and ETA on a stream (standard error by default).

    On a terminal, a live bar drawn with :mod:`rich` (pairs done, pairs per
    second, time left), redrawn in place; otherwise a plain line when the
    work starts, every :data:`PLAIN_INTERVAL` seconds and when it ends, so
    logs stay short. ``quiet`` silences both. ``clock`` (seconds,
    monotonic) is for tests.
    """

    def __init__(self, total: int, done: int = 0, *, quiet: bool = False, stream: TextIO | None = None,
                 label: str = "pairs", interval: float = PLAIN_INTERVAL, clock: Callable[[], float] = time.monotonic):
        self.total = int(total)
        self.done = int(done)
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.interval = float(interval)
        self._clock = clock
        self._start_done = self.done
        self._start = clock()
        self._last_line = self._start
        # (pairs done, clock) when the first pair of this run finished: the ETA's origin
        self._first: tuple[int, float] | None = None
        self._bar = None
        try:
            self._tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self._tty = False

    @property
    def rate(self) -> float:
        """Pairs per second solved by this run so far (0 before the first)."""
        elapsed = self._clock() - self._start
        fresh = self.done - self._start_done
        return fresh / elapsed if elapsed > 0 and fresh > 0 else 0.0

    @property
    def eta(self) -> str:
        """Time left, ``"--:--"`` until it can be told.

        The first pairs of a run pay for compiling the kernels (a minute on a
        fresh install) and every worker's start, so the rate is measured from
        the first pair finished on, once :data:`ETA_AFTER` more have finished.
        """
        if self._first is None or self.done - self._first[0] < ETA_AFTER:
            return "--:--"
        elapsed = self._clock() - self._first[1]
        if elapsed <= 0:
            return "--:--"
        return _format_seconds((self.total - self.done) * elapsed / (self.done - self._first[0]))

    def _line(self) -> str:
        return f"{self.done}/{self.total} {self.label}  {self.rate:.2f} {self.label}/s  ETA {self.eta}"

    def start(self) -> None:
        if self.quiet:
            return
        if self._tty:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as Bar

            console = Console(file=self.stream, force_terminal=True)
            self._bar = Bar(TextColumn("aligning"), BarColumn(), MofNCompleteColumn(), TextColumn(self.label),
                            TextColumn("{task.fields[rate]}"), TextColumn("ETA {task.fields[eta]}"),
                            TextColumn("elapsed"), TimeElapsedColumn(), console=console, auto_refresh=False, transient=False,
                            get_time=self._clock)
            self._bar.start()
            self._task = self._bar.add_task("pairs", total=self.total, completed=self.done, rate="", eta=self.eta)
            self._bar.refresh()
            return
        self.stream.write(f"aligning {self.total - self.done} of {self.total} {self.label}\n")
        self.stream.flush()

    def advance(self, n: int = 1) -> None:
        now = self._clock()
        if self._first is None:
            self._first = (self.done + n, now)
        self.done += n
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.update(self._task, advance=n, rate=f"{self.rate:.2f} {self.label}/s", eta=self.eta)
            if self.done >= self.total or now - self._last_line >= 0.1:
                self._bar.refresh()
                self._last_line = now
            return
        if self.done >= self.total or now - self._last_line >= self.interval:
            self.stream.write(self._line() + "\n")
            self.stream.flush()
            self._last_line = now

    def close(self) -> None:
        if self._bar is not None:
            self._bar.refresh()
            self._bar.stop()
            self._bar = None


def _format_seconds(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


# -- back ends ----------------------------------------------------------------


def run_pairs(
    clouds: Mapping[str, np.ndarray],
    pairs: Iterable[tuple[str, str]],
    options: PairOptions,
    on_result: ResultCallback,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Progress | None = None,
    seeds: Mapping[tuple[str, str], np.ndarray] | None = None,
) -> None:
    """Solve every pair and hand each result to ``on_result(a, b, alignment)``.

    Parameters
    ----------
    clouds : mapping of str -> ndarray, shape (k, 3)
        Normalised clouds; sent to each worker once.
    pairs : iterable of (str, str)
        Pairs ``(a, b)`` to align (``clouds[a]`` onto ``clouds[b]``).
    options : PairOptions
    on_result : callable
        Called in this process, once per pair, in completion order.
    workers : int, optional
        Local worker processes (default: all cores). ``1`` solves in this
        process. Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask distributed scheduler (``tcp://host:port``).
    progress : Progress, optional
        Advanced once per finished pair.
    seeds : mapping of (str, str) -> ndarray, shape (3, 3), optional
        Starting rotations of pairs solved again (their stored result): the
        search refines from there instead of from the principal axes.

    Notes
    -----
    At most a few tasks per worker are in flight at once, so memory stays
    ``O(workers)`` whatever the number of pairs (``O(N^2)``).
    """
    seeds = dict(seeds or {})
    pairs = [(a, b, seeds.get((a, b))) for a, b in pairs]
    if not pairs:
        return

    def deliver(a: str, b: str, alignment: PairAlignment) -> None:
        on_result(a, b, alignment)
        if progress is not None:
            progress.advance()

    if scheduler is not None:
        _run_dask(clouds, pairs, options, deliver, scheduler)
        return
    if workers is None:
        workers = default_workers()
    if workers < 1:
        raise ParameterError("workers", f"must be at least 1, not {workers}")
    workers = min(workers, len(pairs))
    if workers == 1:
        for a, b, seed in pairs:
            deliver(a, b, solve_pair(clouds, a, b, options, seed))
        return
    _run_process_pool(clouds, pairs, options, deliver, workers)


# State of a pool worker, set once by the initializer.
_WORKER_CLOUDS: dict[str, np.ndarray] = {}
_WORKER_OPTIONS: PairOptions | None = None


def _initialise_worker(clouds: dict[str, np.ndarray], options: PairOptions) -> None:
    global _WORKER_CLOUDS, _WORKER_OPTIONS
    # Ctrl-C reaches the whole process group: the parent alone handles it
    # (it stops the workers), so that no worker prints a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER_CLOUDS = clouds
    _WORKER_OPTIONS = options


def _stop_workers(executor: ProcessPoolExecutor) -> None:
    """End the pool's worker processes now, without waiting for the pairs they are solving.

    ``ProcessPoolExecutor`` offers no way to do so before Python 3.14
    (``terminate_workers``); its ``_processes`` mapping is the only handle.
    """
    for process in list(getattr(executor, "_processes", {}).values()):
        process.terminate()


def _solve_in_worker(a: str, b: str, seed: np.ndarray | None) -> tuple[str, str, PairAlignment]:
    assert _WORKER_OPTIONS is not None, "worker not initialised"
    return a, b, solve_pair(_WORKER_CLOUDS, a, b, _WORKER_OPTIONS, seed)


def _run_process_pool(
    clouds: Mapping[str, np.ndarray],
    pairs: list[tuple[str, str, np.ndarray | None]],
    options: PairOptions,
    deliver: ResultCallback,
    workers: int,
) -> None:
    # "spawn" starts clean interpreters: forking a parent that already runs
    # numba or BLAS threads can deadlock the child.
    context = multiprocessing.get_context("spawn")
    window = 2 * workers
    todo = iter(pairs)
    executor = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=context,
        initializer=_initialise_worker,
        initargs=(dict(clouds), options),
    )
    try:
        in_flight = set()
        for task in todo:
            in_flight.add(executor.submit(_solve_in_worker, *task))
            if len(in_flight) >= window:
                break
        while in_flight:
            try:
                finished, in_flight = wait(in_flight, return_when=FIRST_COMPLETED)
            except KeyboardInterrupt:
                _stop_workers(executor)
                raise
            for future in finished:
                try:
                    a, b, alignment = future.result()
                except BrokenProcessPool:
                    raise MorphoalignError(
                        "a worker process died (killed, or out of memory); the pairs finished so far are "
                        "stored: run the same command again to resume"
                    ) from None
                deliver(a, b, alignment)
                nxt = next(todo, None)
                if nxt is not None:
                    in_flight.add(executor.submit(_solve_in_worker, *nxt))
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


def _solve_on_dask(payload: dict[str, Any], a: str, b: str, seed: np.ndarray | None) -> tuple[str, str, PairAlignment]:
    return a, b, solve_pair(payload["clouds"], a, b, payload["options"], seed)


def _run_dask(
    clouds: Mapping[str, np.ndarray],
    pairs: list[tuple[str, str, np.ndarray | None]],
    options: PairOptions,
    deliver: ResultCallback,
    address: str,
) -> None:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise MorphoalignError(
            "scheduler: running on a Dask cluster needs dask.distributed, which is not installed; "
            "pip install 'morphoalign[dask]'"
        ) from None
    try:
        client = Client(address, timeout=30, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ParameterError("scheduler", f"cannot connect to {address} ({exc})", usage=False) from None
    try:
        n_workers = max(1, len(client.scheduler_info().get("workers", {})))
        # One broadcast puts the clouds in every worker's memory once; tasks
        # then carry only the pair's names.
        [payload] = client.scatter([{"clouds": dict(clouds), "options": options}], broadcast=True, hash=False)
        window = 2 * n_workers
        todo = iter(pairs)
        first = []
        for task in todo:
            first.append(client.submit(_solve_on_dask, payload, *task, pure=False))
            if len(first) >= window:
                break
        running = as_completed(first, loop=client.loop)
        for future in running:
            deliver(*future.result())
            future.release()
            nxt = next(todo, None)
            if nxt is not None:
                running.add(client.submit(_solve_on_dask, payload, *nxt, pure=False))
    finally:
        client.close()
