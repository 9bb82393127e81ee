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
import pathlib
from dataclasses import dataclass, field

import yaml

from . import plants
from .config import MIXER_DEFAULTS, learner_settings

__all__ = ['SCENARIOS', 'CONFIG_DIR', 'Scenario', 'load_scenario', 'build_plant', 'build_controller',
           'MIXER_DEFAULTS', 'learner_from_params']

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
        return plants.plant_spec(self.plant.get('plant'), self.plant.get('plant_module'))

    def controller_kind(self, name: str):
        """The registry entry (:class:`improper_mixer.plants.ControllerKind`) of controller ``name``."""
        params = dict(self.controllers)[name]
        return plants.controller_kind(params.get('kind'), params.get('plant_module'))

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
    """The numpy plant model for a ``plant`` node's parameters (``plant`` names the registered plant,
    ``plant_module`` optionally the module that defines it; the rest are the model's own)."""
    kind = params.get('plant')
    try:
        spec = plants.plant_spec(kind, params.get('plant_module'))
    except ValueError as exc:
        raise ValueError(f'plant.plant: {exc}') from None
    return spec.build(params)


def build_controller(name: str, params: dict):
    """A base controller object from its node's parameters (``kind`` names the registered kind)."""
    try:
        kind = plants.controller_kind(params.get('kind'), params.get('plant_module'))
    except ValueError as exc:
        raise ValueError(f'{name}.kind: {exc}') from None
    return kind.build(name, params)


def learner_from_params(n_controllers: int, mixer: dict, trial: int = 0):
    """The learner a mixer with these parameters runs (shared by the node and offline runs)."""
    return learner_settings(mixer).build(n_controllers, trial=trial)
