"""Dynamic batching for the action server: concurrent requests share one call of the compiled sampler.

    batcher = Batcher(policy, BatchConfig(window_ms=5, max_batch=16))
    batcher.warmup(steps=(10,))                      # compiles batch sizes 1, 2, 4, 8, 16 now, not on a request
    actions, info = batcher.submit(obs, steps=10).result()

Each request is preprocessed in its caller's thread (the server's worker threads, so image resizing and
tokenization run in parallel), then queued. One worker thread takes the first queued request, waits up to
`window_ms` for more (or until `max_batch`), and samples the batch in one call, padded to the next power of two
so at most log2(max_batch) + 1 executables exist per step count (batch 1 is the lock path's plain sampler, which
draws what the keyed one draws). The window opens only under traffic (another request arriving or queued, or the
previous batch held several), so a lone client waits for nobody. Past the
window it keeps waiting, up to `hold_ms` after the first request, while requests that already arrived are still
being read, decoded or preprocessed (`arrival()`): closed-loop clients all come back right after a batch, and
without the hold the batch would close on whichever got through preprocessing first. Requests asking for
different `steps` in one window are sampled in separate calls.

Noise: every request gets its own PRNG key, `jax.random.key(seed)` when it names a seed, else the next key of
the policy's stream; the keyed sampler draws each sample's noise from its key alone, so a request's actions do
not depend on what it was batched with, and a lone request draws exactly what `Policy.predict` would.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from xvla_jax import policy as _policy

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """When the batching worker stops waiting for more requests."""

    window_ms: float = 5.0  # after the first request of a batch arrives, wait at most this long for more
    max_batch: int = 16  # sample at once at most this many requests
    hold_ms: float = 25.0  # ... and up to this long for requests already arrived but still being preprocessed

    def __post_init__(self):
        if self.window_ms < 0 or self.max_batch < 1 or self.hold_ms < self.window_ms:
            raise ValueError(
                f"BatchConfig: window_ms ({self.window_ms}) must be >= 0, max_batch ({self.max_batch}) >= 1 and "
                f"hold_ms ({self.hold_ms}) >= window_ms"
            )

    @property
    def buckets(self) -> tuple[int, ...]:
        """Compiled batch sizes: powers of two up to the first one >= max_batch."""
        out = [1]
        while out[-1] < self.max_batch:
            out.append(out[-1] * 2)
        return tuple(out)

    def bucket(self, n: int) -> int:
        return next(b for b in self.buckets if b >= n)


@dataclasses.dataclass
class _Request:
    obs: Any  # a batch-1 host `Observation`
    domain: _policy.Domain
    steps: int
    key_data: np.ndarray  # the request's PRNG key as host data (`jax.random.key_data`): a batch wraps them at once
    future: concurrent.futures.Future
    preprocess_ms: float
    t_queued: float = 0.0


class Arrival:
    """A request between its arrival and its queueing (body read, decode, preprocess); `done()` is idempotent."""

    def __init__(self, batcher: Batcher):
        self._batcher, self._open = batcher, True
        batcher._count(+1)

    def done(self) -> None:
        if self._open:
            self._open = False
            self._batcher._count(-1)


class Batcher:
    """The queue and the worker thread; `submit` is thread-safe, everything else runs in the worker."""

    def __init__(self, policy: _policy.Policy, config: BatchConfig = BatchConfig()):
        self.policy, self.config = policy, config
        self._queue: queue.Queue[_Request | None] = queue.Queue()
        self._stream_lock = threading.Lock()  # the policy's noise stream advances once per unseeded request
        self._incoming = 0  # requests between arrival and queueing (decode, preprocess), under _count_lock
        self._count_lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="xvla-batcher", daemon=True)
        self._closed = False
        self.batch_sizes: list[int] = []  # requests per sampler call (the benchmark reads it)
        self._last_batch = 0  # size of the previous batch (the worker's only state across batches)
        self._key_impl = None  # the PRNG implementation of the request keys (the policy's)
        self._thread.start()

    def warmup(self, steps: tuple[int, ...] = (10,)) -> None:
        """Compile (and run once) the keyed sampler for every bucket and step count."""
        for n in steps:
            for b in self.config.buckets:
                t = time.perf_counter()
                self.policy.warmup(n, b, keyed=b > 1)  # batch 1 runs the plain sampler (see `_run`)
                log.info("batcher: warmed steps=%d batch=%d in %.1fs", n, b, time.perf_counter() - t)

    def arrival(self) -> Arrival:
        """Count a request as arrived until `done()`: an open batch waits (up to `hold_ms`) for it meanwhile."""
        return Arrival(self)

    @contextlib.contextmanager
    def incoming(self):
        """`arrival()` as a context manager."""
        a = self.arrival()
        try:
            yield
        finally:
            a.done()

    def _count(self, delta: int) -> None:
        with self._count_lock:
            self._incoming += delta

    def submit(
        self, observation: Mapping[str, Any], *, steps: int = 10, seed: int | None = None
    ) -> concurrent.futures.Future:
        """Preprocess `observation` here and queue it → a future of (actions [t, a_domain], info dict).

        Raises `PolicyInputError` at once for an observation the policy cannot use.
        """
        if self._closed:
            raise RuntimeError("Batcher.submit: the batcher is closed")
        with self.incoming():
            t0 = time.perf_counter()
            obs, doms = self.policy.preprocess([observation])
            if seed is not None:
                key = jax.random.key(int(seed))
            else:
                with self._stream_lock:
                    key = self.policy.next_rng()
            self._key_impl = jax.random.key_impl(key)
            data = np.asarray(jax.random.key_data(key))
            ms = 1e3 * (time.perf_counter() - t0)
            req = _Request(obs, doms[0], int(steps), data, concurrent.futures.Future(), ms, time.perf_counter())
            self._queue.put(req)
        return req.future

    def close(self, timeout: float = 10.0) -> None:
        """Stop the worker after the queued requests."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
            self._thread.join(timeout)

    # -- worker --
    def _loop(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch, stop = [first], False
            t_first = time.perf_counter()
            # A lone client (nothing else arriving, the last batch a single request) is not kept waiting for
            # company that is not coming: the window opens only when there is traffic to batch.
            busy = self._incoming > 0 or not self._queue.empty() or self._last_batch > 1
            window = self.config.window_ms / 1e3 if busy else 0.0
            deadline, hold = t_first + window, t_first + self.config.hold_ms / 1e3
            while len(batch) < self.config.max_batch:
                now = time.perf_counter()
                if now >= deadline and (self._incoming == 0 or now >= hold):
                    break
                try:  # past the window: poll while arrived requests are still being preprocessed
                    item = self._queue.get(timeout=deadline - now if now < deadline else 5e-4)
                except queue.Empty:
                    continue
                if item is None:
                    stop = True
                    break
                batch.append(item)
            self._last_batch = len(batch)
            for steps in sorted({r.steps for r in batch}):
                self._run([r for r in batch if r.steps == steps], steps)
            if stop:
                return

    def _run(self, reqs: list[_Request], steps: int) -> None:
        t0 = time.perf_counter()
        try:
            n, b = len(reqs), self.config.bucket(len(reqs))
            obs = jax.tree.map(
                lambda *xs: np.concatenate(xs + (np.zeros((b - n,) + xs[0].shape[1:], xs[0].dtype),)),
                *[r.obs for r in reqs],
            )  # padded rows: zero inputs, sliced off below
            # One host→device wrap per batch (stacking n key arrays with jnp costs ~30x more on CPU).
            data = np.stack([r.key_data for r in reqs] + [np.zeros_like(reqs[0].key_data)] * (b - n))
            keys = jax.random.wrap_key_data(data, impl=self._key_impl)
            if b == 1:  # the plain batch-1 sampler draws exactly what the keyed one draws: one executable less
                raw = self.policy.sample(obs, num_steps=steps, rng=keys[0])
            else:
                raw = self.policy.sample_keyed(obs, keys, num_steps=steps)[:n]
            actions = self.policy.postprocess(raw, [r.domain for r in reqs])
        except Exception as e:
            for r in reqs:
                r.future.set_exception(e)
            return
        sample_ms = 1e3 * (time.perf_counter() - t0)
        self.batch_sizes.append(n)
        for r, a in zip(reqs, actions):
            r.future.set_result(
                (
                    a,
                    {
                        "preprocess_ms": r.preprocess_ms,
                        "queue_ms": 1e3 * (t0 - r.t_queued),
                        "sample_ms": sample_ms,
                        "batch": n,
                        "bucket": b,
                    },
                )
            )
