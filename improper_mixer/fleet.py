"""One learner, many plant groups: the work protocol between them, as pure Python (no ROS here).

The episodes of one update are independent (GradEst's #runs x #rollouts, the score estimator's
batch: Algorithms 3 and 4 of the paper only average them), so they can be played on different
plants at once. A *group* is one plant with its controllers and a mixer, in its own namespace; the
*learner* holds the ask/tell learner and hands each group one episode at a time. Per-tick
selection and forwarding stay in each group's mixer: the learner sees one message per episode.

:class:`FleetLearner` (the learner node's logic)
    plans an iteration (``learner.ask_batch()``), gives plan ``index`` to an idle group, collects
    each finished episode's :class:`EpisodeResult` keyed by ``index`` and, once every index of the
    iteration is in, tells the learner in index order, one episode at a time: exactly the calls a
    single mixer makes. Arrival order and the number of groups therefore cannot change a bit of
    theta.
:class:`FleetClient` (inside each group's mixer, in place of a local learner)
    offers the mixer the plan it was given (``ask``), sends the result (``tell``) and mirrors the
    learner's theta from its broadcast. When the learner has been silent for ``learner_timeout``
    the group is *orphaned*: it keeps mixing with the last theta, tells nothing, and says so.

Same numbers whatever N: an episode's random numbers come from its plan alone. The selection
uniforms are block ``noise_key`` of the selection stream (as offline), and the plant's are block
``episode`` of the plant stream, where ``episode`` is the episode's position in the run (the
offline runner's global episode index): the group's mixer passes it in the plant's reset
(``plant/reset_episode``), so a plant never draws from how many resets it has seen.

Faults
    A group silent for ``group_timeout`` (it sends its status every second), or one that says it
    is leaving (it finished, or was stopped), loses its plan, which goes to the next idle group with
    ``attempt`` + 1; a result whose attempt is not the current
    one (the late result of a reassigned plan), of another learner session (a learner that was
    restarted) or of an index already in, is ignored and counted. A group that asks for work while
    holding a plan (it lost the message, or restarted) is sent the same plan again.

Messages (std_msgs/String, JSON: exact, since Python writes a float as the shortest text that
reads back to the same double) are built and read by :func:`plan_message` /
:func:`result_message` / :func:`theta_message` / :func:`status_message` and their readers;
their layout is in the README ("Many plants at once").
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from .learners import RolloutPlan, UpdateRecord
from .policy import softmax

__all__ = ['FleetPlan', 'EpisodeResult', 'FleetLearner', 'FleetClient', 'episode_of', 'plan_message',
           'read_plan', 'result_message', 'read_result', 'theta_message', 'read_theta', 'status_message',
           'read_status', 'GROUP_TIMEOUT_S', 'LEARNER_TIMEOUT_S', 'STATUS_PERIOD_S', 'THETA_PERIOD_S']

#: A group that sent no status for this long is taken for dead; its plan goes to another group.
GROUP_TIMEOUT_S = 5.0
#: A group that heard nothing from the learner for this long mixes with the last theta (orphaned).
LEARNER_TIMEOUT_S = 5.0
#: How often a group sends its status (idle: a request for work) and the learner its theta.
STATUS_PERIOD_S = 1.0
THETA_PERIOD_S = 1.0
_NS = 1_000_000_000
#: The settings a group's mixer must share with the learner for an episode to mean the same thing.
SHARED_SETTINGS = ('controllers', 'episode_length', 'gamma', 'seed', 'dwell_ticks')


def episode_of(learner, plan) -> int:
    """The run-wide position of ``plan``'s episode: the episodes of every earlier update plus its
    index in the current one (what the offline runner numbers its plant-noise blocks by)."""
    own = getattr(learner, 'plan_episode', None)
    if own is not None:
        return own(plan)
    return int(learner.episodes_done) + int(plan.index)


@dataclass(frozen=True)
class FleetPlan:
    """One episode handed to a group: which one (session, iteration, index, attempt), the
    mixture to play, its selection-noise key and its run-wide episode number."""

    group: str
    session: int
    iteration: int
    index: int
    attempt: int
    episode: int
    noise_key: int
    theta: tuple
    probabilities: tuple

    @property
    def ident(self) -> tuple:
        return (self.session, self.iteration, self.index, self.attempt)

    def rollout_plan(self) -> RolloutPlan:
        return RolloutPlan(np.array(self.theta, dtype=np.float64), np.array(self.probabilities, dtype=np.float64),
                           int(self.noise_key), int(self.index))


@dataclass
class EpisodeResult:
    """A finished episode as the group's mixer would tell it to a local learner."""

    group: str
    ident: tuple            # (session, iteration, index, attempt) of its plan
    ret: float
    selections: np.ndarray  # (T,) int, -1 after the end
    rewards: np.ndarray     # (T,)
    sampled: np.ndarray     # (T,) bool
    available: np.ndarray | None  # (T, M) bool, None: every controller at every tick
    ticks: int

    def tell(self, learner):
        return learner.tell([self.ret], selections=self.selections[None], rewards=self.rewards[None],
                            sampled=self.sampled[None],
                            available=None if self.available is None else self.available[None])


# -- messages (the JSON in std_msgs/String.data) -------------------------------------------------
def _floats(values) -> list:
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f'non-finite value in {out}')
    return out


def plan_message(plan: FleetPlan) -> str:
    return json.dumps({'group': plan.group, 'session': plan.session, 'iteration': plan.iteration,
                       'index': plan.index, 'attempt': plan.attempt, 'episode': plan.episode,
                       'noise_key': plan.noise_key, 'theta': _floats(plan.theta),
                       'probabilities': _floats(plan.probabilities)})


def _object(text: str, what: str) -> dict:
    try:
        d = json.loads(text)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{what} is not JSON ({exc})') from None
    if not isinstance(d, dict):
        raise ValueError(f'{what} is not a JSON object')
    return d


def read_plan(text: str, m: int) -> FleetPlan:
    """The plan in ``text``; ValueError naming what is wrong."""
    d = _object(text, 'plan')
    try:
        plan = FleetPlan(str(d['group']), int(d['session']), int(d['iteration']), int(d['index']), int(d['attempt']),
                         int(d['episode']), int(d['noise_key']), tuple(_floats(d['theta'])),
                         tuple(_floats(d['probabilities'])))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f'malformed plan ({type(exc).__name__}: {exc})') from None
    if len(plan.theta) != m or len(plan.probabilities) != m:
        raise ValueError(f'plan for {len(plan.theta)} controllers, this group mixes {m}')
    return plan


def result_message(res: EpisodeResult) -> str:
    t = res.ticks
    d = {'group': res.group, 'session': res.ident[0], 'iteration': res.ident[1], 'index': res.ident[2],
         'attempt': res.ident[3], 'return': float(res.ret), 'ticks': int(t),
         'selections': [int(x) for x in res.selections], 'rewards': _floats(res.rewards),
         'sampled': [bool(x) for x in res.sampled],
         'available': None if res.available is None else [[bool(x) for x in row] for row in res.available]}
    return json.dumps(d, separators=(',', ':'))


def read_result(text: str, m: int, episode_length: int) -> EpisodeResult:
    d = _object(text, 'result')
    try:
        sel = np.asarray(d['selections'], dtype=np.int64)
        rew = np.asarray(_floats(d['rewards']), dtype=np.float64)
        sampled = np.asarray(d['sampled'], dtype=bool)
        avail = None if d.get('available') is None else np.asarray(d['available'], dtype=bool)
        res = EpisodeResult(str(d['group']), (int(d['session']), int(d['iteration']), int(d['index']),
                                              int(d['attempt'])),
                            _floats([d['return']])[0], sel, rew, sampled, avail, int(d['ticks']))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f'malformed result ({type(exc).__name__}: {exc})') from None
    shapes = (sel.shape, rew.shape, sampled.shape)
    if any(s != (episode_length,) for s in shapes) or (avail is not None and avail.shape != (episode_length, m)):
        raise ValueError(f'result arrays have shapes {shapes} / {None if avail is None else avail.shape}, '
                         f'expected ({episode_length},) and ({episode_length}, {m})')
    return res


def theta_message(session: int, learner, settings: dict, finished: bool, record=None) -> str:
    last = learner.history[-1] if learner.history else None
    return json.dumps({'session': session, 'iteration': int(learner.iteration), 'finished': bool(finished),
                       'theta': _floats(learner.theta), 'probabilities': _floats(learner.probabilities),
                       'mean_return': None if last is None else float(last.mean_return),
                       'episodes': None if last is None else int(last.episodes), **settings})


def read_theta(text: str) -> dict:
    d = _object(text, 'theta message')
    for key in ('session', 'iteration', 'theta', 'probabilities', 'finished'):
        if key not in d:
            raise ValueError(f'theta message without {key!r}')
    return d


def status_message(group: str, idle: bool, done, paused: bool = False, leaving: bool = False) -> str:
    return json.dumps({'group': group, 'idle': bool(idle), 'done': None if done is None else list(done),
                       'paused': bool(paused), 'leaving': bool(leaving)})


def read_status(text: str) -> dict:
    d = _object(text, 'status')
    if not isinstance(d.get('group'), str) or not isinstance(d.get('idle'), bool):
        raise ValueError('status needs a string group and a boolean idle')
    return d


# -- the learner side ----------------------------------------------------------------------------
class FleetLearner:
    """Hands out the episodes of each iteration and updates once they are all in.

    Parameters
    ----------
    learner : _PlannedLearner
        Any ask/tell learner (``ask_batch``, ``tell``, ``history``, ``iteration``, ``theta``,
        ``probabilities``, ``state_dict``).
    session : int
        This learner's run: plans carry it, results must echo it.
    iterations : int or None
        Updates to make (None: until stopped).
    group_timeout : float
        Seconds of silence after which a group's plan goes to another group.
    wait_for_groups : int
        Hand out the first plan only once this many groups have asked (0: at once); a run that
        starts N groups together gives each of them work from the first iteration.
    """

    def __init__(self, learner, session: int, iterations: int | None = None, group_timeout: float = GROUP_TIMEOUT_S,
                 wait_for_groups: int = 0):
        if group_timeout <= 0:
            raise ValueError(f'group_timeout must be > 0, got {group_timeout}')
        if int(wait_for_groups) != wait_for_groups or wait_for_groups < 0:
            raise ValueError(f'wait_for_groups must be a non-negative integer, got {wait_for_groups}')
        self.wait_for_groups = int(wait_for_groups)
        self.started = self.wait_for_groups == 0
        self.learner = learner
        self.session = int(session)
        self.iterations = iterations
        self.group_timeout_ns = int(group_timeout * _NS)
        self.batch = None
        self.first_episode = 0
        self.pending: list = []      # indices waiting for a group, lowest first
        self.assigned: dict = {}     # index -> (group, attempt)
        self.results: dict = {}      # index -> EpisodeResult
        self.attempts: dict = {}     # index -> the current attempt
        self.holding: dict = {}      # group -> index it plays
        self.idle: dict = {}         # group -> steady ns it asked for work (kept in order)
        self.last_seen: dict = {}    # group -> steady ns of its last status or result
        self.paused_since: dict = {}  # group -> steady ns since which it says it is paused (locked, stalled)
        self.ignored = 0
        self.reassigned = 0
        self.episodes_in = 0
        self._ensure_batch()

    @property
    def finished(self) -> bool:
        return bool(self.iterations) and self.learner.iteration >= self.iterations

    def _ensure_batch(self) -> None:
        if self.batch is None and not self.finished:
            self.first_episode = int(self.learner.episodes_done)
            self.batch = self.learner.ask_batch()
            self.pending = list(range(len(self.batch)))
            self.assigned, self.results, self.attempts, self.holding = {}, {}, {}, {}

    def _plan(self, index: int, group: str) -> FleetPlan:
        row = self.batch[index]
        return FleetPlan(group, self.session, int(self.learner.iteration), int(row.index), self.attempts[index],
                         self.first_episode + int(row.index), int(row.noise_key),
                         tuple(float(x) for x in row.theta), tuple(float(x) for x in row.probabilities))

    def _assign(self, group: str) -> FleetPlan | None:
        if self.batch is None or not self.pending:
            return None
        index = self.pending.pop(0)
        self.attempts[index] = self.attempts.get(index, -1) + 1
        if self.attempts[index] > 0:
            self.reassigned += 1
        self.assigned[index] = (group, self.attempts[index])
        self.holding[group] = index
        self.idle.pop(group, None)
        return self._plan(index, group)

    def _release(self, group: str) -> int | None:
        """The group's plan back to the pending ones (lowest index first)."""
        index = self.holding.pop(group, None)
        if index is not None and index in self.assigned and index not in self.results:
            del self.assigned[index]
            self.pending.append(index)
            self.pending.sort()
        return index

    # -- events -------------------------------------------------------------------------------
    def on_status(self, group: str, idle: bool, done, now: int, paused: bool = False, leaving: bool = False) -> list:
        """A group's status (``done``: the ident of the last plan it finished, or None; ``paused``:
        it is locked, stalled or paused, and its plan waits; ``leaving``: it stops, and its plan, if
        any, goes to another group now); returns the plans to send."""
        if leaving:
            self._release(group)
            for table in (self.last_seen, self.idle, self.paused_since):
                table.pop(group, None)
            return self.assign_idle()
        self.last_seen[group] = now
        if paused:
            self.paused_since.setdefault(group, now)
        else:
            self.paused_since.pop(group, None)
        if not idle:
            return []
        held = self.holding.get(group)
        if held is not None and self.batch is not None and held not in self.results and held in self.assigned:
            plan = self._plan(held, group)
            if done is None or tuple(done) != plan.ident:
                return [plan]  # it lost the plan (or restarted): the same one again
            del self.holding[group]  # finished: its result is on the way (another topic)
        else:
            self.holding.pop(group, None)
        self.idle.setdefault(group, now)
        if not self.started:
            if len(self.idle) < self.wait_for_groups:
                return []
            self.started = True
            return self.assign_idle()   # every group that waited, in the order they asked
        plan = self._assign(group)
        return [plan] if plan is not None else []

    def on_result(self, res: EpisodeResult, now: int):
        """A finished episode (which is also the group's request for more). Returns (accepted,
        update record or None, plans to send, why it was ignored)."""
        self.last_seen[res.group] = now
        session, iteration, index, attempt = res.ident
        why = ''
        if session != self.session:
            why = f'of another learner session ({session})'
        elif self.batch is None or iteration != self.learner.iteration:
            why = f'of iteration {iteration}, the learner is at {self.learner.iteration}'
        elif index in self.results:
            why = f'plan {index} is already in'
        elif self.assigned.get(index) != (res.group, attempt):
            why = f'plan {index} attempt {attempt} was reassigned (now {self.assigned.get(index)})'
        if why:
            self.ignored += 1
            return False, None, self.on_status(res.group, True, res.ident, now), why
        self.results[index] = res
        del self.assigned[index]
        if self.holding.get(res.group) == index:
            del self.holding[res.group]
        self.episodes_in += 1
        record = None
        if len(self.results) == len(self.batch):
            record = self._update()
        plans = self.on_status(res.group, True, res.ident, now)
        if record is not None:
            plans += self.assign_idle()
        return True, record, plans, ''

    def _update(self) -> UpdateRecord:
        # index order, one episode per tell: the calls a single mixer makes, whatever the arrival order
        record = None
        results, self.batch, self.results = self.results, None, {}
        for index in range(len(results)):
            record = results[index].tell(self.learner)
        self._ensure_batch()
        return record

    def assign_idle(self) -> list:
        """Plans for the groups that asked for work and got none (after an update or a release)."""
        plans = []
        if not self.started:
            return plans
        for group in sorted(self.idle, key=self.idle.get):
            plan = self._assign(group)
            if plan is None:
                break
            plans.append(plan)
        return plans

    def on_timer(self, now: int) -> list:
        """Groups silent for group_timeout lose their plans and are forgotten; groups paused (an
        emergency lock, no live controller) for that long lose their plans, which must not hold
        up the update (what they play later is ignored). Returns [(group, index or None, why)]."""
        gone = []
        for group, seen in list(self.last_seen.items()):
            if now - seen > self.group_timeout_ns:
                index = self._release(group)
                self.idle.pop(group, None)
                self.paused_since.pop(group, None)
                del self.last_seen[group]
                gone.append((group, index, 'silent'))
            elif now - self.paused_since.get(group, now) > self.group_timeout_ns and group in self.holding:
                gone.append((group, self._release(group), 'paused'))
        return gone

    def live_groups(self) -> list:
        return sorted(self.last_seen)

    def counts(self) -> dict:
        n = 0 if self.batch is None else len(self.batch)
        return {'groups': len(self.last_seen), 'plans': n, 'pending': len(self.pending),
                'assigned': len(self.assigned), 'in': len(self.results), 'ignored_results': self.ignored,
                'reassigned': self.reassigned, 'episodes_in': self.episodes_in}


# -- the group side ------------------------------------------------------------------------------
class FleetClient:
    """Stands in for the learner inside a group's mixer (the mixer's ask/tell interface).

    Parameters
    ----------
    group : str
        This group's name (its mixer's fully qualified node name).
    n_controllers : int
    send_status, send_result : callable (text) -> None
        Publish a status / a result message.
    clock : callable () -> int
        Steady ns (the learner timeout).
    learner_timeout : float
    """

    remote = True

    def __init__(self, group: str, n_controllers: int, send_status, send_result, clock,
                 learner_timeout: float = LEARNER_TIMEOUT_S, theta0=None):
        self.group = group
        self.m = int(n_controllers)
        self.send_status = send_status
        self.send_result = send_result
        self.clock = clock
        self.learner_timeout_ns = int(learner_timeout * _NS)
        self.theta = np.zeros(self.m) if theta0 is None else np.asarray(theta0, dtype=np.float64)
        self.probabilities = softmax(self.theta)
        self.iteration = 0
        self.history: list = []
        self._initial = None
        self.finished = False
        self.session = None
        self.settings: dict = {}
        self.offered: FleetPlan | None = None
        self.current: FleetPlan | None = None
        self.last_heard = None       # steady ns of the learner's last message
        self.last_done = None        # ident of the last plan played to its end
        self.results_sent = 0
        self.stale_plans = 0
        self._told = False

    # -- what the mixer calls -----------------------------------------------------------------
    def ask(self):
        """The plan given to this group, or None (a request for work is sent)."""
        if self.offered is not None:
            self.current, self.offered = self.offered, None
            return self.current.rollout_plan()
        just_told = self.current is None and self._told
        self.current, self._told = None, False
        if not just_told:  # a result sent a moment ago is the request already
            self.send_status(self.status())
        return None

    def plan_episode(self, plan) -> int:
        return self.current.episode if self.current is not None else -1

    def tell(self, returns, selections=None, rewards=None, sampled=None, available=None):
        plan, self.current = self.current, None
        if plan is None:
            return None
        res = EpisodeResult(self.group, plan.ident, float(np.asarray(returns).reshape(-1)[0]),
                            np.asarray(selections)[0], np.asarray(rewards)[0], np.asarray(sampled)[0],
                            None if available is None else np.asarray(available)[0],
                            int(np.count_nonzero(np.asarray(selections)[0] >= 0)))
        self.send_result(result_message(res))
        self.results_sent += 1
        self.last_done, self._told = plan.ident, True
        return None

    def gone(self) -> bool:
        """Heard from the learner before, but not for learner_timeout."""
        return self.last_heard is not None and self.clock() - self.last_heard > self.learner_timeout_ns

    def status(self, paused: bool = False, leaving: bool = False) -> str:
        """Idle (no plan under way: a request for work) or busy, the last plan finished, whether
        the mixer is paused (locked, stalled) and whether it is leaving (finished or stopped)."""
        return status_message(self.group, self.current is None and self.offered is None, self.last_done, paused,
                              leaving)

    # -- what the node feeds in ---------------------------------------------------------------
    def on_plan(self, plan: FleetPlan) -> bool:
        """A plan for this group; True when it is new work for the mixer."""
        if plan.group != self.group:
            return False
        self.last_heard = self.clock()
        if self.session is not None and plan.session != self.session:
            self.stale_plans += 1  # planned by a learner that has since restarted
            return False
        if self.current is not None and self.current.ident == plan.ident:
            return False  # a resend of the plan under way
        if self.current is not None:
            self.stale_plans += 1  # busy: the learner will take it back when this one's result comes
            return False
        self.offered = plan
        return True

    def on_theta(self, d: dict):
        """The learner's broadcast; returns an UpdateRecord when it is a new update, else None."""
        self.last_heard = self.clock()
        if d['session'] != self.session:
            self.session = d['session']
            self.offered = None   # plans of the old session are void
        self.settings = {k: d.get(k) for k in SHARED_SETTINGS}
        self.finished = bool(d['finished'])
        theta = np.asarray(d['theta'], dtype=np.float64)
        probs = np.asarray(d['probabilities'], dtype=np.float64)
        if self._initial is None:
            self._initial = (theta, probs) if int(d['iteration']) == 0 else (self.theta, self.probabilities)
        new = int(d['iteration']) != self.iteration
        self.theta, self.probabilities, self.iteration = theta, probs, int(d['iteration'])
        if not new or d.get('mean_return') is None:
            return None
        record = UpdateRecord(self.iteration, theta, probs, np.zeros(self.m), float(d['mean_return']),
                              int(d.get('episodes') or 0))
        self.history.append(record)
        return record

    def check_settings(self, mine: dict) -> str:
        """'' or how this group's settings differ from the learner's (then its episodes mean
        something else: the mixer must not play them)."""
        diff = [f'{k}: learner {self.settings[k]!r}, this mixer {mine[k]!r}'
                for k in SHARED_SETTINGS if self.settings.get(k) is not None and self.settings[k] != mine[k]]
        return '; '.join(diff)

    # -- reports ------------------------------------------------------------------------------
    def theta_history(self) -> list:
        first = [self._initial[0]] if self._initial is not None else [self.theta]
        return first + [r.theta for r in self.history]

    def probability_history(self) -> list:
        first = [self._initial[1]] if self._initial is not None else [self.probabilities]
        return first + [r.probabilities for r in self.history]

    def state_dict(self) -> dict:
        return {'class': 'FleetClient', 'iteration': self.iteration}

    def load_state_dict(self, state: dict) -> None:
        raise ValueError('a fleet group keeps no learner state: resume the learner node instead')
