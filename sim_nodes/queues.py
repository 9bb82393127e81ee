"""Two queues sharing one server (paper Sec. 3.2 and Sec. 6.2) as a batch plant, with its controllers.

Dynamics
    Two queues with i.i.d. Bernoulli arrivals A_i(t) of rate lambda_i and one server that can take
    at most one packet per slot. The action is the service vector D(t) in {[0,0], [1,0], [0,1]}
    (eq. in Sec. 3.2) and the backlog evolves as::

        Q_i(t+1) = min(B, (Q_i(t) - D_i(t))^+ + A_i(t+1)),   B = buffer = 500

    (the cap is the appendix's "We capped the queue sizes at B = 500"; a packet arriving at a
    full queue is dropped). Service happens before the slot's arrivals, so a packet can leave at
    the earliest one slot after it arrived.

State
    (Q_1, Q_2) as floats, shape (B, 2); the start state is the initial backlog (default empty,
    ``start_noise_dim = 0``).

Reward
    ``-(Q_1(t) + Q_2(t))`` of the state the step *starts* from, so the discounted return of an
    episode from t = 0 is minus the paper's discounted backlog J (eq. (3)):
    return = -sum_t gamma^t (Q_1(t) + Q_2(t)). Never terminates.

Noise
    ``step_noise_dim = 2`` uniforms per step: A_i = (u_i < lambda_i). The plant owns no RNG.

Non-stationary arrivals (Sec. 6.2, "Non-stationary arrival rates")
    ``arrival_rates`` may be a list of rate pairs with ``schedule_episodes`` the global episode
    indices where the next pair takes over: episode k uses pair j = #{switches <= k}.
    :meth:`TwoQueues.reset` reads each environment's episode index, so one batch may straddle a
    switch. :func:`paper_nonstationary_schedule` gives the paper's (0.3,0.6) -> (0.6,0.3) ->
    (0.49,0.49).

Controllers (Sec. 6.2)
    :class:`AlwaysServe` ("always queue i", the paper's K_i: serves queue i even when it is empty)
    and :class:`LongestQueueFirst` (LQF: serves the longer non-empty queue, ties to queue 1,
    nothing when both are empty; delay optimal for this system).
"""
from __future__ import annotations

import numpy as np
from scipy import stats

from improper_mixer import compiled

__all__ = ['TwoQueues', 'AlwaysServe', 'LongestQueueFirst', 'paper_nonstationary_schedule',
           'always_serve_value', 'appendix_always_serve_value', 'appendix_always_serve_bound',
           'PAPER_NONSTATIONARY_RATES', 'DEFAULT_BUFFER', 'PLANT', 'QUEUE_CONTROLLER', 'build_plant',
           'build_queue_controller', 'schedule_phases', 'sample_queue_states']

DEFAULT_BUFFER = 500
PAPER_NONSTATIONARY_RATES = ((0.3, 0.6), (0.6, 0.3), (0.49, 0.49))


def _check_rates(rates, n, what='arrival_rates'):
    r = np.asarray(rates, dtype=np.float64)
    if r.ndim == 1:
        r = r[None, :]
    if r.ndim != 2 or r.shape[1] != n or r.shape[0] < 1:
        raise ValueError(f'{what} must be one tuple of {n} rates or a list of them, got shape {r.shape}')
    if not np.all(np.isfinite(r)) or np.any(r < 0) or np.any(r > 1):
        raise ValueError(f'{what} are Bernoulli probabilities and must lie in [0, 1], got {r.tolist()}')
    return r


def _check_schedule(switches, phases):
    s = np.asarray(list(switches), dtype=np.int64).reshape(-1)
    if len(s) != phases - 1:
        raise ValueError(f'schedule_episodes needs {phases - 1} switch points for {phases} rate '
                         f'tuples, got {s.tolist()}')
    if np.any(s < 0) or np.any(np.diff(s) <= 0):
        raise ValueError(f'schedule_episodes must be non-negative and strictly increasing, got {s.tolist()}')
    return s


def _check_buffer(buffer):
    if int(buffer) != buffer or buffer < 1:
        raise ValueError(f'buffer (queue capacity) must be a positive integer, got {buffer}')
    return int(buffer)


def _service(actions, b, n, sets_ok):
    """Validate a service vector batch (B, n) of 0/1 entries; return it as a bool array."""
    a = np.asarray(actions, dtype=np.float64)
    if a.shape != (b, n):
        raise ValueError(f'actions must be service vectors of shape ({b}, {n}), got {a.shape}')
    d = a > 0.5
    if not (a == d).all():  # each entry 0 or 1 equals its own d (a NaN equals nothing): one pass, not three
        raise ValueError('service vectors must hold only 0 and 1')
    feasible = sets_ok(d)
    if not feasible.all():
        raise ValueError(f'infeasible service vector {a[np.argmin(feasible)].tolist()}')
    return d


class TwoQueues:
    """Two Bernoulli-fed queues with one server, batched.

    Parameters
    ----------
    arrival_rates : (lambda_1, lambda_2) or sequence of such pairs
        Arrival probabilities per slot; several pairs form a schedule over episodes.
    schedule_episodes : sequence of int
        Global episode indices at which the next pair of rates takes over (len = pairs - 1).
    buffer : int
        Queue capacity B (packets beyond it are dropped).
    initial_backlog : (Q_1, Q_2)
        Start state of every episode (default empty queues).
    """

    n_queues = 2
    state_dim = 2
    action_dim = 2
    start_noise_dim = 0
    step_noise_dim = 2
    state_names = ('queue_1', 'queue_2')

    def __init__(self, arrival_rates=(0.49, 0.49), schedule_episodes=(), buffer: int = DEFAULT_BUFFER,
                 initial_backlog=(0, 0)):
        self.schedule_rates = _check_rates(arrival_rates, 2)
        self.schedule_episodes = _check_schedule(schedule_episodes, len(self.schedule_rates))
        self.buffer = _check_buffer(buffer)
        q0 = np.asarray(initial_backlog, dtype=np.float64)
        if q0.shape != (2,) or np.any(q0 < 0) or np.any(q0 > self.buffer) or np.any(q0 != np.round(q0)):
            raise ValueError(f'initial_backlog must be 2 integers in [0, buffer], got {initial_backlog!r}')
        self.initial_backlog = q0
        self.neutral_action = np.zeros(2)
        self._q = np.zeros((0, 2))
        self._rates = np.zeros((0, 2))

    def rates_for(self, episodes) -> np.ndarray:
        """Arrival rates (n, 2) in force for the given global episode indices."""
        e = np.asarray(episodes, dtype=np.int64).reshape(-1)
        phase = np.searchsorted(self.schedule_episodes, e, side='right')
        return self.schedule_rates.take(phase, axis=0)  # take: fancy indexing's rows at under a tenth of its cost

    @property
    def rates(self) -> np.ndarray:
        """Per-environment arrival rates (B, 2) of the current episodes."""
        return self._rates.copy()

    # -- BatchPlant --------------------------------------------------------------------------------
    def reset(self, noise, episodes=None) -> np.ndarray:
        """Start B = len(noise) episodes (noise shape (B, 0)) with empty (initial) queues.

        ``episodes`` (B,) picks each environment's arrival rates from the schedule; without it
        a single-phase plant uses its rates and a scheduled plant refuses (it cannot tell).
        """
        noise = np.asarray(noise, dtype=np.float64)
        if noise.ndim != 2 or noise.shape[1] != 0:
            raise ValueError(f'reset noise must have shape (B, 0), got {noise.shape}')
        b = noise.shape[0]
        if episodes is None:
            if len(self.schedule_rates) > 1:
                raise ValueError('this plant follows a rate schedule: reset needs the global episode indices')
            episodes = np.zeros(b, dtype=np.int64)
        episodes = np.asarray(episodes).reshape(-1)
        if episodes.shape != (b,):
            raise ValueError(f'episodes must have shape ({b},), got {episodes.shape}')
        self._rates = self.rates_for(episodes)
        self._q = np.broadcast_to(self.initial_backlog, (b, 2)).copy()
        return self._q.copy()

    def step(self, actions, noise):
        """Serve D (B, 2), then add Bernoulli arrivals from ``noise`` (B, 2); reward -(Q_1 + Q_2)."""
        b = len(self._q)
        d = _service(actions, b, 2, lambda d: ~(d[:, 0] & d[:, 1]))  # one server: at most one queue
        noise = np.asarray(noise, dtype=np.float64)
        if noise.shape != (b, 2):
            raise ValueError(f'step noise must have shape ({b}, 2), got {noise.shape}')
        reward = -(self._q[:, 0] + self._q[:, 1])
        arrivals = noise < self._rates
        self._q = np.minimum(self.buffer, np.maximum(self._q - d, 0.0) + arrivals)
        return self._q.copy(), reward, np.zeros(b, dtype=bool)

    def admissible_commands(self) -> dict:
        """The service vectors :meth:`step` accepts (:func:`improper_mixer.plants.admissible_commands`):
        0/1 entries, at most one queue served (one server)."""
        return {'lower': [0.0, 0.0], 'upper': [1.0, 1.0], 'values': [0.0, 1.0], 'at_most_one': [[0, 1]]}

    def compiled_ticks(self, controllers):
        """The compiled loop of :mod:`improper_mixer.compiled` for :class:`AlwaysServe` and
        :class:`LongestQueueFirst` controllers, or None (another controller, or no numba)."""
        kinds = []
        for c in controllers:
            if type(c) is AlwaysServe and c.n_queues == 2:
                kinds.append(c.queue - 1)  # 0: serve queue 1, 1: serve queue 2
            elif type(c) is LongestQueueFirst:
                kinds.append(2)
            else:
                return None
        if not compiled.available():
            return None
        loop = compiled.njit(_two_queue_ticks)
        kinds = np.array(kinds, dtype=np.int64)

        def ticks(step_noise, drawn, dwell_ticks, rewards):
            self._q = loop(self._q, self._rates, float(self.buffer), kinds, step_noise, drawn, int(dwell_ticks),
                           rewards)

        return ticks


def _two_queue_ticks(q, rates, buffer, kinds, step_noise, drawn, dwell_ticks, rewards):
    """T ticks of :meth:`TwoQueues.step` under the drawn controllers (kinds: 0 / 1 always serve
    queue 1 / 2, 2 LQF), with the same operations per row as ``act`` and ``step``; returns the
    final backlogs. Written without branches on the random draws (selections, arrivals), which a
    processor cannot predict."""
    q = q.copy()
    for t in range(rewards.shape[0]):
        draw = t // dwell_ticks
        for i in range(rewards.shape[1]):
            q1 = q[i, 0]
            q2 = q[i, 1]
            kind = kinds[drawn[i, draw]]
            lqf_first = (q1 >= q2) & (q1 > 0)  # LongestQueueFirst.act
            d1 = np.float64((kind == 0) | ((kind == 2) & lqf_first))
            d2 = np.float64((kind == 1) | ((kind == 2) & ~lqf_first & (q2 > 0)))
            rewards[t, i] = -(q1 + q2)
            q[i, 0] = min(buffer, max(q1 - d1, 0.0) + np.float64(step_noise[i, t, 0] < rates[i, 0]))
            q[i, 1] = min(buffer, max(q2 - d2, 0.0) + np.float64(step_noise[i, t, 1] < rates[i, 1]))
    return q


def _check_name(name):
    if not isinstance(name, str) or not name:
        raise ValueError(f'name must be a non-empty string, got {name!r}')
    return name


def _states(states, n):
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != n:
        raise ValueError(f'states must have shape (B, {n}), got {s.shape}')
    return s


class AlwaysServe:
    """The paper's K_i: serve queue ``queue`` (1-based, as in the paper) in every slot, even if empty."""

    def __init__(self, queue: int, name: str | None = None, n_queues: int = 2):
        if int(queue) != queue or not (1 <= queue <= n_queues):
            raise ValueError(f'queue must be an integer in 1..{n_queues} (the paper numbers queues '
                             f'from 1), got {queue}')
        self.queue = int(queue)
        self.n_queues = int(n_queues)
        self.name = _check_name(f'always_q{self.queue}' if name is None else name)

    def act(self, states) -> np.ndarray:
        s = _states(states, self.n_queues)
        out = np.zeros(s.shape)
        out[:, self.queue - 1] = 1.0
        return out

    def __repr__(self):
        return f'AlwaysServe(queue={self.queue}, name={self.name!r}, n_queues={self.n_queues})'


class LongestQueueFirst:
    """LQF: serve the longer non-empty queue; ties go to queue 1; serve nothing if both are empty."""

    def __init__(self, name: str = 'lqf'):
        self.name = _check_name(name)

    def act(self, states) -> np.ndarray:
        s = _states(states, 2)
        q1, q2 = s[:, 0], s[:, 1]
        out = np.zeros(s.shape)
        first = (q1 >= q2) & (q1 > 0)
        out[:, 0] = first
        out[:, 1] = ~first & (q2 > 0)
        return out

    def __repr__(self):
        return f'LongestQueueFirst(name={self.name!r})'


def paper_nonstationary_schedule(switch_every: int = 100000):
    """The paper's rates (0.3,0.6) -> (0.6,0.3) -> (0.49,0.49), switching every ``switch_every`` episodes.

    Returns ``(arrival_rates, schedule_episodes)`` for :class:`TwoQueues`.
    """
    if int(switch_every) != switch_every or switch_every < 1:
        raise ValueError(f'switch_every must be a positive integer, got {switch_every}')
    return [list(r) for r in PAPER_NONSTATIONARY_RATES], [int(switch_every), 2 * int(switch_every)]


def _check_gamma_horizon(gamma, horizon):
    if not (0.0 < gamma <= 1.0):
        raise ValueError(f'gamma must lie in (0, 1], got {gamma}')
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f'horizon must be a positive integer, got {horizon}')
    return np.arange(int(horizon))


def appendix_always_serve_value(lambda_other: float, gamma: float, horizon: int) -> float:
    """The appendix's value of "always queue 1" from empty queues: sum_{t<horizon} gamma^t t lambda_2.

    (An episode of ``horizon`` ticks sums t = 0..horizon-1; the appendix's sum to lt is
    ``horizon = lt + 1``.) It counts only the unserved queue and ignores the cap.
    """
    t = _check_gamma_horizon(gamma, horizon)
    return float(np.sum(gamma ** t * t * lambda_other))


def appendix_always_serve_bound(lambda_other: float, gamma: float) -> float:
    """The appendix's bound lambda_2 gamma / (1 - gamma)^2 (44.1 for lambda_2 = 0.49, gamma = 0.9)."""
    if not (0.0 < gamma < 1.0):
        raise ValueError(f'gamma must lie in (0, 1), got {gamma}')
    return lambda_other * gamma / (1.0 - gamma) ** 2


def always_serve_value(rates, gamma: float, horizon: int, queue: int = 1,
                       buffer: int = DEFAULT_BUFFER) -> float:
    """Exact expected discounted backlog J of :class:`AlwaysServe` (queue 1-based) from empty queues.

    Under our dynamics the served queue holds only the packet (if any) that arrived in the last
    slot, E Q_served(t) = lambda_served for t >= 1, and the other queue is Binomial(t, lambda_other)
    capped at ``buffer``. Hence J = sum_{t<horizon} gamma^t (lambda_s [t >= 1] + E min(B, Bin(t, lambda_o))).
    The expected episode return of the plant is -J. Compare :func:`appendix_always_serve_value`,
    which drops the first term.
    """
    t = _check_gamma_horizon(gamma, horizon)
    r = _check_rates(rates, 2)[0]
    if queue not in (1, 2):
        raise ValueError(f'queue must be 1 or 2, got {queue}')
    lam_s, lam_o = r[queue - 1], r[2 - queue]
    buffer = _check_buffer(buffer)
    # E min(B, X) = E X - E (X - B)^+ ; only t > B can exceed the cap
    capped = t * lam_o
    big = t > buffer
    if big.any():
        k = np.arange(buffer + 1, int(t.max()) + 1)
        for i in np.nonzero(big)[0]:
            kk = k[k <= t[i]]
            capped[i] -= np.sum((kk - buffer) * stats.binom.pmf(kk, t[i], lam_o))
    served = np.where(t >= 1, lam_s, 0.0)
    return float(np.sum(gamma ** t * (served + capped)))


# -- the plant's registry entry (improper_mixer.plants) --------------------------------------------
def build_plant(params: dict) -> TwoQueues:
    """The model for a ``plant`` node's parameters: ``arrival_rates`` (pairs, flattened: one pair per
    schedule phase), ``schedule_episodes`` (the switch points), ``buffer``."""
    rates = [float(x) for x in params.get('arrival_rates', [0.49, 0.49])]
    if len(rates) % 2:
        raise ValueError(f'plant.arrival_rates must hold pairs (lambda_1, lambda_2), got {rates}')
    schedule = [rates[i:i + 2] for i in range(0, len(rates), 2)]
    switches = [int(e) for e in params.get('schedule_episodes', [])]
    if len(switches) != len(schedule) - 1:
        raise ValueError(f'plant.schedule_episodes needs {len(schedule) - 1} switch points for '
                         f'{len(schedule)} rate pairs, got {switches}')
    return TwoQueues(arrival_rates=schedule, schedule_episodes=switches, buffer=int(params.get('buffer', 500)))


QUEUE_POLICIES = ('always', 'lqf', 'max_weight', 'max_egress', 'fixed_set')


def build_queue_controller(name: str, params: dict):
    """A ``queue`` controller node's policy: ``policy`` (always | lqf, two queues; max_weight |
    max_egress | fixed_set, the path graph), ``queue`` (always, 1-based), ``set`` (fixed_set,
    1-based links), ``n_links`` (path graph)."""
    policy = params.get('policy')
    if policy == 'always':
        return AlwaysServe(int(params.get('queue', 1)), name=name)
    if policy == 'lqf':
        return LongestQueueFirst(name=name)
    if policy in ('max_weight', 'max_egress', 'fixed_set'):
        from . import path_graph  # imports this module: not at the top
        n_links = int(params.get('n_links', 4))
        if policy == 'max_weight':
            return path_graph.MaxWeight(n_links, name=name)
        if policy == 'max_egress':
            return path_graph.MaxEgressRate(n_links, name=name)
        return path_graph.FixedSet([int(x) for x in params.get('set', [])], n_links, name=name)
    raise ValueError(f'{name}.policy must be one of {", ".join(QUEUE_POLICIES)}; got {policy!r}')


def schedule_phases(params: dict) -> list:
    """[(first global episode, arrival-rate pair)] of a two-queue plant's schedule."""
    rates = [float(x) for x in params.get('arrival_rates', [])]
    pairs = [rates[i:i + 2] for i in range(0, len(rates), 2)]
    starts = [0] + [int(e) for e in params.get('schedule_episodes', [])]
    return list(zip(starts, pairs))


def _bound_figures(experiment, probabilities, seed, **options) -> dict:
    """The paper's bound on the cost of 'always serve queue i', lambda_j gamma / (1 - gamma)^2,
    at the rates of the schedule's last phase."""
    rates = schedule_phases(experiment.plant_params)[-1][1]
    g = experiment.gamma
    if rates is None or len(rates) != 2:
        return {'always_serve_cost_bound': {}}
    return {'always_serve_cost_bound': {'always_q1': rates[1] * g / (1 - g) ** 2,
                                        'always_q2': rates[0] * g / (1 - g) ** 2}}


def sample_queue_states(rng, n, plant):
    """Backlogs 0..30 on every queue, a tenth of the rows with some queues empty (ties and zeros)."""
    q = rng.integers(0, 31, size=(n, int(plant.state_dim))).astype(np.float64)
    q[rng.random(q.shape) < 0.1] = 0.0
    return q


def _example_controllers():
    from . import path_graph
    return [AlwaysServe(1, name='always_q1'), AlwaysServe(2, name='always_q2'), LongestQueueFirst(),
            *path_graph.path_graph_controllers(4)]


def _plant_entry():
    from improper_mixer.plants import ControllerKind, PlantSpec
    from improper_mixer.plants import NodeParameter as P
    queue = ControllerKind('queue', build_queue_controller, 'queue_controller', 'sensor_msgs/msg/JointState',
                           state_dim=lambda params: int(params.get('n_links', 2)), resizable=True,
                           defaults={'policy': 'always', 'queue': 1, 'n_links': 4, 'set': None},
                           examples=_example_controllers,
                           parameters={'policy': P(f'scheduling policy: one of {", ".join(QUEUE_POLICIES)} '
                                                   '(always, lqf: two queues; the rest: the path graph)'),
                                       'queue': P('policy always: the queue served in every slot (1-based)',
                                                  range=(1, 1 << 31)),
                                       'n_links': P('path-graph policies: the number of links N', range=(1, 1 << 31)),
                                       'set': P('policy fixed_set: the independent set served (1-based links)',
                                                type='integer_array')})
    plant = PlantSpec('two_queues', build_plant, 0.01, 'queue_sim', 'sensor_msgs/msg/JointState', (queue,),
                      joint_names=lambda n: [f'queue_{i + 1}' for i in range(n)], figures=_bound_figures,
                      phases=schedule_phases, sample_states=sample_queue_states,
                      defaults={'arrival_rates': [0.49, 0.49], 'schedule_episodes': None, 'buffer': DEFAULT_BUFFER},
                      parameters={'arrival_rates': P('Bernoulli arrival rates (lambda_1, lambda_2) in [0, 1]; '
                                                     'several pairs, flattened, form a schedule'),
                                  'schedule_episodes': P('global episode indices where the next rate pair takes '
                                                         'over (one fewer than the pairs)', type='integer_array'),
                                  'buffer': P('queue capacity B: packets beyond it are dropped', range=(1, 1 << 31))})
    return queue, plant


#: The ``queue`` controller kind (``queue_controller``): serves the two queues and the path graph.
#: This plant's entry in :mod:`improper_mixer.plants` (state: JointState name=[queue_1, queue_2],
#: position = the backlogs; command: JointState position = the 0/1 service vector; 0.01 s a slot).
QUEUE_CONTROLLER, PLANT = _plant_entry()
