"""The simulator and base-controller nodes in one process: protocol, stamps and bit-exact numbers.

Each test runs the node(s) under test and a probe node on one executor in an isolated domain,
and compares what comes out with the numpy models driven offline with the same noise blocks.
Also checks the raw CDR codecs the hot loop uses against rclpy's own (de)serializer.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from improper_mixer import scenarios  # noqa: E402
from improper_mixer.plant import noise_stride  # noqa: E402
from improper_mixer.streams import PLANT, EpisodeStream  # noqa: E402
from sim_nodes import node_common as nc  # noqa: E402
from sim_nodes.controller_nodes import ControllerNode  # noqa: E402
from sim_nodes.sim_node import SimNode  # noqa: E402


# -- codecs ---------------------------------------------------------------------------------------
@pytest.mark.parametrize('names,pos,vel', [
    (['cart', 'pole'], [1.5, -2.25], [3.0, 1e-300]),
    (['queue_1', 'queue_2'], [0.0, 7.0], []),
    ([f'queue_{i}' for i in range(1, 6)], [1.0, 2.0, 3.0, 4.0, 5.0], []),
    (['reward', 'terminated'], [-41.0, 1.0], []),
    (['a'], [math.pi], [math.e]),
])
def test_joint_state_codec_matches_rclpy(names, pos, vel):
    packer = nc.JointStatePacker(names, len(pos), len(vel))
    raw = packer.pack(12, 345, pos, vel)
    msg = deserialize_message(raw, JointState)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 345)
    assert list(msg.name) == names and list(msg.position) == pos and list(msg.velocity) == vel
    assert list(msg.effort) == []
    # and our parser reads rclpy's bytes, whatever the frame_id and names
    for frame in ('', 'x', 'base_link', 'abc'):
        m = JointState(name=names, position=pos, velocity=vel)
        m.header.frame_id = frame
        m.header.stamp.sec, m.header.stamp.nanosec = 7, 8
        stamp, p, v, e = nc.parse_joint_state(serialize_message(m))
        assert stamp == nc._STAMP.pack(7, 8) and list(p) == pos and list(v) == vel and e == ()


def test_wrench_and_clock_codecs_match_rclpy():
    raw = nc.WrenchPacker().pack(3, 4, -7.125)
    msg = deserialize_message(raw, WrenchStamped)
    assert msg.wrench.force.x == -7.125 and (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 4)
    for frame in ('', 'odom', 'abcdefg'):
        m = WrenchStamped()
        m.header.frame_id = frame
        m.header.stamp.sec = 9
        m.wrench.force.x = 0.1
        m.wrench.torque.z = 5.0
        assert nc.parse_wrench_force_x(serialize_message(m)) == (nc._STAMP.pack(9, 0), 0.1)
    clock = deserialize_message(nc.pack_clock(5, 6), Clock)
    assert (clock.clock.sec, clock.clock.nanosec) == (5, 6)


def test_command_codecs_reject_and_recognise_safe_commands():
    j = nc.JointCommandCodec(2)
    assert j.parse(serialize_message(JointState()))[1:] == (None, True)          # the mixer's safe command
    assert j.parse(serialize_message(JointState(position=[1.0])))[1:] == (None, False)
    assert j.parse(serialize_message(JointState(position=[float('nan'), 0.0])))[1:] == (None, False)
    assert j.parse(serialize_message(JointState(position=[0.0, 1.0])))[1:] == ([0.0, 1.0], False)
    w = nc.WrenchCommandCodec()
    m = WrenchStamped()
    m.wrench.force.x = float('inf')
    assert w.parse(serialize_message(m))[1] is None


# -- harness --------------------------------------------------------------------------------------
class Probe:
    """A probe node plus the nodes under test on one executor in a private context."""

    def __init__(self, domain, namespace='/t'):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.ns = namespace
        self.node = rclpy.create_node('probe', namespace=namespace, context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.nodes = []
        self.inbox = {}

    def add(self, node):
        self.nodes.append(node)
        self.ex.add_node(node)
        return node

    def listen(self, topic, cls):
        box = self.inbox.setdefault(topic, [])
        self.node.create_subscription(cls, topic, box.append, nc.STREAM_QOS)
        return box

    def spin_until(self, cond, timeout=5.0):
        t0 = time.monotonic()
        while not cond():
            if time.monotonic() - t0 > timeout:
                raise AssertionError('timed out waiting for the nodes')
            self.ex.spin_once(timeout_sec=0.02)

    def settle(self, seconds=0.3):
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            self.ex.spin_once(timeout_sec=0.02)

    def call_reset(self, service='plant/reset'):
        client = getattr(self, '_client', None) or self.node.create_client(Trigger, service)
        self._client = client
        assert client.wait_for_service(timeout_sec=5.0)
        fut = client.call_async(Trigger.Request())
        self.spin_until(fut.done)
        return fut.result()

    def close(self):
        self.ex.shutdown()
        for n in self.nodes + [self.node]:
            n.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def probe(ros_domain):
    p = Probe(ros_domain)
    yield p
    p.close()


def _plant(probe, scenario, **extra):
    sc = scenarios.load_scenario(scenario)
    params = {**sc.plant, **extra}
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = probe.add(SimNode('plant', default_plant=sc.plant['plant'], namespace=probe.ns,
                             parameter_overrides=overrides, context=probe.ctx))
    return sc, params, node


class Offline:
    """The same plant driven directly, reading the plant stream exactly as the node must."""

    def __init__(self, params):
        self.plant = scenarios.build_plant(params)
        self.stride = noise_stride(self.plant, int(params['episode_length']))
        self.stream = EpisodeStream(int(params['seed']), PLANT, self.stride)
        self.k = 0

    def reset(self):
        self.stream.start(self.k)
        s = self.plant.reset(self.stream.draw(self.plant.start_noise_dim)[None], episodes=np.array([self.k]))
        self.k += 1
        return s

    def step(self, action):
        return self.plant.step(np.array([action], dtype=np.float64),
                               self.stream.draw(self.plant.step_noise_dim)[None])


def _cmd_joint(stamp, values):
    m = JointState(name=[f'queue_{i + 1}' for i in range(len(values))], position=list(values))
    m.header.stamp = stamp
    return m


# -- the simulator node ---------------------------------------------------------------------------
def test_queue_plant_lockstep_protocol_matches_offline(probe):
    sc, params, plant = _plant(probe, 'queues-unequal')
    off = Offline(params)
    states = probe.listen('plant/state', JointState)
    rewards = probe.listen('plant/reward', JointState)
    clocks = []
    probe.node.create_subscription(Clock, '/clock', clocks.append, 10)
    cmd = probe.node.create_publisher(JointState, 'plant/command', nc.STREAM_QOS)
    probe.settle(0.3)
    assert states == [] and rewards == []  # nothing before the first reset

    resp = probe.call_reset()
    assert resp.success and resp.message == 'episode=0 stamp_ns=10000000'
    probe.spin_until(lambda: states)
    expect = off.reset()
    assert list(states[0].name) == ['queue_1', 'queue_2']
    assert np.array_equal(states[0].position, expect[0])
    assert (states[0].header.stamp.sec, states[0].header.stamp.nanosec) == (0, 10_000_000)
    probe.spin_until(lambda: clocks)
    assert clocks[-1].clock.nanosec == 10_000_000

    # a command for another tick is ignored (and counted); the one for this tick steps once
    stale = states[-1].header.stamp.__class__(sec=0, nanosec=5)
    cmd.publish(_cmd_joint(stale, [1.0, 0.0]))
    probe.settle(0.2)
    assert plant.ignored == 1 and len(states) == 1
    actions = [[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [1.0, 0.0]] * 5
    for i, a in enumerate(actions):
        cmd.publish(_cmd_joint(states[-1].header.stamp, a))
        probe.spin_until(lambda: len(states) == i + 2 and len(rewards) == i + 1)
        s, r, term = off.step(a)
        assert np.array_equal(states[-1].position, s[0])
        assert list(rewards[-1].name) == ['reward', 'terminated']
        assert rewards[-1].position[0] == r[0] and rewards[-1].position[1] == float(term[0])
        assert rewards[-1].header.stamp == states[-2].header.stamp  # the state the step started from
        assert states[-1].header.stamp.nanosec == states[-2].header.stamp.nanosec + 10_000_000
        cmd.publish(_cmd_joint(states[-2].header.stamp, a))  # a duplicate for the old tick: ignored
    probe.settle(0.2)
    assert plant.ignored == 1 + len(actions) and plant.steps == len(actions)

    # non-finite: rejected, the neutral action applied; empty (the mixer's safe command): neutral
    for bad, rejected in (([float('nan'), 0.0], 1), ([], 1), ([1.0, float('inf')], 2)):
        n, nr = len(states), len(rewards)
        cmd.publish(_cmd_joint(states[-1].header.stamp, bad))
        probe.spin_until(lambda: len(states) == n + 1 and len(rewards) == nr + 1)
        s, r, _ = off.step([0.0, 0.0])
        assert np.array_equal(states[-1].position, s[0]) and rewards[-1].position[0] == r[0]
        assert plant.rejected == rejected
    assert plant.neutral_steps == 1

    # the k-th reset reads block k of the plant stream and answers with the new stamp
    resp = probe.call_reset()
    probe.spin_until(lambda: states[-1].header.stamp.nanosec == int(resp.message.split('stamp_ns=')[1]) % 10**9)
    assert resp.message.startswith('episode=1 ')
    assert np.array_equal(states[-1].position, off.reset()[0])


def test_cartpole_plant_and_controller_bit_identical(probe):
    sc, params, plant = _plant(probe, 'cartpole-symmetric')
    name, cparams = sc.controllers[0]
    ctrl = probe.add(ControllerNode(name, kind='linear_feedback', namespace=probe.ns, context=probe.ctx,
                                    parameter_overrides=[Parameter(k, value=v) for k, v in cparams.items()]))
    reference = scenarios.build_controller(name, cparams)
    off = Offline(params)
    states = probe.listen('plant/state', JointState)
    commands = probe.listen(f'{name}/command', WrenchStamped)
    fwd = probe.node.create_publisher(WrenchStamped, 'plant/command', nc.STREAM_QOS)
    probe.settle(0.3)
    resp = probe.call_reset()
    assert resp.message == 'episode=0 stamp_ns=20000000'  # tau = 0.02 s
    x = off.reset()
    for t in range(25):
        probe.spin_until(lambda: len(commands) == t + 1)
        st, c = states[-1], commands[-1]
        assert list(st.name) == ['cart', 'pole']
        assert list(st.position) == [x[0, 0], x[0, 2]] and list(st.velocity) == [x[0, 1], x[0, 3]]
        assert c.header.stamp == st.header.stamp
        u = reference.act(x)
        assert c.wrench.force.x == u[0, 0]  # bit for bit
        fwd.publish(c)
        x, _, _ = off.step(u[0])
    assert ctrl.answered == 25 and plant.steps == 24


@pytest.mark.parametrize('scenario,name', [('queues-lqf', 'lqf'), ('path-graph', 'max_egress'),
                                           ('path-graph', 'set_24'), ('queues-equal', 'always_q2')])
def test_queue_controllers_bit_identical(probe, scenario, name):
    sc = scenarios.load_scenario(scenario)
    cparams = dict(sc.controllers)[name]
    probe.add(ControllerNode(name, kind='queue', namespace=probe.ns, context=probe.ctx,
                             parameter_overrides=[Parameter(k, value=v) for k, v in cparams.items()]))
    reference = scenarios.build_controller(name, cparams)
    n = scenarios.build_plant(sc.plant).state_dim
    commands = probe.listen(f'{name}/command', JointState)
    pub = probe.node.create_publisher(JointState, 'plant/state', nc.STREAM_QOS)
    probe.settle(0.3)
    rng = np.random.default_rng(1)
    sent = []
    for t in range(30):
        q = rng.integers(0, 4, size=n).astype(float)
        m = JointState(name=[f'queue_{i + 1}' for i in range(n)], position=q.tolist())
        m.header.stamp.sec, m.header.stamp.nanosec = 1, t
        pub.publish(m)
        sent.append(q)
    probe.spin_until(lambda: len(commands) == len(sent))
    for q, c in zip(sent, commands):
        assert np.array_equal(c.position, reference.act(q[None])[0])
    assert [c.header.stamp.nanosec for c in commands] == list(range(30))


def test_realtime_plant_steps_on_its_timer(probe):
    sc, params, plant = _plant(probe, 'queues-equal', mode='realtime', rate=200.0)
    states = probe.listen('plant/state', JointState)
    cmd = probe.node.create_publisher(JointState, 'plant/command', nc.STREAM_QOS)
    probe.settle(0.3)
    assert states == []  # the timer does not step before the first reset
    probe.call_reset()
    probe.spin_until(lambda: len(states) >= 10)
    assert plant.neutral_steps >= 9  # no command yet: the neutral action
    stamps = [s.header.stamp.nanosec + 10**9 * s.header.stamp.sec for s in states]
    assert all(b - a == 10_000_000 for a, b in zip(stamps, stamps[1:]))
    before = plant.neutral_steps
    # commands keep coming while the plant runs on: the latest fresh one is applied
    for _ in range(10):
        cmd.publish(_cmd_joint(states[-1].header.stamp, [1.0, 0.0]))
        probe.settle(0.01)
    assert plant.steps - before > plant.neutral_steps - before


# -- admissible commands and declared parameters (pure Python) -------------------------------------------
def test_admissible_commands_match_what_each_model_step_accepts():
    """command_problem says '' exactly for the rows the model's step accepts (every 0/1 row of the
    queueing plants, a few forces of the cartpole), so the plant rejects before step would raise."""
    import itertools

    from improper_mixer import plants
    for scenario in ('queues-lqf', 'path-graph', 'cartpole-symmetric'):
        sc = scenarios.load_scenario(scenario)
        model = scenarios.build_plant(sc.plant)
        desc = plants.admissible_commands(model)
        n = model.action_dim
        rows = [list(r) for r in itertools.product([0.0, 1.0, 2.0, -1.0, 0.5], repeat=n)] if n > 1 else \
            [[0.0], [3.5], [-1e6], [float('nan')], [float('inf')]]
        for row in rows:
            model.reset(np.zeros((1, model.start_noise_dim)), episodes=np.array([0]))
            try:
                model.step(np.array([row]), np.full((1, model.step_noise_dim), 0.5))
                ok = True
            except ValueError:
                ok = False
            assert (plants.command_problem(desc, row) == '') == ok, (scenario, row, plants.command_problem(desc, row))
        assert plants.command_problem(desc, [0.0] * (n + 1)).startswith(f'{n + 1} entries')
    two = plants.admissible_commands(scenarios.build_plant(scenarios.load_scenario('queues-lqf').plant))
    assert plants.command_problem(two, [1.0, 1.0]) == 'entries [0, 1] are non-zero together (at most one of [0, 1] may be)'


def test_parameter_entries_coerce_widen_and_refuse_naming_the_parameter():
    e = nc.ParameterEntry('rate', 50.0, 'r', range=(0.0, math.inf))
    assert nc.coerce_parameter(e, 100) == 100.0 and isinstance(nc.coerce_parameter(e, 100), float)
    with pytest.raises(ValueError, match=r"parameter 'rate' must be a number, got 'fast'"):
        nc.coerce_parameter(e, 'fast')
    with pytest.raises(ValueError, match=r"parameter 'rate' must lie in \[0.0, inf\], got -1.0"):
        nc.coerce_parameter(e, -1)
    b = nc.ParameterEntry('buffer', 500, 'b')
    assert nc.coerce_parameter(b, 7.0) == 7
    with pytest.raises(ValueError, match=r"parameter 'buffer' must be an integer, got 7.5"):
        nc.coerce_parameter(b, 7.5)
    r = nc.ParameterEntry('arrival_rates', [0.49, 0.49], 'a')
    assert r.type == 'double_array' and nc.coerce_parameter(r, [1, 0]) == [1.0, 0.0]
    with pytest.raises(ValueError, match='must be a list of numbers'):
        nc.coerce_parameter(r, ['a'])
    s = nc.ParameterEntry('set', None, 's', type='integer_array')
    assert nc.coerce_parameter(s, []) is None and nc.coerce_parameter(s, (1, 3)) == [1, 3]
    with pytest.raises(ValueError, match='cannot tell the ROS type'):
        nc.ParameterEntry('x', None, 'x')


def test_every_registered_node_parameter_has_a_description_and_a_type():
    from improper_mixer import plants
    for spec in plants.registered_plants().values():
        if not spec.executable:
            continue
        owners = [(spec.name, spec.defaults, spec.parameters)] + [(k.kind, k.defaults, k.parameters)
                                                                  for k in spec.controllers if k.executable]
        for owner, defaults, infos in owners:
            for e in nc.entries_from_spec(defaults, infos, owner):
                assert e.description and e.type in plants.PARAMETER_TYPES, (owner, e.name)
                assert e.name in infos, f'{owner}.{e.name} has no NodeParameter (description)'


def test_controllers_have_readable_reprs():
    for scenario in scenarios.SCENARIOS:
        for c in scenarios.load_scenario(scenario).build_controllers():
            assert ' object at 0x' not in repr(c) and c.name in repr(c), repr(c)
