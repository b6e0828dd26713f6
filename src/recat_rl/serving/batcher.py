"""Gather concurrent requests of different sessions into one batched call.

:class:`Batcher` runs on the server's asyncio loop. ``await batcher.submit(item)`` queues one
item (one session's step) and returns its result. A single worker takes the first waiting
item, then waits at most ``max_wait_s`` for more, and stops early once it holds ``max_batch``
items or as many as ``expected()`` says can come (the sessions in an episode: a lone robot is
never made to wait). The batch runs as ``run(items) -> results`` on the loop itself: requests
that arrive meanwhile wait in the socket buffers and form the next batch. (A worker thread would
let the loop read them earlier, at the cost of two thread wake-ups per batch, which on a loaded
machine cost more than that reading: 19 ms p50 measured on 2 shared cores.)
``run`` returns one result per item, in order; a result that is an ``Exception`` is raised to
that item's caller only. If ``run`` itself raises, the exception goes to every item of the
batch.

Examples:
    >>> import asyncio
    >>> calls = []
    >>> def double(items):
    ...     calls.append(len(items))
    ...     return [ValueError("odd") if x % 2 else 2 * x for x in items]
    >>> async def main():
    ...     batcher = Batcher(double, max_batch=8, max_wait_s=0.05, expected=lambda: 3)
    ...     async with batcher:
    ...         return await asyncio.gather(*(batcher.submit(x) for x in (0, 1, 2)),
    ...                                     return_exceptions=True)
    >>> asyncio.run(main()), calls
    ([0, ValueError('odd'), 4], [3])
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence
from typing import Any


class Batcher:
    """Batches ``submit``-ted items into calls of ``run`` (see the module docstring)."""

    def __init__(
        self,
        run: Callable[[Sequence[Any]], Sequence[Any]],
        *,
        max_batch: int,
        max_wait_s: float,
        expected: Callable[[], int] = lambda: 1,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch: expected an int >= 1, got {max_batch}")
        if max_wait_s < 0:
            raise ValueError(f"max_wait_s: expected a number >= 0, got {max_wait_s}")
        self.run, self.max_batch, self.max_wait_s = run, max_batch, max_wait_s
        self.expected = expected
        self._queue: asyncio.Queue | None = None
        self._worker: asyncio.Task | None = None

    async def __aenter__(self) -> Batcher:
        self._queue = asyncio.Queue()
        self._worker = asyncio.create_task(self._work())
        return self

    async def __aexit__(self, *exc) -> None:
        self._worker.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._worker

    async def submit(self, item: Any) -> Any:
        """Queue ``item``; its result once its batch has run (or its exception, raised)."""
        if self._queue is None:
            raise RuntimeError("Batcher.submit: use the batcher inside 'async with batcher:'")
        future = asyncio.get_running_loop().create_future()
        await self._queue.put((item, future))
        return await future

    async def _gather(self) -> list[tuple[Any, asyncio.Future]]:
        loop = asyncio.get_running_loop()
        batch = [await self._queue.get()]
        deadline = loop.time() + self.max_wait_s
        while len(batch) < min(self.max_batch, max(self.expected(), 1)):
            if not self._queue.empty():
                batch.append(self._queue.get_nowait())
                continue
            remaining = deadline - loop.time()
            if remaining <= 0:
                break
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), remaining))
            except asyncio.TimeoutError:  # Python 3.10 raises this one, not TimeoutError
                break
        return batch

    async def _work(self) -> None:
        while True:
            batch = await self._gather()
            live = [(item, fut) for item, fut in batch if not fut.cancelled()]
            if not live:
                continue
            try:
                results = self.run([item for item, _ in live])
            except Exception as err:  # the whole batch failed: every caller hears of it
                results = [err] * len(live)
            for (_, future), result in zip(live, results, strict=True):
                if future.cancelled():
                    continue
                if isinstance(result, Exception):
                    future.set_exception(result)
                else:
                    future.set_result(result)
