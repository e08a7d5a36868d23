"""Silence and sample loss on the node's inputs: the failures of large clouds in transport, which no callback sees.

A cloud lost in transport never reaches the node, so no drop counter can count it. Two things can be seen instead:
a publisher that has matched an input while no sample arrives (:meth:`InputHealth.silent_for`), and the
middleware's lost-sample events of a best-effort reader (:meth:`InputHealth.record_loss`). Each turns the pipeline
diagnostics WARN with the likely cause and the fix; the log names each episode once. No ROS import here: the node
feeds it publisher counts, arrivals and losses with a monotonic clock.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

#: A loss keeps the pipeline WARN this long after it was counted.
LOSS_WARN_S = 30.0
FIX = ("likely a cloud larger than the transport holds: subscribe reliably with a reliable publisher "
       "(-p qos_overrides.{topic}.subscription.reliability:=reliable) or raise net.core.rmem_max (as root: "
       "sudo sysctl -w net.core.rmem_max=33554432); docs/dds.md")


@dataclass
class _Input:
    topic: str
    publishers: int = 0
    matched_at: float | None = None
    last_arrival: float | None = None
    lost: int = 0
    last_loss: float | None = None
    silence_logged: bool = False


@dataclass
class InputHealth:
    """Per-input publisher counts, arrivals and losses; ``timeout_s`` of silence (0: off) makes a warning."""

    timeout_s: float
    _inputs: dict[str, _Input] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def watch(self, role: str, topic: str) -> None:
        """Start tracking input ``role`` subscribed on ``topic``."""
        with self._lock:
            self._inputs[role] = _Input(topic)

    def record_arrival(self, role: str, now: float) -> None:
        """A sample arrived on ``role`` (whatever becomes of it)."""
        with self._lock:
            state = self._inputs[role]
            state.last_arrival = now
            state.silence_logged = False

    def record_loss(self, role: str, count: int, now: float) -> str:
        """``count`` samples on ``role`` were lost in transport; return the warning to log."""
        with self._lock:
            state = self._inputs[role]
            state.lost += count
            state.last_loss = now
            return (f"{state.topic}: {count} sample(s) lost in transport ({state.lost} in all); "
                    + FIX.format(topic=state.topic))

    def update_publishers(self, role: str, count: int, now: float) -> str | None:
        """Record how many publishers match ``role``; return a warning to log once when a silence starts."""
        with self._lock:
            state = self._inputs[role]
            if count == 0:
                state.matched_at = None
            elif state.publishers == 0 or state.matched_at is None:
                state.matched_at = now
            state.publishers = count
            silent = self._silent_for(state, now)
            if silent is None or state.silence_logged:
                return None
            state.silence_logged = True
            return self._silence_text(state, silent)

    def silent_for(self, role: str, now: float) -> float | None:
        """Seconds ``role`` has been silent with a publisher matched, once past the timeout; else None."""
        with self._lock:
            return self._silent_for(self._inputs[role], now)

    def _silent_for(self, state: _Input, now: float) -> float | None:
        if self.timeout_s <= 0 or state.matched_at is None:
            return None
        since = max(state.matched_at, state.last_arrival or state.matched_at)
        silent = now - since
        return silent if silent >= self.timeout_s else None

    @staticmethod
    def _silence_text(state: _Input, silent: float) -> str:
        heard = "no sample yet" if state.last_arrival is None else "no new sample"
        return (f"{state.topic}: {state.publishers} publisher(s) matched, {heard} for {silent:.0f} s: the publisher "
                f"is idle or its samples are lost in transport; " + FIX.format(topic=state.topic))

    def values(self, role: str, now: float) -> dict[str, float | int]:
        """The /diagnostics key/values of ``role``: matched publishers, lost samples, seconds of silence."""
        with self._lock:
            state = self._inputs[role]
            silent = self._silent_for(state, now)
            return {f"{role}_publishers": state.publishers, f"{role}_lost_samples": state.lost,
                    f"{role}_silent_s": round(silent, 1) if silent is not None else 0.0}

    def problems(self, now: float) -> list[str]:
        """Why the inputs need attention now (silence past the timeout, a recent loss), as short sentences."""
        with self._lock:
            found = []
            for state in self._inputs.values():
                silent = self._silent_for(state, now)
                if silent is not None:
                    found.append(f"{state.topic} silent for {silent:.0f} s with {state.publishers} publisher(s) "
                                 f"matched")
                if state.last_loss is not None and now - state.last_loss < LOSS_WARN_S:
                    found.append(f"{state.topic} lost {state.lost} sample(s) in transport")
            if found:
                found.append(FIX.format(topic="<input topic>"))
            return found
