"""The graph of one run, planned once: which nodes, which executables, with which parameters.

A scenario's graph is the simulator ``plant``, one process per base controller (the node named
after the controller) and the ``mixer``, all in the namespace ``/<scenario_with_underscores>``,
every one started with the scenario file and, after it, an overrides file whose sections name
each node fully (``/<ns>/<node>``) so that they beat the file's ``/**/<node>`` sections.
``use_sim_time`` is true for every node but the plant, which publishes ``/clock``.

:func:`plan_graph` writes that down as plain Python (:class:`GraphPlan`, no rclpy, no launch), and
every starter reads it: ``improper-mixer-run`` in both layouts (:mod:`improper_mixer.run`), the
launch files (``launch/_scenario_launch.py``) and the fault-test harness
(``test/test_faults_harness.py``). :func:`parse_set` is the one parser of ``--set NODE.PARAM=VALUE``
(the orchestrator and the offline experiment CLI).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import yaml

from .config import LEARNER_KEYS, MIXER_DEFAULTS

__all__ = ['PlannedNode', 'GraphPlan', 'plan_graph', 'plan_fleet', 'namespace_of', 'parse_set', 'coerce_like',
           'LEARNER_KEYS']


def namespace_of(scenario_name: str) -> str:
    """The namespace of a scenario's graph: ``/`` + its name with ``-`` as ``_``."""
    return '/' + scenario_name.replace('-', '_')


def coerce_like(value, like):
    """``value`` with the type of ``like`` where that is a widening (int -> float, to str).

    A ROS parameter keeps the type it was declared with: ``--set mixer.learning_rate=1`` must
    reach the node as 1.0, not as an integer the double parameter refuses.
    """
    if isinstance(like, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(like, list) and like and isinstance(like[0], float) and isinstance(value, list):
        return [float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in value]
    if isinstance(like, str) and not isinstance(value, str):
        return str(value) if not isinstance(value, bool) else ('true' if value else 'false')
    return value


def parse_set(items, nodes=None) -> dict:
    """``['plant.reward=alive', 'k_plus.delta_seed=26']`` -> ``{'plant': {'reward': 'alive'}, ...}``.

    Values are parsed as YAML (numbers, booleans and lists work; an empty value is the empty
    string). With ``nodes`` (the valid node names), a node outside them is an error naming them.
    Every malformed item raises ValueError with a one-line message.
    """
    out: dict = {}
    for item in items or ():
        key, sep, text = str(item).partition('=')
        node, dot, param = key.partition('.')
        if not sep or not dot or not node or not param:
            raise ValueError(f'--set takes node.param=value, got {item!r}')
        try:
            value = yaml.safe_load(text) if text != '' else ''
        except yaml.YAMLError as exc:
            problem = getattr(exc, 'problem', None) or type(exc).__name__
            raise ValueError(f'--set {item!r}: the value is not valid YAML ({problem})') from None
        out.setdefault(node, {})[param] = value
    if nodes is not None:
        unknown = sorted(set(out) - set(nodes))
        if unknown:
            raise ValueError(f'--set names unknown nodes {unknown}; nodes: {", ".join(nodes)}')
    return out


class _NoAliases(yaml.SafeDumper):
    """Writes a value shared by several nodes (a fleet's groups) out in full each time: rcl's
    parameter file parser refuses YAML anchors and aliases."""

    def ignore_aliases(self, data):
        return True


@dataclass
class PlannedNode:
    """One node of the graph: its name, executable, role, kind and this run's parameter overrides."""

    name: str
    executable: str | None
    role: str                      # plant | controller | mixer | recorder | learner
    params: dict = field(default_factory=dict)
    kind: str | None = None        # the plant's name or the controller's kind
    namespace: str | None = None   # None: the plan's
    group: str | None = None       # a fleet group's name (group_<i>), None outside a fleet
    remaps: tuple = ()             # extra ``-r from:=to`` of this node
    members: tuple = ()            # a process holding several nodes (a fleet group): their PlannedNodes
    argv: tuple = ()               # arguments before ``--ros-args``

    @property
    def exe(self) -> str | None:
        return self.executable

    @property
    def key(self) -> str:
        """Unique within the plan: the node name, under its group's name in a fleet (group_0/plant)."""
        return f'{self.group}/{self.name}' if self.group else self.name

    @property
    def use_sim_time(self) -> bool:
        return self.role != 'plant'


@dataclass
class GraphPlan:
    """The nodes of a run in start order, their namespace and the scenario file they all read."""

    scenario: object               # improper_mixer.scenarios.Scenario
    namespace: str
    nodes: list

    def __iter__(self):
        return iter(self.nodes)

    def __len__(self):
        return len(self.nodes)

    def node(self, key: str) -> PlannedNode:
        for n in self.nodes:
            if n.key == key:
                return n
        raise KeyError(f'{key} is not a node of {self.scenario.name}; nodes: {", ".join(self.names)}')

    @property
    def names(self) -> list:
        return [n.key for n in self.nodes]

    @property
    def fleet(self) -> bool:
        return any(n.role == 'learner' for n in self.nodes)

    @property
    def main(self) -> str:
        """The node whose exit ends the run: the learner of a fleet, else the mixer."""
        return 'learner' if self.fleet else 'mixer'

    def namespace_of(self, node: PlannedNode) -> str:
        return node.namespace or self.namespace

    def overrides_yaml(self, nodes=None) -> str:
        """This run's overrides as a parameters file, one section per node under its full name.

        Why a file and not ``-p``: rcl files ``-p`` values under ``/**``, which any node-specific
        section of the scenario file (``/**/mixer``) beats, so ``-p runs:=2`` would be silently
        ignored for a key the scenario sets. A second ``--params-file`` whose sections name the
        node fully (``/<ns>/mixer``) comes later in the merged parameter list and wins. Empty
        lists are left out (a parameters file cannot say their element type).
        """
        doc = {}
        for n in [m for n in (self.nodes if nodes is None else nodes) for m in (n.members or (n,))]:
            params = {k: v for k, v in n.params.items() if not (isinstance(v, (list, tuple)) and not v)}
            if params:
                doc[f'{self.namespace_of(n)}/{n.name}'] = {'ros__parameters': params}
        return yaml.dump(doc, Dumper=_NoAliases, sort_keys=False, default_flow_style=None, width=1 << 16)

    def ros_args(self, node: PlannedNode, overrides_file=None, node_name: str | None = None) -> list:
        """``--ros-args --params-file <scenario> [--params-file <overrides>] -r __ns:=... -r __node:=...``"""
        args = ['--ros-args', '--params-file', str(self.scenario.path)]
        if overrides_file is not None:
            args += ['--params-file', str(overrides_file)]
        args += ['-r', f'__ns:={self.namespace_of(node)}']
        if not node.members:  # a process of several nodes keeps their own names
            args += ['-r', f'__node:={node_name or node.name}']
        for src, dst in node.remaps:
            args += ['-r', f'{src}:={dst}']
        return args

    def launch_nodes(self) -> list:
        """``[{name, executable, namespace, params_file, use_sim_time}]`` for launch_ros ``Node``s (a fleet's: also ``parameters`` and ``remappings``)."""
        rows = []
        for n in self.nodes:
            row = {'name': n.name, 'executable': n.executable, 'namespace': self.namespace_of(n).lstrip('/'),
                   'params_file': str(self.scenario.path), 'use_sim_time': n.use_sim_time}
            if self.fleet:  # a fleet's nodes also carry their plan's parameters and remappings
                row['parameters'] = {k: v for k, v in n.params.items() if not (isinstance(v, (list, tuple)) and not v)}
                row['remappings'] = list(n.remaps)
            rows.append(row)
        return rows


def plan_graph(sc, *, namespace: str | None = None, shared: dict | None = None, node_params: dict | None = None,
               sets: dict | None = None) -> GraphPlan:
    """The plant, the controllers (in the mixer's order) and the mixer of scenario ``sc``.

    Parameters
    ----------
    sc : improper_mixer.scenarios.Scenario
    namespace : str, optional
        Default :func:`namespace_of` the scenario's name.
    shared : dict, optional
        Overrides for every node (e.g. ``seed``, ``episode_length``).
    node_params : dict, optional
        ``{node: {param: value}}`` overrides, taken as given.
    sets : dict, optional
        ``{node: {param: value}}`` from :func:`parse_set` (``all`` for every node that takes the
        parameter), coerced to the
        type of the scenario's (or the mixer's default) value; applied last.

    The executables come from the plant registry (:mod:`improper_mixer.plants`): the plant's
    simulator and each controller kind's executable, as the scenario file names them (an
    override of ``plant.plant`` reaches the node, whose error then names the valid plants).
    """
    namespace = namespace or namespace_of(sc.name)
    shared = dict(shared or {})
    node_params = node_params or {}
    sets = sets or {}

    def params_for(name, section, role):
        p = dict(shared)
        if role != 'plant':
            p['use_sim_time'] = True
        p.update(node_params.get(name, {}))
        every = sets.get('all', {})
        if every:  # --set all.KEY: every node that takes KEY (a controller has no mode, a plant no estimator)
            from .scenarios import known_parameters
            known = known_parameters(sc, name)
            every = {k: v for k, v in every.items() if k in known or k.startswith('qos_overrides.')}
        for src in (every, sets.get(name, {})):
            for k, v in src.items():
                like = section.get(k, MIXER_DEFAULTS.get(k) if role == 'mixer' else None)
                p[k] = coerce_like(v, like)
        return p

    spec = sc.plant_spec
    if not spec.executable:
        raise ValueError(f'{sc.path}: plant {spec.name!r} has no simulator executable (offline only)')
    if sc.mixer.get('command_type') != spec.command_type:
        raise ValueError(f"{sc.path}: mixer.command_type is {sc.mixer.get('command_type')}, but plant "
                         f'{spec.name!r} takes {spec.command_type}')
    nodes = [PlannedNode('plant', spec.executable, 'plant', params_for('plant', sc.plant, 'plant'), kind=spec.name)]
    for name, section in sc.controllers:
        try:
            kind = sc.controller_kind(name)
        except ValueError as exc:
            raise ValueError(f'{sc.path}: {name}.kind: {exc}') from None
        if not kind.executable:
            raise ValueError(f'{sc.path}: controller kind {kind.kind!r} of {name} has no executable (offline only)')
        nodes.append(PlannedNode(name, kind.executable, 'controller', params_for(name, section, 'controller'),
                                 kind=kind.kind))
    nodes.append(PlannedNode('mixer', 'mixer', 'mixer', params_for('mixer', sc.mixer, 'mixer')))
    return GraphPlan(sc, namespace, nodes)


def plan_fleet(sc, n_groups: int, *, namespace: str | None = None, shared: dict | None = None,
               node_params: dict | None = None, sets: dict | None = None, group_results: str | None = None,
               one_process: bool = False) -> GraphPlan:
    """One learner node and ``n_groups`` plant groups of scenario ``sc`` (see :mod:`improper_mixer.fleet`).

    Group i is :func:`plan_graph`'s graph in ``/<ns>/group_<i>``, its mixer a fleet group
    (``fleet_learner: /<ns>/learner``, no iterations, checkpoint or resume of its own), and every
    node of it hears its own plant's sim time (``/clock`` remapped to ``/<ns>/group_<i>/clock``:
    N plants on one ``/clock`` would make every group's time jump). The learner ``/<ns>/learner``
    takes the mixer section's learner keys (:data:`LEARNER_KEYS`) plus ``node_params['mixer']``'s
    (iterations, result and checkpoint paths). ``group_results``: a format with ``{group}`` for
    each group mixer's result file. ``one_process``: each group is one process (the ``fleet_group``
    executable, :mod:`improper_mixer.group_process`) holding its plant, controllers and mixer.
    """
    if int(n_groups) != n_groups or n_groups < 1:
        raise ValueError(f'the number of plant groups must be a positive integer, got {n_groups}')
    namespace = namespace or namespace_of(sc.name)
    node_params = dict(node_params or {})
    mixer_over = dict(node_params.pop('mixer', {}))
    sets = dict(sets or {})
    learner_params = {k: v for k, v in {**sc.mixer, **(shared or {}), **mixer_over}.items() if k in LEARNER_KEYS}
    for src in (sets.get('all', {}), sets.get('mixer', {})):
        for k, v in src.items():
            if k in LEARNER_KEYS:
                learner_params[k] = coerce_like(v, sc.mixer.get(k, MIXER_DEFAULTS.get(k)))
    for k, v in sets.pop('learner', {}).items():  # --set learner.group_timeout=3
        learner_params[k] = coerce_like(v, sc.mixer.get(k, MIXER_DEFAULTS.get(k)))
    learner_params.update({k: v for k, v in (shared or {}).items() if k in LEARNER_KEYS})
    learner_params = {k: v for k, v in learner_params.items() if v is not None}  # unset (theta): the default
    learner_params['resume'] = bool(learner_params.get('resume', False))
    learner_params.setdefault('wait_for_groups', int(n_groups))  # all start together: all get work
    if mixer_over.get('wait_for_observers'):  # a recorder: it hears the plans from the first one
        learner_params.setdefault('wait_for_observers', int(mixer_over['wait_for_observers']))
    nodes = [PlannedNode('learner', 'learner', 'learner', learner_params)]
    group_mixer = {k: v for k, v in mixer_over.items() if k not in ('iterations', 'result_path', 'checkpoint_path',
                                                                     'resume')}
    for i in range(int(n_groups)):
        group = f'group_{i}'
        gns = f'{namespace}/{group}'
        mixer = {**group_mixer, 'fleet_learner': f'{namespace}/learner', 'iterations': 0,
                 'checkpoint_path': '', 'resume': False}
        if group_results:
            mixer['result_path'] = group_results.format(group=group)
        g = plan_graph(sc, namespace=gns, shared=shared, node_params={**node_params, 'mixer': mixer}, sets=sets)
        remaps = (('/clock', f'{gns}/clock'),)
        for node in g.nodes:
            node.namespace, node.group, node.remaps = gns, group, remaps
        if one_process:
            nodes.append(PlannedNode('group', 'fleet_group', 'group', {}, namespace=gns, group=group, remaps=remaps,
                                     members=tuple(g.nodes), argv=(str(sc.path),)))
        else:
            nodes.extend(g.nodes)
    return GraphPlan(sc, namespace, nodes)
