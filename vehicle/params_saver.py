"""Coalesced, off-loop saving of params files: one saver thread for any number of vehicles.

Why a thread: an fsync costs milliseconds, and a QGC bulk upload to a swarm
sets thousands of parameters within a second. The loop thread only marks a
vehicle dirty (a dict store and a notify, about a microsecond); the saver waits
``interval_s`` after the first change, so a burst of sets becomes one atomic
write per vehicle, and writes every dirty vehicle's file off the loop. A kill at
any instant loses at most the changes of the last interval; the file on disk
is always whole (:func:`vehicle.params_file.write_atomic`).

``close()`` (a clean exit) stops the thread and writes whatever is still dirty.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from vehicle.params import ParameterStore
from vehicle.params_file import ParamsFile

DEFAULT_INTERVAL_S = 0.5


@dataclass(slots=True)
class SaverStats:
    saves: int = 0
    failures: int = 0
    total_save_s: float = 0.0
    max_save_s: float = 0.0
    batches: int = 0

    def summary(self) -> str:
        mean_ms = 1e3 * self.total_save_s / self.saves if self.saves else 0.0
        return (f"params saves={self.saves} in {self.batches} batches, mean {mean_ms:.2f} ms, "
                f"max {1e3 * self.max_save_s:.2f} ms, failures={self.failures}")


@dataclass(eq=False, slots=True)
class _Entry:
    store: ParameterStore
    file: ParamsFile
    last_written: dict[str, float] | None = None
    failing: bool = False


@dataclass(eq=False, slots=True)
class _Storage:
    """The ParamStorage a store is given: reads its file, asks the saver to save."""

    saver: ParamsSaver
    entry: _Entry

    def read(self) -> dict[str, float]:
        return dict(self.entry.file.read().values)

    def request_save(self, *, now: bool = False) -> None:
        self.saver._mark(self.entry, force=True, now=now)


@dataclass(eq=False)
class ParamsSaver:
    interval_s: float = DEFAULT_INTERVAL_S
    log: Callable[[str], None] = field(default=lambda text: print(text, file=sys.stderr, flush=True))

    def __post_init__(self) -> None:
        if not self.interval_s >= 0:
            raise ValueError(f"interval_s must be >= 0, got {self.interval_s}")
        self.stats = SaverStats()
        self._cond = threading.Condition()
        self._dirty: dict[int, tuple[_Entry, bool]] = {}      # id(entry) -> (entry, forced)
        self._now = False
        self._closing = False
        self._entries: list[_Entry] = []
        self._thread: threading.Thread | None = None

    def attach(self, store: ParameterStore, file: ParamsFile, *, written: bool = False) -> None:
        """Save ``store`` to ``file`` after every accepted set; give the store its storage.
        ``written``: the file already holds ``store.persisted()`` (just loaded)."""
        entry = _Entry(store, file, last_written=store.persisted() if written else None)
        self._entries.append(entry)
        store.storage = _Storage(self, entry)
        store.subscribe(lambda name: self._mark(entry))
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="params-saver", daemon=True)
            self._thread.start()

    # ---- loop thread -------------------------------------------------------

    def _mark(self, entry: _Entry, *, force: bool = False, now: bool = False) -> None:
        with self._cond:
            previous = self._dirty.get(id(entry))
            self._dirty[id(entry)] = (entry, force or (previous is not None and previous[1]))
            if now:
                self._now = True
            if previous is None or now:
                self._cond.notify()

    # ---- saver thread ------------------------------------------------------

    def _run(self) -> None:
        cond = self._cond
        while True:
            with cond:
                while not self._dirty and not self._closing:
                    cond.wait()
                if self._closing:
                    return
                deadline = time.monotonic() + self.interval_s
                while not self._now and not self._closing:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    cond.wait(remaining)
                if self._closing:
                    return          # close() writes what is left, on its own thread
                batch, self._dirty, self._now = self._dirty, {}, False
            self._save_batch(batch)

    def _save_batch(self, batch: dict[int, tuple[_Entry, bool]]) -> None:
        self.stats.batches += 1
        for entry, forced in batch.values():
            values = entry.store.persisted()
            if not forced and values == entry.last_written:
                continue
            t0 = time.perf_counter()
            try:
                entry.file.write(values)
            except OSError as exc:
                self.stats.failures += 1
                if not entry.failing:
                    self.log(f"params: cannot save {entry.file.path}: {exc.strerror or exc}; will retry")
                entry.failing = True
                with self._cond:          # retry at the next interval
                    self._dirty.setdefault(id(entry), (entry, True))
                continue
            dt = time.perf_counter() - t0
            if entry.failing:
                self.log(f"params: saved {entry.file.path} again")
            entry.failing = False
            entry.last_written = values
            self.stats.saves += 1
            self.stats.total_save_s += dt
            self.stats.max_save_s = max(self.stats.max_save_s, dt)

    def flush(self) -> None:
        """Write every dirty vehicle now, on the caller's thread (tests, close)."""
        with self._cond:
            batch, self._dirty, self._now = self._dirty, {}, False
        if batch:
            self._save_batch(batch)

    def close(self) -> None:
        """Stop the thread and write the last values (a clean exit loses nothing)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self.flush()
        # a failed save is retried once more here; after that it is reported, not hidden
        with self._cond:
            left = dict(self._dirty)
            self._dirty.clear()
        if left:
            self._save_batch(left)
            for entry, _ in self._dirty.values():
                self.log(f"params: {entry.file.path} not saved at exit")
