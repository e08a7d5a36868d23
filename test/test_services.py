"""Service calls that are sent again while unanswered, against a real rclpy service over Fast DDS: a server that
starts answering late gets the request again and its answer is taken; one that never answers ends in None at the
deadline, with no request left pending."""
from __future__ import annotations

import threading
import time

import pytest

from flat_ros.ros.services import FIRST_PATIENCE_S, call_until_answered

pytestmark = pytest.mark.ros


@pytest.fixture
def trigger_pair(ros_context):
    """(server node, its executor, client, list of request arrival times) on a private domain; the client's node
    spins on a background thread, the server's executor is started by the test."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    received: list[float] = []

    def answer(request, response):
        received.append(time.monotonic())
        response.success, response.message = True, "done"
        return response

    server = rclpy.create_node("late_server", context=ros_context)
    server.create_service(Trigger, "/services_test/reset", answer)
    caller = rclpy.create_node("caller", context=ros_context)
    client = caller.create_client(Trigger, "/services_test/reset")
    caller_executor = SingleThreadedExecutor(context=ros_context)
    caller_executor.add_node(caller)
    threading.Thread(target=caller_executor.spin, daemon=True).start()
    server_executor = SingleThreadedExecutor(context=ros_context)
    server_executor.add_node(server)
    assert client.wait_for_service(timeout_sec=10.0)
    yield server_executor, client, received
    caller_executor.shutdown()
    server_executor.shutdown()
    caller.destroy_node()
    server.destroy_node()


def test_a_request_unanswered_in_time_is_sent_again_and_answered(trigger_pair):
    from std_srvs.srv import Trigger

    server_executor, client, received = trigger_pair
    late_start = threading.Timer(FIRST_PATIENCE_S + 1.0,
                                 lambda: threading.Thread(target=server_executor.spin, daemon=True).start())
    late_start.start()
    try:
        future = call_until_answered(client, Trigger.Request(), time.monotonic() + 30.0)
    finally:
        late_start.cancel()
    assert future is not None and future.result().message == "done"
    assert len(received) >= 2          # the first request and at least one resend reached the server


def test_a_service_that_never_answers_gives_none_at_the_deadline(trigger_pair):
    from std_srvs.srv import Trigger

    _, client, received = trigger_pair
    polled = []
    started = time.monotonic()
    future = call_until_answered(client, Trigger.Request(), started + FIRST_PATIENCE_S + 0.5,
                                 poll=lambda: polled.append(1))
    assert future is None
    assert time.monotonic() - started >= FIRST_PATIENCE_S + 0.5
    assert received == [] and polled   # never served; the caller's poll ran while it waited
    assert client._pending_requests == {}          # abandoned requests are not kept
