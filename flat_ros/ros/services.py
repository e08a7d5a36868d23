"""Service calls that survive a lost request or reply.

A request sent just after a service appears can go unanswered for good: the server's reply writer may not yet have
matched the client's reply reader (a DDS discovery race), and rclpy never times a call out. Callers of idempotent
services (parameters, ``~/reset``, ``~/enable``) therefore send again while no answer comes, with growing patience.
Needs no rclpy import of its own: it works on any rclpy ``Client``.
"""
from __future__ import annotations

import time
from typing import Any, Callable

#: Seconds to wait for an answer before the request is sent again; the wait doubles up to the maximum.
FIRST_PATIENCE_S = 2.0
MAX_PATIENCE_S = 16.0
_POLL_S = 0.02


def call_until_answered(client: Any, request: Any, deadline: float, poll: Callable[[], None] | None = None) -> Any:
    """The done future of ``client.call_async(request)``, the request sent again while unanswered, or None when
    ``time.monotonic()`` passes ``deadline`` first.

    ``client``'s node must be spinning elsewhere. ``poll`` is called while waiting (e.g. to raise when the server
    process died). Only for idempotent services: the server may receive the request more than once.
    """
    patience = FIRST_PATIENCE_S
    while True:
        future = client.call_async(request)
        resend_at = min(deadline, time.monotonic() + patience)
        while not future.done() and time.monotonic() < resend_at:
            if poll is not None:
                poll()
            time.sleep(_POLL_S)
        if future.done():
            return future
        client.remove_pending_request(future)
        if future.done():              # answered between the last check and the removal
            return future
        if time.monotonic() >= deadline:
            return None
        patience = min(2.0 * patience, MAX_PATIENCE_S)
