"""Path-graph interference network (paper Sec. 6.2, "Path Graph Networks", Table 2) as a batch plant.

Network
    N transmitter-receiver links on a line (the paper: N = 4); adjacent links interfere, so a
    slot may serve any *independent set* of the path graph 1 - 2 - ... - N. For N = 4 these are
    the paper's {}, {1}, {2}, {3}, {4}, {1,3}, {2,4}, {1,4}.

Dynamics
    Link j has i.i.d. Bernoulli(lambda_j) arrivals (the paper: 0.495 on every link) and
    Q_j(t+1) = min(B, (Q_j(t) - D_j(t))^+ + A_j(t)) with B = buffer = 500, where the action D(t)
    is the service (0/1) vector of an independent set. Service happens before the slot's
    arrivals, as in :mod:`sim_nodes.queues`.

State, reward, noise
    State (Q_1..Q_N) as floats (B, N), start empty (``start_noise_dim = 0``); reward
    ``-sum_j Q_j(t)`` of the state the step starts from; ``step_noise_dim = N`` uniforms per step
    (A_j = u_j < lambda_j); never terminates.

Order of the independent sets
    :func:`independent_sets` lists them by size, then by span (last - first link), then
    lexicographically; for N = 4 this is exactly the paper's listing. The controllers break ties
    towards the *first* set in this order (numpy's argmax), which is what an implementation
    scanning the paper's list would do. For Max Weight a tie between sets that serve the same
    non-empty queues is harmless (serving an empty queue does nothing); a tie between e.g. {2}
    and {1,3} at Q = (1, 2, 1, 0) goes to {2}.

Controllers
    :class:`MaxWeight` (argmax over sets of sum_{j in s} Q_j), :class:`MaxEgressRate` (argmax of the
    number of non-empty queues in the set, ties broken by Max Weight, then by the order) and
    :class:`FixedSet` (the paper's K_3..K_5 = {1,3}, {2,4}, {1,4}). :func:`mean_delays` gives
    Table 2: the mean packet delay by Little's law.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations

import numpy as np

from improper_mixer import compiled

from .queues import DEFAULT_BUFFER, _check_buffer, _check_name, _check_rates, _service, _states

__all__ = ['PathGraph', 'MaxWeight', 'MaxEgressRate', 'FixedSet', 'independent_sets', 'set_matrix',
           'is_independent', 'mean_delays', 'DelayRow', 'PAPER_SETS', 'PAPER_ARRIVAL_RATE',
           'PAPER_TABLE2', 'TABLE2_HORIZON', 'path_graph_controllers', 'discounted_backlogs', 'PLANT',
           'build_plant', 'delay_figures']

PAPER_ARRIVAL_RATE = 0.495
#: The paper's independent sets of the 4-link path graph, in its order (1-based links).
PAPER_SETS = ((), (1,), (2,), (3,), (4,), (1, 3), (2, 4), (1, 4))
#: Table 2: controller -> (mean delay, standard deviation) over 200 trials.
PAPER_TABLE2 = {'max_weight': (22.11, 0.63), 'max_egress': (20.96, 0.65), 'set_13': (80.10, 0.92),
                'set_24': (80.22, 0.90), 'set_14': (80.13, 0.91)}
#: Episode length at which our fixed-set delays are closest to the paper's ~80 (see mean_delays).
TABLE2_HORIZON = 320


def _check_n(n_links):
    if int(n_links) != n_links or n_links < 1:
        raise ValueError(f'n_links must be a positive integer, got {n_links}')
    return int(n_links)


def independent_sets(n_links: int = 4):
    """All independent sets of the path 1 - 2 - ... - N as tuples of 1-based links.

    Ordered by size, then span (max - min), then lexicographically; for N = 4 this is the
    paper's list ``PAPER_SETS``.
    """
    n = _check_n(n_links)
    sets = [()]
    for k in range(1, (n + 1) // 2 + 1):
        sets += [c for c in combinations(range(1, n + 1), k) if all(b - a >= 2 for a, b in zip(c, c[1:]))]
    return sorted(sets, key=lambda s: (len(s), (s[-1] - s[0]) if s else 0, s))


def set_matrix(n_links: int = 4) -> np.ndarray:
    """0/1 matrix (S, N): row k is the service vector of ``independent_sets(N)[k]``."""
    sets = independent_sets(n_links)
    m = np.zeros((len(sets), n_links))
    for k, s in enumerate(sets):
        m[k, [j - 1 for j in s]] = 1.0
    return m


def is_independent(service) -> np.ndarray:
    """Rows (B, N) of 0/1 (or bool) service vectors that serve no two adjacent links."""
    d = np.asarray(service) > 0.5
    # link pair by link pair: an ``any`` along a short last axis is numpy's slow path, and it
    # cost as much as the rest of a plant step
    clash = np.zeros(d.shape[0], dtype=bool)
    for j in range(1, d.shape[1]):
        clash |= d[:, j] & d[:, j - 1]
    return ~clash


class PathGraph:
    """A batch of N-link path-graph networks with Bernoulli arrivals.

    Parameters
    ----------
    n_links : int
        N, the number of links (queues).
    arrival_rates : float or sequence
        One rate for every link, or N rates (default the paper's 0.495).
    buffer : int
        Queue capacity (default 500).
    """

    start_noise_dim = 0

    def __init__(self, n_links: int = 4, arrival_rates=PAPER_ARRIVAL_RATE, buffer: int = DEFAULT_BUFFER):
        self.n_links = _check_n(n_links)
        r = np.atleast_1d(np.asarray(arrival_rates, dtype=np.float64)).reshape(-1)
        if r.size == 1:
            r = np.full(self.n_links, r[0])
        self.arrival_rates = _check_rates(r, self.n_links)[0]
        self.buffer = _check_buffer(buffer)
        self.state_dim = self.action_dim = self.step_noise_dim = self.n_links
        self.state_names = tuple(f'queue_{j}' for j in range(1, self.n_links + 1))
        self.neutral_action = np.zeros(self.n_links)
        self._q = np.zeros((0, self.n_links))

    def reset(self, noise, episodes=None) -> np.ndarray:
        noise = np.asarray(noise, dtype=np.float64)
        if noise.ndim != 2 or noise.shape[1] != 0:
            raise ValueError(f'reset noise must have shape (B, 0), got {noise.shape}')
        self._q = np.zeros((noise.shape[0], self.n_links))
        return self._q.copy()

    def step(self, actions, noise):
        """Serve an independent set per row (B, N), then Bernoulli arrivals from ``noise`` (B, N)."""
        b, n = self._q.shape
        d = _service(actions, b, n, is_independent)
        noise = np.asarray(noise, dtype=np.float64)
        if noise.shape != (b, n):
            raise ValueError(f'step noise must have shape ({b}, {n}), got {noise.shape}')
        reward = -_row_sum(self._q)
        self._q = np.minimum(self.buffer, np.maximum(self._q - d, 0.0) + (noise < self.arrival_rates))
        return self._q.copy(), reward, np.zeros(b, dtype=bool)

    def admissible_commands(self) -> dict:
        """The service vectors :meth:`step` accepts (:func:`improper_mixer.plants.admissible_commands`):
        0/1 entries, no two adjacent links served together (an independent set)."""
        n = self.n_links
        return {'lower': [0.0] * n, 'upper': [1.0] * n, 'values': [0.0, 1.0],
                'at_most_one': [[j - 1, j] for j in range(1, n)]}

    def compiled_ticks(self, controllers):
        """The compiled loop of :mod:`improper_mixer.compiled` for :class:`MaxWeight`,
        :class:`MaxEgressRate` and :class:`FixedSet` controllers of this network, or None (another
        controller, another number of links, or no numba)."""
        sets = independent_sets(self.n_links)
        kinds, fixed = [], []
        for c in controllers:
            if getattr(c, 'n_links', None) != self.n_links:
                return None
            if type(c) is MaxWeight:
                kinds.append(0)
            elif type(c) is MaxEgressRate:
                kinds.append(1)
            elif type(c) is FixedSet:
                kinds.append(2)
            else:
                return None
            fixed.append(sets.index(c.links) if type(c) is FixedSet else -1)
        if not compiled.available():
            return None
        loop = compiled.njit(_path_graph_ticks)
        kinds, fixed = np.array(kinds, dtype=np.int64), np.array(fixed, dtype=np.int64)
        # members[k] = the 0-based links of set k in order, padded with n_links (a zero column)
        members = np.full((len(sets), max(len(m) for m in sets)), self.n_links, dtype=np.int64)
        for k, m in enumerate(sets):
            members[k, :len(m)] = [j - 1 for j in m]
        service = set_matrix(self.n_links)

        def ticks(step_noise, drawn, dwell_ticks, rewards):
            self._q = loop(self._q, self.arrival_rates, float(self.buffer), kinds, fixed, members, service,
                           step_noise, drawn, int(dwell_ticks), rewards)

        return ticks


def _path_graph_ticks(q, rates, buffer, kinds, fixed, members, service, step_noise, drawn, dwell_ticks, rewards):
    """T ticks of :meth:`PathGraph.step` under the drawn controllers (kinds: 0 Max Weight, 1 Max
    Egress Rate, 2 the fixed set ``fixed[k]``). The backlogs are whole numbers, so every set weight
    is exact in any order, as in the controllers' sums; ties go to the first set as numpy's argmax
    does. Returns the final backlogs."""
    n = q.shape[1]
    q = np.concatenate((q, np.zeros((q.shape[0], 1))), axis=1)  # a zero column for the padding
    for t in range(rewards.shape[0]):
        draw = t // dwell_ticks
        for i in range(rewards.shape[1]):
            k = drawn[i, draw]
            kind = kinds[k]
            if kind == 2:
                best = fixed[k]
            elif kind == 0:  # MaxWeight.act: the first set of largest weight
                best, best_weight = 0, -np.inf
                for s in range(members.shape[0]):
                    weight = 0.0
                    for w in range(members.shape[1]):
                        weight += q[i, members[s, w]]  # n: the zero column (padding)
                    if weight > best_weight:
                        best, best_weight = s, weight
            else:  # MaxEgressRate.act: most non-empty queues, then largest weight, then first
                best, best_weight, best_egress = 0, -np.inf, -1
                for s in range(members.shape[0]):
                    weight = 0.0
                    egress = 0
                    for w in range(members.shape[1]):
                        backlog = q[i, members[s, w]]
                        weight += backlog
                        egress += backlog > 0
                    if egress > best_egress or (egress == best_egress and weight > best_weight):
                        best, best_egress, best_weight = s, egress, weight
            total = 0.0
            for j in range(n):  # _row_sum: left to right
                total = total + q[i, j]
            rewards[t, i] = -total
            for j in range(n):
                arrival = np.float64(step_noise[i, t, j] < rates[j])
                q[i, j] = min(buffer, max(q[i, j] - service[best, j], 0.0) + arrival)
    return q[:, :n].copy()


def _row_sum(x):
    """Sum over the columns left to right (the same floats for any batch size)."""
    acc = np.zeros(len(x))
    for j in range(x.shape[1]):
        acc = acc + x[:, j]
    return acc


class _SetController:
    def __init__(self, n_links, name):
        self.n_links = _check_n(n_links)
        self.name = _check_name(name)
        self.sets = independent_sets(self.n_links)
        self._m = set_matrix(self.n_links)
        # member_index[i, k] = the i-th (0-based) link of set k, or n_links (a row of zeros) for
        # sets with fewer members: the sums are explicit, fixed-order additions, no BLAS
        width = max(len(s) for s in self.sets)
        self._member_index = np.full((width, len(self.sets)), self.n_links, dtype=np.intp)
        for k, members in enumerate(self.sets):
            self._member_index[:len(members), k] = [j - 1 for j in members]
        # With at most two links per set (N <= 4: the paper's network), a 0/1 matrix product is
        # exact in any summation order: x * 1 and x * 0 are exact, adding zeros is exact, and the
        # one addition of two members rounds the same way whichever comes first. So the product
        # gives the member-by-member sums bit for bit, in one numpy call instead of several.
        self._pairs = width <= 2
        self._m_t = np.ascontiguousarray(self._m.T)  # (N, S)

    def _weights(self, x, exact_product=None):
        """W[k, b] = sum_{j in set k} x[b, j] (sets-major), added member by member in set order.

        The same additions for every row whatever the batch, so a controller node acting on one
        state computes the same sums as a batched rollout. Sets-major, because gathering whole
        rows (``take`` along axis 0) is far cheaper in numpy than gathering columns.
        ``exact_product`` is :meth:`_exact_product` of x when the caller knows it.
        """
        if self._exact_product(x) if exact_product is None else exact_product:
            return self._m @ x.T
        padded = np.zeros((self.n_links + 1, len(x)))
        padded[:self.n_links] = x.T
        w = padded.take(self._member_index[0], axis=0)
        for index in self._member_index[1:]:
            w = w + padded.take(index, axis=0)
        return w

    def _exact_product(self, x) -> bool:
        """The matrix product gives the member sums exactly: sets of <= 2 links, finite x
        (inf * 0 would put NaN into sets without the infinite link)."""
        return self._pairs and bool(np.isfinite(x).all())

    def _serve(self, best_set):
        """Service vectors (B, N) of the chosen set indices (ties already went to the first set)."""
        return self._m.take(best_set, axis=0)

    def __repr__(self):
        return f'{type(self).__name__}(n_links={self.n_links}, name={self.name!r})'


class MaxWeight(_SetController):
    """Max Weight: serve the independent set with the largest total backlog (ties: first set)."""

    def __init__(self, n_links: int = 4, name: str = 'max_weight'):
        super().__init__(n_links, name)

    def act(self, states) -> np.ndarray:
        s = _states(states, self.n_links)
        if self._exact_product(s):
            # row-major weights (B, S): argmax along the contiguous last axis, numpy's fast case
            return self._serve(np.argmax(s @ self._m_t, axis=1))
        return self._serve(np.argmax(self._weights(s).T.copy(), axis=1))


class MaxEgressRate(_SetController):
    """Max Egress Rate: serve the set with most non-empty queues; ties by Max Weight, then order."""

    def __init__(self, n_links: int = 4, name: str = 'max_egress'):
        super().__init__(n_links, name)

    def act(self, states) -> np.ndarray:
        s = _states(states, self.n_links)
        # egress counts are sums of 0/1 entries: exact in any order, so the product serves any N
        egress = self._weights((s > 0).astype(np.float64), exact_product=True)
        weight = self._weights(s)
        best = egress == egress.max(axis=0)
        return self._serve(np.argmax(np.where(best, weight, -np.inf).T.copy(), axis=1))


class FixedSet:
    """Serve a fixed independent set (1-based links) in every slot, e.g. the paper's {1, 3}."""

    def __init__(self, links, n_links: int = 4, name: str | None = None):
        self.n_links = _check_n(n_links)
        links = tuple(sorted(int(j) for j in links))
        if any(j < 1 or j > self.n_links for j in links) or len(set(links)) != len(links):
            raise ValueError(f'set must list distinct links in 1..{self.n_links}, got {links}')
        if any(b - a < 2 for a, b in zip(links, links[1:])):
            raise ValueError(f'set {links} is not independent: adjacent links interfere')
        self.links = links
        self.name = _check_name(('set_' + ''.join(map(str, links)) if links else 'set_none') if name is None else name)
        self._d = np.zeros(self.n_links)
        self._d[[j - 1 for j in links]] = 1.0

    def act(self, states) -> np.ndarray:
        s = _states(states, self.n_links)
        return np.repeat(self._d[None], len(s), axis=0)

    def __repr__(self):
        return f'FixedSet({list(self.links)}, n_links={self.n_links}, name={self.name!r})'


def path_graph_controllers(n_links: int = 4):
    """The paper's five base controllers: MW, MER, {1,3}, {2,4}, {1,4} (needs n_links >= 4)."""
    return [MaxWeight(n_links), MaxEgressRate(n_links), FixedSet((1, 3), n_links), FixedSet((2, 4), n_links),
            FixedSet((1, 4), n_links)]


@dataclass
class DelayRow:
    """One row of Table 2: mean packet delay (slots) over the trials and its standard deviation."""

    mean: float
    std: float
    trials: int
    horizon: int
    per_trial: np.ndarray = field(default=None, compare=False, repr=False)  # (trials,) values


def mean_delays(rows=None, trials: int = 200, horizon: int = TABLE2_HORIZON, seed: int = 0,
                plant: PathGraph | None = None):
    """Table 2: mean packet delay of controllers or mixtures, by Little's law.

    Each trial is one episode of ``horizon`` slots from empty queues. Its delay is the
    time-average total backlog over the states t = 0..horizon-1 (minus the mean reward) divided by
    the total arrival rate sum_j lambda_j (Little's law, L = lambda W). The fixed sets never serve
    two of the links, whose queues grow like 0.495 t, so their "delay" is about horizon / 4 and
    has no steady state; ``TABLE2_HORIZON = 320`` is where they come closest to the paper's ~80.

    At load 0.99 Max Weight and Max Egress Rate relax very slowly, so the paper's delays for them
    are not reached at the horizon where the fixed sets sit at ~80 (docs/measurements.md has the
    figures); :func:`discounted_backlogs` is a reading that matches the fixed sets better.

    Parameters
    ----------
    rows : dict label -> spec, or sequence of controllers, optional
        A spec is a controller or ``(controllers, probabilities)`` for an i.i.d. per-tick mixture.
        Default: the paper's five controllers.
    trials, horizon, seed : int
        Episodes per row (the same arrivals for every row), their length, and the seed of the
        :class:`improper_mixer.streams.BlockStream` plant and selection streams.
    plant : PathGraph, optional
        Default ``PathGraph()`` (4 links, 0.495).

    Returns
    -------
    dict label -> DelayRow
        ``std`` is the standard deviation of the per-trial delays (not of their mean);
        ``per_trial`` holds them (trial i of every row saw the same arrivals, so rows can be
        compared pairwise).
    """
    plant = PathGraph() if plant is None else plant
    total_rate = float(plant.arrival_rates.sum())
    if total_rate <= 0:
        raise ValueError("Little's law needs a positive total arrival rate")
    out = {}
    for label, batch in _run_rows(rows, trials, horizon, 1.0, seed, plant):
        delay = -batch.rewards.mean(axis=1) / total_rate
        out[label] = DelayRow(float(delay.mean()), float(delay.std(ddof=1)) if trials > 1 else 0.0,
                              int(trials), int(horizon), delay)
    return out


def discounted_backlogs(rows=None, trials: int = 200, horizon: int = 30, gamma: float = 0.9, seed: int = 0,
                        plant: PathGraph | None = None):
    """Mean discounted backlog J = E sum_{t<horizon} gamma^t sum_j Q_j(t) and its standard error.

    Not a delay, but our best reading of how Table 2 was produced: with the appendix's lt = 30,
    gamma = 0.9 the fixed sets come close to the paper's numbers, and the paper's "standard
    deviation" matches a standard error over the trials (docs/measurements.md has the figures).
    ``std`` of the returned rows is the standard error of the mean.
    """
    if not (0.0 < gamma <= 1.0):
        raise ValueError(f'gamma must lie in (0, 1], got {gamma}')
    plant = PathGraph() if plant is None else plant
    out = {}
    for label, batch in _run_rows(rows, trials, horizon, gamma, seed, plant):
        j = -batch.returns
        se = float(j.std(ddof=1) / np.sqrt(trials)) if trials > 1 else 0.0
        out[label] = DelayRow(float(j.mean()), se, int(trials), int(horizon), j)
    return out


def _run_rows(rows, trials, horizon, gamma, seed, plant):
    """Roll out every row on the same arrivals; yields (label, EpisodeBatch)."""
    from improper_mixer.rollout import rollout
    from improper_mixer.streams import PLANT, SELECTION, BlockStream

    if int(trials) != trials or trials < 1 or int(horizon) != horizon or horizon < 1:
        raise ValueError(f'trials and horizon must be positive integers, got {trials}, {horizon}')
    trials, horizon = int(trials), int(horizon)
    if rows is None:
        rows = path_graph_controllers(plant.n_links)
    if not isinstance(rows, dict):
        rows = {c.name: c for c in rows}
    noise = BlockStream(seed, PLANT, plant.start_noise_dim + horizon * plant.step_noise_dim).blocks(np.arange(trials))
    unif = BlockStream(seed, SELECTION, horizon).blocks(np.arange(trials))
    for label, spec in rows.items():
        if isinstance(spec, tuple):
            ctrls, p = list(spec[0]), np.asarray(spec[1], dtype=np.float64)
            if p.shape != (len(ctrls),) or np.any(p < 0) or not np.isclose(p.sum(), 1.0):
                raise ValueError(f'{label}: probabilities must be a distribution over its {len(ctrls)} controllers')
        else:
            ctrls, p = [spec], np.ones(1)
        yield label, rollout(plant, ctrls, np.broadcast_to(p, (trials, len(p))), horizon, gamma, noise, unif)


# -- the plant's registry entry (improper_mixer.plants) --------------------------------------------
def build_plant(params: dict) -> PathGraph:
    """The model for a ``plant`` node's parameters: ``n_links``, ``arrival_rates`` (one, or one per
    link), ``buffer``."""
    return PathGraph(n_links=int(params.get('n_links', 4)),
                     arrival_rates=[float(x) for x in params.get('arrival_rates', [0.495])],
                     buffer=int(params.get('buffer', 500)))


def delay_figures(experiment, probabilities, seed, *, delay_kw=None, **options) -> dict:
    """Table 2 for a mixture: the mean packet delay (Little's law) of every base controller and
    of the mixture (``learned``), over ``trials`` episodes of ``horizon`` slots."""
    kw = dict(delay_kw or {})
    trials = int(kw.get('trials', 200))
    horizon = TABLE2_HORIZON if kw.get('horizon') is None else int(kw['horizon'])
    rows = {c.name: c for c in experiment.controllers}
    rows['learned'] = (list(experiment.controllers), np.asarray(probabilities, dtype=np.float64))
    table = mean_delays(rows, trials=trials, horizon=horizon, seed=seed, plant=experiment.plant)
    return {'delays': {'trials': trials, 'horizon': horizon,
                       'rows': {k: {'mean': v.mean, 'std': v.std} for k, v in table.items()}}}


def _plant_entry():
    from improper_mixer.plants import NodeParameter as P
    from improper_mixer.plants import PlantSpec

    from .queues import QUEUE_CONTROLLER, sample_queue_states
    return PlantSpec('path_graph', build_plant, 0.01, 'queue_sim', 'sensor_msgs/msg/JointState', (QUEUE_CONTROLLER,),
                     joint_names=lambda n: [f'queue_{i + 1}' for i in range(n)], figures=delay_figures,
                     sample_states=sample_queue_states,
                     defaults={'n_links': 4, 'arrival_rates': [PAPER_ARRIVAL_RATE], 'buffer': DEFAULT_BUFFER},
                     parameters={'n_links': P('N, the number of links on the path (adjacent links interfere)',
                                              range=(1, 1 << 31)),
                                 'arrival_rates': P('Bernoulli arrival rates in [0, 1]: one for every link, or N'),
                                 'buffer': P('queue capacity B: packets beyond it are dropped', range=(1, 1 << 31))})


#: This plant's entry in :mod:`improper_mixer.plants` (state: JointState name=[queue_1..queue_N],
#: position = the backlogs; command: JointState position = the 0/1 service vector; 0.01 s a slot).
PLANT = _plant_entry()
