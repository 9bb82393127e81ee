"""Fault injection on the real graph: processes killed and stalled in isolated domains.

The protocol's fault logic (stale, dead and rogue controllers, stall and replay, lock and dead-man,
plant timeout, reset retries, resend) is tested deterministically on the pure Mixer with a fake
clock (test/test_mixer.py). These tests keep what only real processes show, through the installed
executables (test_faults_harness.Graph) and a probe node in the test process
(test_faults_harness.Probe) that matches forwarded commands to ticks by stamp:

* a controller killed (SIGKILL) mid-run is masked, the run goes on with the live controllers,
  /diagnostics shows it ERROR, a restarted process brings it back (OK, or WARN while DDS still
  lists the dead writer) and it is selected again; nothing forwarded while it was dead came from it;
* the mixer SIGKILLed mid-iteration and restarted with resume:=true finishes the run, losing at most
  the interrupted iteration, and its checkpoint is valid JSON at every moment;
* a plant that stops (SIGSTOP) ends the run with a clear error and exit code 3.

Every wait is for an event, with a generous deadline; nothing asserts how long something took.
"""
from __future__ import annotations

import json
import signal
import threading
import time

import pytest

rclpy = pytest.importorskip('rclpy')

from test_faults_harness import Graph, Probe, Ticks, raw_position, raw_stamp, read_json  # noqa: E402

OK, WARN, ERROR = 0, 1, 2   # diagnostic_msgs levels
TIMEOUT = 0.3          # per-controller deadline (s) in these tests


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


def check_forwarded_commands(ticks: Ticks, allow_safe: bool = False, unobservable=None):
    """Every stamp was forwarded once (or resent unchanged), and the command is the finally
    selected controller's for that stamp (or, with allow_safe, the safe command: an empty service
    vector). Returns the number of ticks checked. A tick whose controller command or selection the
    probe did not receive (a restarted process's writer not yet matched with the probe, or a message
    the loaded probe lost) cannot be checked: at most 10, or 5 % of the ticks, besides those
    ``unobservable(stamp, selected, t)`` names (the probe is known not to have matched the writer yet)."""
    first = max(min(v) for v in ticks.ctrl.values() if v) if any(ticks.ctrl.values()) else 0
    checked = unobserved = 0
    for stamp, fwd in ticks.forwarded.items():
        # a repeat is the mixer's resend after RESEND_S without a reward: the same command
        assert len({p for _, p in fwd}) == 1, f'tick {stamp} forwarded different commands {fwd}'
        pos = fwd[0][1]
        if pos == ():
            assert allow_safe, f'tick {stamp}: a safe command while controllers were live'
            continue
        if stamp < first:
            continue  # before the probe had matched every controller's publisher
        sel = ticks.selections.get(stamp)
        if not sel or ticks.ctrl[sel[-1]].get(stamp) is None:   # the probe lost mixer/selected or the command
            if not (sel and unobservable is not None and unobservable(stamp, sel[-1], fwd[0][0])):
                unobserved += 1
            continue
        assert ticks.ctrl[sel[-1]].get(stamp) == pos, \
            f'tick {stamp}: forwarded {pos}, not the command of {sel[-1]} ({ticks.ctrl[sel[-1]].get(stamp)})'
        checked += 1
    assert unobserved <= max(10, 0.05 * len(ticks.forwarded)), \
        f'the probe missed the controllers\' commands of {unobserved} of {len(ticks.forwarded)} ticks'
    return checked


# -- 1. a controller dies and comes back ----------------------------------------------------------
def test_killed_controller_is_masked_and_restarted_controller_comes_back(ros_domain, tmp_path):
    g = Graph(tmp_path, ros_domain, 'queues-lqf')
    names = g.sc.controller_names                      # always_q1, always_q2, lqf
    victim = 'lqf'
    probe = Probe(ros_domain, g.ns, names)
    try:
        g.start_all(skip=('mixer',))
        # unbounded: the run lasts until the test has seen everything, then SIGINT stops it cleanly
        # the live ones get a patient deadline: on a loaded machine two starved past TIMEOUT at
        # once would stall the mixer (the safe command), which is right but not this test's case
        patient = {f'inputs.{n}.timeout': 5.0 for n in names if n != victim}
        mixer = g.start_observed(probe, **mixer_params(tmp_path, names, iterations=0, **patient))
        probe.wait_for(lambda: len(probe.selected) > 20, 30, 'the mixer to start learning', g)
        old_gids = probe.publisher_gids(f'{victim}/command')
        g[victim].signal(signal.SIGKILL)
        g[victim].wait(10)
        # the mixer notices when it next selects the victim: that tick is redrawn among the others
        seen = {}
        start = 0

        def redrawn():
            nonlocal start
            items, start = new_items(probe.selected, start)
            for t, b in items:
                seen.setdefault(raw_stamp(b), []).append(names[int(raw_position(b)[0])])
            return any(len(v) > 1 and v[0] == victim for v in seen.values())
        probe.wait_for(redrawn, 30, f'the mixer to redraw a tick that selected the dead {victim}', g)
        t_redrawn = time.monotonic()
        probe.wait_for(lambda: level(probe, victim, t_redrawn) == ERROR, 30, f'/diagnostics: {victim} ERROR', g)
        masked = probe.diag(f'mixer: {victim}')
        assert 'masked' in masked[1] and int(masked[2]['missed_ticks']) >= 1, masked

        cstart = len(probe.ctrl[victim])                # only the restarted process's commands count
        t_restart = time.monotonic()
        g.start(victim)
        probe.wait_for(lambda: probe.publisher_gids(f'{victim}/command') - old_gids, 30,
                       f'the restarted {victim} on the graph', g)
        back = {}
        tk = Ticks(probe, names)
        checked_upto = len(tk.order)

        def forwarded_again():
            # the restarted victim selected and its command forwarded for some tick
            nonlocal cstart, checked_upto
            items, cstart = new_items(probe.ctrl[victim], cstart)
            for t, b in items:
                back.setdefault('first', t)
            if 'first' not in back:
                return False
            tk.update()
            # forwarded ticks the last poll had no selection or command for are checked again
            recent, checked_upto = tk.order[checked_upto:], max(checked_upto, len(tk.order) - 200)
            return any(t >= back['first'] and tk.selections.get(s, [None])[-1] == victim
                       and tk.ctrl[victim].get(s) == pos for t, s, pos in recent)
        probe.wait_for(forwarded_again, 60, f'the restarted {victim} to be selected and forwarded', g)
        t_again = time.monotonic()
        # OK once DDS drops the killed process's writer (its participant's lease, ~20 s in Fast
        # DDS); until then WARN: two publishers matched, one writer sending, forwarded
        again = probe.wait_for(lambda: (lambda d: d if d and d[0] in (OK, WARN) else None)(
            probe.diag(f'mixer: {victim}', t_again)), 30, f'/diagnostics: {victim} live again', g)
        assert again[1] == 'live' or 'from one writer' in again[1], again
        mixer.signal(signal.SIGINT)
        rc = mixer.wait(60)
        assert rc == 0, g.logs()
        time.sleep(0.3)
    finally:
        g.stop()
        probe.close()

    result = read_json(tmp_path / 'mixer_result.json')   # written on SIGINT: what was learned
    assert result['exit_code'] == 0 and result['iterations'] >= 1
    assert result['missed_ticks'][names.index(victim)] >= 1
    assert result['safe_commands'] == 0
    assert 'interleave' not in g['mixer'].log()   # the dead writer was never taken for a live second one
    ticks = Ticks(probe, names)
    # the mixer forwards the restarted process's commands once it has matched its writer, which
    # can be before this probe has (discovery is not symmetric): those ticks cannot be checked
    assert check_forwarded_commands(ticks, unobservable=lambda s, sel, t: sel == victim and
                                    t_restart <= t < back['first']) > 100
    # while the victim was dead every forwarded command came from a live controller. Dead: after
    # the last tick its old process answered, until the restart (not until the probe first heard
    # the new process: the mixer may match the new writer first, discovery is not symmetric, and
    # rightly forward its commands before that).
    old_last = max(s for t, s in ticks.ctrl_times[victim] if t < t_restart)
    after = sorted(s for s, f in ticks.forwarded.items() if s > old_last and f[0][0] < t_restart)
    if after and ticks.selections.get(after[0], [None])[-1] == victim and after[0] not in ticks.ctrl[victim]:
        # the old process's last answer: a writer sends a sample to its readers one after another,
        # and SIGKILL between the mixer and the probe leaves only the mixer with it
        after = after[1:]
    assert after, 'nothing was forwarded while the controller was dead'
    for s in after:
        if s not in ticks.selections:
            continue      # the probe lost the selection: counted by check_forwarded_commands
        chosen, pos = ticks.selections[s][-1], ticks.forwarded[s][0][1]
        assert chosen != victim, (s, ticks.selections[s])
        # so is a command of the chosen one the probe lost
        assert ticks.ctrl[chosen].get(s, pos) == pos, (s, chosen, ticks.ctrl[chosen][s], pos)
    redraws = {s: v for s, v in ticks.selections.items() if len(v) > 1}
    assert any(v[0] == victim and v[-1] != victim for v in redraws.values()), redraws
    # the plant never saw a command that did not answer its current state, except the mixer's
    # repeats; it may have stepped once more on the command in flight when the mixer stopped
    stats = plant_stats(g['plant'])
    assert stats['ignored_commands'] == resent(ticks), (stats, resent(ticks))
    assert stats['steps'] - result['ticks'] in (0, 1), (stats, result['ticks'])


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
    checkpointed = [state['learner']['initial'][0]] + [h['theta'] for h in state['learner']['history']]
    assert result['theta_history'][:k + 1] == checkpointed
    assert not reads['bad'], reads['bad'][:3]
    assert reads['ok'] > 50, reads
    final = read_json(ck)
    assert final['learner']['iteration'] == iterations
    assert [final['learner']['initial'][0]] + [h['theta'] for h in final['learner']['history']] == \
        result['theta_history']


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
        rc = mixer.wait(30)
    finally:
        g.stop()
        probe.close()
    assert rc == 3, g.logs()
    log = mixer.log()
    errors = [line for line in log.splitlines() if '[ERROR]' in line]
    assert len(errors) == 1 and 'plant_timeout' in errors[0] and 'stopping learning' in errors[0], log
    ticks = Ticks(probe, names)
    # nothing forwarded for a state the plant did not send: at most the tick in flight when it
    # stopped, whose state the probe may not have got (its arrival time says nothing: a loaded
    # probe takes older commands late); no safe command either
    newest_state = max(s for _, s in ticks.states)
    assert len({s for s in ticks.forwarded if s > newest_state}) <= 1, (newest_state, sorted(ticks.forwarded)[-3:])
    check_forwarded_commands(ticks)
    result = read_json(tmp_path / 'mixer_result.json')
    assert result['exit_code'] == 3 and 1 <= result['iterations'] < 1000
