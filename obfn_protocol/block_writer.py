"""The writer thread of the onboard logs (`autopilot.loop.RecordLog`, `obfn_protocol.dataflash.
DataFlashLog`): the loop hands full blocks over a queue, this thread encodes and appends them to
the file in order and gives each block back for reuse, so the loop never waits for the disk.
A write that fails (a full disk, a bad value) is kept in `error` and never stops the vehicle."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import BinaryIO, Generic, TypeVar

Item = TypeVar("Item")


class BlockWriter(Generic[Item]):
    """`put(item)` from the loop; `rows(item)`, `encode(item)` (its bytes) and `recycle(item)` run
    on the writer thread, in the order the items were put (its rows count as written even when the
    write fails)."""

    def __init__(
        self,
        file: BinaryIO,
        name: str,
        encode: Callable[[Item], bytes],
        rows: Callable[[Item], int],
        recycle: Callable[[Item], None],
    ) -> None:
        self._file = file
        self._encode = encode
        self._rows = rows
        self._recycle = recycle
        self._full: queue.SimpleQueue[Item | None] = queue.SimpleQueue()
        self._written = threading.Condition()
        self.written_rows = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item: Item) -> None:
        self._full.put(item)

    def _run(self) -> None:
        while True:
            item = self._full.get()
            if item is None:
                return
            n = self._rows(item)
            try:
                self._file.write(self._encode(item))
                self._file.flush()
            except Exception as exc:  # a full disk (or a bad value) must not stop the vehicle
                self.error = exc
            with self._written:
                self.written_rows += n
                self._written.notify_all()
            self._recycle(item)

    def wait_written(self, rows: int, timeout: float) -> bool:
        """Block until at least `rows` rows are in the file (not for the loop: tools and tests)."""
        with self._written:
            return self._written.wait_for(lambda: self.written_rows >= rows, timeout)

    def close(self, timeout: float = 5.0) -> None:
        """Write what was put, stop the thread and close the file."""
        self._full.put(None)
        self._thread.join(timeout=timeout)
        self._file.close()
