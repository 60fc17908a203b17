"""The flight recorder's disk side: a writer thread, rotating files, a bounded budget.

:meth:`RecordingWriter.submit` is called on the event loop's thread (from the core's tick)
and never waits: the chunk goes on a queue unless more than ``max_pending_bytes`` are already
waiting, in which case it is dropped and counted (a stalled flash card costs recording, never
a control tick). The writer thread only does system calls (``os.write``, ``open``,
``unlink``), which release the GIL: it does no packing or other Python work that could hold
the GIL when a tick is due.

Files are ``<directory>/racbotd-<YYYYmmdd-HHMMSS>-<run>-<index>.rec``, mode 0640. When a
new file opens, the oldest ``*.rec`` files of the directory (any run) are deleted until
the directory's recordings fit ``max_total_bytes``.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass

from racbotd.flight.format import FILE_SUFFIX
from racbotd.flight.recorder import Chunk

__all__ = ["RecordingWriter", "WriterStats", "default_directory"]

log = logging.getLogger("racbotd.recorder")

CLOSE_TIMEOUT_S = 2.0
"""How long :meth:`RecordingWriter.close` waits for the thread to write what is queued."""


def default_directory(environ: dict[str, str] | None = None) -> str:
    """Where recordings go when ``recorder.directory`` is empty (see its description)."""
    env = os.environ if environ is None else environ
    if env.get("STATE_DIRECTORY"):
        return os.path.join(env["STATE_DIRECTORY"].split(":")[0], "recordings")
    state_home = env.get("XDG_STATE_HOME") or os.path.join(
        env.get("HOME") or os.path.expanduser("~"), ".local", "state"
    )
    return os.path.join(state_home, "racbotd", "recordings")


@dataclass
class WriterStats:
    """What the writer did (reported in Status as ``recorder_*`` counters)."""

    bytes_written: int = 0
    files_opened: int = 0
    files_deleted: int = 0
    chunks_dropped: int = 0
    bytes_dropped: int = 0
    write_errors: int = 0


class RecordingWriter:
    """Writes :data:`Chunk` s to rotating files in a thread (see the module docstring).

    Args:
        directory: created if missing (mode 0750).
        run_id: the recorder's run id (in the file names).
        max_file_bytes: the size a file grows to (room kept for it in the budget).
        max_total_bytes: budget of the directory's ``*.rec`` files.
        max_pending_bytes: queued bytes beyond which a chunk is dropped.
    """

    def __init__(
        self,
        directory: str,
        run_id: str,
        max_file_bytes: int,
        max_total_bytes: int,
        max_pending_bytes: int,
    ) -> None:
        os.makedirs(directory, mode=0o750, exist_ok=True)
        if not os.access(directory, os.W_OK | os.X_OK):
            raise PermissionError(errno.EACCES, "not writable by this user", directory)
        self.directory = directory
        self.run_id = run_id
        self.stats = WriterStats()
        self.current_path: str | None = None
        self._stamp = time.strftime("%Y%m%d-%H%M%S")
        # Files of earlier runs and earlier files of this one share what the current file
        # does not need (it grows to about max_file_bytes plus one chunk).
        self._budget_others = max(max_total_bytes - max_file_bytes, 0)
        self._max_pending = max_pending_bytes
        self._pending = 0
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[Chunk | None] = queue.SimpleQueue()
        self._fd: int | None = None
        self._fd_index = -1
        self._dropped_since_check = False
        self._thread = threading.Thread(target=self._run, name="racbotd-recorder", daemon=True)
        self._thread.start()

    # --- loop side -----------------------------------------------------------------------------
    def submit(self, chunk: Chunk) -> None:
        """Queue a chunk for the disk, or drop and count it if too much is waiting."""
        size = len(chunk[1])
        with self._lock:
            if self._pending + size > self._max_pending:
                self.stats.chunks_dropped += 1
                self.stats.bytes_dropped += size
                self._dropped_since_check = True
                return
            self._pending += size
        self._queue.put(chunk)

    def take_dropped(self) -> bool:
        """True once after data was dropped (the recorder then starts a new file)."""
        with self._lock:
            dropped, self._dropped_since_check = self._dropped_since_check, False
        return dropped

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Write what is queued (bounded wait), close the file, stop the thread."""
        self._queue.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("recorder: the disk did not take the last data within %.1f s", timeout_s)

    # --- thread side ----------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            chunk = self._queue.get()
            if chunk is None:
                break
            index, data = chunk
            with self._lock:
                self._pending -= len(data)
            try:
                if index != self._fd_index:
                    self._open(index)
                self._write(data)
            except OSError as exc:
                self.stats.write_errors += 1
                if self.stats.write_errors == 1 or self.stats.write_errors % 1000 == 0:
                    log.error("recorder: writing %s failed: %s", self.current_path, exc)
        self._close_file()

    def _open(self, index: int) -> None:
        self._close_file()
        name = f"racbotd-{self._stamp}-{self.run_id}-{index:04d}{FILE_SUFFIX}"
        path = os.path.join(self.directory, name)
        self._fd_index = index
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o640)
        self.current_path = path
        self.stats.files_opened += 1
        self._enforce_budget(keep=path)

    def _write(self, data: bytes) -> None:
        if self._fd is None:
            return
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
            self.stats.bytes_written += written

    def _close_file(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            finally:
                self._fd = None

    def _enforce_budget(self, keep: str) -> None:
        """Delete the oldest recordings until the directory fits the budget, with room for
        one more file being written (``keep`` is never deleted)."""
        files: list[tuple[float, str, int]] = []
        for entry in os.scandir(self.directory):
            if entry.name.endswith(FILE_SUFFIX) and entry.is_file() and entry.path != keep:
                st = entry.stat()
                files.append((st.st_mtime, entry.path, st.st_size))
        files.sort()
        total = sum(size for _, _, size in files)
        for _, path, size in files:
            if total <= self._budget_others:
                break
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            total -= size
            self.stats.files_deleted += 1
