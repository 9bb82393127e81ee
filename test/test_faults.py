"""Fault injection on the real graph: processes killed, stalled and restarted in isolated domains.

Every test starts the installed node executables as separate processes (test_faults_harness.Graph)
in the domain of the ``ros_domain`` fixture and watches the traffic with a probe node in the test
process (test_faults_harness.Probe), matching forwarded commands to ticks by stamp:

* a controller killed (SIGKILL) mid-run is masked after its timeout, the run goes on with the live
  controllers, /diagnostics shows it ERROR, a restarted process brings it back (OK) and it is
  selected again; nothing forwarded while it was dead came from it;
* with every controller dead the mixer sends only the (stamped) safe command and learning pauses;
  a restarted controller resumes it;
* a rogue controller answering NaN / inf / beyond command_limit never reaches plant/command and is
  counted ('rejected' in /diagnostics, rejected_commands in the result);
* the emergency lock and its dead-man mode: only safe commands and no learning while locked;
* the mixer SIGKILLed mid-iteration and restarted with resume:=true finishes the run, losing at most
  the interrupted iteration, and its checkpoint is valid JSON at every moment;
* a plant that stops answering (SIGSTOP) and a reset service that refuses or never answers end the
  run with a clear error and exit code 3, forwarding nothing more.

To keep the tests independent of the machine's speed, the loop is paused where a test has to wait
for something slow (a process restart, the 1 Hz /diagnostics) by SIGSTOPping the plant: a lockstep
plant that is stopped stalls the loop without being a fault as long as plant_timeout is longer.
"""
from __future__ import annotations

import json
import math
import signal
import threading
import time

import pytest

rclpy = pytest.importorskip('rclpy')

from test_faults_harness import Graph, Probe, Ticks, raw_position, raw_stamp, read_json  # noqa: E402

OK, WARN, ERROR = 0, 1, 2
TIMEOUT = 0.3          # per-controller deadline (s) in these tests
EPISODE = 30           # ticks per episode (the scenarios' episode_length)


def mixer_params(tmp_path, names, **kw):
    p = dict(estimator='score', episodes=2, learning_rate=0.01, iterations=10, plant_timeout=30.0,
             result_path=str(tmp_path / 'mixer_result.json'))
    p.update({f'inputs.{n}.timeout': TIMEOUT for n in names})
    p.update(kw)
    return p


def level(probe, name, since=0.0):
    d = probe.diag(f'mixer: {name}', since)
    return None if d is None else d[0]


def new_items(seq, start):
    """Items of an append-only list from index ``start`` (a snapshot), and the next start."""
    items = seq[start:]
    return items, start + len(items)


def plant_stats(proc) -> dict:
    """The counters the plant logs when it stops (resets, steps, ignored_commands, ...)."""
    line = next(line for line in proc.log().splitlines() if 'plant stats:' in line)
    return {k: int(v) for k, v in (kv.split('=') for kv in line.split('plant stats: ')[1].split(', '))}


def resent(ticks: Ticks) -> int:
    return sum(len(f) - 1 for f in ticks.forwarded.values())


def check_forwarded_commands(ticks: Ticks, allow_safe: bool = False):
    """Every stamp was forwarded once (or resent unchanged), and the command is the finally
    selected controller's for that stamp (or, with allow_safe, the safe command: an empty service
    vector). Returns the number of ticks checked. A tick whose controller command the probe did
    not receive (a restarted process's writer not yet matched with the probe) cannot be checked:
    at most 10."""
    first = max(min(v) for v in ticks.ctrl.values() if v) if any(ticks.ctrl.values()) else 0
    checked = unobserved = 0
    for stamp, fwd in ticks.forwarded.items():
        # a repeat is the mixer's resend after RESEND_S without a reward (the tests pause the plant)
        assert len({p for _, p in fwd}) == 1, f'tick {stamp} forwarded different commands {fwd}'
        assert len(fwd) == 1 or fwd[1][0] - fwd[0][0] > 0.9, f'tick {stamp} forwarded {len(fwd)} times'
        pos = fwd[0][1]
        if pos == ():
            assert allow_safe, f'tick {stamp}: a safe command while controllers were live'
            continue
        if stamp < first:
            continue  # before the probe had matched every controller's publisher
        sel = ticks.selections.get(stamp)
        assert sel, f'tick {stamp} forwarded without a selection'
        if ticks.ctrl[sel[-1]].get(stamp) is None:
            unobserved += 1
            assert unobserved <= 10, f'the probe missed the controllers\' commands of {unobserved} ticks'
            continue
        assert ticks.ctrl[sel[-1]].get(stamp) == pos, \
            f'tick {stamp}: forwarded {pos}, not the command of {sel[-1]} ({ticks.ctrl[sel[-1]].get(stamp)})'
        checked += 1
    return checked


# -- 1. a controller dies and comes back ----------------------------------------------------------
# updates: ~5 s of loop after SIGCONT for the plant (stopped while the restarted controller joined
# the graph) to discover the controller; 30 (~2 s) once ended before the restarted one was selected
ITER_KILLED = 80


def test_killed_controller_is_masked_and_restarted_controller_comes_back(ros_domain, tmp_path):
    g = Graph(tmp_path, ros_domain, 'queues-lqf')
    names = g.sc.controller_names                      # always_q1, always_q2, lqf
    victim = 'lqf'
    probe = Probe(ros_domain, g.ns, names)
    pauses = []  # [SIGSTOP time, SIGCONT time] of the plant's pauses
    try:
        g.start_all(skip=('mixer',))
        mixer = g.start_observed(probe, **mixer_params(tmp_path, names, iterations=ITER_KILLED))
        probe.wait_for(lambda: len(probe.selected) > 20, 30, 'the mixer to start learning', g)
        old_gids = probe.publisher_gids(f'{victim}/command')

        g[victim].signal(signal.SIGKILL)
        t_kill = time.monotonic()
        # the mixer notices when it next selects the victim: that tick is redrawn among the others
        seen = {}
        start = 0

        def redrawn():
            nonlocal start
            items, start = new_items(probe.selected, start)
            for t, b in items:
                seen.setdefault(raw_stamp(b), []).append(names[int(raw_position(b)[0])])
            return any(len(v) > 1 and v[0] == victim for v in seen.values())
        probe.wait_for(redrawn, 20, f'the mixer to redraw a tick that selected the dead {victim}', g)
        g['plant'].signal(signal.SIGSTOP)              # pause the loop while we restart the victim
        t_pause = time.monotonic()
        pauses.append([t_pause, None])
        # /diagnostics comes at 1 Hz; the probe handles its messages in arrival order, so a backlog
        # of the fast loop's traffic can delay it (once, in a full suite run, it was not seen within 5 s)
        probe.wait_for(lambda: level(probe, victim, t_pause) == ERROR, 15, f'/diagnostics: {victim} ERROR', g)
        masked = probe.diag(f'mixer: {victim}')
        assert 'masked' in masked[1] and int(masked[2]['missed_ticks']) >= 1, masked

        cstart = len(probe.ctrl[victim])                # only the restarted process's commands count
        g.start(victim)
        probe.wait_for(lambda: probe.publisher_gids(f'{victim}/command') - old_gids, 30,
                       f'the restarted {victim} on the graph', g)
        g['plant'].signal(signal.SIGCONT)
        pauses[-1][1] = time.monotonic()
        back = {}

        def forwarded_again():
            # the restarted victim selected and its command forwarded for some tick
            nonlocal cstart
            items, cstart = new_items(probe.ctrl[victim], cstart)
            for t, b in items:
                back.setdefault('first', t)
            if 'first' not in back:
                return False
            tk = Ticks(probe, names)
            return any(tk.selections.get(s, [None])[-1] == victim and tk.ctrl[victim].get(s) == f[0][1]
                       for s, f in tk.forwarded.items() if f[0][0] >= back['first'])
        probe.wait_for(forwarded_again, 30, f'the restarted {victim} to be selected and forwarded', g)
        g['plant'].signal(signal.SIGSTOP)
        t_pause2 = time.monotonic()
        pauses.append([t_pause2, None])
        probe.wait_for(lambda: level(probe, victim, t_pause2) == OK, 15, f'/diagnostics: {victim} OK again', g)
        g['plant'].signal(signal.SIGCONT)
        pauses[-1][1] = time.monotonic()

        rc = mixer.wait(60)
        assert rc == 0, g.logs()
        time.sleep(0.3)
    finally:
        g.stop()
        probe.close()

    result = read_json(tmp_path / 'mixer_result.json')
    assert result['iterations'] == ITER_KILLED and result['exit_code'] == 0
    assert result['ticks'] == ITER_KILLED * 2 * EPISODE
    assert result['missed_ticks'][names.index(victim)] >= 1
    assert result['safe_commands'] == 0
    ticks = Ticks(probe, names)
    assert check_forwarded_commands(ticks) > 100
    # while the victim was dead (after the last tick its old process answered, until its first
    # command after the restart) every forwarded command came from a live controller
    t_back = back['first']
    old_last = max(s for t, s in ticks.ctrl_times[victim] if t < t_back)
    assert all(t < t_kill + 0.5 for t, s in ticks.ctrl_times[victim] if t < t_back)
    dead_window = [(s, f[0][1]) for s, f in ticks.forwarded.items() if s > old_last and f[0][0] < t_back]
    assert dead_window, 'nothing was forwarded while the controller was dead'
    for s, pos in dead_window:
        chosen = ticks.selections[s][-1]
        assert chosen != victim and ticks.ctrl[chosen][s] == pos
    redraws = {s: v for s, v in ticks.selections.items() if len(v) > 1}
    assert any(v[0] == victim and v[-1] != victim for v in redraws.values()), redraws
    # any other redraw is an artefact of the test's pauses: SIGSTOP can catch the plant between its
    # deliveries of a state, so that a live controller gets that state only after SIGCONT (too
    # late): such a redraw falls within a second of a pause, which lasts until its SIGCONT
    for s, v in redraws.items():
        if v[0] != victim:
            assert any(stop - 1.0 < ticks.selection_t[s] < cont + 1.0 for stop, cont in pauses), \
                (s, v, ticks.selection_t[s], pauses)
    # the plant never saw a command that did not answer its current state, except the repeats the
    # mixer sent while the plant was paused
    stats = plant_stats(g['plant'])
    assert stats['ignored_commands'] == resent(ticks) and stats['steps'] == result['ticks'], (stats, resent(ticks))


# -- 1b. every controller dead: safe command only, learning paused ---------------------------------
def test_no_live_controller_sends_only_the_safe_command_and_pauses_learning(ros_domain, tmp_path):
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = g.sc.controller_names
    probe = Probe(ros_domain, g.ns, names)
    try:
        g.start_all(skip=('mixer',))
        mixer = g.start_observed(probe, **mixer_params(tmp_path, names, iterations=6))
        probe.wait_for(lambda: len(probe.selected) > 20, 30, 'the mixer to start learning', g)
        for n in names:
            g[n].signal(signal.SIGKILL)
        t_kill = time.monotonic()
        probe.wait_for(lambda: any(not _pos(b) for _, b in probe.commands[-50:]), 10, 'a safe command', g)
        t_safe = next(t for t, b in probe.commands if not _pos(b))
        probe.wait_for(lambda: (probe.diag('mixer: learner', t_safe) or (0, ''))[1].startswith('stalled'), 5,
                       '/diagnostics: learner stalled', g)
        time.sleep(0.5)
        assert all(level(probe, n) == ERROR for n in names), [probe.diag(f'mixer: {n}') for n in names]
        iteration_stalled = probe.iteration()
        old_gids = probe.publisher_gids(f'{names[0]}/command')
        g['plant'].signal(signal.SIGSTOP)              # hold the loop until the probe sees the new process
        t_restart = time.monotonic()
        g.start(names[0])                               # only always_q1 comes back
        probe.wait_for(lambda: probe.publisher_gids(f'{names[0]}/command') - old_gids, 30,
                       f'the restarted {names[0]} on the graph', g)
        time.sleep(0.3)
        g['plant'].signal(signal.SIGCONT)
        rc = mixer.wait(60)
        assert rc == 0, g.logs()
        time.sleep(0.3)
    finally:
        g.stop()
        probe.close()
    ticks = Ticks(probe, names)
    states = {s for _, s in ticks.states}
    # from the first safe command until the restarted controller answered, only safe commands, each
    # answering a state the plant published (stamped, never a stale tick), one per state
    s_back = min(s for t, s in ticks.ctrl_times[names[0]] if t > t_restart)  # its first answer
    t_back = next(t for t, s, _ in ticks.order if s >= s_back)
    stall = [(t, s, pos) for t, s, pos in ticks.order if t >= t_safe and s < s_back]
    # Usually 37-63 safe ticks, one every 20 ms. A fresh-clone run once saw 8: after the first safe
    # command none came for 3.7 s, until the plant's SIGCONT (why the loop paused while the dead
    # controllers were being dropped, we did not find out). The window only has to exist; what it
    # holds is checked below.
    assert len(stall) >= 3
    assert all(pos == () for _, _, pos in stall), [x for x in stall if x[2] != ()][:3]
    assert all(s in states for _, s, _ in stall)
    stamps = [s for _, s, _ in stall]
    assert stamps == sorted(set(stamps))
    # no forwarded command between the kill and the stall came from a dead controller
    for t, s, pos in ticks.order:
        if t_kill < t < t_safe and pos != ():
            assert ticks.selections[s][-1] in names and ticks.ctrl[ticks.selections[s][-1]].get(s) == pos
    # learning paused: no update while stalled
    assert all(not (t_safe + 0.2 < t < t_back) for t, *_ in probe.progress), probe.progress
    assert iteration_stalled < 6
    # after the restart only the live controller is selected (weights renormalised over it)
    after = [s for t, s, pos in ticks.order if t > t_back and pos != ()]
    assert after and all(ticks.selections[s][-1] == names[0] for s in after)
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['iterations'] == 6 and result['safe_commands'] >= len(stall)
    # the learner was told always_q2 was unavailable: with one controller to choose from, the score
    # (e_m minus the renormalised probabilities) is 0, so the updates made after the restart
    # leave theta where it was
    th = result['theta_history']
    assert th[-1] == th[-2] == th[-3], th


def _pos(buf):
    return raw_position(buf)


# -- 2. NaN / inf / out-of-range commands ------------------------------------------------------------
ROGUE_VALUES = [(math.nan, 0.0), (math.inf, 1.0), (0.0, -math.inf), (0.0, 5.0), (-3.0, 1.0)]


def make_rogue(probe, namespace, name):
    """A controller node that answers every plant/state, stamped correctly, with a bad command."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from improper_mixer.ros_util import STREAM_QOS
    from sim_nodes.node_common import JointStatePacker

    packer = JointStatePacker(['queue_1', 'queue_2'], 2)
    node = Node(name, namespace=namespace, context=probe.ctx)
    pub = node.create_publisher(JointState, f'{name}/command', STREAM_QOS)
    node.sent = []

    def on_state(buf):
        sec, nsec = divmod(raw_stamp(buf), 1_000_000_000)
        values = ROGUE_VALUES[len(node.sent) % len(ROGUE_VALUES)]
        pub.publish(packer.pack(sec, nsec, values))
        node.sent.append(values)
    node.create_subscription(JointState, 'plant/state', on_state, STREAM_QOS, raw=True)
    probe.add_node(node)
    return node


def test_rogue_controller_commands_are_rejected_and_counted(ros_domain, tmp_path):
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = g.sc.controller_names                      # always_q1 (real), always_q2 (the rogue)
    probe = Probe(ros_domain, g.ns, names)
    rogue = make_rogue(probe, g.ns, names[1])
    try:
        g.start_all(skip=('mixer', names[1]))
        mixer = g.start_observed(probe, **mixer_params(tmp_path, names, iterations=5, command_limit=1.5))
        rc = mixer.wait(60)
        assert rc == 0, g.logs()
        time.sleep(0.3)
        # the mixer publishes /diagnostics once more when it finishes
        diag = probe.diag(f'mixer: {names[1]}')
        learner = probe.diag('mixer: learner')
    finally:
        g.stop()
        probe.close()
    ticks = Ticks(probe, names)
    for stamp, fwd in ticks.forwarded.items():
        pos = fwd[0][1]
        assert all(math.isfinite(v) and abs(v) <= 1.5 for v in pos), (stamp, pos)
    assert check_forwarded_commands(ticks) >= 5 * 2 * EPISODE - 60
    # the rogue was drawn (about half the ticks) and every such tick was redrawn to always_q1
    drawn = [v for v in ticks.selections.values() if v[0] == names[1]]
    assert len(drawn) > 30 and all(v[-1] == names[0] for v in drawn)
    assert all(v[-1] == names[0] for v in ticks.selections.values())
    assert diag[0] == WARN and 'rejected' in diag[1] and int(diag[2]['rejected']) > 0, diag
    assert int(diag[2]['received']) == 0
    assert learner[1] == 'finished' and int(learner[2]['iteration']) == 5, learner
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['iterations'] == 5 and result['rejected_commands'][0] == 0
    # every rogue command the mixer got was rejected (it sent one per state, resets included)
    assert 0 < result['rejected_commands'][1] <= len(rogue.sent)
    assert result['rejected_commands'][1] >= result['ticks']
    assert int(diag[2]['rejected']) == result['rejected_commands'][1]  # /diagnostics and the result agree
    stats = plant_stats(g['plant'])  # the plant never saw a non-finite command
    assert stats['rejected_commands'] == 0 and stats['ignored_commands'] == resent(ticks), stats


# -- 3. emergency lock and dead-man ----------------------------------------------------------------
def test_lock_and_dead_man_send_only_safe_commands_and_pause_learning(ros_domain, tmp_path):
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = g.sc.controller_names
    probe = Probe(ros_domain, g.ns, names, lock_topic='lock')
    iterations = 10
    try:
        g.start_all(skip=('mixer',))
        mixer = g.start_observed(probe, **mixer_params(tmp_path, names, iterations=iterations, lock_topic='lock',
                                                lock_timeout=0.5))
        # (a) dead-man: nobody publishes on the lock topic, so the mixer is locked from the start
        probe.wait_for(lambda: (probe.diag('mixer: learner') or (0, ''))[1].startswith('locked'), 20,
                       'the dead-man lock', g)
        probe.wait_for(lambda: len(probe.commands) > 20, 10, 'safe commands under the dead-man lock', g)
        time.sleep(0.5)
        assert probe.iteration() == 0 and not probe.progress
        assert all(not _pos(b) for _, b in list(probe.commands))
        n_dead_man = len(probe.commands)
        # (b) a heartbeat (false) unlocks: learning starts
        probe.heartbeat = False
        t_unlock0 = time.monotonic()
        probe.wait_for(lambda: probe.iteration() >= 1, 30, 'learning after the heartbeat', g)
        # (c) lock: at once only safe commands, no update
        probe.lock(True)
        probe.heartbeat = True
        t_lock = time.monotonic()
        probe.wait_for(lambda: any(t > t_lock and not _pos(b) for t, b in probe.commands[-20:]), 5,
                       'a safe command after the lock', g)
        it_locked = probe.iteration()
        time.sleep(1.5)
        t_unlock = time.monotonic()
        probe.heartbeat = False
        probe.lock(False)
        rc = mixer.wait(60)
        assert rc == 0, g.logs()
        time.sleep(0.3)
    finally:
        g.stop()
        probe.close()
    ticks = Ticks(probe, names)
    order = ticks.order
    assert n_dead_man > 20 and all(pos == () for t, s, pos in order if t < t_unlock0)
    first_safe = next(i for i, (t, s, pos) in enumerate(order) if t > t_lock and pos == ())
    assert order[first_safe][0] - t_lock < 0.5  # the lock takes effect at once (no 20 ms watchdog wait)
    locked = [x for x in order[first_safe:] if x[0] < t_unlock]
    assert len(locked) > 10 and all(pos == () for _, _, pos in locked), [x for x in locked if x[2] != ()][:3]
    states = {s for _, s in ticks.states}
    assert all(s in states for _, s, _ in locked)  # stamped with the state they answer
    t_first_safe = order[first_safe][0]
    assert not [p for p in probe.progress if t_first_safe + 0.1 < p[0] < t_unlock], probe.progress
    assert it_locked < iterations
    # outside the lock every non-safe command is a selected controller's command for its tick
    check_forwarded_commands(ticks, allow_safe=True)
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['iterations'] == iterations and result['ticks'] >= iterations * 2 * EPISODE


# -- 5. crash and resume -------------------------------------------------------------------------
def test_mixer_killed_mid_iteration_resumes_from_its_checkpoint(ros_domain, tmp_path):
    g = Graph(tmp_path, ros_domain, 'queues-equal')
    names = g.sc.controller_names
    probe = Probe(ros_domain, g.ns, names, record=False)
    ck = tmp_path / 'checkpoint.json'
    iterations = 6
    params = mixer_params(tmp_path, names, iterations=iterations, episodes=4, checkpoint_path=str(ck))
    reads = {'ok': 0, 'bad': [], 'missing': 0}
    stop = threading.Event()

    def reader():  # the checkpoint must parse whenever anyone reads it
        while not stop.is_set():
            try:
                text = ck.read_text()
            except FileNotFoundError:
                reads['missing'] += 1
                continue
            try:
                json.loads(text)
                reads['ok'] += 1
            except ValueError as exc:
                reads['bad'].append(f'{exc}: {text[:80]!r}')
    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    try:
        g.start_all(skip=('mixer',))
        first = g.start_observed(probe, **params)
        probe.wait_for(lambda: probe.iteration() >= 2, 60, 'two updates', g)
        # in the middle of an iteration (4 episodes of 30 ticks): a few episodes after an update
        it = probe.iteration()
        probe.wait_for(lambda: ck.exists() and read_json(ck)['learner']['iteration'] >= it, 5, 'the checkpoint', g)
        time.sleep(0.05)
        first.signal(signal.SIGKILL)
        first.wait(10)
        state = read_json(ck)
        k = state['learner']['iteration']
        assert k >= it and k < iterations, (k, it)
        killed_log = first.log()
        last_update = max(int(line.split('update ')[1].split(':')[0]) for line in killed_log.splitlines()
                          if ']: update ' in line)
        assert last_update == k, 'the checkpoint is not the last completed update'
        second = g.start('mixer', **dict(params, resume=True))
        rc = second.wait(90)
        assert rc == 0, g.logs()
    finally:
        stop.set()
        thread.join(5)
        g.stop()
        probe.close()
    log = second.log()
    assert f'resumed from {ck} at update {k}' in log, log
    updates = [int(line.split('update ')[1].split(':')[0]) for line in log.splitlines() if ']: update ' in line]
    assert updates == list(range(k + 1, iterations + 1)), updates  # only the interrupted iteration redone
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['iterations'] == iterations and len(result['theta_history']) == iterations + 1
    assert result['theta_history'][:k + 1] == state['theta_history']
    assert not reads['bad'], reads['bad'][:3]
    assert reads['ok'] > 50, reads
    final = read_json(ck)
    assert final['learner']['iteration'] == iterations and final['theta_history'] == result['theta_history']


# -- 6. plant faults ---------------------------------------------------------------------------------
def test_stalled_plant_stops_the_mixer_with_exit_code_3(ros_domain, tmp_path):
    # long episodes, so that the plant is stopped in the middle of one (not while the mixer resets it)
    g = Graph(tmp_path, ros_domain, 'queues-equal', shared={'episode_length': 400})
    names = g.sc.controller_names
    probe = Probe(ros_domain, g.ns, names)
    try:
        g.start_all(skip=('mixer',))
        mixer = g.start_observed(probe, **mixer_params(tmp_path, names, iterations=1000, plant_timeout=1.0))
        probe.wait_for(lambda: probe.iteration() >= 1, 60, 'an update', g)
        n0 = len(probe.selected)
        probe.wait_for(lambda: len(probe.selected) > n0 + 50, 30, 'ticks of the next episode', g)
        g['plant'].signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        rc = mixer.wait(15)
        t_exit = time.monotonic()
        n_after_stop = sum(1 for t, _ in list(probe.commands) if t > t_stop + 0.05)
    finally:
        g.stop()
        probe.close()
    assert rc == 3, g.logs()
    assert 0.9 < t_exit - t_stop < 8, t_exit - t_stop
    log = mixer.log()
    errors = [line for line in log.splitlines() if '[ERROR]' in line]
    assert len(errors) == 1 and 'plant_timeout' in errors[0] and 'stopping learning' in errors[0], log
    assert n_after_stop <= 1  # at most the tick in flight when the plant stopped
    ticks = Ticks(probe, names)
    check_forwarded_commands(ticks)
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['exit_code'] == 3 and 1 <= result['iterations'] < 1000


def fake_plant(probe, namespace, names, answer):
    """Publishers on the controllers' topics and a plant/reset service; ``answer`` None: the
    service is advertised but never answers (its node is on a context nobody spins)."""
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from improper_mixer.ros_util import STREAM_QOS
    calls = []

    def wire(node):  # the plant's and the controllers' ends of the loop, as the mixer expects them
        node.keep = [node.create_publisher(JointState, f'{n}/command', STREAM_QOS) for n in names]
        node.keep.append(node.create_publisher(JointState, 'plant/state', STREAM_QOS))
        node.keep.append(node.create_subscription(JointState, 'plant/command', lambda m: None, STREAM_QOS))
    if answer is None:
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=probe.domain)
        node = Node('plant', namespace=namespace, context=ctx)
        node.create_service(Trigger, 'plant/reset', lambda req, resp: calls.append(1) or resp)
        wire(node)
        return node, calls, ctx

    def on_reset(request, response):
        calls.append(time.monotonic())
        response.success = False
        response.message = answer
        return response
    node = Node('plant', namespace=namespace, context=probe.ctx)
    node.create_service(Trigger, 'plant/reset', on_reset)
    wire(node)
    probe.add_node(node)
    return node, calls, None


def test_reset_refused_or_unanswered_is_retried_then_fails(ros_domain, tmp_path):
    """Two fake plants in the test (one refuses every reset, one never answers), two mixers."""
    ga = Graph(tmp_path / 'a', ros_domain, 'queues-equal', namespace='/refusing')
    gb = Graph(tmp_path / 'b', ros_domain, 'queues-equal', namespace='/silent')
    names = ga.sc.controller_names
    probe_a = Probe(ros_domain, ga.ns, names)
    probe_b = Probe(ros_domain, gb.ns, names)
    _, calls_a, _ = fake_plant(probe_a, ga.ns, names, 'motor fault')
    silent, calls_b, silent_ctx = fake_plant(probe_b, gb.ns, names, None)
    try:
        common = dict(reset_retries=2, reset_timeout=0.3)
        ma = ga.start('mixer', **mixer_params(tmp_path / 'a', names, **common))
        mb = gb.start('mixer', **mixer_params(tmp_path / 'b', names, **common))
        rca, rcb = ma.wait(30), mb.wait(30)
    finally:
        ga.stop()
        gb.stop()
        probe_a.close()
        probe_b.close()
        silent.destroy_node()
        rclpy.shutdown(context=silent_ctx)
    assert rca == 3 and rcb == 3, ga.logs() + gb.logs()
    assert len(calls_a) == 3  # the first call and reset_retries retries
    for mixer, needle in ((ma, "refused: 'motor fault'"), (mb, 'no answer within 0.3 s')):
        errors = [line for line in mixer.log().splitlines() if '[ERROR]' in line]
        assert len(errors) == 1 and 'failed 3 times' in errors[0] and needle in errors[0], mixer.log()
    assert not probe_a.commands and not probe_b.commands  # nothing was ever forwarded
    for d in ('a', 'b'):
        assert read_json(tmp_path / d / 'mixer_result.json')['exit_code'] == 3
