"""What every agrl node shares: safe ROS environment defaults, parameters with descriptors, the spin loop."""

from __future__ import annotations

import collections
import contextlib
import ctypes
import difflib
import hashlib
import hmac
import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerGuardCondition, uninstall_signal_handlers

from msg_spec import STATUS_PERIOD_S, TOPICS, encode_json, message_class, qos_profile

DRAIN_S = 0.5  # see drain


def limit_torch_threads() -> None:
    """One intra-op thread: at batch 1 a thread pool only adds wake-ups and contention with the other nodes
    on the machine (docs/ros.md)."""
    import torch

    torch.set_num_threads(1)


def declare(
    node: Node,
    name: str,
    default: Any,
    description: str,
    *,
    read_only: bool = True,
    choices: tuple[str, ...] | None = None,
    minimum: float | None = None,
    maximum: float | None = None,
) -> Any:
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
            descriptor.floating_point_range = [
                FloatingPointRange(
                    from_value=float(minimum if minimum is not None else -1e300),
                    to_value=float(maximum if maximum is not None else 1e300),
                )
            ]
    try:
        value = node.declare_parameter(name, default, descriptor).value
    except InvalidParameterTypeException as err:  # "-p seed:=abc": rclpy's own message names value and types
        raise ParameterError(f"{node.get_name()}: parameter {name}: {str(err).rsplit(': ', 1)[0]}") from None
    except InvalidParameterValueException as err:  # outside the descriptor's range
        reason = str(err).split("Reason: ", 1)[-1].rsplit(": ", 1)[0]
        raise ParameterError(f"{node.get_name()}: parameter {name}: {reason}") from None
    if choices and value not in choices:
        raise ParameterError(f"{node.get_name()}: parameter {name}={value!r}: choose from {', '.join(choices)}")
    return value


def given_parameters(node: Node) -> dict[str, Any]:
    """The parameters given to this node (``-p``, a params file, ``parameter_overrides``), by name: what rcl
    parsed for it, kept by rclpy in a private field (no public API tells a given value from a default)."""
    return getattr(node, "_parameter_overrides", {})


def declare_json_object(
    node: Node, name: str, description: str, *, deprecated_name: str | None = None
) -> dict[str, Any]:
    """Declare a string parameter holding a JSON object (default ``{}``) and return it parsed; a value that is
    not a JSON object is a ``ParameterError`` naming it.

    ``deprecated_name`` is the parameter's old name, still accepted for one release: declared too (so it is
    not an unknown parameter, and ``ros2 param describe`` names its successor), its value used with one
    warning, and a ``ParameterError`` when both names are given (which one was meant cannot be known)."""
    text, shown = declare(node, name, "{}", description), name
    if deprecated_name is not None:
        old = declare(node, deprecated_name, "{}", f"deprecated: use {name} (the same JSON object)")
        if deprecated_name in given_parameters(node):
            if name in given_parameters(node):
                raise ParameterError(
                    f"{node.get_name()}: parameters {deprecated_name} and {name} are both given: {deprecated_name} "
                    f"is the old name of {name}; give only {name}"
                )
            node.get_logger().warning(f"parameter {deprecated_name} is deprecated: use {name} (the same JSON object)")
            text, shown = old, deprecated_name
    try:
        value = json.loads(text)
    except ValueError as err:
        raise ParameterError(f"{node.get_name()}: parameter {shown}={text!r}: {err}") from None
    if not isinstance(value, dict):
        raise ParameterError(f"{node.get_name()}: parameter {shown}={text!r}: not a JSON object")
    return value


def declare_fleet_key(node: Node) -> bytes | None:
    """The ``fleet_key_file`` parameter: a file holding a fleet's shared secret for signed checkpoint
    announcements and replay transitions (a file, not the value: parameters can be read by anyone on the graph).
    None when empty."""
    path = declare(
        node,
        "fleet_key_file",
        "",
        "file with the fleet's shared key: checkpoint announcements and replay transitions are signed "
        "(HMAC-SHA256) and unsigned or wrongly signed ones refused; empty = no signatures",
    )
    if not path:
        return None
    try:
        key = Path(path).read_bytes().strip()
    except OSError as err:
        raise ParameterError(f"{node.get_name()}: parameter fleet_key_file={path!r}: {err}") from None
    if len(key) < 16:
        raise ParameterError(f"{node.get_name()}: parameter fleet_key_file={path!r}: the key needs 16 bytes or more")
    return key


def transition_hmac(key: bytes, msg: Any) -> str:
    """HMAC-SHA256 (hex) of a replay transition: its data (header and row) as little-endian float64 bytes. The
    layout is not signed: the codec accepts only the contract's."""
    import numpy as np

    return hmac.new(key, np.asarray(msg.data, dtype="<f8").tobytes(), hashlib.sha256).hexdigest()


def drain(executor: SingleThreadedExecutor, seconds: float = DRAIN_S) -> None:
    """Spin ``seconds`` before the node goes, so that reliable delivery of its last messages (a "done" event,
    a final checkpoint announcement) completes: DDS retransmits only while the writer exists."""
    end = time.monotonic() + seconds
    while executor.context.ok() and time.monotonic() < end:
        executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))


# The topics a simulator of one's own talks to: their QoS can be changed at start with ROS's standard
# ``qos_overrides.<topic>.<publisher|subscription>.<policy>`` parameters (e.g. a best-effort sensor-data
# publisher of observations needs ``qos_overrides./agrl/observation.subscription.reliability: best_effort``).
QOS_OVERRIDABLE = ("observation", "maneuver")


def _create(node: Node, key: str, make: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    if key in QOS_OVERRIDABLE:
        from rclpy.qos_overriding_options import QoSOverridingOptions

        kwargs["qos_overriding_options"] = QoSOverridingOptions.with_default_policies()
    try:
        return make(*args, **kwargs)
    except (ValueError, TypeError, KeyError) as err:  # a qos_overrides value rclpy cannot use
        raise ParameterError(f"{node.get_name()}: qos_overrides for {key}: {err}") from None


def publisher(node: Node, key: str, under: str = "") -> Any:
    """A publisher of topic ``key`` with the contract's type and QoS. Its name is relative, so rcl resolves it
    in the node's namespace and ``--ros-args -r maneuver:=...`` remaps it; ``under`` puts it under another
    namespace first (a relative one is resolved in the node's: "car1" in "/" is "/car1/...")."""
    topic = TOPICS[key]
    return _create(
        node, key, node.create_publisher, message_class(topic.msg_type), topic_name(key, under), qos_profile(topic.qos)
    )


def subscription(node: Node, key: str, callback: Callable[[Any], None], raw: bool = False, under: str = "") -> Any:
    """A subscription to topic ``key``; names as in :func:`publisher`."""
    topic = TOPICS[key]
    return _create(
        node,
        key,
        node.create_subscription,
        message_class(topic.msg_type),
        topic_name(key, under),
        callback,
        qos_profile(topic.qos),
        raw=raw,
    )


def warn_unknown_parameters(node: Node) -> list[str]:
    """Log one warning per parameter given to this node (``-p``, a params file) that it does not declare: rclpy
    ignores them silently, so ``-p metirc:=cosine`` would leave the metric at its default. The names warned."""
    overrides = given_parameters(node)
    declared = node.list_parameters([], 0).names
    unknown = sorted(name for name in overrides if not node.has_parameter(name))
    for name in unknown:
        close = difflib.get_close_matches(name, declared, n=1)
        hint = f"; did you mean {close[0]}?" if close else f" (it declares: {', '.join(sorted(declared))})"
        node.get_logger().warning(f"unknown parameter {name!r} is ignored{hint}")
    return unknown


class LatchedStatus:
    """A node's JSON status on a latched topic: republished at most every ``period_s`` and only after
    ``changed()`` (a burst of changes must not flood it), and once more at ``close``."""

    def __init__(
        self, node: Node, key: str, build: Callable[[], dict[str, Any]], period_s: float = STATUS_PERIOD_S
    ) -> None:
        self.pub = publisher(node, key)
        self.build = build
        self.dirty = True
        node.create_timer(period_s, self.publish)

    def changed(self) -> None:
        self.dirty = True

    def publish(self) -> None:
        if self.dirty:
            self.dirty = False
            self.pub.publish(encode_json(self.build()))

    def close(self) -> None:
        self.dirty = True
        with contextlib.suppress(Exception):  # after a shutdown signal nobody can be told; the node's log says it
            self.publish()


def publish_waiting(node: Node, pub: Any, msg: Any, why: str) -> float:
    """Publish on a reliable keep-all topic, waiting for room if the readers are behind; the seconds it took
    (some µs, unless they are behind).

    DDS holds every sample not yet taken (some thousands on each side); once that is full ``publish`` blocks
    until a reader takes one, and fails after ~0.1 s. Trying again until a reader has made room slows the
    publisher to the reader's pace (backpressure) and drops nothing. A reader that vanishes frees its samples.
    """
    started = time.perf_counter()
    while True:
        try:
            pub.publish(msg)
            return time.perf_counter() - started
        except Exception as err:  # noqa: BLE001 - rclpy's RCLError ("cannot publish data") is private
            if not node.context.ok():
                raise
            node.get_logger().warning(
                f"backpressure on {pub.topic_name}: {why} ({err}); waiting", throttle_duration_sec=5.0
            )


class _SerializedMessage(ctypes.Structure):
    """rcl's ``rcl_serialized_message_t`` (``rcutils_uint8_array_t``): the bytes, their length and capacity, and
    an allocator (five pointers) that publishing never uses."""

    _fields_ = [
        ("buffer", ctypes.c_char_p),
        ("buffer_length", ctypes.c_size_t),
        ("buffer_capacity", ctypes.c_size_t),
        ("allocator", ctypes.c_void_p * 5),
    ]


class Outbox:
    """The messages of one reliable keep-all publisher, published in order from a thread of its own, so that the
    caller never waits for a reader that holds the writer up.

    A keep-all writer keeps each sample until every matched reader has acknowledged it, 5,000 at most (Fast DDS's
    resource limit); then ``publish`` blocks ~0.1 s and fails until one does (``publish_waiting`` retries). A
    reader that was SIGKILLed acknowledges nothing, and it stays matched until its participant's lease runs out
    (20 s by default), so while it pins the history every publish blocks: the lock-step loop stalled.
    rclpy's ``publish`` holds the GIL while it blocks, so a Python thread of its own would still stop every
    other thread: this one publishes through rcl's C API (``rcl_publish_serialized_message``) by ctypes, which
    releases the GIL during the call.

    ``put`` waits only while ``capacity`` messages are queued (backpressure from a learner that stays behind,
    as before, at a larger margin). Nothing is dropped: what ``close`` finds unpublished is returned. ``put(msg,
    other)`` publishes on another publisher of the same node, in the same order as the rest: the bridge sends its
    lock-step topics through one Outbox (a Fast DDS call can also block for seconds after a peer was SIGKILLed).
    """

    def __init__(self, node: Node, pub: Any, capacity: int, why: str) -> None:
        self.node, self.pub, self.capacity, self.why = node, pub, capacity, why
        self.queue: collections.deque[tuple[Any, bytes]] = collections.deque()
        self.busy = False  # the thread holds a message it has not yet published
        self.stopping = False
        self.most_queued = 0  # since the last ``take_most_queued``
        self.cond = threading.Condition()
        rcl = ctypes.CDLL("librcl.so")  # already loaded by rclpy: the same library
        self._publish = rcl.rcl_publish_serialized_message
        self._publish.argtypes = [ctypes.c_void_p, ctypes.POINTER(_SerializedMessage), ctypes.c_void_p]
        self._publish.restype = ctypes.c_int
        rcutils = ctypes.CDLL("librcutils.so")
        self._reset_error = rcutils.rcutils_reset_error
        self.thread = threading.Thread(target=self._run, name=f"outbox {pub.topic_name}", daemon=True)
        self.thread.start()

    def put(self, msg: Any, pub: Any = None) -> float:
        """Queue ``msg`` for ``pub`` (default: this Outbox's); the seconds it waited for room (0 unless
        ``capacity`` messages were queued)."""
        from rclpy.serialization import serialize_message

        data = (self.pub if pub is None else pub, serialize_message(msg))
        waited = 0.0
        with self.cond:
            while len(self.queue) >= self.capacity and not self.stopping:
                started = time.perf_counter()
                if not self.cond.wait(timeout=5.0):
                    self.node.get_logger().warning(
                        f"backpressure on {self.pub.topic_name}: {self.why} ({len(self.queue)} queued); waiting",
                        throttle_duration_sec=5.0,
                    )
                waited += time.perf_counter() - started
            self.queue.append(data)
            self.most_queued = max(self.most_queued, len(self.queue))
            self.cond.notify_all()
        return waited

    def pending(self) -> int:
        """Messages not yet published."""
        with self.cond:
            return len(self.queue) + self.busy

    def take_most_queued(self) -> int:
        """The most messages queued at once since the last call."""
        with self.cond:
            most, self.most_queued = self.most_queued, len(self.queue)
            return most

    def flush(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s until every queued message is published; True if it was."""
        with self.cond:
            return self.cond.wait_for(lambda: not self.queue and not self.busy, timeout)

    def close(self) -> int:
        """Stop the thread (after the message it is publishing); the messages left unpublished."""
        with self.cond:
            self.stopping = True
            self.cond.notify_all()
        self.thread.join(timeout=5.0)
        return self.pending()

    def _run(self) -> None:
        while True:
            with self.cond:
                self.cond.wait_for(lambda: self.queue or self.stopping)
                if self.stopping:
                    return
                (pub, data), self.busy = self.queue[0], True
            while not self._publish_once(pub, data):
                if self.stopping or not self.node.context.ok():
                    with self.cond:
                        self.busy = False
                    return
            with self.cond:
                self.queue.popleft()
                self.busy = False
                self.cond.notify_all()

    def _publish_once(self, pub: Any, data: bytes) -> bool:
        message = _SerializedMessage(data, len(data), len(data))
        try:
            with pub.handle:  # the publisher cannot be destroyed during the call
                code = self._publish(pub.handle.pointer, ctypes.byref(message), None)
        except Exception:  # noqa: BLE001 - InvalidHandle: the node is being destroyed
            return False
        if code == 0:
            return True
        self._reset_error()  # rcl's error state is per thread: this one's is ours to clear
        if self.node.context.ok():
            self.node.get_logger().warning(
                f"backpressure on {pub.topic_name}: {self.why} (rcl returned {code}); waiting",
                throttle_duration_sec=5.0,
            )
        return False


class _Allocator(ctypes.Structure):
    """``rcutils_allocator_t``: four function pointers and a state."""

    _fields_ = [("functions", ctypes.c_void_p * 4), ("state", ctypes.c_void_p)]


class _TakenMessage(ctypes.Structure):
    """``rcl_serialized_message_t`` (``rcutils_uint8_array_t``) with its allocator, which rmw uses to grow it."""

    _fields_ = [
        ("buffer", ctypes.c_void_p),
        ("buffer_length", ctypes.c_size_t),
        ("buffer_capacity", ctypes.c_size_t),
        ("allocator", _Allocator),
    ]


RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401  # rcl/types.h: nothing to take


class _RawTake:
    """``rcl_take_serialized_message`` by ctypes (the GIL released during the call), then ``deserialize_message``.
    One buffer, reused (rmw grows it); ``free`` releases it."""

    def __init__(self, subscription: Any) -> None:
        self.subscription = subscription
        rcl, rcutils = ctypes.CDLL("librcl.so"), ctypes.CDLL("librcutils.so")
        self._take = rcl.rcl_take_serialized_message
        self._take.argtypes = [ctypes.c_void_p, ctypes.POINTER(_TakenMessage), ctypes.c_void_p, ctypes.c_void_p]
        self._take.restype = ctypes.c_int
        self._reset_error = rcutils.rcutils_reset_error
        default_allocator = rcutils.rcutils_get_default_allocator
        default_allocator.restype = _Allocator
        init = rcutils.rcutils_uint8_array_init
        init.argtypes = [ctypes.POINTER(_TakenMessage), ctypes.c_size_t, ctypes.POINTER(_Allocator)]
        self._fini = rcutils.rcutils_uint8_array_fini
        self._fini.argtypes = [ctypes.POINTER(_TakenMessage)]
        self.message = _TakenMessage()
        allocator = default_allocator()
        if init(ctypes.byref(self.message), 1024, ctypes.byref(allocator)) != 0:
            raise MemoryError("rcutils_uint8_array_init failed")
        self.info = ctypes.create_string_buffer(512)  # rmw_message_info_t (under 100 bytes), not read
        self.alive = True

    def take(self) -> Any:
        """The next message, or None when there is none."""
        from rclpy.serialization import deserialize_message

        sub = self.subscription
        with sub.handle:  # the subscription cannot be destroyed during the call
            code = self._take(sub.handle.pointer, ctypes.byref(self.message), self.info, None)
        if code != 0:
            self._reset_error()  # rcl's error state is per thread
            if code != RCL_RET_SUBSCRIPTION_TAKE_FAILED:
                raise RuntimeError(f"rcl_take_serialized_message on {sub.topic_name} returned {code}")
            return None
        data = ctypes.string_at(self.message.buffer, self.message.buffer_length)
        return data if sub.raw else deserialize_message(data, sub.msg_type)

    def free(self) -> None:
        if self.alive:
            self.alive = False
            self._fini(ctypes.byref(self.message))


def topic_name(key: str, under: str = "") -> str:
    """The name a node creates for topic ``key``: relative (resolved in its namespace), or under ``under``."""
    topic = TOPICS[key]
    return topic.name(under) if under else topic.relative


def one_subscription_wait_set(context: Any) -> Any:
    """rcl's wait set for one subscription and one guard condition: the only private rclpy API in agrl_ros.

    rclpy has no public wait set (``rclpy.wait_for_message`` builds this same one from the same internals), and
    the executor's rebuilds itself on every wake-up (see ``LockstepWait``). tests/ros/test_namespaces.py fails if
    rclpy changes it.
    """
    from rclpy.impl.implementation_singleton import rclpy_implementation

    return rclpy_implementation.WaitSet(1, 1, 0, 0, 0, 0, context.handle)


class LockstepWait:
    """Wait on one subscription alone and run its callback on each message taken.

    ``executor.spin_once`` rebuilds its wait set from every entity of the node (subscriptions, the six
    parameter services, guard conditions) and dispatches through a task on every wake-up. A lock-step round
    trip has two wake-ups on its critical path (the decision node's on the observation, the bridge's on the
    maneuver), so those two wait here on a wait set of one subscription, as ``rclpy.wait_for_message`` does;
    everything else is served by ``executor.spin_once(timeout_sec=0)`` off that path. The callback is the
    subscription's own, so a message the executor happens to take is handled the same way (docs/ros.md,
    Lock-step timing, has the figures).

    rclpy's wait releases the GIL, its take does not. With ``gil_free_take`` the message is taken serialized
    through rcl's C call by ctypes (GIL released, as ``Outbox`` publishes) and deserialized after: a take that
    a Fast DDS lock holds up then stops only this thread, not the process's Python.
    """

    def __init__(self, node: Node, subscription: Any, gil_free_take: bool = False) -> None:
        self.subscription = subscription
        self.context = node.context
        self.raw_take = _RawTake(subscription) if gil_free_take else None
        self.wait_set = one_subscription_wait_set(node.context)
        self.sigint: SignalHandlerGuardCondition | None = SignalHandlerGuardCondition(node.context)  # Ctrl-C wakes
        # run_node destroys it, after rclpy's signal thread has stopped and before the node's entities go
        node.__dict__.setdefault("_lockstep_waits", []).append(self)

    def spin_once(self, timeout_sec: float, busy_sec: float = 0.0) -> bool:
        """Wait up to ``timeout_sec`` for a message and run the callback on it; True if one was handled.

        The first ``busy_sec`` of the wait poll instead of blocking: see ``SimBridgeNode.busy_wait_s``.
        """
        if busy_sec > 0.0:
            start = time.perf_counter()
            end = start + min(busy_sec, timeout_sec)
            while time.perf_counter() < end:
                if self._take(0):
                    return True
            timeout_sec -= time.perf_counter() - start
        return self._take(max(0, int(timeout_sec * 1e9)))

    def _take(self, timeout_ns: int) -> bool:
        sub, wait_set = self.subscription, self.wait_set
        if self.sigint is None:
            raise ExternalShutdownException()
        wait_set.clear_entities()
        wait_set.add_subscription(sub.handle)
        wait_set.add_guard_condition(self.sigint.handle)
        wait_set.wait(timeout_ns)
        if not self.context.ok():
            raise ExternalShutdownException()
        if sub.handle.pointer not in wait_set.get_ready_entities("subscription"):
            return False
        if self.raw_take is not None:
            msg = self.raw_take.take()
        else:
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
            msg = None if taken is None else taken[0]
        if msg is None:
            return False
        sub.callback(msg)
        return True

    def destroy(self) -> None:
        """Empty and free the wait set, then unregister and free the Ctrl-C guard condition; the subscription
        itself is the node's. Idempotent. Safe only while no signal is being handled (see ``run_node``)."""
        if self.sigint is None:
            return
        if self.raw_take is not None:
            self.raw_take.free()
        self.wait_set.clear_entities()
        self.wait_set.destroy_when_not_in_use()
        self.sigint.destroy()
        self.sigint = None


def spin_lockstep(node: Node, executor: SingleThreadedExecutor, subscription: Any, poll_s: float = 0.05) -> None:
    """``executor.spin()`` for a node that answers one topic in lock step: that subscription through a
    ``LockstepWait``, and after each message or ``poll_s`` of quiet the executor for everything else."""
    hot = LockstepWait(node, subscription)  # destroyed by run_node, in its order
    while node.context.ok():
        hot.spin_once(poll_s)
        executor.spin_once(timeout_sec=0)


def run_node(
    make: Callable[[], Node],
    args: list[str] | None = None,
    body: Callable[[Node, SingleThreadedExecutor], int | None] | None = None,
) -> int:
    """Init rclpy, build the node, spin it (or run ``body``) on a SingleThreadedExecutor, shut down cleanly.

    rclpy's own handlers turn SIGINT and SIGTERM into a context shutdown, so a terminated node still runs
    its cleanup (``node.close()``: the trainer's last checkpoint, the recorder's bag close). A node that
    cannot start prints one line instead of a traceback and exits with status 2 for a bad parameter value
    (``ParameterError``), 1 for anything else (an unreadable initial checkpoint, say).

    SIGINT stops a node the way SIGTERM does, through rclpy's context shutdown alone: Python's own handler
    (KeyboardInterrupt) is set to ignore first, because a KeyboardInterrupt raised inside an rclpy call
    surfaces as a RuntimeError at a random point. Loops that do not spin check ``node.context.ok()``.
    Teardown order: rclpy's signal thread first (``stop_signal_thread``), then the lock-step wait sets, then
    ``close()``, then the node's entities, the executor and the context.
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # rclpy's handler, installed next, chains to nothing
    rclpy.init(args=sys.argv if args is None else args)
    executor = SingleThreadedExecutor()
    node: Node | None = None
    code = 0
    signalled = False
    try:
        node = make()
        warn_unknown_parameters(node)
        executor.add_node(node)
        if body is None:
            executor.spin()
        else:
            code = int(body(node, executor) or 0)
    except (KeyboardInterrupt, ExternalShutdownException):
        signalled = True
    except StartupError as err:
        print(f"[ERROR] {err}", file=sys.stderr)
        code = 2 if isinstance(err, ParameterError) else 1
    except Exception:
        # rclpy raises RCLError ("context is not valid") when the shutdown lands inside one of its calls
        if executor.context.ok():
            raise
        signalled = True
    finally:
        stop_signal_thread(executor.context, signalled)
        if node is not None:
            for wait in node.__dict__.get("_lockstep_waits", []):
                wait.destroy()
            close = getattr(node, "close", None)
            if close is not None:
                close()
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()
    return code


def stop_signal_thread(context: Any, signalled: bool) -> None:
    """Stop rclpy's signal thread before anything it touches is destroyed.

    On SIGINT or SIGTERM that thread triggers every registered Ctrl-C guard condition (the executor's, each
    ``LockstepWait``'s) and then shuts the context down, holding no lock against their destruction: one
    destroyed during that pass is a use after free (SIGSEGV). The context is shut down last in a pass, so
    once it is not ok the pass is over; uninstalling the handlers then joins the thread, and a second signal
    during teardown cannot start another pass: SIGINT stays ignored (the process is ending), SIGTERM terminates.
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # replaces rclpy's handler: no new pass
    if signalled:
        deadline = time.monotonic() + 5.0  # a bound only: the join below also waits for a pass in progress
        while context.ok() and time.monotonic() < deadline:
            time.sleep(0.01)  # releases the GIL to the signal thread
    uninstall_signal_handlers()


class StartupError(RuntimeError):
    """A node cannot start; the message is the whole explanation (no traceback). Exit status 1."""


class ParameterError(StartupError):
    """A parameter value a node cannot use; the message names it. Exit status 2, like a CLI usage error."""
