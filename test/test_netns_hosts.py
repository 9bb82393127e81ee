"""DDS across hosts made of network namespaces (test/netns_hosts.py): traffic crosses the veths, and only them.

A talker on host 0 and listeners on hosts 1 and 2 exchange std_msgs/String over one ROS domain with
discovery range SUBNET and Fast DDS on UDPv4 only. The veth byte counters must grow by at least
the payload each host sent or received (a shared-memory shortcut between processes of one kernel
would leave them near zero). Meanwhile an rclpy listener in the machine's own (root) namespace,
on the same domain and topic with LOCALHOST discovery, hears a control talker of the root
namespace but nothing from the hosts and sees none of their publishers, while the host listeners
fail on any message but the host talker's (so the control never reaches them). The structural leakage
checks hold, and every namespace is gone afterwards: after success, after an exception inside the
``with``, and (cleaned by the next run) after the owning process was SIGKILLed. On a bridge that
drops multicast, a Fast DDS discovery server or ROS_STATIC_PEERS connects the hosts instead.

Needs root and ``ip netns``; skipped with the reason otherwise.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from conftest import ROOT, fresh_domain
from netns_hosts import (NetnsHosts, clean_stale, list_netns, netns_hosts,  # noqa: F401 (fixture)
                         netns_unavailable_reason, require_netns)

SIZE = 8000          # payload characters per message: > MTU, so each message is several fragments
WANT = 40            # well-formed messages each host listener must hear
PERIOD = 0.02        # talker period (s)
DEADLINE = 60.0      # s for the listeners to hear WANT messages each (and exit): alone it takes
#                      3-5 s; beside a fleet graph on two cores one took ~20 s

TALKER = textwrap.dedent('''
    """Publish String '<prefix>:<seq>:' + 'x' * size every period s on topic until SIGINT."""
    import sys
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from std_msgs.msg import String

    topic, prefix, size, period, name = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5]
    rclpy.init()
    node = rclpy.create_node(name)
    pub = node.create_publisher(String, topic, 10)
    sent = [0]

    def tick():
        pub.publish(String(data=f'{prefix}:{sent[0]}:' + 'x' * size))
        sent[0] += 1

    node.create_timer(period, tick)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    print(f'sent {sent[0]}', flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
''')

LISTENER = textwrap.dedent('''
    """Hear `want` messages 'seq:<n>:' + 'x' * size (n increasing) on topic, print 'done', exit 0; exit 3 on any other.

    Stopped by SIGINT before that, it prints 'stopped <count>' and exits 0.
    """
    import sys
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from std_msgs.msg import String

    topic, want, size, name = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    rclpy.init()
    node = rclpy.create_node(name)
    state = {'count': 0, 'last': -1, 'bad': None}

    def heard(msg):
        parts = msg.data.split(':', 2)
        ok = (len(parts) == 3 and parts[0] == 'seq' and parts[1].isdigit() and int(parts[1]) > state['last']
              and len(parts[2]) == size and not parts[2].strip('x'))
        if not ok:
            state['bad'] = msg.data[:40]
            return
        state['last'] = int(parts[1])
        state['count'] += 1

    node.create_subscription(String, topic, heard, 10)
    try:
        while rclpy.ok() and state['count'] < want and state['bad'] is None:
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):   # stopped before `want`: say how many
        print(f'stopped {state["count"]}', flush=True)
        sys.exit(0)
    if state['bad'] is not None:
        print(f'bad message {state["bad"]!r}', flush=True)
        sys.exit(3)
    print(f'done {state["count"]}', flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
''')


@pytest.fixture
def scripts(tmp_path):
    talker, listener = tmp_path / 'talker.py', tmp_path / 'listener.py'
    talker.write_text(TALKER)
    listener.write_text(LISTENER)
    return str(talker), str(listener)


class RootListener:
    """An rclpy subscriber in the test process (root namespace, LOCALHOST discovery) counting messages by prefix."""

    def __init__(self, domain: int, topic: str):
        rclpy = pytest.importorskip('rclpy')
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String
        self.rclpy = rclpy
        self.topic = topic
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node('root_listener', context=self.ctx)
        self.heard: dict[str, int] = {}
        self.control_heard = threading.Event()
        self.node.create_subscription(String, topic, self._on_message, 10)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        try:
            while self.ctx.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception:   # the context was shut down under spin_once
            pass

    def _on_message(self, msg):
        prefix = msg.data.split(':', 1)[0]
        self.heard[prefix] = self.heard.get(prefix, 0) + 1
        if prefix == 'ctl':
            self.control_heard.set()

    def node_names(self) -> set[str]:
        return {name for name, _ns in self.node.get_node_names_and_namespaces()}

    def wait_for_node(self, name: str, deadline: float) -> set[str]:
        """The graph's node names once ``name`` is among them, or at ``deadline``.

        rmw learns node names from its discovery-info topic, later than DDS matches endpoints.
        """
        while True:
            names = self.node_names()
            if name in names or time.monotonic() > deadline:
                return names
            time.sleep(0.05)

    def close(self):
        self.rclpy.try_shutdown(context=self.ctx)
        self.thread.join(5.0)


def _communicate(proc, deadline):
    try:
        out, _ = proc.communicate(timeout=max(0.1, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        return None
    return out


def test_dds_between_hosts_crosses_the_veths_and_nothing_leaks(scripts):
    require_netns()
    talker_py, listener_py = scripts
    domain = fresh_domain()
    topic = f'/netns_chatter_{os.getpid()}'
    root = RootListener(domain, topic)
    control = None
    try:
        with NetnsHosts(3, domain) as hosts:
            names = [*hosts.names, hosts.bridge]
            assert set(names) <= set(list_netns())
            assert hosts.leakage_problems() == []
            before = [hosts.counters(i) for i in range(3)]
            # The root namespace's own talker (LOCALHOST, this test's environment): the root listener's control.
            control = subprocess.Popen([sys.executable, talker_py, topic, 'ctl', '10', '0.05', 'root_control'],
                                       env=dict(os.environ, ROS_DOMAIN_ID=str(domain)), stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL,
                                       start_new_session=True)
            run = dict(stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            listeners = [hosts.popen(i, [sys.executable, listener_py, topic, str(WANT), str(SIZE),
                                         f'netns_listener{i}'], **run) for i in (1, 2)]
            talker = hosts.popen(0, [sys.executable, talker_py, topic, 'seq', str(SIZE), str(PERIOD), 'netns_talker'],
                                 **run)
            deadline = time.monotonic() + DEADLINE
            outs = [_communicate(p, deadline) for p in listeners]
            after = [hosts.counters(i) for i in range(3)]
            assert root.control_heard.wait(max(0.1, deadline - time.monotonic())), \
                'the root listener heard not even the root control talker: its silence would prove nothing'
            root_nodes = root.wait_for_node('root_control', deadline)
            root_publishers = root.node.count_publishers(topic)
            problems = hosts.leakage_problems()
            talker_code = hosts.stop(talker)
            talker_out = talker.stdout.read()

            for i, (proc, out) in enumerate(zip(listeners, outs), start=1):
                if out is None:   # SIGINT: it says how many it heard (none: no match; some: a slow link)
                    hosts.stop(proc)
                    said = proc.communicate()[0]   # a retried communicate keeps what the first one read
                    pytest.fail(f'host {i} listener heard fewer than {WANT} messages in {DEADLINE} s: '
                                f'{said.strip()!r}; talker: {talker_out.strip()!r}')
                assert proc.returncode == 0 and out.strip().endswith(f'done {WANT}'), (i, proc.returncode, out)
            assert talker_code == 0, talker_out
            delta = [{k: a[k] - b[k] for k in a} for b, a in zip(before, after)]
            # Fast DDS sends each reliable sample to each matched reader: two readers, WANT samples or more each.
            assert delta[0]['tx_bytes'] >= 2 * WANT * SIZE, delta
            for i in (1, 2):
                assert delta[i]['rx_bytes'] >= WANT * SIZE, delta
            assert problems == []
            assert root.heard.get('seq', 0) == 0, root.heard
            assert root_publishers == 1, 'the root namespace sees a publisher other than its control talker'
            assert not root_nodes & {'netns_talker', 'netns_listener1', 'netns_listener2'}, root_nodes
            assert 'root_control' in root_nodes
    finally:
        if control is not None and control.poll() is None:
            os.killpg(control.pid, signal.SIGINT)
            try:
                control.wait(10.0)
            except subprocess.TimeoutExpired:
                os.killpg(control.pid, signal.SIGKILL)
                control.wait()
        root.close()
    assert control.returncode == 0, control.stdout.read()
    assert not set(names) & set(list_netns()), 'namespaces left behind'


@pytest.mark.parametrize('discovery', ['server', 'static_peers'])
def test_unicast_discovery_when_the_network_drops_multicast(scripts, discovery, netns_hosts):
    """Peers find each other through a Fast DDS discovery server, or ROS_STATIC_PEERS on one side alone.

    The bridge floods no multicast, so plain SUBNET discovery cannot work: a listener on host 0
    with neither setting, running while host 2 hears everything, hears nothing.
    """
    talker_py, listener_py = scripts
    topic = '/netns_unicast'
    hosts = netns_hosts(3, fresh_domain(), multicast=False)
    run = dict(stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    server = None
    if discovery == 'server':
        # The discovery server of the Fast DDS wheels, on host 0 (`fastdds discovery`, default port 11811).
        server = hosts.popen(0, ['fastdds', 'discovery', '-i', '0', '-l', hosts.addresses[0], '-p', '11811'],
                             **run)
        talker_env = listener_env = {'ROS_DISCOVERY_SERVER': f'{hosts.addresses[0]}:11811'}
    else:
        # scripts/env.sh's LOCALHOST range kept, and only the talker names the listener's host.
        talker_env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_STATIC_PEERS': hosts.addresses[2]}
        listener_env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    deaf = hosts.popen(0, [sys.executable, listener_py, topic, str(WANT), '100', 'multicast_only_listener'],
                       **run)
    listener = hosts.popen(2, [sys.executable, listener_py, topic, str(WANT), '100', 'unicast_listener'],
                           env_extra=listener_env, **run)
    talker = hosts.popen(1, [sys.executable, talker_py, topic, 'seq', '100', str(PERIOD), 'unicast_talker'],
                         env_extra=talker_env, **run)
    out = _communicate(listener, time.monotonic() + DEADLINE)
    deaf_code = hosts.stop(deaf)
    deaf_out = deaf.stdout.read()
    talker_code = hosts.stop(talker)
    assert out is not None, f'no {WANT} messages through {discovery} discovery in {DEADLINE} s'
    assert listener.returncode == 0 and out.strip().endswith(f'done {WANT}'), out
    assert talker_code == 0
    assert deaf_code == 0 and deaf_out.strip().endswith('stopped 0'), deaf_out
    if server is not None:
        assert server.poll() is None, 'the discovery server died'
        hosts.stop(server)
        assert 'Server is running' in server.stdout.read()
    assert hosts.leakage_problems() == []


@pytest.mark.parametrize('error', [RuntimeError, KeyboardInterrupt])
def test_teardown_after_an_exception_stops_processes_and_deletes_namespaces(error):
    require_netns()
    with pytest.raises(error, match='inside the with'):
        with NetnsHosts(2, fresh_domain()) as hosts:
            names = [*hosts.names, hosts.bridge]
            sleeper = hosts.popen(1, ['sleep', '60'])
            assert sleeper.poll() is None
            raise error('inside the with')
    assert sleeper.returncode is not None, 'the process started in a host outlived the teardown'
    assert not set(names) & set(list_netns())


def test_namespaces_of_a_killed_run_are_cleaned_by_the_next(tmp_path):
    require_netns()
    child = subprocess.Popen(
        [sys.executable, '-c', textwrap.dedent('''
            import sys, time
            sys.path.insert(0, sys.argv[1])
            from netns_hosts import NetnsHosts
            hosts = NetnsHosts(2, 5)
            hosts.open()
            sleeper = hosts.popen(0, ['sleep', '60'])
            print(sleeper.pid, ' '.join([*hosts.names, hosts.bridge]), flush=True)
            time.sleep(60)
        '''), str(ROOT / 'test')],
        stdout=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        pid, *stale = child.stdout.readline().split()
        assert len(stale) == 3, stale
    finally:
        os.killpg(child.pid, signal.SIGKILL)   # no teardown runs: its namespaces and its sleep stay behind
        child.wait()
    assert set(stale) <= set(list_netns())
    with NetnsHosts(1, fresh_domain()) as hosts:
        assert not set(stale) & set(list_netns()), 'the next run did not clean the killed run\'s namespaces'
        # Namespaces whose owner is alive (ours now) are left alone by the stale sweep.
        assert clean_stale() == []
        assert hosts.names[0] in list_netns()
    assert _gone(int(pid), 5.0), 'the process left inside a stale namespace was not killed'


def _gone(pid: int, timeout: float) -> bool:
    """Whether ``pid`` has exited (absent, or a zombie awaiting its reaper) within ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        try:
            with open(f'/proc/{pid}/stat') as f:
                if f.read().rsplit(')', 1)[1].split()[0] == 'Z':
                    return True
        except FileNotFoundError:
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.05)


def test_bad_arguments_are_value_errors():
    with pytest.raises(ValueError, match='count'):
        NetnsHosts(0, 1)
    with pytest.raises(ValueError, match='domain'):
        NetnsHosts(2, 300)
    if netns_unavailable_reason() is None:
        with NetnsHosts(2, fresh_domain()) as hosts:
            with pytest.raises(ValueError, match='host index'):
                hosts.popen(2, ['true'])
            with pytest.raises(ValueError, match='argv'):
                hosts.popen(0, [])
