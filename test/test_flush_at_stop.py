"""A stopping node waits for its subscribers' acknowledgements (ros_util.flush_publishers), and says
which topics a reader left unacknowledged.

The reader is a second process on the topics; SIGSTOP freezes it after the match, so it can
acknowledge nothing: what a reader that matched late (or is stuck) looks like to the writer.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

rclpy = pytest.importorskip('rclpy')

from std_msgs.msg import String  # noqa: E402

from improper_mixer.ros_util import HISTORY_QOS, STREAM_QOS, flush_publishers  # noqa: E402

from test_bag_common import wait_for  # noqa: E402

READER = textwrap.dedent('''
    import sys
    import rclpy
    from std_msgs.msg import String
    from improper_mixer.ros_util import HISTORY_QOS, STREAM_QOS
    rclpy.init()
    node = rclpy.create_node('flush_reader')
    node.create_subscription(String, 'history', lambda m: None, HISTORY_QOS)
    node.create_subscription(String, 'stream', lambda m: None, STREAM_QOS)
    print('ready', flush=True)
    try:
        rclpy.spin(node)
    except BaseException:
        pass
''')


def test_flush_waits_for_acknowledgements_and_names_the_topics_left(ros_domain, capfd):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    node = rclpy.create_node('flush_writer', context=ctx)
    history = node.create_publisher(String, 'history', HISTORY_QOS)
    stream = node.create_publisher(String, 'stream', STREAM_QOS)
    reader = subprocess.Popen([sys.executable, '-c', READER], env=dict(os.environ), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for(lambda: history.get_subscription_count() and stream.get_subscription_count(), 30,
                 'the reader matched on both topics')
        history.publish(String(data='kept'))
        stream.publish(String(data='live'))
        assert flush_publishers([node], timeout=10.0, history_timeout=10.0)   # a live reader acknowledges
        os.killpg(reader.pid, signal.SIGSTOP)   # frozen: it acknowledges nothing
        history.publish(String(data='kept 2'))
        stream.publish(String(data='live 2'))
        t0 = time.monotonic()
        assert not flush_publishers([node], timeout=0.3, history_timeout=0.5)
        assert time.monotonic() - t0 < 5.0      # bounded by the budgets (plus the call overheads)
        err = capfd.readouterr().err
        assert 'not every subscriber acknowledged' in err and '/history' in err and '/stream' in err, err
        os.killpg(reader.pid, signal.SIGCONT)
        assert flush_publishers([node], timeout=10.0, history_timeout=10.0)   # it catches up
    finally:
        os.killpg(reader.pid, signal.SIGCONT)
        os.killpg(reader.pid, signal.SIGINT)
        try:
            reader.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(reader.pid, signal.SIGKILL)
            reader.wait(5)
        node.destroy_node()
        rclpy.shutdown(context=ctx)
