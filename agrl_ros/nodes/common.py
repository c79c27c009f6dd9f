"""What every agrl node shares: safe ROS environment defaults, parameters with descriptors, the spin loop."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from msg_spec import TOPICS, message_class, qos_profile


def limit_torch_threads() -> None:
    """One intra-op thread: at batch 1 torch's thread pool costs 10+ ms per decision on a busy 2-core
    machine (measured 0.56 ms with one thread, 15 ms with two while other processes run)."""
    import torch

    torch.set_num_threads(1)


def declare(node: Node, name: str, default: Any, description: str, *, read_only: bool = True,
            choices: tuple[str, ...] | None = None, minimum: float | None = None,
            maximum: float | None = None) -> Any:  # fmt: skip
    """Declare a parameter with a descriptor (shown by ``ros2 param describe``) and return its value."""
    text = description + (f" (one of: {', '.join(choices)})" if choices else "")
    descriptor = ParameterDescriptor(description=text, read_only=read_only)
    if minimum is not None or maximum is not None:
        if isinstance(default, bool):
            pass
        elif isinstance(default, int):
            descriptor.integer_range = [
                IntegerRange(
                    from_value=int(minimum if minimum is not None else -(2**31)),
                    to_value=int(maximum if maximum is not None else 2**31 - 1),
                )
            ]
        elif isinstance(default, float):
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=float(minimum if minimum is not None else -1e300),
                to_value=float(maximum if maximum is not None else 1e300))]  # fmt: skip
    value = node.declare_parameter(name, default, descriptor).value
    if choices and value not in choices:
        raise ValueError(f"parameter {name}={value!r}: choose from {choices}")
    return value


def publisher(node: Node, key: str, namespace: str) -> Any:
    topic = TOPICS[key]
    return node.create_publisher(message_class(topic.msg_type), topic.name(namespace), qos_profile(topic.qos))


def subscription(node: Node, key: str, namespace: str, callback: Callable[[Any], None], raw: bool = False) -> Any:
    topic = TOPICS[key]
    return node.create_subscription(message_class(topic.msg_type), topic.name(namespace), callback,
                                    qos_profile(topic.qos), raw=raw)  # fmt: skip


def run_node(make: Callable[[], Node], args: list[str] | None = None,
             body: Callable[[Node, SingleThreadedExecutor], int | None] | None = None) -> int:  # fmt: skip
    """Init rclpy, build the node, spin it (or run ``body``) on a SingleThreadedExecutor, shut down cleanly.

    rclpy's own handlers turn SIGINT and SIGTERM into a context shutdown, so a terminated node still runs
    its cleanup (``node.close()``: the trainer's last checkpoint, the recorder's bag close). A node that
    cannot start (bad parameter, unreadable initial checkpoint) logs the reason and exits with status 1
    instead of a traceback.
    """
    rclpy.init(args=sys.argv if args is None else args)
    executor = SingleThreadedExecutor()
    node: Node | None = None
    code = 0
    try:
        node = make()
        executor.add_node(node)
        if body is None:
            executor.spin()
        else:
            code = int(body(node, executor) or 0)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as err:
        print(f"[ERROR] {err}", file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
    return code


class StartupError(RuntimeError):
    """A node cannot start; the message is the whole explanation (no traceback)."""
