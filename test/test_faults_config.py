"""Bad parameters and wiring, and the mixer core's validation properties.

* Every bad configuration of the mixer executable (empty or duplicate controllers, a step size
  <= 0, episode_length 0, an unknown estimator, an unreadable or malformed parameters file, an input
  topic published with another type than command_type) ends the process with exactly one error line
  naming the parameter and what is allowed, a non-zero exit, and nothing on the output topic. The
  mixers run concurrently in one domain while a probe listens on plant/command.
* improper-mixer-run: an unknown scenario, and a bad mixer parameter passed through it.
* Properties (hypothesis) the existing test_mixer_core properties did not cover: every numeric
  parameter of the fault handling is either accepted as a finite number in range or refused by
  name; command validation looks inside arrays of messages; a redraw after an unusable pick follows
  softmax renormalised over the available controllers and keeps the selection stream aligned;
  select() takes the stream's uniforms one per call, also past episode_length calls.
"""
from __future__ import annotations

import math
import subprocess
import time

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy import stats

from improper_mixer.learners import make_learner
from improper_mixer.mixer import EpisodePlayer, MixerConfig, command_is_valid, command_values
from improper_mixer.scenarios import CONFIG_DIR, MIXER_DEFAULTS
from test_faults_harness import ROOT, Graph, Probe, exe, ros_env

SCENARIO = CONFIG_DIR / 'queues-equal.yaml'

# (name, parameters-file text for the mixer or None, extra --ros-args, words the error line names)
BAD = [
    ('empty-controllers', {'controllers': ['']}, [], ["'controllers'", 'at least one']),
    ('duplicate-controllers', {'controllers': ['always_q1', 'always_q1']}, [], ["'controllers'", 'duplicate',
                                                                               'unique']),
    ('zero-learning-rate', {'learning_rate': 0.0}, [], ["'learning_rate'", '> 0']),
    ('negative-learning-rate', {'learning_rate': -0.5}, [], ["'learning_rate'", '> 0']),
    ('integer-negative-learning-rate', {'learning_rate': -1}, [], ["'learning_rate'", '> 0']),
    ('zero-episode-length', {'episode_length': 0}, [], ["'episode_length'", '> 0']),
    ('unknown-estimator', {'estimator': 'adam'}, [], ["'estimator'", "'paper'", "'two-sided'", "'score'", 'adam']),
    ('controllers-not-a-list', {'controllers': 'always_q1'}, [], ["'controllers'", 'list']),
    ('nan-command-limit', {'command_limit': float('nan')}, [], ["'command_limit'", 'finite']),
    ('unknown-command-type', {'command_type': 'no_pkg/msg/Nothing'}, [], ["'command_type'", 'no_pkg/msg/Nothing']),
    ('missing-params-file', None, ['--params-file', '/nonexistent/mixer.yaml'], ['/nonexistent/mixer.yaml',
                                                                               'No such file']),
    ('params-file-is-a-directory', None, ['--params-file', '/tmp'], ['/tmp', 'Is a directory']),
    ('params-file-not-yaml', 'x: [1, 2\n', [], ['not valid YAML', 'line']),
]


def test_bad_parameters_give_one_error_line_and_exit_2(ros_domain, tmp_path):
    env = ros_env(ros_domain)
    probe = Probe(ros_domain, '/queues_equal', record=True)
    procs = {}
    try:
        for name, params, extra, _ in BAD:
            args = ['--ros-args', '--params-file', str(SCENARIO)]
            if isinstance(params, dict):
                import yaml
                f = tmp_path / f'{name}.yaml'
                f.write_text(yaml.safe_dump({'/queues_equal/mixer': {'ros__parameters': params}}))
                args += ['--params-file', str(f)]
            elif isinstance(params, str):
                f = tmp_path / f'{name}.yaml'
                f.write_text(params)
                args += ['--params-file', str(f)]
            args += [*extra, '-r', '__ns:=/queues_equal', '-r', '__node:=mixer']
            procs[name] = subprocess.Popen([exe('mixer'), *args], env=env, stdout=subprocess.PIPE,
                                           stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL,
                                           start_new_session=True)
        outputs = {name: p.communicate(timeout=60) for name, p in procs.items()}
        time.sleep(0.3)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        probe.close()
    for name, _, _, words in BAD:
        out = outputs[name][0]
        lines = [line for line in out.splitlines() if line.strip()]
        assert procs[name].returncode == 2, (name, procs[name].returncode, out)
        assert len(lines) == 1 and lines[0].startswith('[mixer] error: '), (name, out)
        for w in words:
            assert w in lines[0], (name, w, lines[0])
    assert not probe.commands  # nothing ever reached the output topic


def test_input_topic_of_another_type_is_a_wiring_error(ros_domain, tmp_path):
    """always_q1/command published as WrenchStamped while command_type is JointState."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    import rclpy

    from improper_mixer.ros_util import STREAM_QOS
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    probe = Probe(ros_domain, g.ns, g.sc.controller_names)
    # its own participant (one participant cannot have a topic under two types); nobody spins it
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=ros_domain)
    fake = Node('plant', namespace=g.ns, context=ctx)
    fake.create_service(Trigger, 'plant/reset', lambda req, resp: resp)
    keep = [fake.create_publisher(WrenchStamped, 'always_q1/command', STREAM_QOS),   # the wrong type
            fake.create_publisher(JointState, 'always_q2/command', STREAM_QOS),
            fake.create_publisher(JointState, 'plant/state', STREAM_QOS),
            fake.create_subscription(JointState, 'plant/command', lambda m: None, STREAM_QOS)]
    try:
        mixer = g.start('mixer', iterations=1)
        rc = mixer.wait(30)
    finally:
        g.stop()
        probe.close()
        fake.destroy_node()
        rclpy.shutdown(context=ctx)
    assert keep
    log = mixer.log()
    errors = [line for line in log.splitlines() if 'error' in line.lower()]
    assert rc == 2, log
    assert len(errors) == 1, log
    for w in ("'command_type'", 'sensor_msgs/msg/JointState', f'{g.ns}/always_q1/command',
              'geometry_msgs/msg/WrenchStamped'):
        assert w in errors[0], (w, errors[0])
    assert 'graph is up' not in log and not probe.commands


def test_improper_mixer_run_reports_bad_input(ros_domain, tmp_path):
    run = str(ROOT / 'install' / 'improper_mixer' / 'lib' / 'improper_mixer' / 'improper-mixer-run')
    env = ros_env(ros_domain)
    p = subprocess.run([run, 'queues-nowhere', '--out', str(tmp_path / 'a')], capture_output=True, text=True,
                       timeout=60, env=env)
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert "unknown scenario 'queues-nowhere'" in lines[0] and 'queues-equal' in lines[0]
    assert not (tmp_path / 'a').exists()
    # a bad mixer parameter through the orchestrator: refused in the mixer's own words before any
    # node starts (one line, exit 2), and nothing forwarded
    probe = Probe(ros_domain, '/queues_equal')
    try:
        p = subprocess.run([run, 'queues-equal', '--set', 'mixer.learning_rate=0', '--no-bag', '--iterations', '1',
                            '--out', str(tmp_path / 'b'), '--domain-id', str(ros_domain), '--timeout', '60'],
                           capture_output=True, text=True, timeout=90, env=env)
    finally:
        probe.close()
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert p.returncode == 2 and len(lines) == 1, p.stdout + p.stderr
    assert "parameter 'learning_rate' must be > 0" in lines[0]
    assert not (tmp_path / 'b' / 'logs').exists()  # no node was started
    assert not probe.commands


# -- properties -------------------------------------------------------------------------------------
def params(**kw):
    p = dict(MIXER_DEFAULTS)
    p['controllers'] = ['a', 'b']
    p.update(kw)
    return p


numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10))


@settings(max_examples=300, deadline=None)
@given(key=st.sampled_from(['command_limit', 'lock_timeout', 'plant_timeout', 'theta0', 'inputs.a.timeout',
                            'reset_retries', 'alpha', 'rescale', 'gamma']),
       value=numbers)
@example(key='command_limit', value=float('nan'))  # once accepted, and then limited nothing
@example(key='theta0', value=float('inf'))         # once accepted, a non-finite learner
@example(key='command_limit', value=-1.0)
def test_fault_parameters_property(key, value):
    """Accepted as a finite number in its range, or refused with the parameter's name."""
    try:
        cfg = MixerConfig.from_params(params(**{key: value}))
    except ValueError as exc:
        assert key in str(exc)
        return
    if key == 'inputs.a.timeout':
        got = cfg.inputs[0].timeout
        assert math.isfinite(got) and got > 0
    elif key == 'command_limit':  # 0 is "no limit": None in the typed config
        assert cfg.command_limit is None if value == 0 else (math.isfinite(cfg.command_limit) and
                                                             cfg.command_limit > 0)
    elif key == 'gamma':
        assert 0 < cfg.learner.gamma < 1
    elif key == 'theta0':
        assert math.isfinite(cfg.learner.theta0)
    elif key in ('alpha', 'rescale', 'lock_timeout'):  # 0 is "not set": None
        got = getattr(cfg.learner if key != 'lock_timeout' else cfg, key)
        assert got is None if value == 0 else (math.isfinite(got) and got > 0)
    else:
        got = getattr(cfg, key)
        assert math.isfinite(got) and (got >= 0 if key != 'plant_timeout' else got > 0)


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=200, deadline=None)
@given(position=st.lists(floats, max_size=4), velocity=st.lists(floats, max_size=3),
       effort=st.lists(floats, max_size=3), limit=st.floats(0.1, 1e6))
def test_command_validation_joint_state_property(position, velocity, effort, limit):
    from sensor_msgs.msg import JointState
    msg = JointState(position=position, velocity=velocity, effort=effort)
    values = position + velocity + effort
    ok, reason = command_is_valid(msg, limit)
    assert ok == all(math.isfinite(v) and abs(v) <= limit for v in values)
    assert ok or reason


@settings(max_examples=100, deadline=None)
@given(xs=st.lists(floats, min_size=1, max_size=4))
def test_command_validation_looks_inside_message_arrays(xs):
    """A command type holding a sequence of messages (geometry_msgs/PoseArray): every pose counts."""
    from geometry_msgs.msg import Pose, PoseArray
    msg = PoseArray(poses=[Pose() for _ in xs])
    for pose, x in zip(msg.poses, xs):
        pose.position.y = x
    assert len(command_values(msg)) == 7 * len(xs)
    assert command_is_valid(msg)[0] == all(math.isfinite(x) for x in xs)


def test_redraw_follows_the_renormalised_softmax():
    """Three equally likely controllers, the first unusable whenever it is drawn: the redraw must
    pick the other two half and half (reusing the tick's uniform as it was would always pick the
    CDF neighbour, i.e. 2/3 vs 1/3)."""
    learner = make_learner(3, 'score', episodes=1, seed=1, theta0=0.0)
    n = 30000
    player = EpisodePlayer(3, n, 0.9, seed=9)
    player.begin(learner.ask())
    counts = np.zeros(3)
    redraws = 0
    for _ in range(n):
        m = player.select()
        if m == 0:
            m = player.reselect(np.array([False, True, True]))
            redraws += 1
        counts[m] += 1
        player.record(0.0)
    assert counts[0] == 0 and redraws > n / 4
    assert stats.chisquare(counts[1:], [n / 2, n / 2]).pvalue > 1e-3, counts
    assert player.available[:, 0].sum() == n - redraws


def test_redraw_keeps_the_selection_stream_aligned():
    """A redraw draws no uniform: later ticks select as they would have without it."""
    learner = make_learner(3, 'score', episodes=1, seed=2)
    plan = learner.ask()
    a, b = EpisodePlayer(3, 50, 0.9, seed=4), EpisodePlayer(3, 50, 0.9, seed=4)
    a.begin(plan)
    b.begin(plan)
    for t in range(50):
        ma, mb = a.select(), b.select()
        if t in (3, 10, 11):
            a.reselect(np.array([i != ma for i in range(3)]))
        else:
            assert ma == mb
        a.record(1.0)
        b.record(1.0)


def test_select_takes_one_uniform_per_call_from_the_stream():
    """select() uses the selection stream's uniforms in order, one per call, also past T calls (a
    realtime mixer retries a tick when no controller is live); a pick is the inverse CDF of its
    uniform, renormalised under a mask (the player draws them in blocks: same numbers)."""
    from improper_mixer.policy import cumulative, sample_index
    from improper_mixer.streams import SELECTION, EpisodeStream
    learner = make_learner(3, 'score', episodes=1, seed=3, theta0=0.0)
    plan = learner.ask()
    T = 7
    player = EpisodePlayer(3, T, 0.9, seed=5)
    player.begin(plan)
    stream = EpisodeStream(5, SELECTION, T)
    stream.start(plan.noise_key)
    masks = [None, np.array([True, False, True]), np.array([False, False, False])]
    for k in range(3 * T):
        mask = masks[k % 3]
        m = player.select(mask)
        u = float(stream.draw(1)[0])
        assert player.u == u
        if mask is None:
            assert m == int(sample_index(cumulative(plan.probabilities), u))
        elif mask.any():
            q = plan.probabilities * mask
            assert m == int(sample_index(cumulative(q / q.sum()), u))
        else:
            assert m == -1
            continue  # the tick is retried: no reward for it
        if player.t < T - 1:
            player.record(0.0)
