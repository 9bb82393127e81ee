"""Scenarios: one parameters file per paper experiment, read by the ROS graph *and* the offline run.

A scenario file ``config/<name>.yaml`` is an ordinary ROS 2 parameters file (``ros__parameters``
per node) with one section for the simulator node ``plant``, one per base controller (the node is
named after the controller, its ``kind`` says which executable runs it) and one for ``mixer``.
The orchestrator hands the file to every process with ``--params-file``; the offline experiment
builds the same plant, controllers and learner from the same sections, so both paths run the same
numbers. Nothing here imports rclpy.
"""
from __future__ import annotations

import copy
import pathlib
from dataclasses import dataclass, field

import yaml

from .config import MIXER_DEFAULTS, learner_settings

__all__ = ['SCENARIOS', 'CONFIG_DIR', 'Scenario', 'load_scenario', 'build_plant', 'build_controller',
           'CONTROLLER_EXECUTABLES', 'MIXER_DEFAULTS', 'learner_from_params']

CONFIG_DIR = pathlib.Path(__file__).resolve().parents[1] / 'config'

SCENARIOS = ('cartpole-symmetric', 'cartpole-asymmetric', 'queues-equal', 'queues-unequal',
             'queues-lqf', 'queues-nonstationary', 'path-graph')

# Which installed executable runs a controller of each kind.
CONTROLLER_EXECUTABLES = {'linear_feedback': 'linear_feedback_controller', 'queue': 'queue_controller'}
PLANT_EXECUTABLES = {'cartpole': 'cartpole_sim', 'two_queues': 'queue_sim', 'path_graph': 'queue_sim'}

@dataclass
class Scenario:
    """A parsed scenario file."""

    name: str
    path: pathlib.Path
    plant: dict
    controllers: list  # [(name, params)] in the mixer's order
    mixer: dict
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def controller_names(self):
        return [n for n, _ in self.controllers]

    def build_plant(self):
        return build_plant(self.plant)

    def build_controllers(self):
        return [build_controller(n, p) for n, p in self.controllers]

    def with_overrides(self, mixer=None, plant=None) -> 'Scenario':
        s = copy.deepcopy(self)
        s.mixer.update(mixer or {})
        s.plant.update(plant or {})
        return s


def _node_section(raw: dict, node: str):
    for key in (f'/**/{node}', node, f'/{node}', f'**/{node}'):
        if key in raw:
            return raw[key].get('ros__parameters', {})
    return None


def load_scenario(name_or_path) -> Scenario:
    """Parse ``config/<name>.yaml`` (or a path) into a :class:`Scenario`.

    Raises ValueError naming the scenario and the allowed names when it does not exist, and
    naming the missing section or parameter when the file is incomplete.
    """
    path = pathlib.Path(str(name_or_path))
    if path.suffix not in ('.yaml', '.yml'):
        if name_or_path not in SCENARIOS:
            raise ValueError(f'unknown scenario {name_or_path!r}; allowed: {", ".join(SCENARIOS)}')
        path = CONFIG_DIR / f'{name_or_path}.yaml'
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ValueError(f'cannot read scenario file {path}: {exc.strerror}') from None
    except yaml.YAMLError as exc:
        raise ValueError(f'scenario file {path} is not valid YAML: {exc}') from None
    if not isinstance(raw, dict):
        raise ValueError(f'scenario file {path} must map node names to ros__parameters')
    shared = raw.get('/**', {}).get('ros__parameters', {}) if isinstance(raw.get('/**'), dict) else {}
    plant = _node_section(raw, 'plant')
    mixer = _node_section(raw, 'mixer')
    if plant is None or mixer is None:
        raise ValueError(f'scenario file {path} needs sections for the nodes "plant" and "mixer"')
    plant = {**shared, **plant}
    merged = dict(MIXER_DEFAULTS)
    merged.update(shared)
    merged.update(mixer)
    names = list(merged['controllers'])
    if not names:
        raise ValueError(f'{path}: mixer.controllers must list at least one controller')
    controllers = []
    for n in names:
        params = _node_section(raw, n)
        if params is None:
            raise ValueError(f'{path}: controller {n!r} listed in mixer.controllers has no section')
        controllers.append((n, {**shared, **params}))
    stem = path.stem
    return Scenario(stem, path, dict(plant), controllers, merged, raw)


def build_plant(params: dict):
    """The numpy plant model for a ``plant`` node's parameters."""
    kind = params.get('plant')
    if kind == 'cartpole':
        from sim_nodes.cartpole import CartPole
        kw = {k: params[k] for k in ('force_mag', 'reward', 'cost_scale') if k in params}
        return CartPole(**kw)
    if kind == 'two_queues':
        from sim_nodes.queues import TwoQueues
        rates = [float(x) for x in params.get('arrival_rates', [0.49, 0.49])]
        if len(rates) % 2:
            raise ValueError(f'plant.arrival_rates must hold pairs (lambda_1, lambda_2), got {rates}')
        schedule = [rates[i:i + 2] for i in range(0, len(rates), 2)]
        switches = [int(e) for e in params.get('schedule_episodes', [])]
        if len(switches) != len(schedule) - 1:
            raise ValueError(f'plant.schedule_episodes needs {len(schedule) - 1} switch points for '
                             f'{len(schedule)} rate pairs, got {switches}')
        return TwoQueues(arrival_rates=schedule, schedule_episodes=switches,
                         buffer=int(params.get('buffer', 500)))
    if kind == 'path_graph':
        from sim_nodes.path_graph import PathGraph
        return PathGraph(n_links=int(params.get('n_links', 4)),
                         arrival_rates=[float(x) for x in params.get('arrival_rates', [0.495])],
                         buffer=int(params.get('buffer', 500)))
    raise ValueError(f"plant.plant must be one of cartpole, two_queues, path_graph; got {kind!r}")


def build_controller(name: str, params: dict):
    """A base controller object from its node's parameters."""
    kind = params.get('kind')
    if kind == 'linear_feedback':
        from sim_nodes.cartpole import LinearFeedback, cartpole_gain
        gain = cartpole_gain(params.get('gain_mode', 'lqr'), gain=params.get('gain'),
                             delta_seed=params.get('delta_seed'), delta_scale=params.get('delta_scale'),
                             delta=params.get('delta', 'symmetric'))
        return LinearFeedback(name, gain)
    if kind == 'queue':
        from sim_nodes import path_graph, queues
        policy = params.get('policy')
        if policy == 'always':
            return queues.AlwaysServe(int(params.get('queue', 1)), name=name)
        if policy == 'lqf':
            return queues.LongestQueueFirst(name=name)
        n_links = int(params.get('n_links', 4))
        if policy == 'max_weight':
            return path_graph.MaxWeight(n_links, name=name)
        if policy == 'max_egress':
            return path_graph.MaxEgressRate(n_links, name=name)
        if policy == 'fixed_set':
            return path_graph.FixedSet([int(x) for x in params.get('set', [])], n_links, name=name)
        raise ValueError(f'{name}.policy must be one of always, lqf, max_weight, max_egress, '
                         f'fixed_set; got {policy!r}')
    raise ValueError(f'{name}.kind must be one of {", ".join(CONTROLLER_EXECUTABLES)}; got {kind!r}')


def learner_from_params(n_controllers: int, mixer: dict, trial: int = 0):
    """The learner a mixer with these parameters runs (shared by the node and offline runs)."""
    return learner_settings(mixer).build(n_controllers, trial=trial)
