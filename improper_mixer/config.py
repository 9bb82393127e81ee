"""The mixer's settings: every parameter, its default and its meaning, written once (no ROS here).

:data:`MIXER_PARAMETERS` is the table the mixer node declares (with each row's description),
scenario files are merged over and the orchestrator coerces overrides by. :class:`MixerConfig` is
the checked, typed form: :meth:`MixerConfig.from_params` turns a flat parameter dict (ROS names,
ROS types) into it, raising one ``ValueError`` per bad parameter that names it and the allowed
values. ROS parameters cannot be unset, so a few of them use ``0`` (or ``''``) for "not set";
:meth:`MixerConfig.from_params` is the one place that turns those into ``None``.

The learner's part is a :class:`~improper_mixer.learners.LearnerSettings` (defaults there); the
estimator names are :data:`improper_mixer.estimators.ESTIMATORS`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .estimators import ROLLOUT_ESTIMATORS
from .fleet import GROUP_TIMEOUT_S, LEARNER_TIMEOUT_S
from .learners import LearnerSettings

__all__ = ['ParameterSpec', 'MIXER_PARAMETERS', 'MIXER_DEFAULTS', 'DYNAMIC_PARAMETERS', 'ON_FINISH', 'REWARD_TYPES', 'MODES', 'INPUT_DEFAULTS', 'InputConfig',
           'MixerConfig', 'learner_settings', 'LEARNER_KEYS', 'FLEET_LEARNER_PARAMETERS', 'fleet_learner_settings']

MODES = ('lockstep', 'realtime')
REWARD_TYPES = ('sensor_msgs/msg/JointState', 'std_msgs/msg/Float64', 'std_msgs/msg/Float32')
_LEARNER = LearnerSettings()


@dataclass(frozen=True)
class ParameterSpec:
    """One mixer parameter as ROS sees it: name, default (ROS type), what it means, whether it
    may change while the node runs (``ros2 param set``; otherwise read-only), and its range
    (inclusive bounds for ``ros2 param describe``; the exact rule is in the description)."""

    name: str
    default: object
    description: str
    dynamic: bool = False
    range: tuple | None = None


def _p(name, default, description, dynamic=False, range=None):  # noqa: A002 - the ROS word
    return ParameterSpec(name, default, description, dynamic, range)


_POSITIVE = (0.0, math.inf)


MIXER_PARAMETERS = (
    _p('controllers', [], 'names of the base controllers, in order (required)'),
    _p('command_type', 'geometry_msgs/msg/WrenchStamped', 'message type of every input and of output_topic'),
    _p('output_topic', 'plant/command', "where the selected controller's command goes"),
    _p('state_topic', 'plant/state', "the plant's state (stamped: matches commands to ticks in lockstep)"),
    _p('state_type', 'sensor_msgs/msg/JointState', 'message type of state_topic'),
    _p('reward_topic', 'plant/reward', 'per-tick reward (see reward_type)'),
    _p('reward_type', 'sensor_msgs/msg/JointState',
       f'one of {", ".join(REWARD_TYPES)}; JointState: position [reward, terminated], stamped with the '
       "tick's state; Float64/Float32: unstamped, in lockstep the reward after a forwarded command is its tick's"),
    _p('terminated_topic', '', "std_msgs/Bool: true ends the episode at the tick in progress; '' = none"),
    _p('admissible_topic', 'plant/admissible', "std_msgs/String (latched JSON) of the plant's admissible commands: "
       "commands outside them are rejected like NaN; '' = none"),
    _p('reset_service', 'plant/reset', "std_srvs/Trigger reset of the plant; '' = none (episodes are windows)"),
    _p('reset_episode_service', 'plant/reset_episode',
       "rcl_interfaces/SetParameters reset for a given episode (integer 'episode'), used instead of reset_service "
       "when the plant offers it (its noise then follows the episode, not its reset count); '' = never"),
    _p('fleet_learner', '', "fleet group: the learner node's name (e.g. /queues_equal/learner) whose plans this "
       "mixer plays and to which it sends its episodes; '' = the mixer's own learner"),
    _p('learner_timeout', LEARNER_TIMEOUT_S, 'fleet group: s without a word from the learner after which the group '
       'mixes with the last theta (orphaned) and tells nothing (> 0)', range=_POSITIVE),
    _p('mode', 'lockstep', f'one of {", ".join(MODES)}'),
    _p('rate', 50.0, 'realtime mode: mixer ticks per second (> 0)', range=_POSITIVE),
    _p('estimator', _LEARNER.estimator, f'gradient estimator: one of {", ".join(ROLLOUT_ESTIMATORS)}'),
    _p('learning_rate', _LEARNER.learning_rate, 'step size eta (> 0); applies from the next update', True, _POSITIVE),
    _p('runs', _LEARNER.runs, 'GradEst #runs (Algorithm 4), >= 1', range=(1, 1 << 31)),
    _p('rollouts', _LEARNER.rollouts, 'GradEst #rollouts per run (Algorithm 4), >= 1', range=(1, 1 << 31)),
    _p('alpha', 0.0, "GradEst perturbation radius; 0 = the paper's 1/sqrt(#runs)"),
    _p('rescale', 0.0, 'g <- rescale * g/|g| when > 0 (cartpole appendix: 10); 0 = off'),
    _p('episodes', _LEARNER.episodes, 'episodes per update (score estimator), >= 1', range=(1, 1 << 31)),
    _p('step_size', _LEARNER.step_size, 'natural: step in standard errors of the natural direction (> 0)',
       range=_POSITIVE),
    _p('natural_episodes', _LEARNER.natural_episodes, 'natural: episodes per update (>= 1)', range=(1, 1 << 31)),
    _p('window', _LEARNER.window, 'natural: earlier episodes the baseline is fitted on (0: no baseline)',
       range=(0, 1 << 31)),
    _p('max_kl', _LEARNER.max_kl, 'natural: KL(pi_old || pi_new) per update at most this; 0 = no trust region',
       range=_POSITIVE),
    _p('momentum', _LEARNER.momentum, 'natural: averaging of the direction that gates the step, in [0, 1)',
       range=(0.0, 1.0)),
    _p('reuse', _LEARNER.reuse, 'natural: importance-weighted reuse of the kept episodes'),
    _p('exploration', 0.0, "exp3: uniform exploration gamma; ucb1: bonus width c; 0 = the method's default"),
    _p('surface_radius', _LEARNER.surface_radius, 'response-surface: size of the local lattice around the '
       'recommendation, in (0, 1]', range=(0.0, 1.0)),
    _p('surface_confidence', _LEARNER.surface_confidence, 'response-surface: z of the test that moves the '
       'recommendation off the best single controller (>= 0)', range=_POSITIVE),
    _p('surface_memory', _LEARNER.surface_memory, 'response-surface: episodes the surface is fitted on '
       '(>= one lattice pass)', range=(1, 1 << 31)),
    _p('gamma', _LEARNER.gamma, 'discount factor in (0, 1)', range=(0.0, 1.0)),
    _p('episode_length', 30, 'ticks per episode (lt), >= 1', range=(1, 1 << 31)),
    _p('dwell_ticks', 1, 'resample the controller only every k ticks (>= 1); applies from the next tick', True,
       (1, 1 << 31)),
    _p('seed', _LEARNER.seed, "the run's seed (selection and learner streams)"),
    _p('iterations', 0, 'updates before on_finish; 0 = run until shut down; checked at the next update', True,
       (0, 1 << 31)),
    _p('theta0', _LEARNER.theta0, 'initial weight of every controller'),
    _p('result_path', '', "JSON result written at the end; '' = none"),
    _p('checkpoint_path', '', "learner state written atomically after every update; '' = none"),
    _p('resume', False, 'continue from checkpoint_path'),
    _p('reset_timeout', 5.0, 's per reset attempt (> 0)', range=_POSITIVE),
    _p('reset_retries', 3, 'reset attempts after the first before the run ends with an error', range=(0, 1 << 31)),
    _p('command_limit', 0.0, 'commands with |value| above it are rejected when > 0; 0 = no limit; applies at once',
       True, _POSITIVE),
    _p('lock_topic', '', "std_msgs/Bool emergency lock; '' = none"),
    _p('lock_timeout', 0.0, 'dead-man: a lock topic silent this long locks, when > 0; 0 = off; applies at once',
       True, _POSITIVE),
    _p('plant_timeout', 5.0, 's without state, reward or reset answer: stop with exit code 3 (> 0)', range=_POSITIVE),
    _p('executor', 'events', 'rclpy executor: events or single'),
    _p('wait_for_observers', 0, 'start only when this many subscribers hear ~/selected (a recorder)',
       range=(0, 1 << 31)),
    _p('exclusive_inputs', True, 'an input with more than one publisher is a possible intrusion: ERROR, and (true) '
       'its commands are forwarded only while they come from one writer (a run of DDS sequence numbers; a '
       'restarted controller whose dead writer DDS still lists), never once two writers interleave'),
    _p('learning', True, 'update theta from episode returns; false: mix with the current theta (deploy)', True),
    _p('theta', None, 'initial theta, one per controller (unset: theta0 for every one)'),
    _p('on_finish', 'stop', 'after iterations: stop (the node exits) or freeze (keep mixing, learning off)'),
)
MIXER_DEFAULTS = {p.name: p.default for p in MIXER_PARAMETERS}
DYNAMIC_PARAMETERS = frozenset(p.name for p in MIXER_PARAMETERS if p.dynamic)
ON_FINISH = ('stop', 'freeze')
# Per input (twist_mux style), ``inputs.<name>.<key>``; the topic default is ``<name>/command``.
INPUT_DEFAULTS = {'timeout': 0.5}


@dataclass(frozen=True)
class InputConfig:
    """One base controller's input, twist_mux style: its command topic and freshness timeout (s)."""

    name: str
    topic: str
    timeout: float


@dataclass(frozen=True)
class MixerConfig:
    """The checked mixer settings (see :data:`MIXER_PARAMETERS` for each one's meaning).

    ``None`` is "not set": no iteration limit, no command limit, no lock topic or dead-man, no
    reset service, no result or checkpoint file.
    """

    controllers: tuple
    inputs: tuple
    learner: LearnerSettings = field(default_factory=LearnerSettings)
    command_type: str = MIXER_DEFAULTS['command_type']
    output_topic: str = MIXER_DEFAULTS['output_topic']
    state_topic: str = MIXER_DEFAULTS['state_topic']
    state_type: str = MIXER_DEFAULTS['state_type']
    reward_topic: str = MIXER_DEFAULTS['reward_topic']
    reward_type: str = MIXER_DEFAULTS['reward_type']
    terminated_topic: str | None = None
    admissible_topic: str | None = MIXER_DEFAULTS['admissible_topic']
    reset_service: str | None = MIXER_DEFAULTS['reset_service']
    reset_episode_service: str | None = MIXER_DEFAULTS['reset_episode_service']
    fleet_learner: str | None = None
    learner_timeout: float = MIXER_DEFAULTS['learner_timeout']
    mode: str = MIXER_DEFAULTS['mode']
    rate: float = MIXER_DEFAULTS['rate']
    episode_length: int = MIXER_DEFAULTS['episode_length']
    dwell_ticks: int = MIXER_DEFAULTS['dwell_ticks']
    iterations: int | None = None
    result_path: str | None = None
    checkpoint_path: str | None = None
    resume: bool = False
    reset_timeout: float = MIXER_DEFAULTS['reset_timeout']
    reset_retries: int = MIXER_DEFAULTS['reset_retries']
    command_limit: float | None = None
    lock_topic: str | None = None
    lock_timeout: float | None = None
    plant_timeout: float = MIXER_DEFAULTS['plant_timeout']
    executor: str = MIXER_DEFAULTS['executor']
    wait_for_observers: int = MIXER_DEFAULTS['wait_for_observers']
    learning: bool = True
    on_finish: str = 'stop'
    exclusive_inputs: bool = True

    @property
    def lockstep(self) -> bool:
        return self.mode == 'lockstep'

    @classmethod
    def from_params(cls, params: dict) -> 'MixerConfig':
        """Validate a flat parameter dict (ROS names; missing keys take their defaults)."""
        p = {**MIXER_DEFAULTS, **params}
        names = [n for n in list(p.get('controllers') or []) if n != '']
        if not names:
            raise ValueError("parameter 'controllers' must list at least one controller name, got []")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"parameter 'controllers' has duplicate names {dup}; names must be unique")
        for n in names:
            if not n.replace('_', 'a').isalnum() or n[0].isdigit():
                raise ValueError(f"parameter 'controllers': {n!r} is not a valid ROS name "
                                 '(letters, digits and _, not starting with a digit)')
        inputs = tuple(InputConfig(n, str(p.get(f'inputs.{n}.topic') or f'{n}/command'),
                                   _number(p, f'inputs.{n}.timeout', INPUT_DEFAULTS['timeout'], positive=True))
                       for n in names)
        mode = p['mode']
        if mode not in MODES:
            raise ValueError(f"parameter 'mode' must be one of {list(MODES)}, got {mode!r}")
        if p['estimator'] not in ROLLOUT_ESTIMATORS:
            raise ValueError(f"parameter 'estimator' must be one of {list(ROLLOUT_ESTIMATORS)} (a plant has no "
                             f"exact gradient oracle), got {p['estimator']!r}")
        for key in ('output_topic', 'state_topic', 'reward_topic', 'command_type'):
            if not str(p[key]).strip():
                raise ValueError(f'parameter {key!r} must not be empty')
        if p['executor'] not in ('events', 'single'):
            raise ValueError(f"parameter 'executor' must be 'events' or 'single', got {p['executor']!r}")
        if p['reward_type'] not in REWARD_TYPES:
            raise ValueError(f"parameter 'reward_type' must be one of {list(REWARD_TYPES)}, got {p['reward_type']!r}")
        if p['on_finish'] not in ON_FINISH:
            raise ValueError(f"parameter 'on_finish' must be one of {list(ON_FINISH)}, got {p['on_finish']!r}")
        if not isinstance(p['learning'], bool):
            raise ValueError(f"parameter 'learning' must be true or false, got {p['learning']!r}")
        command_limit = _number(p, 'command_limit', zero_ok=True)
        lock_timeout = _number(p, 'lock_timeout', zero_ok=True)
        iterations = _integer(p, 'iterations', zero_ok=True)
        cfg = cls(
            controllers=tuple(names), inputs=inputs, learner=learner_settings(p, len(names)),
            command_type=str(p['command_type']), output_topic=str(p['output_topic']),
            state_topic=str(p['state_topic']), state_type=str(p['state_type']),
            reward_topic=str(p['reward_topic']), reward_type=p['reward_type'],
            terminated_topic=str(p['terminated_topic']) or None,
            admissible_topic=str(p['admissible_topic']) or None, reset_service=str(p['reset_service']) or None,
            reset_episode_service=(str(p['reset_episode_service']) or None) if str(p['reset_service']) else None,
            fleet_learner=_fleet_learner(p['fleet_learner']),
            learner_timeout=_number(p, 'learner_timeout', positive=True),
            mode=mode, rate=_number(p, 'rate', positive=True),
            episode_length=_integer(p, 'episode_length'), dwell_ticks=_integer(p, 'dwell_ticks'),
            iterations=iterations or None,
            result_path=str(p['result_path']) or None, checkpoint_path=str(p['checkpoint_path']) or None,
            resume=bool(p['resume']),
            reset_timeout=_number(p, 'reset_timeout', positive=True),
            reset_retries=_integer(p, 'reset_retries', zero_ok=True),
            command_limit=command_limit or None, lock_topic=str(p['lock_topic']) or None,
            lock_timeout=lock_timeout or None, plant_timeout=_number(p, 'plant_timeout', positive=True),
            executor=str(p['executor']), wait_for_observers=_integer(p, 'wait_for_observers', zero_ok=True),
            learning=p['learning'], on_finish=p['on_finish'], exclusive_inputs=bool(p['exclusive_inputs']),
        )
        if cfg.fleet_learner and (cfg.resume or cfg.checkpoint_path):
            raise ValueError("a fleet group (parameter 'fleet_learner' set) keeps no learner state: "
                             "'checkpoint_path' and 'resume' belong to the learner node")
        if cfg.resume and not cfg.checkpoint_path:
            raise ValueError("parameter 'resume' is true but 'checkpoint_path' is empty")
        return cfg


#: The mixer parameters that configure its learner (:func:`learner_settings` reads them) plus the
#: run's length and files: what a fleet's learner node takes (improper_mixer.learner_node).
LEARNER_KEYS = ('controllers', 'estimator', 'learning_rate', 'runs', 'rollouts', 'alpha', 'rescale', 'episodes',
                'step_size', 'natural_episodes', 'window', 'max_kl', 'momentum', 'reuse', 'exploration',
                'surface_radius', 'surface_confidence', 'surface_memory', 'gamma', 'episode_length', 'dwell_ticks',
                'seed', 'iterations', 'theta0', 'theta', 'result_path', 'checkpoint_path', 'resume')


#: The fleet learner node's own parameters (beside :data:`LEARNER_KEYS`), checked by
#: :func:`fleet_learner_settings`.
FLEET_LEARNER_PARAMETERS = (
    _p('group_timeout', GROUP_TIMEOUT_S, "s without a group's status after which its plan goes to another group (> 0)",
       range=_POSITIVE),
    _p('wait_for_groups', 0, 'hand out the first plan once this many groups ask for work (0: at once)',
       range=(0, 1 << 31)),
    _p('wait_for_observers', 0, 'hand out plans only once this many subscribers besides a group hear ~/plans '
       '(a recorder)', range=(0, 1 << 31)),
)


def fleet_learner_settings(params: dict) -> tuple:
    """(group_timeout, wait_for_groups, wait_for_observers) of the learner node's parameters, checked."""
    p = {**{spec.name: spec.default for spec in FLEET_LEARNER_PARAMETERS}, **params}
    return (_number(p, 'group_timeout', positive=True), _integer(p, 'wait_for_groups', zero_ok=True),
            _integer(p, 'wait_for_observers', zero_ok=True))


def learner_settings(params: dict, n_controllers: int | None = None) -> LearnerSettings:
    """The learner settings of a flat mixer parameter dict (missing keys: their defaults).
    A ``theta`` list must hold one finite number per controller (``n_controllers``)."""
    p = {**MIXER_DEFAULTS, **params}
    theta0 = _number(p, 'theta0')
    if p.get('theta') is not None and len(p['theta']):
        theta = p['theta']
        if isinstance(theta, (str, bytes)) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                        and math.isfinite(x) for x in theta):
            raise ValueError(f"parameter 'theta' must be a list of finite numbers, got {theta!r}")
        if n_controllers is not None and len(theta) != n_controllers:
            raise ValueError(f"parameter 'theta' must hold one number per controller ({n_controllers}), "
                             f'got {len(theta)}')
        theta0 = tuple(float(x) for x in theta)
    gamma = _number(p, 'gamma')
    if not (0.0 < gamma < 1.0):
        raise ValueError(f"parameter 'gamma' must lie in (0, 1), got {gamma}")
    seed = _integer(p, 'seed', zero_ok=True, what='a non-negative integer')
    alpha = _number(p, 'alpha', zero_ok=True)
    rescale = _number(p, 'rescale', zero_ok=True)
    momentum = _number(p, 'momentum', zero_ok=True)
    if momentum >= 1.0:
        raise ValueError(f"parameter 'momentum' must lie in [0, 1), got {momentum}")
    if not isinstance(p['reuse'], bool):
        raise ValueError(f"parameter 'reuse' must be true or false, got {p['reuse']!r}")
    max_kl = _number(p, 'max_kl', zero_ok=True)
    exploration = _number(p, 'exploration', zero_ok=True)
    surface_radius = _number(p, 'surface_radius', positive=True)
    if surface_radius > 1.0:
        raise ValueError(f"parameter 'surface_radius' must lie in (0, 1], got {surface_radius}")
    return LearnerSettings(
        surface_radius=surface_radius, surface_confidence=_number(p, 'surface_confidence', zero_ok=True),
        surface_memory=_integer(p, 'surface_memory'),
        step_size=_number(p, 'step_size', positive=True), natural_episodes=_integer(p, 'natural_episodes'),
        window=_integer(p, 'window', zero_ok=True), max_kl=max_kl or None, momentum=momentum,
        reuse=p['reuse'], exploration=exploration or None,
        estimator=str(p['estimator']), learning_rate=_number(p, 'learning_rate', positive=True),
        gamma=gamma, seed=seed, runs=_integer(p, 'runs'), rollouts=_integer(p, 'rollouts'),
        alpha=alpha or None, rescale=rescale or None, episodes=_integer(p, 'episodes'),
        theta0=theta0)


def _fleet_learner(value) -> str | None:
    name = str(value).strip()
    if not name:
        return None
    if not name.startswith('/') or name.endswith('/') or '//' in name or \
            not all(part.replace('_', 'a').isalnum() and not part[0].isdigit() for part in name[1:].split('/')):
        raise ValueError(f"parameter 'fleet_learner' must be a fully qualified node name such as "
                         f"/queues_equal/learner, got {value!r}")
    return name


def _number(p: dict, key: str, default=None, *, positive=False, zero_ok=False) -> float:
    """A finite float; ``positive``: > 0; ``zero_ok``: >= 0. Refused naming the parameter."""
    raw = p.get(key, default)
    try:
        if isinstance(raw, bool):
            raise TypeError
        v = float(raw)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f'parameter {key!r} must be a number, got {raw!r}') from None
    if not math.isfinite(v):
        raise ValueError(f'parameter {key!r} must be finite, got {v}')
    if positive and v <= 0:
        raise ValueError(f'parameter {key!r} must be > 0, got {v}')
    if zero_ok and v < 0:
        extra = ' (0 means not set)' if key in MIXER_DEFAULTS and MIXER_DEFAULTS[key] == 0 else ''
        raise ValueError(f'parameter {key!r} must be >= 0{extra}, got {v}')
    return v


def _integer(p: dict, key: str, *, zero_ok=False, what=None) -> int:
    """A whole number > 0 (>= 0 with ``zero_ok``). Refused naming the parameter."""
    raw = p.get(key)
    try:
        if isinstance(raw, bool):
            raise TypeError
        v = int(raw)
        if float(raw) != v:
            raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f'parameter {key!r} must be {what or "an integer"}, got {raw!r}') from None
    if v < 0 or (v == 0 and not zero_ok):
        raise ValueError(f'parameter {key!r} must be {what or (">= 0" if zero_ok else "> 0")}, got {v}')
    return v
