"""The clock simulated hardware waits on."""
from __future__ import annotations

import threading
import time


class SimClock:
    """Time for simulated hardware: ``wait(s)`` advances simulated time by ``s`` and sleeps
    ``s * time_scale`` real seconds (1 real time, 0 no waiting). ``simulated_s`` is what a real
    cell would have spent, for campaign-time estimates."""

    def __init__(self, time_scale: float = 0.0) -> None:
        if time_scale < 0:
            raise ValueError("time_scale must be >= 0")
        self.time_scale = time_scale
        self._simulated = 0.0
        self._lock = threading.Lock()

    @property
    def simulated_s(self) -> float:
        return self._simulated

    def wait(self, seconds: float, cancel: threading.Event | None = None) -> float:
        """Wait ``seconds`` of simulated time; returns the simulated seconds actually waited
        (less if ``cancel`` was set part-way)."""
        seconds = max(float(seconds), 0.0)
        waited = seconds
        if self.time_scale > 0 and seconds > 0:
            real = seconds * self.time_scale
            start = time.monotonic()
            if cancel is not None:
                if cancel.wait(real):
                    waited = min(seconds, (time.monotonic() - start) / self.time_scale)
            else:
                time.sleep(real)
        elif cancel is not None and cancel.is_set():
            waited = 0.0
        with self._lock:
            self._simulated += waited
        return waited
