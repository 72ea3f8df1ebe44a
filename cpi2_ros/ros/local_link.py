"""The composed worker's intra-process hand-over of state and command, like rclcpp's.

In one process the simulator's state bytes go straight to the controller's ``on_state``, and
the controller's command bytes straight to the simulator's ``on_command``: neither node has a
DDS subscription to the other's per-step topic.  Each state and command still goes out on DDS
while anything outside the process subscribes to it (``ros2 topic echo``, a learner recording
per-step topics); matched events keep that count (:class:`~cpi2_ros.ros.watch.Watch`), not a
graph query per step.

A hand-over is a call, and a rollout is a ping-pong of them: the :class:`Trampoline` queues each
one and the outermost call drains the queue, so that a rollout's steps run one after the other
in the callback that set it going (a start, a policy, a resend) without deepening the stack.
That callback finishes first (the controller's stiffness and desired point of the command it
sent go out before the simulator takes the command), as with a message through DDS.

:class:`Trampoline` and :class:`Handover` hold the logic and import no ROS; :func:`link` wires
them into a simulator and a controller node with rclpy's public API.
"""

from __future__ import annotations

import inspect
from collections import deque
from typing import Callable

Handler = Callable[[bytes], None]


class Trampoline:
    """Hand-overs queued and run one after the other by the outermost call.

    :meth:`send` queues ``handler(data)``; outside any :meth:`entry` or drain it drains at
    once.  :meth:`entry` wraps a callback (a subscription's, a timer's): the queue is drained
    when the callback returns.  A handler that raises ends the drain; what it left queued is
    dropped, so that the next callback starts clean (a message lost in transit, which the
    simulator's resend timer covers).
    """

    def __init__(self):
        self.queue: deque[tuple[Handler, bytes]] = deque()
        self.busy = False  # draining, or in an entry: a hand-over only queues

    def send(self, handler: Handler, data: bytes) -> None:
        self.queue.append((handler, data))
        if not self.busy:
            self._run(None)

    def drain(self) -> None:
        """Run what is queued, and what that queues, unless a drain or an entry runs already."""
        self._run(None)

    def queued(self) -> int:
        """Return how many hand-overs wait (0 in a handler of a lockstep pair)."""
        return len(self.queue)

    def entry(self, callback: Callable, n_args: int) -> Callable:
        """Return ``callback`` of ``n_args`` arguments, its hand-overs run when it returns.

        rclpy passes a subscription's message info, or a timer's, only to a callback that
        takes it: the wrapper takes as many arguments as ``callback``.
        """
        run = self._run
        if n_args == 0:
            return lambda: run(callback)
        if n_args == 1:
            return lambda msg: run(callback, msg)
        return lambda msg, info: run(callback, msg, info)

    def _run(self, callback: Callable | None, *args) -> None:
        if self.busy:  # a callback run from a handler (an executor spun there): the outer drain
            # takes its hand-overs
            if callback is not None:
                callback(*args)
            return
        self.busy = True
        queue = self.queue
        pop = queue.popleft
        try:
            if callback is not None:
                callback(*args)
            while queue:
                handler, data = pop()
                handler(data)
        finally:
            queue.clear()
            self.busy = False


class Handover:
    """A publisher stand-in: each message goes to ``handler`` and, while watched, to ``pub``.

    ``watch`` is the :class:`~cpi2_ros.ros.watch.Watch` of ``pub`` (its external subscribers:
    the process's own reader is gone).  Anything else is ``pub``'s (``topic_name``,
    ``qos_profile``, ``get_subscription_count``).
    """

    def __init__(self, pub, watch, trampoline: Trampoline, handler: Handler):
        self.pub, self.watch = pub, watch
        self._trampoline, self._handler = trampoline, handler
        self._append = trampoline.queue.append

    def publish(self, data: bytes) -> None:
        if self.watch.on:  # the copy for outside goes first: a recorder sees steps in order
            self.pub.publish(data)
        # Trampoline.send, inlined: this is the per-step path
        self._append((self._handler, data))
        if not self._trampoline.busy:
            self._trampoline.drain()

    def __getattr__(self, name: str):
        return getattr(self.pub, name)


def n_args(callback: Callable) -> int | None:
    """Return how many positional arguments ``callback`` takes: 0, 1 or 2 (None: another)."""
    sig = inspect.signature(callback)
    for n in range(3):
        try:
            sig.bind(*(None,) * n)
            return n
        except TypeError:
            continue
    return None


def _reader(node, callback: Handler, topic: str):
    """Return ``node``'s subscription on ``topic`` that calls ``callback`` (None: none)."""
    return next(
        (s for s in node.subscriptions if s.callback == callback and s.topic_name == topic), None
    )


def _hand_over(trampoline: Trampoline, src, attr: str, dst, handler: Handler) -> bool:
    """Replace ``src.<attr>`` by a :class:`Handover` to ``dst``'s ``handler``; False: no match.

    Only a reader of ``dst`` on the very topic of the publisher (after remapping) is replaced:
    a pair remapped apart keeps talking through DDS.
    """
    from .watch import watched_publisher

    old = getattr(src, attr)
    topic = old.topic_name
    sub = _reader(dst, handler, topic)
    if sub is None:
        return False
    dst.destroy_subscription(sub)
    # The same topic, type and offer, with matched events: they count outside readers only.
    pub, watch = watched_publisher(src, old.msg_type, topic, old.qos_profile)
    src.destroy_publisher(old)
    setattr(src, attr, Handover(pub, watch, trampoline, handler))
    return True


def link(sim, ctl) -> Trampoline:
    """Hand states from ``sim`` to ``ctl`` and commands back inside the process.

    ``sim`` is a :class:`~cpi2_ros.ros.simulator_node.SimulatorNode`, ``ctl`` an
    :class:`~cpi2_ros.ros.impedance_controller_node.ImpedanceControllerNode`; call it before
    their nodes join an executor.  Their other callbacks become the trampoline's entries.
    """
    trampoline = Trampoline()
    linked = [
        name
        for name, src, attr, dst, handler in (
            ("state", sim, "pub_state", ctl, ctl.on_state),
            ("command", ctl, "pub_cmd", sim, sim.on_command),
        )
        if _hand_over(trampoline, src, attr, dst, handler)
    ]
    unlinked = [n for n in ("state", "command") if n not in linked]
    sim.get_logger().info(
        f"{' and '.join(linked) or 'nothing'} handed over inside the process"
        + (f"; {' and '.join(unlinked)} through DDS (remapped apart)" if unlinked else "")
    )
    for node in (sim, ctl):
        for sub in node.subscriptions:
            n = n_args(sub.callback)
            if n in (1, 2):
                sub.callback = trampoline.entry(sub.callback, n)
        for timer in node.timers:
            # a timer callback with an argument gets the timer's info by its annotation, which
            # a wrapper would hide: such a timer keeps its callback (its hand-overs drain at once)
            if timer.callback is not None and n_args(timer.callback) == 0:
                timer.callback = trampoline.entry(timer.callback, 0)
    return trampoline
