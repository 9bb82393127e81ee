"""Offline reproduction of the paper's simulations (Sec. 6): ``improper-mixer-experiment NAME``.

Every experiment runs all its trials vectorised in one :class:`~improper_mixer.rollout.OfflineRunner`
batch: one learner per trial, trial t drawing its plant, selection and learner streams from
``(seed, t)``. The seven plant experiments read ``config/<name>.yaml`` through
:mod:`improper_mixer.scenarios`, exactly as the ROS graph does, so an offline run and a lockstep
graph run of the same scenario use the same plant, controllers, learner and settings. The two
finite-MDP experiments (``chain-mdp``, ``nonconcavity``) have no scenario file: their plants
(``chain_mdp``, ``nonconcavity_mdp``) come with their own controllers, and a finite MDP
(:class:`improper_mixer.exact.FiniteMDP`) is the only plant whose exact gradient (Algorithm 1,
:func:`improper_mixer.exact.value_and_gradient`) is available. Every plant is looked up in
:mod:`improper_mixer.plants`; its spec adds the plant's own figures (the cartpole's falls table,
the path graph's delays, ...) to the generic values. ``NAME`` may also be a scenario file
(``my_plant.yaml``): any registered plant runs, judged on the controllers its final mixture
keeps (probability > 0.05).

Outputs (``DIR``, default ``results/<name>/``): ``result.json`` (see :func:`run_experiment`),
``history.npz`` (every trial's probabilities after every iteration) and PNG figures drawn by
:mod:`improper_mixer.plotting`.

The support of pi* (the controllers the paper's c-bar is taken over, Sec. 6):

* cartpole-symmetric, queues-equal, queues-unequal, queues-nonstationary: both controllers (the
  best mixture is strictly improper: Sec. 6.1 "(ii) ... a strict improper mixture", Sec. 6.2 "in
  all three cases a mixed controller is optimal"; for the unequal rates the value grid confirms an
  interior optimum);
* cartpole-asymmetric: K_opt; queues-lqf: LQF; path-graph: MER (the optimal corners named in
  the paper);
* chain-mdp, nonconcavity: {m : pi*_m > 1e-6} with pi* from :func:`improper_mixer.exact.best_mixture`
  (both controllers for the chain, K_2 for the non-concavity MDP).

Defaults are the paper's settings (GradEst, learning rate 1e-4, #runs = #rollouts = 10,
alpha = 1/sqrt(#runs), lt = 30, gamma = 0.9, theta_m = 1, 20 trials; cartpole: gradient rescaled
to norm 10) as the scenario files hold them; ``chain-mdp`` has no file and uses the same numbers;
``nonconcavity`` (Lemma C.1, not a simulation of the paper) defaults to the exact gradient; the
exact gradient steps with learning rate 10. Default iterations (:data:`SPECS`): cartpole 2000,
queues-equal / queues-unequal 1000, queues-lqf 6000, queues-nonstationary 3000 (the scenario's
switches at episodes 100000 and 200000 are iterations 1000 and 2000 of the paper's 100-episode
updates), path-graph 2000, chain-mdp 1000, nonconcavity 500: long enough to show where the paper's
settings go (a few minutes each), which is not always where the paper says they go; the
estimators and step sizes that do get there within a small budget are the ``--estimator score`` /
``two-sided`` settings documented in the project's reports.

``run_experiment(name, **overrides)`` is the CLI's engine and the ROS orchestrator's;
``evaluate_mixture(name, probabilities, seed)`` gives an experiment's own figures (values, Table 1
falls, Table 2 delays) for any mixture, e.g. the one a ROS graph learned. Scenario parameters can
be overridden per node (``params={'plant': {...}}``, CLI ``--set plant.reward=alive``).

Nothing here imports rclpy.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import pathlib
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from . import exact, plants, scenarios
from .estimators import ESTIMATORS
from .graph_plan import parse_set
from .learners import make_learner
from .plant import noise_stride
from .rollout import OfflineRunner, rollout
from .streams import PLANT, SELECTION, BlockStream

__all__ = ['EXPERIMENTS', 'SPECS', 'ExperimentSpec', 'Experiment', 'run_experiment', 'evaluate_mixture',
           'parse_set', 'main', 'EVAL_TRIAL', 'INIT_STREAM']

#: Stream "trial" index of every evaluation episode (values, grids): disjoint from the training
#: trials 0..trials-1, so evaluating never reuses a training block.
EVAL_TRIAL = 1 << 20
#: Stream id (spawn key) of the random initial weights (``theta0='random'``); PLANT, SELECTION and
#: LEARNER are 1, 2, 3 in :mod:`improper_mixer.streams`.
INIT_STREAM = 4


@dataclass(frozen=True)
class ExperimentSpec:
    """What an experiment is and how it is judged.

    ``iterations`` is the default number of gradient updates, ``support`` the controllers of
    pi*'s support (None: computed from the exact best mixture, or for a plant without one from
    the final mixture), ``exact_learning_rate`` the step size the exact-gradient learner uses
    when none is given, ``paper`` the paper's numbers.
    """

    name: str
    plant: str | None  # a plant without a scenario file (its own controllers); None: config/<name>.yaml
    iterations: int
    support: tuple | None
    description: str
    paper: dict = field(default_factory=dict)
    exact_learning_rate: float | None = None
    # extra controllers valued for comparison (not mixed): {name: controller node parameters}
    reference: dict = field(default_factory=dict)
    defaults: dict = field(default_factory=dict)  # learner settings of a plant without a scenario file


_LQF = {'lqf': {'kind': 'queue', 'policy': 'lqf'}}

SPECS = {
    'cartpole-asymmetric': ExperimentSpec(
        'cartpole-asymmetric', None, 2000, ('k_opt',),
        '{K_opt, K_opt + Delta}: the corner K_opt is optimal (Sec. 6.1, Fig. 3a)',
        {'final_probabilities': [1.0, 0.0], 'note': 'converges to the best controller K_opt'}),
    'cartpole-symmetric': ExperimentSpec(
        'cartpole-symmetric', None, 2000, ('k_minus', 'k_plus'),
        '{K_opt - Delta, K_opt + Delta}: a strict mixture stabilises (Sec. 6.1, Fig. 3b, Table 1)',
        {'final_probabilities': [0.53, 0.47],
         'falls_table': {'K_opt + Delta': {'mean_rounds': 403, 'falls': 38},
                         'K_opt - Delta': {'mean_rounds': 355, 'falls': 46},
                         'K_conv': {'mean_rounds': 465, 'falls': 8},
                         'K_opt': {'falls': 0}},
         'note': 'Table 1 orders the rows K_1 = K_opt + Delta, K_2 = K_opt - Delta; Fig. 3b and the text '
                 'call K_1 = K_opt - Delta. Our controllers are [k_minus, k_plus].'},
        reference={'k_opt': {'kind': 'linear_feedback', 'gain_mode': 'lqr'}}),
    'queues-equal': ExperimentSpec(
        'queues-equal', None, 1000, ('always_q1', 'always_q2'),
        'two queues, arrivals (0.49, 0.49), experts "always serve queue i" (Sec. 6.2, Fig. 4a, 4c)',
        {'final_probabilities': [0.5, 0.5], 'always_serve_cost_bound': 44.1}, reference=_LQF),
    'queues-unequal': ExperimentSpec(
        'queues-unequal', None, 1000, ('always_q1', 'always_q2'),
        'two queues, arrivals (0.3, 0.4) (Sec. 6.2, Fig. 4b)',
        {'note': 'converges to the best (interior) mixture; no number given'}, reference=_LQF),
    'queues-lqf': ExperimentSpec(
        'queues-lqf', None, 6000, ('lqf',),
        'three experts: always q1, always q2, LQF; LQF optimal (Sec. 6.2, Fig. 4d)',
        {'final_probabilities': [0.0, 0.0, 1.0]}),
    'queues-nonstationary': ExperimentSpec(
        'queues-nonstationary', None, 3000, ('always_q1', 'always_q2'),
        'arrival rates (0.3,0.6) -> (0.6,0.3) -> (0.49,0.49) during learning (Sec. 6.2, Fig. 5b)',
        {'note': 'tracks the optimal mixture of each phase'}, reference=_LQF),
    'path-graph': ExperimentSpec(
        'path-graph', None, 2000, ('max_egress',),
        '4-link path graph, arrivals 0.495: MW, MER, {1,3}, {2,4}, {1,4}; MER optimal (Sec. 6.2, Fig. 5a, Table 2)',
        {'final_probabilities': [0.0, 1.0, 0.0, 0.0, 0.0],
         'delays': {'max_weight': [22.11, 0.63], 'max_egress': [20.96, 0.65], 'set_13': [80.10, 0.92],
                    'set_24': [80.22, 0.90], 'set_14': [80.13, 0.91]},
         'note': 'Table 2: mean packet delay (time slots) over 200 trials and its standard deviation'}),
    'chain-mdp': ExperimentSpec(
        'chain-mdp', 'chain_mdp', 1000, None,
        '10-state chain, K_1 hesitates at s_5, K_2 at s_6; (K_1 + K_2)/2 optimal (Sec. 6.3, Fig. 6)',
        {'final_probabilities': [0.5, 0.5], 'note': "closed forms: see the result's paper_chain_values"},
        # the paper's GradEst, as the scenario files hold it (the library default is response-surface)
        exact_learning_rate=10.0, defaults={'estimator': 'paper'}),
    'nonconcavity': ExperimentSpec(
        'nonconcavity', 'nonconcavity_mdp', 500, None,
        'Lemma C.1 MDP: V is non-concave in the mixture; K_2 (corner) optimal (Appendix C)',
        {'values': 'V(K_1) = gamma r/16, V(K_2) = 9 gamma r/16, V((K_1+K_2)/2) = gamma r/4'},
        exact_learning_rate=10.0, defaults={'estimator': 'exact'}),
}
EXPERIMENTS = tuple(SPECS)
#: Default iterations of an experiment named by its scenario file (no entry in SPECS).
DEFAULT_FILE_ITERATIONS = 100

# Settings a caller may override (CLI flags map onto them).
_LEARNER_KEYS = ('estimator', 'learning_rate', 'runs', 'rollouts', 'episodes', 'episode_length', 'alpha',
                 'rescale', 'gamma', 'dwell_ticks', 'seed', 'theta0', 'plant_crn')


def _jsonable(x):
    """numpy scalars/arrays and dataclasses -> plain JSON values (non-finite floats -> None)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if hasattr(x, '__dataclass_fields__'):
        return _jsonable(dict(x.__dict__))
    return x


def _apply_params(scenario, params: dict):
    """A copy of ``scenario`` with ``{node: {param: value}}`` merged into its sections (``all``: every one)."""
    if not params:
        return scenario
    s = copy.deepcopy(scenario)
    names = s.controller_names
    nodes = ['plant', 'mixer', *names, 'all']
    for node, values in params.items():
        if not isinstance(values, dict):
            raise ValueError(f'parameter overrides must map node -> {{parameter: value}}, got {node}: {values!r}')
        if node not in nodes:
            raise ValueError(f'no node {node!r} in scenario {s.name}; nodes: {", ".join(nodes)}')
    scenarios.check_overrides(s, params)
    for node in sorted(params, key=lambda n: n != 'all'):  # 'all' first: a node's own value wins
        values = params[node]
        sections = ([s.plant, s.mixer, *(p for _, p in s.controllers)] if node == 'all' else
                    [s.plant] if node == 'plant' else [s.mixer] if node == 'mixer' else
                    [s.controllers[names.index(node)][1]])
        for section in sections:
            section.update(values)
    return s


class Experiment:
    """One experiment's plant, controllers, settings and learners (no state of a run).

    Parameters
    ----------
    name : str
        One of :data:`EXPERIMENTS`.
    params : dict, optional
        ``{node: {parameter: value}}`` applied to the scenario file's sections before anything is
        built (``plant``, a controller's name, or ``mixer``), e.g. ``{'plant': {'reward': 'alive'}}``
        (the CLI's ``--set plant.reward=alive``). Not available for the finite MDPs.
    **overrides
        Any of ``estimator, learning_rate, runs, rollouts, episodes, episode_length, alpha,
        rescale, gamma, dwell_ticks, seed, theta0`` (None means "the default").
    """

    def __init__(self, name: str, params: dict | None = None, **overrides):
        name = str(name)
        if name in SPECS:
            self.spec = SPECS[name]
            path = name
        elif pathlib.Path(name).suffix in ('.yaml', '.yml'):
            path = name
            name = pathlib.Path(name).stem
            self.spec = ExperimentSpec(name, None, DEFAULT_FILE_ITERATIONS, None, f'scenario file {path}')
        else:
            raise ValueError(f'unknown experiment {name!r}; allowed: {", ".join(EXPERIMENTS)} '
                             '(or a scenario .yaml file)')
        self.name = name
        unknown = set(overrides) - set(_LEARNER_KEYS)
        if unknown:
            raise ValueError(f'unknown settings {sorted(unknown)}; allowed: {", ".join(_LEARNER_KEYS)}')
        overrides = {k: v for k, v in overrides.items() if v is not None}
        if overrides.get('estimator') not in (None, *ESTIMATORS):
            raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}; got {overrides['estimator']!r}")
        self.scenario = None
        if self.spec.plant is not None:  # a plant with its own controllers, no scenario file
            if params:
                raise ValueError(f'{name} has no scenario file: node parameter overrides do not apply')
            settings = {k: scenarios.MIXER_DEFAULTS[k] for k in
                        ('estimator', 'learning_rate', 'runs', 'rollouts', 'alpha', 'rescale', 'episodes',
                         'gamma', 'episode_length', 'dwell_ticks', 'seed', 'theta0')}
            settings.update(self.spec.defaults)
            self.plant_spec = plants.plant_spec(self.spec.plant)
            self.plant_params = {'plant': self.spec.plant, 'gamma': float(overrides.get('gamma', settings['gamma']))}
            self.plant = self.plant_spec.build(self.plant_params)
            self.controllers = list(self.plant_spec.default_controllers(self.plant_params))
        else:
            self.scenario = _apply_params(scenarios.load_scenario(path), params or {})
            from .run import check_mixer_parameters  # the ROS mixer's own start-up validation
            check_mixer_parameters(self.scenario.mixer)
            settings = dict(self.scenario.mixer)
            self.plant_params = dict(self.scenario.plant)
            self.plant_spec = self.scenario.plant_spec
            self.plant = self.scenario.build_plant()
            self.controllers = self.scenario.build_controllers()
        # the exact gradient needs the transition model: a finite MDP and tabular controllers
        self.mdp = self.plant if isinstance(self.plant, exact.FiniteMDP) else None
        self.K = np.stack([np.asarray(c.K) for c in self.controllers]) if self.mdp is not None else None
        if overrides.get('estimator') == 'exact' and self.mdp is None:
            raise ValueError(f"estimator 'exact' is only available for the finite MDPs (chain-mdp, "
                             f"nonconcavity), not {name!r}")
        if overrides.get('estimator', settings['estimator']) == 'exact' and 'learning_rate' not in overrides:
            settings['learning_rate'] = self.spec.exact_learning_rate
        settings.update(overrides)
        self.settings = settings
        self.names = [c.name for c in self.controllers]
        self.M = len(self.controllers)
        self.episode_length = int(settings['episode_length'])
        self.gamma = float(settings['gamma'])
        self.dwell_ticks = int(settings['dwell_ticks'])
        self.seed = int(settings['seed'])
        if self.mdp is not None:
            self.pi_star, self.v_star = exact.best_mixture(self.mdp, self.K)
            self.support = [m for m in range(self.M) if self.pi_star[m] > 1e-6]
        else:
            self.pi_star, self.v_star = None, None
            # None: judged on the final mixture's controllers (run_experiment)
            self.support = [self.names.index(n) for n in self.spec.support] if self.spec.support else None

    # -- learners -------------------------------------------------------------------------------
    @property
    def estimator(self) -> str:
        return str(self.settings['estimator'])

    def learner_settings(self) -> dict:
        """The learner's settings as they are used (JSON-serialisable)."""
        s = self.settings
        out = {'estimator': self.estimator, 'learning_rate': float(s['learning_rate']), 'gamma': self.gamma,
               'episode_length': self.episode_length, 'dwell_ticks': self.dwell_ticks,
               'theta0': s['theta0'] if isinstance(s['theta0'], str) else np.asarray(s['theta0'], float).tolist()}
        if self.estimator in ('paper', 'two-sided'):
            runs = int(s['runs'])
            out.update(runs=runs, rollouts=int(s['rollouts']),
                       alpha=float(s['alpha']) if float(s['alpha']) > 0 else 1.0 / math.sqrt(runs),
                       rescale=float(s['rescale']) if float(s['rescale']) > 0 else None,
                       common_random_numbers=self.estimator == 'two-sided', plant_crn=self.plant_crn)
        elif self.estimator == 'score':
            out.update(episodes=int(s['episodes']))
        if self.estimator != 'two-sided':
            out['plant_crn'] = self.plant_crn
        return out

    def _theta0(self, trial: int):
        t0 = self.settings['theta0']
        if isinstance(t0, str):
            if t0 in ('ones', 'paper'):
                return 1.0
            if t0 == 'random':
                # A random initial mixture per trial: p0 ~ Dirichlet(1, ..., 1) floored at 0.02
                # (uniform on the simplex), theta0 = log p0, from its own seeded stream.
                rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(trial, INIT_STREAM)))
                p0 = np.maximum(rng.dirichlet(np.ones(self.M)), 0.02)
                return np.log(p0 / p0.sum())
            raise ValueError(f"theta0 must be a number, M numbers, 'ones' or 'random', got {t0!r}")
        if np.ndim(t0) == 0:
            return float(t0)
        t0 = np.asarray(t0, dtype=np.float64).reshape(-1)
        if t0.shape != (self.M,) or not np.all(np.isfinite(t0)):
            raise ValueError(f'theta0 must hold {self.M} finite weights, got {t0.tolist()}')
        return t0

    def learner(self, trial: int):
        """The learner of trial ``trial`` (streams (seed, trial))."""
        s = self.settings
        theta0 = self._theta0(trial)
        if self.scenario is not None and np.isscalar(theta0):
            # exactly what the ROS mixer builds from the same scenario file
            mixer = dict(s, theta0=theta0, seed=self.seed)
            return scenarios.learner_from_params(self.M, mixer, trial=trial)
        grad_fn = None
        if self.estimator == 'exact':
            mdp, K = self.mdp, self.K
            grad_fn = lambda th: exact.value_and_gradient(mdp, K, th)[1]  # noqa: E731
        return make_learner(
            self.M, self.estimator, gamma=self.gamma, learning_rate=float(s['learning_rate']),
            seed=self.seed, trial=trial, runs=int(s['runs']), rollouts=int(s['rollouts']),
            alpha=float(s['alpha']) if float(s['alpha']) > 0 else None,
            rescale=float(s['rescale']) if float(s['rescale']) > 0 else None,
            episodes=int(s['episodes']), theta0=theta0, gradient_fn=grad_fn)

    @property
    def plant_crn(self) -> bool:
        """Whether episodes sharing a noise key share the plant's noise block (common random numbers).

        Default: on for the two-sided estimator (offline only). ``plant_crn=False`` reproduces what
        a ROS graph does, where the simulator draws block k at its k-th reset whatever the key.
        """
        crn = self.settings.get('plant_crn')
        return self.estimator == 'two-sided' if crn is None else bool(crn)

    def runner(self, trials: int) -> OfflineRunner:
        return OfflineRunner(self.plant, self.controllers, self.episode_length, self.gamma, seed=self.seed,
                             n_trials=trials, dwell_ticks=self.dwell_ticks,
                             common_random_numbers=self.plant_crn)

    # -- schedule (non-stationary queues) -------------------------------------------------------
    def phases(self):
        """[(first global episode, label)] of the plant's schedule (the spec's ``phases``; one entry if stationary)."""
        # a schedule that lists nothing (e.g. a queue plant with its default arrival rates) is one phase
        return list(self.plant_spec.phases(self.plant_params)) or [(0, None)]

    # -- evaluation -----------------------------------------------------------------------------
    def reference_controllers(self):
        """Controllers valued for comparison only (LQF for two queues, K_opt for the cartpole)."""
        return [scenarios.build_controller(name, params) for name, params in self.spec.reference.items()]

    def mc_values(self, mixtures, episodes: int, seed: int, controllers=None, episode_index: int = 0,
                  chunk: int = 200_000):
        """Monte-Carlo value (discounted return over lt ticks) of each mixture, with its standard error.

        All mixtures see the same evaluation blocks (common random numbers: differences between
        mixtures are measured much more precisely than the values themselves). ``episode_index``
        is the global episode index given to the plant (selects a schedule phase).
        Returns ``(mean (n,), se (n,), plant steps)``.
        """
        controllers = self.controllers if controllers is None else controllers
        mixtures = np.atleast_2d(np.asarray(mixtures, dtype=np.float64))
        n = len(mixtures)
        stride = noise_stride(self.plant, self.episode_length)
        noise = BlockStream(seed, PLANT, stride, EVAL_TRIAL).blocks(np.arange(episodes))
        unif = BlockStream(seed, SELECTION, self.episode_length, EVAL_TRIAL).blocks(np.arange(episodes))
        rets = np.empty((n, episodes))
        steps = 0
        per = max(1, chunk // episodes)
        for lo in range(0, n, per):
            hi = min(n, lo + per)
            k = hi - lo
            batch = rollout(self.plant, controllers, np.repeat(mixtures[lo:hi], episodes, axis=0),
                            self.episode_length, self.gamma, np.tile(noise, (k, 1)), np.tile(unif, (k, 1)),
                            self.dwell_ticks, np.full(k * episodes, int(episode_index), dtype=np.int64))
            rets[lo:hi] = batch.returns.reshape(k, episodes)
            steps += batch.steps
        return rets.mean(axis=1), rets.std(axis=1, ddof=1) / math.sqrt(episodes), steps

    def values(self, mixtures, episodes: int, seed: int, episode_index: int = 0):
        """Values of mixtures: exact (finite MDPs; se 0) or Monte-Carlo. (mean, se, steps)."""
        mixtures = np.atleast_2d(np.asarray(mixtures, dtype=np.float64))
        if self.mdp is not None:
            v = np.array([exact.value(self.mdp, self.K, probabilities=p) for p in mixtures])
            return v, np.zeros(len(v)), 0
        return self.mc_values(mixtures, episodes, seed, episode_index=episode_index)


# -- the experiment's own figures ---------------------------------------------------------------------
def _value_rows(exp: Experiment, learned, episodes, seed, episode_index=0):
    """{label: {'value', 'se'}} for the base controllers, the learned mixture and references."""
    eye = np.eye(exp.M)
    mixtures = np.vstack([eye, np.asarray(learned, dtype=np.float64)[None]])
    v, se, steps = exp.values(mixtures, episodes, seed, episode_index)
    rows = {name: {'value': v[m], 'se': se[m]} for m, name in enumerate(exp.names)}
    rows['learned'] = {'value': v[-1], 'se': se[-1], 'probabilities': list(map(float, learned))}
    refs = exp.reference_controllers()
    for c in refs:
        rv, rse, s2 = exp.mc_values(np.ones((1, 1)), episodes, seed, controllers=[c], episode_index=episode_index)
        rows[f'{c.name} (reference)'] = {'value': rv[0], 'se': rse[0]}
        steps += s2
    return rows, steps


def _grid(exp: Experiment, episodes, seed, points=41, episode_index=0):
    """Value of (p, 1 - p) on a grid of p (two controllers only)."""
    p1 = np.linspace(0.0, 1.0, points)
    mixtures = np.stack([p1, 1.0 - p1], axis=1)
    v, se, steps = exp.values(mixtures, episodes, seed, episode_index)
    best = int(np.argmax(v))
    return {'p1': p1, 'value': v, 'se': se, 'best_p1': p1[best], 'best_value': v[best]}, steps


def _figures(exp: Experiment, learned, seed, eval_episodes, grid_points=41, falls_trials=100,
             falls_horizon=500, delay_kw=None, per_trial=None):
    """The experiment's own figures for a mixture ``learned`` (M,). Returns (dict, plant steps).

    ``per_trial`` (L, M), each trial's final mixture: their values are averaged too (the value of
    the mean mixture can hide trials that went elsewhere).
    """
    learned = np.asarray(learned, dtype=np.float64)
    fig = {}
    steps = 0
    phases = exp.phases()
    last_start, last_rates = phases[-1]
    rows, s = _value_rows(exp, learned, eval_episodes, seed, episode_index=last_start)
    steps += s
    if per_trial is not None and len(per_trial) > 1:
        v, _, s = exp.values(per_trial, eval_episodes, seed, episode_index=last_start)
        steps += s
        rows['learned, per trial'] = {'value': float(v.mean()), 'se': float(v.std(ddof=1) / math.sqrt(len(v))),
                                      'values': v, 'note': 'mean over trials of the value of each trial\'s '
                                      'final mixture; se = spread over trials / sqrt(trials)'}
    fig['values'] = rows
    if exp.mdp is not None:
        fig['v_star'] = exp.v_star
        fig['pi_star'] = exp.pi_star
        fig['learned_gap'] = exp.v_star - rows['learned']['value']
    if len(phases) > 1:
        fig['phases'] = []
        for start, rates in phases:
            r, s = _value_rows(exp, learned, eval_episodes, seed, episode_index=start)
            steps += s
            fig['phases'].append({'first_episode': start, 'arrival_rates': rates, 'values': r})
    # the plant's own figures (its registry entry): falls table, delays, bounds, closed forms
    try:
        fig.update(exp.plant_spec.figures(exp, learned, seed, falls_trials=falls_trials, falls_horizon=falls_horizon,
                                          delay_kw=delay_kw, values=rows))
    except (ValueError, TypeError, KeyError, IndexError, ArithmeticError) as exc:
        # the plant module's own figures failed on these parameters: the learning and the values
        # stand; say so in the result and on stderr rather than lose the run
        fig['plant_figures_error'] = f'{exp.plant_spec.name} figures: {type(exc).__name__}: {exc}'
        print(f"improper-mixer-experiment: warning: {fig['plant_figures_error']}", file=sys.stderr, flush=True)
    if exp.M == 2 and grid_points:
        if len(phases) > 1:
            fig['value_grid'] = []
            for start, rates in phases:
                g, s = _grid(exp, eval_episodes, seed, grid_points, episode_index=start)
                g.update(first_episode=start, arrival_rates=rates)
                fig['value_grid'].append(g)
                steps += s
        else:
            fig['value_grid'], s = _grid(exp, eval_episodes, seed, grid_points)
            steps += s
    return fig, steps


def evaluate_mixture(name: str, probabilities, seed: int = 0, eval_episodes: int = 2000,
                     grid_points: int = 0, falls_trials: int = 100, falls_horizon: int = 500,
                     **settings) -> dict:
    """The experiment's own figures for a given mixture (e.g. the ROS graph's learned one).

    Returns ``{'experiment', 'controllers', 'probabilities', 'seed', 'values', ...}`` with, per
    experiment: values of the base controllers and of the mixture (exact for the finite MDPs,
    Monte-Carlo mean and standard error over ``eval_episodes`` episodes of lt ticks otherwise),
    V* and pi* (finite MDPs), the paper's always-serve bound (queues; per schedule phase for the
    non-stationary queues), the falls table (cartpole, Table 1: ``falls_trials`` episodes of
    ``falls_horizon`` ticks), the mean delays (path graph, Table 2). ``settings`` override the
    scenario's (e.g. ``episode_length``).
    """
    exp = Experiment(name, **settings)
    p = np.asarray(probabilities, dtype=np.float64).reshape(-1)
    if p.shape != (exp.M,) or np.any(p < 0) or not np.isclose(p.sum(), 1.0):
        raise ValueError(f'{name}: probabilities must be a distribution over {exp.names}, got {probabilities}')
    fig, steps = _figures(exp, p, seed, eval_episodes, grid_points, falls_trials, falls_horizon)
    return _jsonable({'experiment': exp.name, 'controllers': exp.names, 'probabilities': p, 'seed': seed,
                      **fig, 'eval_env_steps': steps})


# -- running ------------------------------------------------------------------------------------------
#: A run of more plant steps than this is announced with its estimated size (it takes minutes).
LONG_RUN_STEPS = 2e8


def _check_out_dir(out: pathlib.Path) -> None:
    """``out`` is (made) a writable directory: one-line ValueError otherwise, before any work."""
    from .run import check_writable_dir
    check_writable_dir(out, '--out')


def estimate_resources(exp: 'Experiment', trials: int, iterations: int, eval_episodes: int,
                       grid_points: int = 41, falls_trials: int = 100, falls_horizon: int = 500):
    """(peak bytes, plant steps) of :func:`run_experiment` with these sizes, estimated.

    The peak is the larger of one training iteration (every trial's episodes in one batch: the
    plant noise blocks, the selection uniforms and a few doubles per tick of the rollout) and the
    evaluation (:meth:`Experiment.mc_values` chunks of at most 200,000 episodes, plus the shared
    noise blocks), plus the histories (probabilities, returns and each learner's theta history).
    """
    lt = exp.episode_length
    stride = noise_stride(exp.plant, lt)
    per_update = 0 if exp.estimator == 'exact' else int(exp.learner(0).episodes_per_update)
    batch = trials * per_update
    train = 8.0 * batch * (stride + 4 * lt + 4 * exp.M)
    rows = 0 if exp.mdp is not None else max(eval_episodes, min(200_000, eval_episodes * max(grid_points, exp.M + 1)))
    evaluation = 8.0 * (rows * (stride + 4 * lt) + eval_episodes * (stride + lt))
    history = 8.0 * (iterations + 1) * trials * (3 * exp.M + 4)
    steps = batch * lt * iterations + (0 if exp.mdp is not None else
                                       (exp.M + 1 + grid_points) * eval_episodes * lt)
    return max(train, evaluation) + history, steps


def check_resources(exp, trials, iterations, eval_episodes, grid_points=41, falls_trials=100, falls_horizon=500,
                    warn: bool = True) -> None:
    """ValueError (one line) when the run would need more memory than /proc/meminfo says is
    available; a one-line warning on stderr when it is long (more than :data:`LONG_RUN_STEPS`)."""
    from .run import check_memory
    try:
        need, steps = estimate_resources(exp, trials, iterations, eval_episodes, grid_points, falls_trials,
                                         falls_horizon)
    except OverflowError:  # sizes beyond any float: beyond any machine
        need, steps = math.inf, math.inf
    check_memory(need, f'{exp.name} with {trials} trials, episodes of {exp.episode_length} ticks and '
                 f'{eval_episodes} evaluation episodes', 'use fewer --trials, a shorter --episode-length or fewer '
                 '--eval-episodes')
    if warn and steps > LONG_RUN_STEPS:
        print(f'improper-mixer-experiment: warning: about {steps:.2g} plant steps and {need / 2**30:.1f} GiB: '
              'this takes a long time (the paper uses 20 trials)', file=sys.stderr, flush=True)


def run_experiment(name: str, *, trials: int = 20, iterations: int | None = None, out=None,
                   plots: bool = True, progress: bool = True, write: bool = True,
                   eval_episodes: int = 2000, grid_points: int = 41, falls_trials: int = 100,
                   falls_horizon: int = 500, **settings) -> dict:
    """Run one experiment (all trials in one batch) and return its result dict.

    Parameters
    ----------
    name : str
        One of :data:`EXPERIMENTS`.
    trials, iterations : int
        Number of independent trials (paper: 20) and gradient updates per trial (default: the
        experiment's, :data:`SPECS`).
    out : path, optional
        Output directory (default ``results/<name>``); nothing is written if ``write`` is False.
    plots, progress : bool
        Draw the PNGs; show a tqdm bar over iterations.
    eval_episodes, grid_points, falls_trials, falls_horizon : int
        Size of the evaluation of the learned mixture (Monte-Carlo values, the value grid of
        two-controller experiments, Table 1).
    **settings
        ``seed, estimator, learning_rate, runs, rollouts, episodes, episode_length, alpha, rescale,
        gamma, dwell_ticks, theta0`` (defaults: the scenario file's, i.e. the paper's).

    Returns
    -------
    dict
        ``experiment, controllers, seed, trials, iterations, settings, env_steps,
        env_steps_per_trial, final_probabilities, final_probabilities_std, support, c_bar,
        c_bar_t, probabilities_mean, probabilities_std, ...`` plus the experiment's figures
        (``values``, ``falls_table``, ``delays``, ``value_grid``, ``v_star``...) and ``paper``.
    """
    t_start = time.perf_counter()
    exp = Experiment(name, **settings)
    name = exp.name  # a scenario file's stem
    if write:  # before any work: a read-only or non-directory --out is one line, not a lost run
        out = pathlib.Path(out) if out else pathlib.Path('results') / name
        _check_out_dir(out)
    iterations = exp.spec.iterations if iterations is None else int(iterations)
    trials = int(trials)
    if trials < 1 or iterations < 0:
        raise ValueError(f'need trials >= 1 and iterations >= 0, got {trials}, {iterations}')
    if exp.mdp is None and int(eval_episodes) < 2:
        raise ValueError('eval_episodes must be >= 2 (a Monte-Carlo value and its standard error), '
                         f'got {eval_episodes}')
    check_resources(exp, trials, iterations, eval_episodes, grid_points, falls_trials, falls_horizon)
    learners = [exp.learner(t) for t in range(trials)]
    runner = exp.runner(trials)
    probs = np.empty((iterations + 1, trials, exp.M))
    probs[0] = [lr.probabilities for lr in learners]
    mean_returns = np.full((iterations, trials), np.nan)
    grad_norms = np.full((iterations, trials), np.nan)
    steps_hist = np.zeros((iterations + 1, trials), dtype=np.int64)  # plant steps of each trial so far
    bar = range(iterations)
    if progress:
        from tqdm import tqdm
        bar = tqdm(bar, desc=name, unit='it', dynamic_ncols=True, file=sys.stderr)
    for k in bar:
        records = runner.iterate(learners)
        for t, rec in enumerate(records):
            mean_returns[k, t] = rec.mean_return
            grad_norms[k, t] = float(np.linalg.norm(rec.gradient))
        probs[k + 1] = [lr.probabilities for lr in learners]
        if not np.all(np.isfinite(probs[k + 1])):
            raise ValueError(f'the mixture diverged at iteration {k + 1} (non-finite probabilities; learning rate '
                             f"{exp.settings['learning_rate']:g} too large?)")
        steps_hist[k + 1] = runner.env_steps_per_trial
    if progress:
        bar.close()
    train_time = time.perf_counter() - t_start
    episodes_per_update = learners[0].episodes_per_update if learners else 0

    # the paper's c-bar over the support of pi* (unknown: the controllers the final mixture keeps)
    if exp.support is None:
        exp.support = [m for m, p in enumerate(probs[-1].mean(axis=0)) if p > 0.05] or list(range(exp.M))
    minp = probs[:, :, exp.support].min(axis=2)
    running = np.minimum.accumulate(minp, axis=0)
    c_bar_t = running.mean(axis=1)
    c_bar = float(running[-1].min())
    final = probs[-1]
    learned = final.mean(axis=0)

    seed = exp.seed
    fig, eval_steps = _figures(exp, learned, seed, eval_episodes, grid_points, falls_trials, falls_horizon,
                               per_trial=final)
    result = {
        'experiment': name, 'description': exp.spec.description, 'controllers': exp.names,
        'seed': seed, 'trials': trials, 'iterations': iterations, 'settings': exp.learner_settings(),
        'scenario_overrides': settings.get('params') or {},
        'episodes_per_update': episodes_per_update,
        'env_steps': int(runner.env_steps), 'env_steps_per_trial': runner.env_steps / trials,
        'final_probabilities': learned, 'final_probabilities_std': final.std(axis=0),
        'final_probabilities_per_trial': final,
        'support': [exp.names[m] for m in exp.support],
        'c_bar': c_bar, 'c_bar_t': c_bar_t,
        'probabilities_mean': probs.mean(axis=1), 'probabilities_std': probs.std(axis=1),
        'mean_return': np.nanmean(mean_returns, axis=1) if iterations and exp.estimator != 'exact' else [],
        **fig,
        'eval_env_steps': eval_steps, 'paper': exp.spec.paper,
    }
    if exp.mdp is not None:
        # exact value of every trial's mixture after every iteration (Algorithm 1's objective)
        vals = _exact_values(exp, probs)
        result['value_mean'] = vals.mean(axis=1)
        result['value_std'] = vals.std(axis=1)
        result['final_values_per_trial'] = vals[-1]
    # per-trial values of the learned mixtures (not only of their mean)
    phases = exp.phases()
    switch_its = []
    if len(phases) > 1 and episodes_per_update:
        switch_its = [int(math.ceil(start / episodes_per_update)) for start, _ in phases[1:]]
        result['switch_iterations'] = switch_its
        result['phase_tracking'] = []
        for i, (start, rates) in enumerate(phases):
            end_it = min(iterations, switch_its[i] if i < len(switch_its) else iterations)
            entry = {'arrival_rates': rates, 'first_episode': start,
                     'first_iteration': 0 if i == 0 else switch_its[i - 1], 'last_iteration': end_it,
                     'reached': (0 if i == 0 else switch_its[i - 1]) < iterations}
            entry['probabilities_at_end'] = probs[end_it].mean(axis=0)
            entry['probabilities_at_end_std'] = probs[end_it].std(axis=0)
            if isinstance(fig.get('value_grid'), list):
                entry['grid_best_p1'] = fig['value_grid'][i]['best_p1']
            result['phase_tracking'].append(entry)
    result['wall_time_s'] = time.perf_counter() - t_start
    result['train_time_s'] = train_time
    result = _jsonable(result)
    if write:
        np.savez_compressed(out / 'history.npz', probabilities=probs, mean_returns=mean_returns,
                            gradient_norms=grad_norms, env_steps=steps_hist, controllers=np.array(exp.names))
        if plots:
            result['figures'] = [str(p.name) for p in _plot(exp, result, probs, mean_returns, out, switch_its)]
        (out / 'result.json').write_text(json.dumps(result, indent=1, allow_nan=False) + '\n')
        result['out'] = str(out)
    return result


def _exact_values(exp, probs):
    """V^{pi_p}(mu) for probs (..., M), batched linear solves."""
    K = np.asarray(exp.K)
    shape = probs.shape[:-1]
    p = probs.reshape(-1, exp.M)
    pi = np.einsum('bm,msa->bsa', p, K)
    p_pi = np.einsum('bsa,sat->bst', pi, exp.mdp.P)
    r_pi = np.einsum('bsa,sa->bs', pi, exp.mdp.r)
    lhs = np.eye(exp.mdp.n_states)[None] - exp.mdp.gamma * p_pi
    v = np.linalg.solve(lhs, r_pi[..., None])[..., 0]
    return (v @ exp.mdp.mu).reshape(shape)


def _plot(exp: Experiment, result, probs, mean_returns, out, switches):
    from . import plotting
    its = np.arange(probs.shape[0])
    title = f'{exp.name}: {exp.estimator}, lr={exp.settings["learning_rate"]:g}, {probs.shape[1]} trials'
    optimum = exp.pi_star
    grid = result.get('value_grid')
    if optimum is None and isinstance(grid, dict) and exp.M == 2:
        optimum = np.array([grid['best_p1'], 1 - grid['best_p1']])
    mean, std = probs.mean(axis=1), probs.std(axis=1)
    files = [plotting.plot_probabilities(out / 'probabilities.png', its, mean, std, exp.names, title,
                                         switches, optimum),
             plotting.plot_c_bar(out / 'c_bar.png', its, result['c_bar_t'], result['c_bar'],
                                 f'{exp.name}: support {result["support"]}', switches),
             plotting.plot_learning(out / 'learning.png', its, mean, std, exp.names, result['c_bar_t'],
                                    result['c_bar'], title, switches, optimum)]
    refs = {f'{k}': v['value'] for k, v in result['values'].items() if not k.startswith('learned')}
    if exp.mdp is not None:
        refs['V*'] = result['v_star']
        files.append(plotting.plot_values(out / 'values.png', its, result['value_mean'], result['value_std'],
                                          refs, f'{exp.name}: exact value of the learned mixture',
                                          'V(mu) (exact)'))
    elif len(mean_returns):
        for k, v in result.get('always_serve_cost_bound', {}).items():
            refs[f"paper's bound on -cost({k})"] = -v
        x = np.arange(1, len(mean_returns) + 1)
        files.append(plotting.plot_values(out / 'values.png', x, np.nanmean(mean_returns, axis=1),
                                          np.nanstd(mean_returns, axis=1), refs,
                                          f"{exp.name}: mean return of each iteration's rollouts",
                                          f'discounted return over lt={exp.episode_length}', switches))
    if isinstance(grid, dict):
        files.append(plotting.plot_value_grid(out / 'value_grid.png', grid['p1'], grid['value'], grid['se'],
                                              learned=result['final_probabilities'][0],
                                              optimum=grid['best_p1'],
                                              title=f'{exp.name}: value of ({exp.names[0]} p, {exp.names[1]} 1-p)',
                                              xlabel=f'p = probability of {exp.names[0]}'))
    elif isinstance(grid, list):
        curves = {f'rates {g["arrival_rates"]}': (g['value'], g['se']) for g in grid}
        files.append(plotting.plot_value_grid(out / 'value_grid.png', grid[0]['p1'], None, curves=curves,
                                              learned=result['final_probabilities'][0],
                                              optimum=[g['best_p1'] for g in grid],
                                              title=f'{exp.name}: value per phase',
                                              xlabel=f'p = probability of {exp.names[0]}'))
    return files


# -- CLI ----------------------------------------------------------------------------------------------
def _parser():
    from .run import _Parser
    p = _Parser(
        prog='improper-mixer-experiment',
        description='Offline reproduction of the paper\'s simulations, all trials in one numpy batch. '
                    'Defaults are the paper\'s (GradEst, lr 1e-4, #runs=10, #rollouts=10, lt=30, '
                    'gamma=0.9, 20 trials) as written in config/<NAME>.yaml (chain-mdp: the same without a '
                    'file; nonconcavity: the exact gradient; the exact gradient steps with lr 10). '
                    'Default iterations: '
                    + ', '.join(f'{n} {s.iterations}' for n, s in SPECS.items()) + '.')
    p.add_argument('name', metavar='NAME', type=_experiment_name,
                   help='one of: ' + ', '.join(EXPERIMENTS) + ' (or a scenario .yaml file)')
    p.add_argument('--trials', type=positive_int, default=20, help='independent trials (default 20, the paper)')
    p.add_argument('--iterations', type=nonnegative_int, default=None, help='gradient updates per trial')
    p.add_argument('--seed', type=seed_int, default=None, help="the run's seed (default: the scenario's, 0)")
    p.add_argument('--out', default=None, help='output directory (default results/NAME)')
    p.add_argument('--estimator', choices=ESTIMATORS, default=None,
                   help='gradient estimator (exact: finite MDPs only)')
    p.add_argument('--learning-rate', type=positive_float, default=None)
    p.add_argument('--runs', type=positive_int, default=None, help='GradEst #runs')
    p.add_argument('--rollouts', type=positive_int, default=None, help='GradEst #rollouts')
    p.add_argument('--episodes', type=positive_int, default=None, help='episodes per update (score estimator)')
    p.add_argument('--episode-length', type=positive_int, default=None, help='lt, ticks per episode')
    p.add_argument('--alpha', type=nonnegative_float, default=None,
                   help='GradEst perturbation radius (default 1/sqrt(#runs))')
    p.add_argument('--rescale', type=nonnegative_float, default=None, help='GradEst g <- c g/||g|| (0: off)')
    p.add_argument('--gamma', type=unit_float, default=None, help='discount factor in (0, 1)')
    p.add_argument('--dwell-ticks', type=positive_int, default=None)
    p.add_argument('--no-plant-crn', action='store_true',
                   help='two-sided without common plant noise (what a ROS graph can do)')
    p.add_argument('--theta0', default=None,
                   help="initial weights: a number, M comma-separated numbers, 'ones' (paper: all 1) or 'random' "
                        "(p0 ~ Dirichlet(1,...,1) per trial)")
    p.add_argument('--set', action='append', default=[], metavar='NODE.PARAM=VALUE',
                   help='override a scenario file parameter, e.g. --set plant.reward=alive (repeatable)')
    p.add_argument('--eval-episodes', type=eval_episodes_int, default=2000,
                   help='Monte-Carlo episodes per value (>= 2)')
    p.add_argument('--no-plots', action='store_true', help='do not draw PNGs')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    return p


def positive_int(text):
    from .run import positive_int as check
    return check(text)


def nonnegative_int(text):
    """0 or a positive int (0 iterations: evaluate the initial mixture only)."""
    from .run import positive_int as check
    return 0 if str(text).strip() == '0' else check(text)


def seed_int(text):
    from .run import seed_int as check
    return check(text)


def positive_float(text):
    from .run import positive_float as check
    return check(text)


def nonnegative_float(text):
    from .run import nonnegative_float as check
    return check(text)


def unit_float(text):
    """A discount factor: a number in (0, 1)."""
    value = positive_float(text)
    if not value < 1.0:
        raise argparse.ArgumentTypeError(f'must be in (0, 1), got {text}')
    return value


def eval_episodes_int(text):
    """Monte-Carlo episodes per value: >= 2 (the standard error needs two)."""
    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f'must be >= 2 (a value and its standard error), got {value}')
    return value


def _experiment_name(text):
    if text in SPECS or pathlib.Path(text).suffix in ('.yaml', '.yml'):
        return text
    raise argparse.ArgumentTypeError(f'invalid choice: {text!r} (choose from {", ".join(EXPERIMENTS)} '
                                     'or a scenario .yaml file)')


def _theta0_arg(s):
    if s is None or s in ('ones', 'paper', 'random'):
        return s
    try:
        values = [float(x) for x in s.split(',')]
    except ValueError:
        raise ValueError(f"--theta0 takes a number, comma-separated numbers, 'ones' or 'random', got {s!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f'--theta0 must be finite, got {s!r}')
    return values if ',' in s else values[0]


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import warnings
    try:
        with warnings.catch_warnings():
            # a diverging mixture is reported in one line below (not numpy's RuntimeWarnings on the way)
            warnings.simplefilter('ignore', RuntimeWarning)
            result = _run_from_args(args)
    except (ValueError, OverflowError, FloatingPointError) as exc:  # bad settings, or a learner refusing a step
        print(f'improper-mixer-experiment: error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}',
              file=sys.stderr)
        return 2
    except MemoryError:
        print('improper-mixer-experiment: error: out of memory (use fewer --trials, a shorter --episode-length '
              'or fewer --eval-episodes)', file=sys.stderr)
        return 2
    print(_summary(result))
    return 0


def _run_from_args(args) -> dict:
    """:func:`run_experiment` with the command line's settings."""
    params = parse_set(args.set)
    theta0 = _theta0_arg(args.theta0)
    return run_experiment(
        args.name, trials=args.trials, iterations=args.iterations, out=args.out, plots=not args.no_plots,
        progress=not args.quiet, eval_episodes=args.eval_episodes, seed=args.seed,
        estimator=args.estimator, learning_rate=args.learning_rate, runs=args.runs,
        rollouts=args.rollouts, episodes=args.episodes, episode_length=args.episode_length,
        alpha=args.alpha, rescale=args.rescale, dwell_ticks=args.dwell_ticks, gamma=args.gamma,
        theta0=theta0, params=params or None, plant_crn=False if args.no_plant_crn else None)


def _summary(r) -> str:
    fp = ', '.join(f'{n}={m:.3f}±{s:.3f}' for n, m, s in
                   zip(r['controllers'], r['final_probabilities'], r['final_probabilities_std']))
    lines = [f"{r['experiment']}: {r['trials']} trials x {r['iterations']} iterations, "
             f"{r['settings']['estimator']} lr={r['settings']['learning_rate']:g}, "
             f"{r['env_steps']} plant steps, {r['wall_time_s']:.1f} s",
             f'  final probabilities: {fp}',
             f"  c_bar = {r['c_bar']:.4f} on {r['support']}"]
    for k, v in r.get('values', {}).items():
        se = f" ± {v['se']:.4f}" if v.get('se') is not None else ''
        lines.append(f"  value {k}: {v['value']:.4f}{se}" if v.get('value') is not None else f'  value {k}: -')
    if 'v_star' in r:
        lines.append(f"  V* = {r['v_star']:.6f} at pi* = {np.round(r['pi_star'], 4).tolist()}")
    ft = r.get('falls_table')
    if ft:
        for k, v in ft['rows'].items():
            lines.append(f"  falls {k}: mean rounds {v['mean_rounds']:.1f}, falls {v['falls']}/{ft['trials']}")
    if r.get('delays'):
        for k, v in r['delays']['rows'].items():
            lines.append(f"  delay {k}: {v['mean']:.2f} (std {v['std']:.2f}) over {r['delays']['trials']} trials "
                         f"of {r['delays']['horizon']} slots")
    if r.get('out'):
        lines.append(f"  wrote {r['out']}/result.json")
    return '\n'.join(lines)


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
