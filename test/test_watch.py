"""The per-step publishers of cpi2_ros.ros.watch, in one process.

A BytesPublisher delivers packed bytes and message objects alike, and refuses to publish once
destroyed; a watched publisher's Watch sees its subscriber.
"""

import os
import time

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from msg_helpers import fill_state, make_state_msg
from msg_helpers.raw import state_decoder

pytestmark = pytest.mark.graph  # every test here starts ROS 2 nodes


@pytest.fixture(scope="module")
def node():
    import rclpy
    from rclpy.context import Context

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ctx = Context()
    rclpy.init(context=ctx, domain_id=92)
    n = rclpy.create_node("watch_test", context=ctx)
    yield n
    n.destroy_node()
    ctx.try_shutdown()


def _spin_until(node, done, timeout=10.0):
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=node.context)
    ex.add_node(node)
    t0 = time.monotonic()
    while not done() and time.monotonic() - t0 < timeout:
        ex.spin_once(timeout_sec=0.05)
    ex.remove_node(node)
    return done()


def test_bytes_and_messages_arrive_alike(node):
    from cpi2_ros.ros.qos import RELIABLE_STEP_QOS
    from cpi2_ros.ros.watch import BytesPublisher, watched_publisher

    pub, watch = watched_publisher(node, Float64MultiArray, "watch_test/a", RELIABLE_STEP_QOS)
    assert isinstance(pub, BytesPublisher) and not watch.on
    got = []
    sub = node.create_subscription(
        Float64MultiArray, "watch_test/a", got.append, RELIABLE_STEP_QOS
    )
    assert _spin_until(node, lambda: watch.on and pub.get_subscription_count() == 1)
    msg = fill_state(make_state_msg(), 3, 4, 0.5, (1.0, 2.0), (3.0, 4.0))
    pub.publish(state_decoder().pack(3, 4, 0.5, 1.0, 2.0, 3.0, 4.0))  # bytes: publish_raw
    pub.publish(msg)  # a message: Publisher.publish
    assert _spin_until(node, lambda: len(got) == 2)
    assert [list(m.data) for m in got] == [list(msg.data)] * 2
    assert got[0] == got[1] == msg
    with pytest.raises(TypeError):
        pub.publish("not a message")
    node.destroy_subscription(sub)
    node.destroy_publisher(pub)
    with pytest.raises(Exception, match="invalid"):  # a destroyed publisher refuses bytes too
        pub.publish(serialize_message(msg))


def test_watched_gains_are_the_fill_functions_messages(node):
    """Watched, ``stiffness`` and ``desired`` carry each command's schedule row.

    The packed bytes deserialize to what ``fill_stiffness`` and ``fill_point`` make.
    """
    from rclpy.serialization import deserialize_message

    from cpi2_ros.core.experiment import Session
    from cpi2_ros.core.policies import policy_fields
    from cpi2_ros.core.settings import load_settings
    from cpi2_ros.graph.protocol import NS
    from cpi2_ros.graph.rollout_guard import policy_check
    from cpi2_ros.ros.impedance_controller_node import ImpedanceControllerNode
    from msg_helpers import fill_point, fill_stiffness, make_point_msg, make_stiffness_msg
    from msg_helpers import pack_record

    ctl = ImpedanceControllerNode(context=node.context)
    try:
        sent = {"cmd": [], "stiff": [], "des": []}
        for key in sent:
            pub = getattr(ctl, f"pub_{key}")
            pub.publish = (lambda out, t: lambda b: out.append(deserialize_message(b, t)))(
                sent[key], pub.msg_type
            )
        ctl._stiff_watch.on = ctl._des_watch.on = True
        session = Session(load_settings("via-points"), "cpi2", [0])
        f = policy_fields(session.policy, session.learner.mean[0], 1)
        f["token"] = np.array([0.0])
        f["check"] = np.array([policy_check(0, f, session.policy.kind)])
        ctl.on_policy(serialize_message(pack_record(session.policy.kind, f)))
        st = make_state_msg()
        for step in range(3):
            t_ns = 2_000_000 * (step + 1)
            ctl.on_state(
                serialize_message(fill_state(st, 1, step, t_ns / NS, (0.01, 0.02), (0.1, 0.0)))
            )
            row = ctl.machine.row
            K = [row[0:2], row[2:4]]
            assert sent["stiff"][-1] == fill_stiffness(make_stiffness_msg(), K)
            assert sent["des"][-1] == fill_point(make_point_msg(), t_ns, row[4:6])
        assert len(sent["cmd"]) == len(sent["stiff"]) == len(sent["des"]) == 3
        assert ctl.diag.counts == {}
    finally:
        ctl.destroy_node()
