"""Scenarios: one parameters file per paper experiment, read by the ROS graph *and* the offline run.

A scenario file ``config/<name>.yaml`` is an ordinary ROS 2 parameters file (``ros__parameters``
per node) with one section for the simulator node ``plant``, one per base controller (the node is
named after the controller, its ``kind`` says which executable runs it) and one for ``mixer``.
The orchestrator hands the file to every process with ``--params-file``; the offline experiment
builds the same plant, controllers and learner from the same sections, so both paths run the same
numbers. The plant and the controller kinds are looked up in :mod:`improper_mixer.plants` (a
scenario of a user's plant names its module with ``plant_module`` in the ``/**`` section).
Nothing here imports rclpy.
"""
from __future__ import annotations

import copy
import difflib
import pathlib
from collections.abc import Mapping
from dataclasses import dataclass, field

import yaml

from . import plants
from .config import INPUT_DEFAULTS, MIXER_DEFAULTS, learner_settings
from .files import load_yaml_strict

__all__ = ['SCENARIOS', 'CONFIG_DIR', 'Scenario', 'load_scenario', 'build_plant', 'build_controller',
           'MIXER_DEFAULTS', 'learner_from_params', 'RESERVED_NODE_NAMES', 'known_parameters',
           'check_known_keys', 'check_overrides', 'unknown_key_error']

#: Node names of a run that a controller may not take (the graph's own nodes).
RESERVED_NODE_NAMES = ('plant', 'mixer', 'recorder', 'all')
#: Parameters of the simulator node itself, whatever the plant (sim_nodes/sim_node.py).
SIM_NODE_PARAMETERS = ('plant', 'plant_module', 'seed', 'episode_length', 'mode', 'rate', 'dt', 'stale_ticks')
#: Parameters every rclpy node has.
ROS_NODE_PARAMETERS = ('use_sim_time',)

CONFIG_DIR = pathlib.Path(__file__).resolve().parents[1] / 'config'

SCENARIOS = ('cartpole-symmetric', 'cartpole-asymmetric', 'queues-equal', 'queues-unequal',
             'queues-lqf', 'queues-nonstationary', 'path-graph')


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

    @property
    def plant_spec(self):
        """The registry entry (:class:`improper_mixer.plants.PlantSpec`) of this scenario's plant."""
        return plants.plant_spec(*_names(self.plant, 'plant', 'plant'))

    def controller_kind(self, name: str):
        """The registry entry (:class:`improper_mixer.plants.ControllerKind`) of controller ``name``."""
        params = dict(self.controllers)[name]
        return plants.controller_kind(*_names(params, 'kind', name))

    def build_plant(self):
        return build_plant(self.plant)

    def build_controllers(self):
        return [build_controller(n, p) for n, p in self.controllers]

    def with_overrides(self, mixer=None, plant=None) -> 'Scenario':
        s = copy.deepcopy(self)
        s.mixer.update(mixer or {})
        s.plant.update(plant or {})
        return s


def _names(params: dict, key: str, node: str):
    """(``params[key]``, ``params['plant_module']``), each a name or None; ValueError otherwise."""
    out = []
    for k in (key, 'plant_module'):
        value = params.get(k)
        if value is not None and not isinstance(value, str):
            raise ValueError(f'{node}.{k} must be a name (a string), got {value!r}')
        out.append(value or None if k == 'plant_module' else value)
    return out


def _node_section(raw: dict, node: str):
    for key in (f'/**/{node}', node, f'/{node}', f'**/{node}'):
        if key in raw:
            return raw[key].get('ros__parameters', {})
    return None


def load_scenario(name_or_path, check_keys: bool = True) -> Scenario:
    """Parse ``config/<name>.yaml`` (or a path) into a :class:`Scenario`.

    Raises ValueError naming the scenario and the allowed names when it does not exist, and
    naming the missing section or parameter when the file is incomplete, a key that is given
    twice (ROS would keep the last one silently), a controller named twice, and (with
    ``check_keys``) a key that no node takes (:func:`check_known_keys`).
    """
    path = pathlib.Path(str(name_or_path))
    if path.suffix not in ('.yaml', '.yml'):
        if name_or_path not in SCENARIOS:
            raise ValueError(f'unknown scenario {name_or_path!r}; allowed: {", ".join(SCENARIOS)}')
        path = CONFIG_DIR / f'{name_or_path}.yaml'
    try:
        raw = load_yaml_strict(path.read_text())
    except OSError as exc:
        raise ValueError(f'cannot read scenario file {path}: {exc.strerror or exc}') from None
    except UnicodeDecodeError:
        raise ValueError(f'scenario file {path} is not UTF-8 text') from None
    except yaml.YAMLError as exc:
        raise ValueError(f'scenario file {path} is not valid YAML: {_yaml_problem(exc)}') from None
    if not isinstance(raw, dict):
        raise ValueError(f'scenario file {path} must map node names to ros__parameters')
    for key, body in raw.items():
        if not isinstance(body, dict) or not isinstance(body.get('ros__parameters') or {}, dict):
            raise ValueError(f'scenario file {path}: section {key!r} must hold a ros__parameters mapping')
    shared = raw.get('/**', {}).get('ros__parameters', {}) or {}
    plant = _node_section(raw, 'plant')
    mixer = _node_section(raw, 'mixer')
    if plant is None or mixer is None:
        raise ValueError(f'scenario file {path} needs sections for the nodes "plant" and "mixer"')
    plant = {**shared, **(plant or {})}
    merged = dict(MIXER_DEFAULTS)
    merged.update(shared)
    merged.update(mixer or {})
    names = merged['controllers']
    if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f'{path}: mixer.controllers must be a list of node names, got {names!r}')
    if not names:
        raise ValueError(f'{path}: mixer.controllers must list at least one controller')
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:  # two processes with one node name: one of them would be left running, unheard
        raise ValueError(f'{path}: mixer.controllers names {", ".join(repeated)} more than once; '
                         'each controller is a node of its own name')
    reserved = [n for n in names if n in RESERVED_NODE_NAMES]
    if reserved:
        raise ValueError(f'{path}: mixer.controllers may not use the graph\'s own node names {reserved}')
    controllers = []
    for n in names:
        params = _node_section(raw, n)
        if params is None:
            raise ValueError(f'{path}: controller {n!r} listed in mixer.controllers has no section')
        controllers.append((n, {**shared, **(params or {})}))
    stem = path.stem
    sc = Scenario(stem, path, dict(plant), controllers, merged, raw)
    if check_keys:
        check_known_keys(sc)
    return sc


def _yaml_problem(exc) -> str:
    mark = getattr(exc, 'problem_mark', None)
    where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
    return f"{getattr(exc, 'problem', None) or exc}{where}".replace('\n', ' ')


class _ReadKeys(Mapping):
    """A read-only view of a node's parameters that records every key a builder asks for."""

    def __init__(self, params: dict):
        self._params = params
        self.read: set = set()

    def __getitem__(self, key):
        self.read.add(key)
        return self._params[key]

    def __contains__(self, key):
        self.read.add(key)
        return key in self._params

    def get(self, key, default=None):
        self.read.add(key)
        return self._params.get(key, default)

    def __iter__(self):  # a builder that walks every key reads every key
        self.read.update(self._params)
        return iter(self._params)

    def __len__(self):
        return len(self._params)


def known_parameters(sc: Scenario, node: str, params: dict | None = None) -> set:
    """The parameter names node ``node`` of scenario ``sc`` takes (with these ``params``).

    The mixer: :data:`improper_mixer.config.MIXER_DEFAULTS` and ``inputs.<controller>.topic`` /
    ``.timeout``. The plant: the simulator node's own (:data:`SIM_NODE_PARAMETERS`), the plant
    spec's ``defaults`` and every key its ``build`` and ``phases`` read from these parameters. A
    controller: its kind's ``node_defaults()`` and every key the kind's ``build`` and
    ``state_dim`` read. (A registered plant need not list its model's parameters: reading them
    is declaring them.) Raises ValueError when the plant or kind is not registered.
    """
    known = set(ROS_NODE_PARAMETERS)
    if node == 'learner':  # a fleet's learner node (improper_mixer.learner_node)
        from .config import LEARNER_KEYS
        return known | set(LEARNER_KEYS) | {'group_timeout', 'wait_for_groups', 'wait_for_observers'}
    if node == 'mixer':
        known |= set(MIXER_DEFAULTS)
        for n in sc.controller_names:
            known |= {f'inputs.{n}.topic', *(f'inputs.{n}.{k}' for k in INPUT_DEFAULTS)}
        return known
    if node == 'plant':
        spec = sc.plant_spec
        section = dict(sc.plant if params is None else params)
        known |= set(SIM_NODE_PARAMETERS) | set(spec.defaults)
        view = _ReadKeys(section)
        for reader in (spec.build, spec.phases):
            _read_or_refuse(reader, view, f'plant ({spec.name})')
        return known | view.read
    kind = sc.controller_kind(node)
    section = dict(dict(sc.controllers)[node] if params is None else params)
    known |= set(kind.node_defaults()) | {'plant_module'}
    view = _ReadKeys(section)
    for reader in (lambda v: kind.build(node, v), kind.state_dim):
        _read_or_refuse(reader, view, f'controller {node} ({kind.kind})')
    return known | view.read


def _read_or_refuse(reader, view, who: str) -> None:
    """Call a builder on the recording view; a value it refuses is the node's error, said now in
    one line (before any node starts) -- and a half-read section cannot tell typos apart."""
    try:
        reader(view)
    except (ValueError, TypeError, KeyError, IndexError, OverflowError, ArithmeticError) as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f'{who}: {text}') from None


def unknown_key_error(where: str, key: str, known) -> ValueError:
    """``ValueError`` naming an unknown parameter, where it was set and the closest known name."""
    close = difflib.get_close_matches(str(key), sorted(known), n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else f'; known: {", ".join(sorted(known))}'
    return ValueError(f'unknown parameter {key!r} {where}{hint}')


def _flat(d: dict, prefix: str = '') -> list:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flat(v, f'{prefix}{k}.')
        else:
            out.append(f'{prefix}{k}')
    return out


def _is_ros_extra(key: str) -> bool:
    return key.startswith('qos_overrides.')


def check_known_keys(sc: Scenario) -> None:
    """Every key of the scenario file's node sections is a parameter of its node; the shared
    ``/**`` keys are a parameter of some node. ValueError with the closest name otherwise (a
    typo such as ``bufer`` or ``gama`` would otherwise be ignored by every node)."""
    nodes = ['plant', 'mixer', *sc.controller_names]
    known = {n: known_parameters(sc, n) for n in nodes}
    for section, body in sc.raw.items():
        keys = _flat((body or {}).get('ros__parameters') or {})
        target = str(section).rstrip('/').split('/')[-1]
        if target in ('**', '*', ''):
            every = set().union(*known.values())
            for k in keys:
                if k not in every and not _is_ros_extra(k):
                    raise unknown_key_error(f'in {sc.path} [{section}] (no node takes it)', k, every)
            continue
        if target not in known:
            close = difflib.get_close_matches(target, nodes, n=1)
            hint = f'; did you mean {close[0]!r}?' if close else ''
            raise ValueError(f'{sc.path}: section {section!r} names no node of this scenario '
                             f'(nodes: {", ".join(nodes)}){hint}')
        for k in keys:
            if k not in known[target] and not _is_ros_extra(k):
                raise unknown_key_error(f'for node {target} in {sc.path} [{section}]', k, known[target])


def check_overrides(sc: Scenario, sets: dict, skip=('recorder',)) -> None:
    """Every ``--set NODE.PARAM`` names a parameter of NODE (``all``: of some node); ValueError
    with the closest name otherwise. Nodes in ``skip`` (the recorder) are not checked here."""
    nodes = ['plant', 'mixer', *sc.controller_names]
    known = {}
    for node, values in (sets or {}).items():
        if node in skip:
            continue
        if node == 'all':
            every = set().union(*(known_parameters(sc, n) for n in nodes))
            for k in values:
                if k not in every and not _is_ros_extra(k):
                    raise unknown_key_error('in --set all.* (no node takes it)', k, every)
            continue
        if node not in known:
            base = sc.plant if node == 'plant' else dict(sc.controllers).get(node, {}) \
                if node not in ('mixer', 'learner') else None
            known[node] = known_parameters(sc, node, None if base is None else {**base, **values})
        for k in values:
            if k not in known[node] and not _is_ros_extra(k):
                raise unknown_key_error(f'in --set {node}.{k}', k, known[node])


def build_plant(params: dict):
    """The numpy plant model for a ``plant`` node's parameters (``plant`` names the registered plant,
    ``plant_module`` optionally the module that defines it; the rest are the model's own)."""
    try:
        spec = plants.plant_spec(*_names(params, 'plant', 'plant'))
    except ValueError as exc:
        raise ValueError(f'plant.plant: {exc}') from None
    return spec.build(params)


def build_controller(name: str, params: dict):
    """A base controller object from its node's parameters (``kind`` names the registered kind)."""
    try:
        kind = plants.controller_kind(*_names(params, 'kind', name))
    except ValueError as exc:
        raise ValueError(f'{name}.kind: {exc}') from None
    return kind.build(name, params)


def learner_from_params(n_controllers: int, mixer: dict, trial: int = 0):
    """The learner a mixer with these parameters runs (shared by the node and offline runs)."""
    return learner_settings(mixer).build(n_controllers, trial=trial)
