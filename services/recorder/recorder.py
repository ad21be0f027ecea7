"""The recording pipeline: Zenoh callback → queue → one writer thread → MCAP.

The Zenoh callback only stamps the receive time and enqueues the sample (it never blocks the
network thread on disk I/O); the writer thread turns samples into MCAP records
(:class:`services.recorder.mcapfile.BusMcapWriter`), closes a chunk and fsyncs at least every
``flush_period_s`` (crash safety), and splits files by size/duration. Nothing is lost silently:
``received = written + excluded + deletes + dropped + rejected + queued``; a full queue counts drops,
and a sample the writer refuses (:class:`ValueError` and kin, before anything reached the file)
counts as rejected — no payload ends the writer thread; only a file error (:class:`OSError`) does.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from services.recorder.mcapfile import BusMcapWriter

log = logging.getLogger("hpr.recorder")
_STOP = object()


@dataclass
class Counts:
    received: int
    written: int
    flushed: int
    dropped: int
    excluded: int
    deletes: int
    queued: int
    raw: int
    schemaless: int
    seq_gaps: int
    files: int
    bytes: int
    rejected: int = 0
    bad_stamps: int = 0
    overflow: int = 0

    def as_counters(self) -> dict[str, int]:
        return dict(self.__dict__)


# Decisions cached per concrete key; past this many keys the cache starts again (a key flood must
# not grow memory without bound; the regular keys of a robot are a few dozen).
KEY_CACHE_MAX = 100_000


class KeyFilter:
    """Exclude key expressions, decided once per concrete key (cached, bounded)."""

    def __init__(self, exclude: list[str]) -> None:
        self._exclude = [zenoh.KeyExpr(e) for e in exclude]
        self._cache: dict[str, bool] = {}

    def excluded(self, key: str) -> bool:
        if not self._exclude:
            return False
        hit = self._cache.get(key)
        if hit is None:
            ke = zenoh.KeyExpr(key)
            hit = any(ex.intersects(ke) for ex in self._exclude)
            if len(self._cache) >= KEY_CACHE_MAX:
                self._cache.clear()
            self._cache[key] = hit
        return hit


def minimal_exprs(exprs: list[str]) -> list[str]:
    """``exprs`` without those another one already includes (``hpr/r1/**`` inside ``hpr/**``)."""
    kes = [zenoh.KeyExpr(e) for e in dict.fromkeys(exprs)]
    out = []
    for i, ke in enumerate(kes):
        if not any(j != i and other.includes(ke) and not (ke.includes(other) and j > i)
                   for j, other in enumerate(kes)):
            out.append(str(ke))
    return out


class Recorder:
    """Owns the queue and the writer thread; feed it with :meth:`on_sample` (a Zenoh callback)."""

    def __init__(self, writer: BusMcapWriter, *, exclude: list[str] | None = None, flush_period_s: float = 0.5,
                 max_queue: int = 200_000) -> None:
        if flush_period_s <= 0 or flush_period_s > 1.0:
            raise ValueError(f"flush_period_s {flush_period_s} must be in (0, 1] s (crash safety: ≤ 1 s lost)")
        self.writer = writer
        self.filter = KeyFilter(exclude or [])
        self.flush_period_s = flush_period_s
        self.max_queue = max_queue
        self.error: str = ""
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._dequeued = 0
        self._dropped = 0
        self._excluded = 0
        self._deletes = 0
        self._rejected = 0
        self.last_reject = ""
        self._drop_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._subs: list[Any] = []
        self._stopped = False

    # --- Zenoh side ------------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: receive time + enqueue, nothing else. A sample still delivered after
        :meth:`stop` (zenoh-python's callback thread may hold one past the undeclare) came after the
        recording ended: not counted, not written."""
        if self._stopped:
            return
        if self._q.qsize() >= self.max_queue:
            with self._drop_lock:
                self._dropped += 1
            return
        self._q.put((time.time_ns(), sample))

    def subscribe(self, session: zenoh.Session, key_exprs: list[str]) -> list[str]:
        """One raw subscriber per expression; expressions inside another are dropped (no duplicates)."""
        chosen = minimal_exprs(key_exprs)
        for i, expr in enumerate(chosen):
            earlier = [zenoh.KeyExpr(e) for e in chosen[:i] if zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(expr))]
            callback = self.on_sample if not earlier else self._skip_if_matched(earlier)
            self._subs.append(session.declare_subscriber(expr, callback))
        return chosen

    def _skip_if_matched(self, earlier: list[zenoh.KeyExpr]):
        """Callback for an expression overlapping earlier ones: their subscribers already get those keys."""
        seen: dict[str, bool] = {}

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            dup = seen.get(key)
            if dup is None:
                ke = zenoh.KeyExpr(key)
                dup = any(e.includes(ke) for e in earlier)
                if len(seen) >= KEY_CACHE_MAX:
                    seen.clear()
                seen[key] = dup
            if not dup:
                self.on_sample(sample)

        return on_sample

    # --- lifecycle -------------------------------------------------------------------------
    def start(self) -> Recorder:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 30.0) -> Counts:
        """Undeclare the subscribers, write what is queued, close the file(s)."""
        if not self._stopped:
            self._stopped = True
            for sub in self._subs:
                try:
                    sub.undeclare()
                except Exception:  # the session may already be closed
                    pass
            self._subs.clear()
            self._q.put(_STOP)
            if self._thread.is_alive():
                self._thread.join(timeout_s)
            if self._thread.is_alive():
                self.error = self.error or f"writer thread did not finish within {timeout_s} s"
        return self.counts()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def counts(self) -> Counts:
        """Counters (exact once stopped; while running the writer thread may be one sample ahead)."""
        # once stopped and drained, what is left arrived after the recording ended (on_sample)
        queued = 0 if self._stopped and not self._thread.is_alive() else self._q.qsize()
        st = self.writer.stats
        return Counts(received=self._dequeued + self._dropped + queued, written=st.written, flushed=st.flushed,
                      dropped=self._dropped,
                      excluded=self._excluded, deletes=self._deletes, queued=queued, raw=st.raw,
                      schemaless=st.schemaless, seq_gaps=st.seq_gaps, files=st.files, bytes=self.writer.size,
                      rejected=self._rejected, bad_stamps=st.bad_stamps, overflow=st.overflow)

    # --- writer thread ---------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # disk full, permission… : reported by the service, never silent
            self.error = f"writing {self.writer.path}: {type(exc).__name__}: {exc}"
            if isinstance(exc, OSError):
                log.error("%s", self.error)
            else:
                log.exception("writer thread failed")
            # Keep counting what arrives so the diagnostics show the loss.
            while True:
                item = self._q.get()
                if item is _STOP:
                    break
                self._dequeued += 1
                with self._drop_lock:
                    self._dropped += 1
            return
        finally:
            try:
                self.writer.close()
            except Exception as exc:
                self.error = self.error or f"closing {self.writer.path}: {exc}"

    def _loop(self) -> None:
        q = self._q
        writer = self.writer
        period = self.flush_period_s
        next_flush = time.monotonic() + period
        excluded = self.filter.excluded
        put = zenoh.SampleKind.PUT
        while True:
            timeout = next_flush - time.monotonic()
            try:
                item = q.get(timeout=timeout) if timeout > 0 else q.get_nowait()
            except queue.Empty:
                item = None
            if item is _STOP:
                # Drain: everything enqueued before stop() is written.
                while True:
                    try:
                        rest = q.get_nowait()
                    except queue.Empty:
                        break
                    if rest is not _STOP:
                        self._handle(rest, writer, excluded, put)
                writer.flush()
                return
            if item is not None:
                self._handle(item, writer, excluded, put)
            if time.monotonic() >= next_flush:
                writer.flush()
                next_flush = time.monotonic() + period

    def _handle(self, item: tuple[int, zenoh.Sample], writer: BusMcapWriter, excluded, put) -> None:
        received, sample = item
        self._dequeued += 1
        key = str(sample.key_expr)
        if sample.kind != put:
            self._deletes += 1
            return
        if excluded(key):
            self._excluded += 1
            return
        try:
            writer.write(key, sample.payload.to_bytes(), str(sample.encoding), received)
        except OSError:
            raise
        except Exception as exc:  # checked before any byte reached the file: count it and go on
            self._rejected += 1
            self.last_reject = f"{key}: {type(exc).__name__}: {exc}"[:200]
