"""Python logging onto the cell's ``log`` topic, so the MCAP record holds every module's log.

``BusLogHandler`` publishes each record as a ``foxglove.Log`` (level mapped, ``name`` the logger's,
file and line of the call) through the process's ``Bus``; ``publish_logs`` installs it on the
``cell``, ``drivers`` and ``solver`` loggers for as long as a campaign, daemon or recorder runs.
A warning from the CAN driver or the recorder thus reaches Foxglove next to the campaign's events.

Two rules keep logging from hurting the bus:

* a record logged on one of the bus's callback threads (a recorder writing, a command handler
  refusing) is handed to a worker thread and published from there: a callback holds locks of
  its own (the recorder's), and publishing from it would wait on the delivery it is part of.
  Every other record is published at once, in order with the messages around it;
* a record logged while this handler publishes (by the bus itself, say) is not published:
  logging about logging would never end. It still reaches the other handlers (the terminal).

The handler never takes ``logging.Handler``'s own lock: a callback thread waiting for it behind a
publishing thread is the deadlock the first rule avoids.
"""
from __future__ import annotations

import logging
import queue
import threading
from contextlib import contextmanager
from typing import Iterator, Sequence

from cell.record import messages as msg
from cell.record.bus import Bus, BusError, in_callback
from cell.record.foxglove import log_message

CELL_LOGGERS = ("cell", "drivers", "solver")
_STOP = None


def foxglove_level(levelno: int) -> int:
    """Foxglove's LogLevel (0 UNKNOWN, 1 DEBUG ... 5 FATAL) for a ``logging`` level number."""
    for threshold, level in ((logging.CRITICAL, 5), (logging.ERROR, 4), (logging.WARNING, 3),
                             (logging.INFO, 2), (logging.DEBUG, 1)):
        if levelno >= threshold:
            return level
    return 0


class BusLogHandler(logging.Handler):
    """Publishes log records as ``foxglove.Log`` on ``bus``'s ``log`` key (see the module)."""

    def __init__(self, bus: Bus, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.setFormatter(logging.Formatter("%(message)s"))   # a traceback, if any, follows it
        self._bus = bus
        self._publishing = threading.local()
        self._queue: queue.SimpleQueue[logging.LogRecord | None] = queue.SimpleQueue()
        self._worker = threading.Thread(target=self._drain, name="bus-log", daemon=True)
        self._worker.start()

    def handle(self, record: logging.LogRecord) -> bool:
        """``logging.Handler.handle`` without the handler lock (``emit`` is thread-safe)."""
        passed = self.filter(record)
        if isinstance(passed, logging.LogRecord):          # Python >= 3.12 filters may replace it
            record = passed
        if passed:
            self.emit(record)
        return bool(passed)

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._publishing, "active", False):
            return                                          # logged while publishing a log
        if in_callback():
            self._queue.put(record)
        else:
            self._publish(record)

    def close(self) -> None:
        """Publish what the worker still holds, then stop it (before the bus closes)."""
        if self._worker.is_alive():
            self._queue.put(_STOP)
            self._worker.join(timeout=5.0)
        super().close()

    def _drain(self) -> None:
        while (record := self._queue.get()) is not _STOP:
            self._publish(record)

    def _publish(self, record: logging.LogRecord) -> None:
        self._publishing.active = True
        try:
            self._bus.publish(msg.LOG, log_message(
                foxglove_level(record.levelno), self.format(record), record.name,
                int(record.created * 1e9), file=record.pathname or "", line=max(record.lineno or 0, 0)))
        except BusError:
            pass                          # the bus is closing: the terminal still has the line
        except Exception:
            self.handleError(record)
        finally:
            self._publishing.active = False


@contextmanager
def publish_logs(bus: Bus, loggers: Sequence[str] = CELL_LOGGERS,
                 level: int = logging.INFO) -> Iterator[BusLogHandler]:
    """Publish the records of ``loggers`` at ``level`` and above on ``bus`` while the block runs.

    Loggers quieter than ``level`` are opened to it for the time (their records still reach the
    terminal only through its handler's own level); their levels are restored afterwards.
    """
    handler = BusLogHandler(bus, level)
    opened: list[tuple[logging.Logger, int]] = []
    for name in loggers:
        logger = logging.getLogger(name)
        if logger.getEffectiveLevel() > level:
            opened.append((logger, logger.level))
            logger.setLevel(level)
        logger.addHandler(handler)
    try:
        yield handler
    finally:
        for name in loggers:
            logging.getLogger(name).removeHandler(handler)
        for logger, previous in opened:
            logger.setLevel(previous)
        handler.close()


__all__ = ["CELL_LOGGERS", "BusLogHandler", "foxglove_level", "publish_logs"]
