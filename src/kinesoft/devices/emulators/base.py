"""What every emulator shares: a raw pseudo-terminal (optionally behind a stable symlink, like
/dev/serial/by-id), one daemon thread that speaks on it, start/stop and a context manager.

A subclass implements `_run()` (its serial loop, until `self._stop` is set) and reads/writes `self._master`.
"""

from __future__ import annotations

import os
import threading
import tty
from pathlib import Path
from typing import Self


class PtyEmulator:
    """link_path: also expose the port under this path (a symlink to the pty). thread_name: names the thread."""

    def __init__(self, link_path: Path | None, thread_name: str):
        self._link = Path(link_path) if link_path is not None else None
        self._master = self._slave = -1
        self._slave_name = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)

    @property
    def port_name(self) -> str:
        """The path a driver opens: the symlink if one was asked for, else the pty slave."""
        return str(self._link) if self._link is not None else self._slave_name

    def start(self) -> Self:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._close_pty()
        if self._link is not None and self._link.is_symlink():
            self._link.unlink()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        raise NotImplementedError

    def _open_pty(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # bytes pass untouched (no echo, no CR/LF mapping) until the driver opens it
        os.set_blocking(self._master, False)
        self._slave_name = os.ttyname(self._slave)
        if self._link is not None:
            tmp = self._link.with_name(self._link.name + ".new")
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            tmp.symlink_to(self._slave_name)
            os.replace(tmp, self._link)  # atomic: a reconnecting driver sees the old or the new pty, never none

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1
