"""One driver per sweep: a lease held in the study's own storage and renewed while the driver runs.

A second ``mdd-sweep`` on the same sweep (``--resume`` while the first still drives it) is refused
in one line naming the holder, instead of failing the first's running trials and writing their
folders beside it. A driver that dies stops renewing: its lease expires after ``TTL`` seconds
(at once when the holder is a process of this machine that no longer exists), and ``--resume``
takes over.
"""

from __future__ import annotations

import os
import secrets
import socket
import threading
import time

import optuna

from mdd.errors import MddError

KEY = "mdd.driver_lease"
TTL = 60.0  # seconds a lease lasts unless renewed
RENEW = 10.0  # seconds between renewals
SETTLE = 0.5  # seconds between writing a lease and reading it back (two drivers starting at once)


def _alive_here(lease: dict) -> bool:
    if lease.get("host") != socket.gethostname():
        return True  # another machine's process: only its expiry can tell
    try:
        os.kill(int(lease["pid"]), 0)
        return True
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError, KeyError):
        return True


class Lease:
    def __init__(self, study: optuna.Study):
        self.study = study
        self.token = secrets.token_hex(8)
        self.mine = {"holder": f"{socket.gethostname()} pid {os.getpid()}", "host": socket.gethostname(),
                     "pid": os.getpid(), "token": self.token}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lost = False

    def _current(self) -> dict | None:
        return self.study.user_attrs.get(KEY)  # read from the storage at every call

    def _write(self, expires: float) -> None:
        self.study.set_user_attr(KEY, {**self.mine, "expires": expires})

    def acquire(self) -> "Lease":
        held = self._current()
        if held and held.get("token") != self.token and held.get("expires", 0) > time.time() and _alive_here(held):
            until = time.strftime("%H:%M:%S", time.localtime(held["expires"]))
            raise MddError(f"this sweep is being driven by {held.get('holder', '?')} (its lease runs to {until} and "
                           "is renewed while it lives): stop that driver first; if it died, --resume works once "
                           f"its lease has expired (at most {TTL:.0f} s)")
        self._write(time.time() + TTL)
        time.sleep(SETTLE)
        held = self._current()
        if not held or held.get("token") != self.token:
            raise MddError(f"another driver took this sweep at the same moment ({(held or {}).get('holder', '?')})")
        self._thread = threading.Thread(target=self._renew, name="mdd-sweep-lease", daemon=True)
        self._thread.start()
        return self

    def _renew(self) -> None:
        while not self._stop.wait(RENEW):
            try:
                held = self._current()
                if held and held.get("token") != self.token:
                    self.lost = True  # someone else drives it now: say so, keep out of their way
                    return
                self._write(time.time() + TTL)
            except Exception:  # noqa: BLE001 (a storage hiccup: the next renewal tries again)
                pass

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        try:
            held = self._current()
            if held and held.get("token") == self.token:
                self._write(0.0)
        except Exception:  # noqa: BLE001 (an expired lease is released anyway)
            pass

    def __enter__(self) -> "Lease":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
