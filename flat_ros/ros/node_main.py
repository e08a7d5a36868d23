"""Console entry point ``flat_registration_node``: the node on a multi-threaded executor until SIGINT or shutdown.

Usage: ``flat_registration_node --ros-args --params-file config/flat_node.yaml -r ~/source:=/points``.
Before rclpy starts, the shipped Fast DDS profile is applied unless the user chose one (:mod:`flat_ros.ros.dds`).
"""
from __future__ import annotations

import signal
import sys
import threading

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation

from flat_ros.ros import dds
from flat_ros.ros.node import RegistrationNode

RCLError = rclpy_implementation.RCLError
#: What ``--help`` prints (before rclpy starts: ROS would refuse the argument).
USAGE = """usage: flat_registration_node --ros-args [--params-file FILE] [-r ~/source:=TOPIC] [-r ~/target:=TOPIC]
                              [-p NAME:=VALUE ...]

Point cloud registration with FLAT (or a classical baseline) as a ROS 2 node: clouds in on ~/source and
~/target, the pose, its covariance, a quality verdict and the matched correspondences out.
Defaults: config/flat_node.yaml; every parameter, topic and service: the README, "The ROS 2 node".
launch_scripts/run_node.sh starts it with the shipped parameter file and remapped inputs."""
#: Input callbacks, inference, control (services, timer, parameters) and one spare for middleware events.
EXECUTOR_THREADS = 4


def main(argv: list[str] | None = None) -> int:
    """Run the node; exit 0 on a clean shutdown (SIGINT included), 2 when the parameters or registrar are invalid.

    rclpy's SIGINT handler shuts the context down, which ends the spin, and then chains to Python's handler. That
    one is replaced by a flag before rclpy installs its own, so that no KeyboardInterrupt can land in the middle of
    the cleanup (or after it, turning a clean exit into death by signal).
    """
    args = sys.argv if argv is None else argv
    own = args[1:args.index("--ros-args")] if "--ros-args" in args else args[1:]
    if {"-h", "--help"} & set(own):
        print(USAGE)
        return 0
    interrupted = threading.Event()
    signal.signal(signal.SIGINT, lambda signum, frame: interrupted.set())
    dds_setup = dds.apply_shipped_profile()
    rclpy.init(args=args)
    node: RegistrationNode | None = None
    executor: MultiThreadedExecutor | None = None
    try:
        try:
            node = RegistrationNode()
        except ValueError as error:
            print(f"flat_registration_node: {error}", file=sys.stderr)
            return 2
        dds_setup.log(node.get_logger().info, node.get_logger().warning)
        executor = MultiThreadedExecutor(num_threads=EXECUTOR_THREADS)
        executor.add_node(node)
        if not interrupted.is_set():
            executor.spin()
    except ExternalShutdownException:
        pass
    except RCLError:
        if not interrupted.is_set() and rclpy.ok():  # rcl failed by itself, not because SIGINT shut it down
            raise
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        _shutdown()
    return 0


def _shutdown() -> None:
    """Shut rclpy down unless the SIGINT handler (another thread) already did or is doing it."""
    try:
        rclpy.try_shutdown()
    except RCLError:  # "rcl_shutdown already called": the signal handler won the race
        pass


if __name__ == "__main__":
    sys.exit(main())
