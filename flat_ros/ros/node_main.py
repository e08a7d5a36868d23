"""Console entry point ``flat_registration_node``: the node on a multi-threaded executor until SIGINT or shutdown.

Usage: ``flat_registration_node --ros-args --params-file config/flat_node.yaml -r ~/source:=/points``.
"""
from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

from flat_ros.ros.node import RegistrationNode

#: Input callbacks, inference, control (services, timer, parameters) and one spare for middleware events.
EXECUTOR_THREADS = 4


def main(argv: list[str] | None = None) -> int:
    """Run the node; exit 0 on a clean shutdown (SIGINT included), 2 when the parameters or registrar are invalid.

    rclpy's signal handler shuts the context down and then raises KeyboardInterrupt wherever the main thread is,
    so the whole life of the node, construction included, sits inside the handler.
    """
    rclpy.init(args=sys.argv if argv is None else argv)
    node: RegistrationNode | None = None
    executor: MultiThreadedExecutor | None = None
    try:
        try:
            node = RegistrationNode()
        except ValueError as error:
            print(f"flat_registration_node: {error}", file=sys.stderr)
            return 2
        executor = MultiThreadedExecutor(num_threads=EXECUTOR_THREADS)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
