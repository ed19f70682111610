"""A server process fed from the bridge's thread without a system call there.

:class:`Feeder` starts ``python -m MODULE ARGS...``, waits for its ``READY``
line, and then owns two helper threads: one that every ``period_s`` takes what
the bridge appended to a bounded deque (:meth:`put`: one ``deque.append``, no
system call, nothing to wait for; when the deque is full the oldest item is
dropped and counted) and writes it to the process's stdin; one that reads the
process's stdout, if it speaks back, and calls ``on_output`` with the bytes.
Both threads spend their time in system calls (which release the interpreter)
and hold it only to serialise a few items: the control loop neither waits for
them nor for the process. Used by :mod:`mavswarm.gcs` and :mod:`mavswarm.view`.
"""

from __future__ import annotations

import collections
import os
import select
import subprocess
import sys
import threading
import time
from typing import Any, Callable

__all__ = ["Feeder", "StartError"]


class StartError(OSError):
    """The process did not start (the message is its ERROR line, or why not)."""


class Feeder:
    """A child process fed with items through a bounded deque and a writer thread.

    Parameters
    ----------
    argv : list of str
        After ``python -m``.
    init : bytes
        Written to the child's stdin before anything else (blocking, once).
    encode : callable
        ``encode(items) -> bytes``: what the writer thread writes for the items it took.
    on_output : callable, optional
        Called on the reader thread with each chunk the child writes after its READY line.
    maxlen : int
        Items held at most; beyond, the oldest are dropped (:attr:`dropped`).
    period_s : float
        How often the writer thread takes what is queued.
    """

    def __init__(self, argv: list[str], init: bytes, encode: Callable[[list], bytes],
                 on_output: Callable[[bytes], None] | None = None, maxlen: int = 4096, period_s: float = 0.01,
                 start_timeout_s: float = 20.0, nice: bool = True):
        self._q: collections.deque = collections.deque(maxlen=maxlen)
        self.dropped = 0
        self.written = 0
        self._encode = encode
        self._on_output = on_output
        self._period_s = period_s
        self._stop = threading.Event()
        self.proc = subprocess.Popen([sys.executable, "-m", *argv], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL)
        try:
            if init:
                self.proc.stdin.write(init)
                self.proc.stdin.flush()
            self.ready_line = self._readline(start_timeout_s)
        except OSError as exc:
            self._kill()
            raise StartError(f"did not start ({exc})") from None
        if not self.ready_line.startswith("READY"):
            self._kill()
            raise StartError(self.ready_line.removeprefix("ERROR ").strip() or "the process exited")
        self._writer = threading.Thread(target=self._write_loop, name=f"feed-{argv[0]}", daemon=True)
        self._writer.start()
        self._reader = None
        if on_output is not None:
            self._reader = threading.Thread(target=self._read_loop, name=f"read-{argv[0]}", daemon=True)
            self._reader.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _readline(self, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        buf = b""
        fd = self.proc.stdout.fileno()
        while not buf.endswith(b"\n"):
            left = end - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return ""
            chunk = os.read(fd, 1)  # byte by byte: what follows the line belongs to the reader thread
            if not chunk:
                break
            buf += chunk
        return buf.decode(errors="replace").strip()

    # ------------------------------------------------------------ the bridge's thread
    def put(self, item: Any) -> None:
        """Queue one item (never waits; drops the oldest when full)."""
        if len(self._q) == self._q.maxlen:
            self.dropped += 1
        self._q.append(item)

    # ------------------------------------------------------------ helper threads
    def _take(self) -> list:
        q, items = self._q, []
        while q:
            items.append(q.popleft())
        return items

    def _write_loop(self) -> None:
        fd = self.proc.stdin.fileno()
        try:
            while not self._stop.wait(self._period_s):
                items = self._take()
                if items:
                    self._write_all(fd, self._encode(items))
                    self.written += len(items)
            items = self._take()  # what is left at close
            if items:
                self._write_all(fd, self._encode(items))
                self.written += len(items)
        except (BrokenPipeError, OSError):
            pass  # the process is gone: what comes next is dropped with the deque

    @staticmethod
    def _write_all(fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)  # blocks only this thread when the process is slow
            view = view[n:]

    def _read_loop(self) -> None:
        fd = self.proc.stdout.fileno()
        try:
            while True:
                chunk = os.read(fd, 65536)
                if not chunk:
                    return
                self._on_output(chunk)
        except OSError:
            return

    # ------------------------------------------------------------ lifetime
    def _kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5.0)
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except OSError:
                pass

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued, end the child's input, wait for it (killed after ``timeout_s``)."""
        self._stop.set()
        self._writer.join(timeout=timeout_s)
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        if self._reader is not None:
            self._reader.join(timeout=timeout_s)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pass
        self._kill()
