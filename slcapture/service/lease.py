"""A database-level leader lease: of many API replicas, one runs what must run once.

A lease is a row (``leases``: ``name``, ``holder``, ``expires_at``). ``try_acquire``
renews it for its holder or takes it over once it has expired, atomically (one
``UPDATE … WHERE`` or the first ``INSERT``), so at most one holder has an
unexpired lease; ``Leader`` keeps trying every ``ttl_s / 3`` and runs its
``duty`` while it holds it. A replica that dies stops renewing: another takes
the lease within ``ttl_s``. Replicas on a shared database use it instead of
the data directory's ``flock`` (``slcapture.service.lock``), which only works
for processes on one machine.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from collections.abc import Callable
from datetime import timedelta

from sqlalchemy import update
from sqlalchemy.exc import IntegrityError

from slcapture.service.db import Database, LeaseRow, utcnow

__all__ = ["Leader", "Lease"]

log = logging.getLogger(__name__)


class Lease:
    """The lease ``name`` for ``holder`` (default: host, pid and a random suffix)."""

    def __init__(self, db: Database, name: str, holder: str | None = None,
                 ttl_s: float = 15.0) -> None:
        if ttl_s <= 0:
            raise ValueError(f"ttl_s must be > 0, got {ttl_s}")
        self.db = db
        self.name = name
        self.holder = holder or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
        self.ttl_s = ttl_s

    def try_acquire(self) -> bool:
        """Renew the lease or take it over if it expired; whether this holder has it now."""
        now = utcnow()
        until = now + timedelta(seconds=self.ttl_s)
        with self.db.session() as s:
            renewed = s.execute(update(LeaseRow).where(
                LeaseRow.name == self.name, LeaseRow.holder == self.holder,
                LeaseRow.expires_at >= now).values(expires_at=until)).rowcount
            if renewed == 1:
                return True
            taken = s.execute(update(LeaseRow).where(
                LeaseRow.name == self.name, LeaseRow.expires_at < now).values(
                holder=self.holder, expires_at=until, acquired_at=now)).rowcount
            if taken == 1:
                return True
        try:
            with self.db.session() as s:
                s.add(LeaseRow(name=self.name, holder=self.holder, expires_at=until,
                               acquired_at=now))
        except IntegrityError:  # there is a row, held by another
            return False
        return True

    def release(self) -> None:
        """Give the lease up now (others need not wait for it to expire)."""
        with self.db.session() as s:
            s.execute(update(LeaseRow).where(LeaseRow.name == self.name,
                                             LeaseRow.holder == self.holder)
                      .values(expires_at=utcnow() - timedelta(seconds=1)))

    def holder_now(self) -> str | None:
        """Who holds the lease now (``None``: nobody, or it expired)."""
        row = self.db.get(LeaseRow, self.name)
        if row is None or row.expires_at < utcnow():
            return None
        return row.holder


class Leader:
    """A thread that holds ``lease`` when it can and runs ``duty()`` on every turn it holds
    it (the first right after it was elected); ``leading`` says whether it holds it now."""

    def __init__(self, lease: Lease, duty: Callable[[], object],
                 interval_s: float | None = None) -> None:
        self.lease = lease
        self.duty = duty
        self.interval_s = interval_s if interval_s is not None else lease.ttl_s / 3
        self.leading = False
        self.terms = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def turn(self) -> bool:
        """One turn: try to hold the lease, and if held run the duty. Whether it leads."""
        try:
            held = self.lease.try_acquire()
        except Exception as exc:  # the database is away: not leading, try again next turn
            log.warning("lease %s: cannot reach the database: %s", self.lease.name, exc)
            held = False
        if held and not self.leading:
            self.terms += 1
            log.info("lease %s: %s leads", self.lease.name, self.lease.holder)
        self.leading = held
        if held:
            try:
                self.duty()
            except Exception:  # the duty failed this turn; the next turn runs it again
                log.exception("lease %s: the leader's duty failed", self.lease.name)
        return held

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.turn()
            self._stop.wait(self.interval_s)

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._loop, daemon=True,
                                            name=f"slcapture-lease-{self.lease.name}")
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout_s)
            self._thread = None
        if self.leading:
            try:
                self.lease.release()
            except Exception as exc:  # it expires by itself
                log.warning("lease %s: not released (%s); it expires in %g s",
                            self.lease.name, exc, self.lease.ttl_s)
            self.leading = False
