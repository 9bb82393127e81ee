"""The plant registry: everything the graph and the offline runs need to know about a plant, in one object.

A plant module (``sim_nodes/cartpole.py``, ``sim_nodes/queues.py``, ... or a user's own module)
exports one :class:`PlantSpec` named ``PLANT`` (or several, ``PLANTS``). The spec says how to
build the numpy model from the ``plant`` node's parameters, the sim-time step, which executable
simulates it, how its state and command travel as messages, which base-controller kinds drive it
(how to build each one from its node's parameters, which executable runs it), how to evaluate a
mixture of its controllers (the experiment's own figures) and the parameter defaults of its
nodes. Everything outside the plant's module (scenarios, the simulator and controller nodes, the
graph plan, the experiment runner) asks this registry, so that adding a plant is one module plus
one scenario file (docs/design.md, "Adding a plant").

Discovery, in this order:

1. the entry-point group :data:`ENTRY_POINT_GROUP` (``improper_mixer.plants``): each entry names
   a module and is called after a plant or a controller kind that module defines
   (``two_queues = sim_nodes.queues``), so that a lookup imports that one module first and all
   of them only if the name is not an entry's; setup.py declares the project's own. Under
   ``colcon build --symlink-install`` the entry points are read from
   ``build/improper_mixer/improper_mixer.egg-info``, which the sourced environment puts on
   ``PYTHONPATH``; when this package is not installed (a checkout used without building or
   sourcing it), its entries are read from this source tree's setup.py;
2. the modules listed in the environment variable :data:`PLANTS_ENV` (comma-separated dotted
   names), for a plant that is not packaged;
3. a module a scenario file names with the parameter ``plant_module`` (``my_pkg.my_plant``), which
   :func:`load_module` imports before the lookup.

Modules are imported when a lookup first needs them, so ``improper_mixer`` never imports a plant
package at import time (no cycle with ``sim_nodes``, which imports ``improper_mixer``). Nothing
here imports rclpy.
"""
from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

__all__ = ['ENTRY_POINT_GROUP', 'PLANTS_ENV', 'GENERIC_SIM_EXECUTABLE', 'GENERIC_CONTROLLER_EXECUTABLE',
           'SIM_NODE_CLASS', 'CONTROLLER_NODE_CLASS', 'PlantSpec', 'ControllerKind', 'register', 'load_module',
           'plant_spec', 'controller_kind', 'registered_plants', 'registered_controller_kinds', 'import_object',
           'NodeParameter', 'PARAMETER_TYPES', 'admissible_commands', 'command_problem']

#: Entry-point group whose entries name plant modules (each exporting ``PLANT`` or ``PLANTS``).
ENTRY_POINT_GROUP = 'improper_mixer.plants'
#: Environment variable listing extra plant modules (comma-separated dotted names).
PLANTS_ENV = 'IMPROPER_MIXER_PLANTS'
#: The generic executables: the simulator of any registered plant (parameter ``plant``) and the
#: controller of any registered kind (parameter ``kind``); a user's plant names these.
GENERIC_SIM_EXECUTABLE = 'plant_sim'
GENERIC_CONTROLLER_EXECUTABLE = 'controller'
#: The rclpy node classes those executables run (for ``--layout single``), as ``module:Class``.
SIM_NODE_CLASS = 'sim_nodes.sim_node:SimNode'
CONTROLLER_NODE_CLASS = 'sim_nodes.controller_nodes:ControllerNode'


#: The parameter types a :class:`NodeParameter` may name (ROS parameter types).
PARAMETER_TYPES = ('bool', 'integer', 'double', 'string', 'integer_array', 'double_array', 'string_array')


@dataclass(frozen=True)
class NodeParameter:
    """What ``ros2 param describe`` says about one parameter of a plant or controller node.

    A spec's ``defaults`` name the parameters its node declares (and the default of each); its
    ``parameters`` map a name to this, for the description, the inclusive ``range`` of a number
    and the ``type`` where the default cannot say it (a default of None: unset unless given; an
    empty list). A name a node's own section sets that is not among ``defaults`` is refused as a
    typo (``bufer``), with the closest declared name.
    """

    description: str
    type: str | None = None
    range: tuple | None = None

    def __post_init__(self):
        if self.type is not None and self.type not in PARAMETER_TYPES:
            raise ValueError(f'NodeParameter type must be one of {", ".join(PARAMETER_TYPES)}, got {self.type!r}')


def _no_figures(experiment, probabilities, seed, **options) -> dict:
    return {}


def _one_phase(params) -> list:
    return [(0, None)]


@dataclass(frozen=True)
class ControllerKind:
    """One kind of base controller (one executable), as named by a controller node's ``kind``.

    Attributes
    ----------
    kind : str
        The value of the controller node's parameter ``kind``.
    build : callable ``(name, params) -> Controller``
        The numpy controller for a node's parameters; the controller node and the offline runs
        call the same function, so both compute the same actions.
    executable : str or None
        The installed executable that runs this kind (None: offline only).
    command_type : str
        The message type of its ``~/command`` (a type :func:`sim_nodes.node_common.command_codec`
        knows: ``geometry_msgs/msg/WrenchStamped`` or ``sensor_msgs/msg/JointState``).
    interleaved_state : bool
        How it reads the state message: True if the state row is (position, velocity) pairs
        (JointState position + velocity), False if the row is the position array.
    state_dim : callable ``params -> int``
        The state size the node expects before its first state message.
    resizable : bool
        Whether the node re-sizes to the first state it receives (a queue controller serves
        whatever number of queues the plant publishes).
    defaults : dict
        The node's own parameters and their defaults (``kind``, ``state_topic``, ``command_topic``
        and ``plant_module`` are added); None: unset unless given (the type in ``parameters``).
        The node declares exactly these and refuses other names in its own section.
    parameters : dict of NodeParameter
        Description, type and range of each parameter of ``defaults`` (``ros2 param describe``).
    examples : callable ``() -> list``
        Controllers of every class ``build`` can return, for the same-float contract test
        (test/test_controller_contract.py).
    node_class : str or None
        ``module:Class`` of the rclpy node the executable runs, constructed as
        ``Class(name, kind=kind, **node_kwargs)``, for ``improper-mixer-run --layout single``,
        which builds every node in one process (default :data:`CONTROLLER_NODE_CLASS`).
    """

    kind: str
    build: Callable
    executable: str | None
    command_type: str
    interleaved_state: bool = False
    state_dim: Callable = lambda params: 1
    resizable: bool = False
    defaults: Mapping = field(default_factory=dict)
    examples: Callable = list
    node_class: str | None = CONTROLLER_NODE_CLASS
    parameters: Mapping = field(default_factory=dict)

    def node_defaults(self) -> dict:
        """Every parameter default of a controller node of this kind."""
        return {'kind': self.kind, 'state_topic': 'plant/state', **self.defaults}


@dataclass(frozen=True)
class PlantSpec:
    """What the project knows about one plant: model, transport, controllers, evaluation.

    Attributes
    ----------
    name : str
        The value of the ``plant`` node's parameter ``plant`` (``cartpole``, ``two_queues``, ...).
    build : callable ``params -> BatchPlant``
        The numpy model (:class:`improper_mixer.plant.BatchPlant`) for the plant node's parameters
        (the scenario's ``plant`` section); raises ValueError naming a bad parameter.
    dt : float
        Sim seconds per tick (the sim node's default for its ``dt`` parameter).
    executable : str or None
        The installed simulator executable (None: offline only, e.g. the finite MDPs).
    command_type : str
        The message type the plant subscribes to on ``~/command``.
    interleaved_state : bool
        True if the state row is (position, velocity) pairs, published as JointState position and
        velocity (the cartpole); False if the row is published as position (the queues).
    joint_names : callable ``n -> list of str`` or None
        The state message's joint names for n joints (None: ``joint_1..joint_n``).
    controllers : tuple of ControllerKind
        The controller kinds that drive this plant.
    defaults : dict
        The plant node's own parameters (the model's) and their defaults, beyond the simulator's
        generic ones (seed, episode_length, mode, rate, dt, stale_ticks); None: unset unless
        given (the type in ``parameters``). The simulator declares exactly these and refuses
        other names in its own section.
    parameters : dict of NodeParameter
        Description, type and range of each parameter of ``defaults`` (``ros2 param describe``).
    figures : callable ``(experiment, probabilities, seed, **options) -> dict``
        The experiment's own figures of a mixture beyond the generic values (the cartpole's falls
        table, the path graph's delays); ``experiment`` is an
        :class:`improper_mixer.experiments.Experiment`, ``options`` carry sizes such as
        ``falls_trials``, ``falls_horizon`` and ``values`` (the value rows already computed).
    phases : callable ``params -> [(first episode, label)]``
        The schedule of a non-stationary plant (one entry ``(0, None)`` if stationary).
    sample_states : callable ``(rng, n, plant) -> ndarray (n, state_dim)``
        Typical states, for the same-float contract test of the controllers.
    default_controllers : callable ``params -> list`` or None
        The plant's own base controllers, for an experiment without a scenario file (the finite
        MDPs).
    node_class : str or None
        ``module:Class`` of the rclpy node the simulator executable runs, constructed as
        ``Class('plant', default_plant=name, **node_kwargs)`` (``--layout single``; default
        :data:`SIM_NODE_CLASS`).
    module : str
        The module that registered the spec (filled in by :func:`register`).
    """

    name: str
    build: Callable
    dt: float
    executable: str | None
    command_type: str
    controllers: tuple
    interleaved_state: bool = False
    joint_names: Callable | None = None
    defaults: Mapping = field(default_factory=dict)
    figures: Callable = _no_figures
    phases: Callable = _one_phase
    sample_states: Callable | None = None
    default_controllers: Callable | None = None
    node_class: str | None = SIM_NODE_CLASS
    module: str = ''
    parameters: Mapping = field(default_factory=dict)

    def controller(self, kind: str) -> ControllerKind:
        """The controller kind ``kind`` of this plant; ValueError naming the plant's kinds."""
        for c in self.controllers:
            if c.kind == kind:
                return c
        raise ValueError(f'plant {self.name!r} has no controller kind {kind!r}; its kinds: '
                         f'{", ".join(c.kind for c in self.controllers)}')

    def states(self, rng: np.random.Generator, n: int, plant=None) -> np.ndarray:
        """``n`` typical states of this plant (uniform in [-1, 1] when the spec gives no sampler)."""
        plant = self.build({'plant': self.name}) if plant is None else plant
        if self.sample_states is not None:
            return np.asarray(self.sample_states(rng, n, plant), dtype=np.float64)
        return rng.uniform(-1.0, 1.0, size=(n, int(plant.state_dim)))


_REGISTRY: dict = {}
_discovered = False


def register(spec: PlantSpec, module: str = '') -> PlantSpec:
    """Add a plant to the registry (a second spec under the same name from another module is an error)."""
    if not isinstance(spec, PlantSpec):
        raise ValueError(f'{module or "a plant module"} exports {type(spec).__name__}, not a PlantSpec')
    if module and not spec.module:
        object.__setattr__(spec, 'module', module)
    old = _REGISTRY.get(spec.name)
    if old is not None and old is not spec and old.module != spec.module:
        raise ValueError(f'plant {spec.name!r} is registered twice: by {old.module} and by {spec.module}')
    _REGISTRY[spec.name] = spec
    return spec


def load_module(dotted: str) -> list:
    """Import a plant module and register the specs it exports (``PLANT`` and/or ``PLANTS``)."""
    try:
        mod = importlib.import_module(str(dotted))
    except ImportError as exc:
        raise ValueError(f'cannot import plant module {dotted!r}: {exc}') from None
    specs = []
    if hasattr(mod, 'PLANT'):
        specs.append(mod.PLANT)
    specs += list(getattr(mod, 'PLANTS', ()))
    if not specs:
        raise ValueError(f'plant module {dotted!r} exports no PLANT (a PlantSpec) or PLANTS')
    return [register(s, mod.__name__) for s in specs]


def _source_tree_entries() -> list:
    """The group's entries as this source tree's setup.py declares them, for a checkout that is not
    built or not sourced (no installed distribution provides the group): read with ``ast``, not run."""
    import ast
    import pathlib
    setup_py = pathlib.Path(__file__).resolve().parents[1] / 'setup.py'
    try:
        tree = ast.parse(setup_py.read_text())
    except (OSError, SyntaxError):
        return []
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == ENTRY_POINT_GROUP and isinstance(value, ast.List):
                    items = [e.value for e in value.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
                    return [tuple(part.strip() for part in item.split('=', 1)) for item in items if '=' in item]
    return []


def _entry_points() -> list:
    """(name, module) of every entry of :data:`ENTRY_POINT_GROUP` (and, if this package is not
    among the installed distributions that provide it, the source tree's setup.py), then of :data:`PLANTS_ENV`."""
    from importlib.metadata import entry_points
    installed = list(entry_points(group=ENTRY_POINT_GROUP))
    out = [(ep.name, ep.value.split(':')[0]) for ep in installed]
    own = [ep for ep in installed
           if ep.dist is not None and str(ep.dist.metadata['Name']).replace('-', '_') == 'improper_mixer']
    if not own:  # this package is not installed (or not sourced): its declarations in setup.py
        out += [(name, value.split(':')[0]) for name, value in _source_tree_entries()]
    out += [('', m.strip()) for m in os.environ.get(PLANTS_ENV, '').split(',') if m.strip()]
    return out


_entries = None


def _load_named(name: str) -> None:
    """Import the modules of the entries called ``name`` (a plant name or a controller kind), so a
    node that needs one plant imports that plant's module only."""
    global _entries
    if _entries is None:
        _entries = _entry_points()
    for entry, dotted in _entries:
        if entry == name:
            load_module(dotted)


def _discover() -> None:
    """Import every module of the entry points and of :data:`PLANTS_ENV` (once)."""
    global _discovered, _entries
    if _discovered:
        return
    _discovered = True
    if _entries is None:
        _entries = _entry_points()
    for dotted in dict.fromkeys(d for _, d in _entries):
        load_module(dotted)


def registered_plants() -> dict:
    """{name: PlantSpec} of every plant found so far (entry points, the environment, loaded modules)."""
    _discover()
    return dict(_REGISTRY)


def plant_spec(name: str, module: str | None = None) -> PlantSpec:
    """The spec of plant ``name``, importing ``module`` first if given; ValueError naming the known plants."""
    if module:
        load_module(module)
    spec = _REGISTRY.get(name)
    if spec is None:
        _load_named(name)
        spec = _REGISTRY.get(name)
    if spec is not None:
        return spec
    plants = registered_plants()
    spec = plants.get(name)
    if spec is None:
        raise ValueError(f'unknown plant {name!r}; registered plants: {", ".join(sorted(plants)) or "none"} '
                         f'(entry-point group {ENTRY_POINT_GROUP}, ${PLANTS_ENV}, or a plant_module parameter)')
    return spec


def registered_controller_kinds() -> dict:
    """{kind: ControllerKind} over every registered plant (one object may serve several plants)."""
    out: dict = {}
    for spec in registered_plants().values():
        for c in spec.controllers:
            old = out.get(c.kind)
            if old is not None and old is not c:
                raise ValueError(f'controller kind {c.kind!r} is defined twice (plant {spec.name!r}, {spec.module})')
            out[c.kind] = c
    return out


def controller_kind(kind: str, module: str | None = None) -> ControllerKind:
    """The controller kind ``kind`` of any registered plant; ValueError naming the known kinds."""
    if module:
        load_module(module)
    for known in (False, True):
        if known:
            _load_named(kind)
        for spec in list(_REGISTRY.values()):
            for c in spec.controllers:
                if c.kind == kind:
                    return c
    kinds = registered_controller_kinds()
    c = kinds.get(kind)
    if c is None:
        raise ValueError(f'unknown controller kind {kind!r}; registered kinds: {", ".join(sorted(kinds)) or "none"}')
    return c


def import_object(path: str):
    """The object ``module:attribute`` names (a spec's ``node_class``); ValueError if it is not there."""
    module, _, attr = str(path).partition(':')
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'cannot load {path!r}: {exc}') from None


# -- admissible commands ---------------------------------------------------------------------------
def admissible_commands(plant) -> dict:
    """The commands a plant model accepts, as a JSON-serialisable description.

    A model may define ``admissible_commands()`` returning any of the keys below; the rest are
    filled in here, so every plant has ``action_dim`` and ``neutral``:

    ``action_dim`` (int), ``neutral`` (the neutral action row), ``lower`` / ``upper`` (per entry,
    None for unbounded, or None as a whole), ``values`` (every entry must be one of these
    numbers, or None), ``at_most_one`` (groups of entry indices of which at most one entry may
    be non-zero: one server, interfering links). Every entry must also be finite.
    :func:`command_problem` checks a row against it; the simulator node publishes it on
    ``plant/admissible`` (sim_nodes/sim_node.py).
    """
    own = getattr(plant, 'admissible_commands', None)
    desc = dict(own()) if callable(own) else {}
    n = int(plant.action_dim)
    out = {'action_dim': n,
           'neutral': [float(x) for x in np.asarray(plant.neutral_action, dtype=np.float64).ravel()],
           'lower': None, 'upper': None, 'values': None, 'at_most_one': []}
    out.update(desc)
    for key in ('lower', 'upper'):
        if out[key] is not None and len(out[key]) != n:
            raise ValueError(f'admissible_commands: {key} needs {n} entries, got {out[key]!r}')
    return out


def command_problem(description: dict, row) -> str:
    """Why the action ``row`` is not admissible under ``description`` (:func:`admissible_commands`),
    or '' if it is: the wrong size, a non-finite entry, an entry outside its bounds or its
    values, or two non-zero entries of an ``at_most_one`` group."""
    import math
    n = int(description['action_dim'])
    if len(row) != n:
        return f'{len(row)} entries, the plant takes {n}'
    lower, upper, values = description.get('lower'), description.get('upper'), description.get('values')
    for i, v in enumerate(row):
        v = float(v)
        if not math.isfinite(v):
            return f'entry {i} is {v}'
        if lower is not None and lower[i] is not None and v < lower[i]:
            return f'entry {i} = {v} is below {lower[i]}'
        if upper is not None and upper[i] is not None and v > upper[i]:
            return f'entry {i} = {v} is above {upper[i]}'
        if values is not None and v not in values:
            return f'entry {i} = {v} is not one of {values}'
    for group in description.get('at_most_one') or ():
        busy = [i for i in group if float(row[i]) != 0.0]
        if len(busy) > 1:
            return f'entries {busy} are non-zero together (at most one of {list(group)} may be)'
    return ''
