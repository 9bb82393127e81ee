"""The mixer's logic without ROS: validated configuration and the per-episode player.

:class:`MixerConfig` turns the node's parameters into a checked configuration (one clear
``ValueError`` per bad parameter, naming it and the allowed values). :class:`EpisodePlayer` plays
one episode of a :class:`~improper_mixer.learners.RolloutPlan` a tick at a time: it draws the
tick's uniform from the selection stream, picks the controller (inverse CDF, as the offline
rollouts do), accumulates the discounted return with the same float operations as
:func:`improper_mixer.rollout.accumulate_return`, and hands the finished episode to the learner.
The mixer node only moves messages in and out of it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .estimators import ESTIMATORS
from .policy import cumulative, sample_index
from .rollout import accumulate_return
from .streams import SELECTION, EpisodeStream

__all__ = ['MixerConfig', 'InputConfig', 'EpisodePlayer', 'command_values', 'command_is_valid',
           'numbers_are_valid']

MODES = ('lockstep', 'realtime')


@dataclass(frozen=True)
class InputConfig:
    """One base controller's input, twist_mux style: its command topic and freshness timeout."""

    name: str
    topic: str
    timeout: float


@dataclass
class MixerConfig:
    controllers: list
    inputs: list
    command_type: str
    output_topic: str
    state_topic: str
    state_type: str
    reward_topic: str
    reset_service: str
    mode: str
    rate: float
    estimator: str
    learning_rate: float
    runs: int
    rollouts: int
    alpha: float
    rescale: float
    episodes: int
    gamma: float
    episode_length: int
    dwell_ticks: int
    seed: int
    iterations: int
    theta0: float
    result_path: str = ''
    checkpoint_path: str = ''
    resume: bool = False
    reset_timeout: float = 5.0
    reset_retries: int = 3
    command_limit: float = math.inf
    lock_topic: str = ''
    lock_timeout: float = 0.0
    plant_timeout: float = 5.0
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_params(cls, params: dict) -> 'MixerConfig':
        """Validate a flat parameter dict (as declared by the node) into a config."""
        p = dict(params)
        names = list(p.get('controllers') or [])
        names = [n for n in names if n != '']
        if not names:
            raise ValueError("parameter 'controllers' must list at least one controller name, got []")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"parameter 'controllers' has duplicate names {dup}; names must be unique")
        for n in names:
            if not n.replace('_', 'a').isalnum() or n[0].isdigit():
                raise ValueError(f"parameter 'controllers': {n!r} is not a valid ROS name "
                                 '(letters, digits and _, not starting with a digit)')
        inputs = []
        for n in names:
            topic = p.get(f'inputs.{n}.topic') or f'{n}/command'
            timeout = float(p.get(f'inputs.{n}.timeout', 0.5))
            if not (timeout > 0 and math.isfinite(timeout)):
                raise ValueError(f"parameter 'inputs.{n}.timeout' must be a positive number of seconds, got {timeout}")
            inputs.append(InputConfig(n, topic, timeout))
        mode = p.get('mode', 'lockstep')
        if mode not in MODES:
            raise ValueError(f"parameter 'mode' must be one of {list(MODES)}, got {mode!r}")
        est = p.get('estimator', 'paper')
        if est not in ESTIMATORS or est == 'exact':
            allowed = [e for e in ESTIMATORS if e != 'exact']
            raise ValueError(f"parameter 'estimator' must be one of {allowed} (a plant has no exact "
                             f'gradient oracle), got {est!r}')

        def positive(key, kind=float, allow_zero=False):
            raw = p.get(key)
            try:
                v = kind(raw)
                if kind is int and float(raw) != v:
                    raise ValueError
            except (TypeError, ValueError, OverflowError):
                what = 'an integer' if kind is int else 'a number'
                raise ValueError(f'parameter {key!r} must be {what}, got {raw!r}') from None
            if kind is float and not math.isfinite(v):
                raise ValueError(f'parameter {key!r} must be finite, got {v}')
            if v < 0 or (v == 0 and not allow_zero):
                bound = '>= 0' if allow_zero else '> 0'
                raise ValueError(f'parameter {key!r} must be {bound}, got {v}')
            return v

        def finite(key, default):
            try:
                v = float(p.get(key, default))
            except (TypeError, ValueError):
                v = math.nan
            if not math.isfinite(v):
                raise ValueError(f'parameter {key!r} must be a finite number, got {p.get(key)!r}')
            return v

        def command_limit():
            v = finite('command_limit', 0.0)
            if v < 0:
                raise ValueError(f"parameter 'command_limit' must be > 0 (0 means no limit), got {v}")
            return v or math.inf

        gamma = float(p.get('gamma', 0.9))
        if not (0.0 < gamma < 1.0):
            raise ValueError(f"parameter 'gamma' must lie in (0, 1), got {gamma}")
        seed = int(p.get('seed', 0))
        if seed < 0:
            raise ValueError(f"parameter 'seed' must be a non-negative integer, got {seed}")
        for key in ('output_topic', 'state_topic', 'reward_topic', 'command_type'):
            if not str(p.get(key, '')).strip():
                raise ValueError(f'parameter {key!r} must not be empty')
        cfg = cls(
            controllers=names, inputs=inputs, command_type=str(p['command_type']),
            output_topic=str(p['output_topic']), state_topic=str(p['state_topic']),
            state_type=str(p.get('state_type', 'sensor_msgs/msg/JointState')),
            reward_topic=str(p['reward_topic']), reset_service=str(p.get('reset_service', '')),
            mode=mode, rate=positive('rate'), estimator=est,
            learning_rate=positive('learning_rate'), runs=positive('runs', int),
            rollouts=positive('rollouts', int), alpha=positive('alpha', allow_zero=True),
            rescale=positive('rescale', allow_zero=True), episodes=positive('episodes', int),
            gamma=gamma, episode_length=positive('episode_length', int),
            dwell_ticks=positive('dwell_ticks', int), seed=seed,
            iterations=positive('iterations', int, allow_zero=True), theta0=finite('theta0', 1.0),
            result_path=str(p.get('result_path', '')), checkpoint_path=str(p.get('checkpoint_path', '')),
            resume=bool(p.get('resume', False)),
            reset_timeout=positive('reset_timeout'), reset_retries=positive('reset_retries', int, allow_zero=True),
            command_limit=command_limit(),
            lock_topic=str(p.get('lock_topic', '')),
            lock_timeout=positive('lock_timeout', allow_zero=True) if 'lock_timeout' in p else 0.0,
            plant_timeout=positive('plant_timeout') if 'plant_timeout' in p else 5.0,
        )
        if cfg.resume and not cfg.checkpoint_path:
            raise ValueError("parameter 'resume' is true but 'checkpoint_path' is empty")
        return cfg

    def learner_params(self) -> dict:
        """The subset :func:`improper_mixer.scenarios.learner_from_params` reads."""
        return {k: getattr(self, k) for k in ('estimator', 'gamma', 'learning_rate', 'seed', 'runs',
                                              'rollouts', 'alpha', 'rescale', 'episodes', 'theta0')}


def command_values(msg) -> list:
    """The numbers a command carries, for validation: every float field, arrays flattened."""
    values = []
    stack = [msg]
    while stack:
        m = stack.pop()
        for name in getattr(m, '__slots__', ()):
            v = getattr(m, name)
            if isinstance(v, float):
                values.append(v)
            elif isinstance(v, (list, tuple, np.ndarray)) or type(v).__name__ == 'array':
                for x in v:
                    if isinstance(x, (float, int, np.floating, np.integer)) and not isinstance(x, bool):
                        values.append(float(x))
                    elif hasattr(x, '__slots__'):  # a sequence of messages (PoseArray.poses, ...)
                        stack.append(x)
            elif hasattr(v, '__slots__') and name != '_header':
                stack.append(v)
    return values


def command_is_valid(msg, limit: float = math.inf) -> tuple:
    """(ok, reason): a command is forwarded only if every number is finite and within +-limit."""
    return numbers_are_valid(command_values(msg), limit)


def numbers_are_valid(values, limit: float = math.inf) -> tuple:
    """(ok, reason) of a command's numbers (:func:`command_values`, or read from its bytes by
    :data:`improper_mixer.cdr.NUMBER_READERS`): ok if every one is finite and within +-limit."""
    for v in values:
        if not math.isfinite(v):
            return False, f'non-finite value {v}'
        if abs(v) > limit:
            return False, f'value {v} beyond the limit {limit}'
    return True, ''


class EpisodePlayer:
    """Plays one episode a tick at a time, exactly as :func:`improper_mixer.rollout.rollout` does.

    Parameters
    ----------
    n_controllers, episode_length, gamma, seed, dwell_ticks : see :class:`MixerConfig`.
    """

    def __init__(self, n_controllers: int, episode_length: int, gamma: float, seed: int,
                 dwell_ticks: int = 1, trial: int = 0):
        self.m = int(n_controllers)
        self.T = int(episode_length)
        self.gamma = float(gamma)
        self.dwell = int(dwell_ticks)
        self.stream = EpisodeStream(seed, SELECTION, self.T, trial)
        self.plan = None

    def begin(self, plan) -> None:
        self.plan = plan
        self.stream.start(plan.noise_key)
        self.cdf = cumulative(plan.probabilities)
        self.t = 0
        self.ret = 0.0
        self.discount = 1.0
        self.current = -1
        self.rewards = np.zeros(self.T)
        self.selections = np.full(self.T, -1, dtype=np.int64)
        self.sampled = np.zeros(self.T, dtype=bool)
        self.available = np.ones((self.T, self.m), dtype=bool)
        self.done = False
        self.terminated = False
        # The episode's selection uniforms, drawn a block of T at a time (the same numbers, bit for
        # bit, as one draw per tick) with the controller each picks from the unmasked CDF: one
        # vectorised sample_index per block instead of numpy calls on every tick.
        self._uniforms = []
        self._picks = []
        self._used = 0        # uniforms used: select() takes the next one
        self._pick = None     # the unmasked pick of this tick's uniform (None once u is rescaled)
        self._drawn = None    # the CDF this tick's fresh draw came from (None: no fresh draw)

    def _draw_block(self) -> None:
        block = self.stream.draw(self.T)
        self._uniforms += block.tolist()
        # sample_index is elementwise over a batch of uniforms: the same pick as u by u
        self._picks += sample_index(self.cdf, block).tolist()

    def select(self, available=None) -> int:
        """The controller for this tick; ``available`` masks controllers with no fresh command
        (None: every controller is available).

        One uniform is drawn every tick (so the stream stays aligned with the offline blocks). A
        controller is drawn afresh every ``dwell_ticks`` ticks, or earlier when the held one is
        unavailable; with a mask the draw uses softmax renormalised over the available
        controllers. Returns -1 when none is available (the node then sends its safe command).
        """
        k = self._used
        if k == len(self._uniforms):
            self._draw_block()
        self._used = k + 1
        self.u = self._uniforms[k]
        self._pick = self._picks[k]
        self._drawn = None
        return self._choose(available, (self.t % self.dwell == 0) or self.current < 0)

    def reselect(self, available) -> int:
        """Redraw this tick's controller among ``available`` (its pick turned out unusable).

        No new uniform is drawn (the stream stays aligned with the offline blocks). If this
        tick's pick was itself a fresh draw from the interval [lo, hi) of the CDF, the redraw uses
        (u - lo) / (hi - lo): given that pick, that is again uniform on [0, 1), so the redraw
        follows softmax renormalised over ``available`` exactly (reusing u as it is would tie the
        redraw to the CDF neighbour of the unusable controller).
        """
        if self._drawn is not None:
            cdf, c, u = self._drawn, self.current, self.u
            # the CDF interval the draw came from (the last index with positive probability owns
            # everything up to 1, see sample_index)
            lo = float(cdf[c - 1]) if c > 0 else 0.0
            hi = float(cdf[c]) if u < cdf[c] else 1.0
            if hi > lo:
                self.u = min(max((u - lo) / (hi - lo), 0.0), math.nextafter(1.0, 0.0))
                self._pick = None
        self._drawn = None
        return self._choose(available, True)

    def _choose(self, available, due: bool) -> int:
        u, t = self.u, self.t
        if available is None:
            everyone = True
            self.available[t] = True
        else:
            avail = np.asarray(available, dtype=bool)
            self.available[t] = avail
            if not avail.any():
                self.current = -1
                self.selections[t] = -1
                return -1
            everyone = bool(avail.all())
        if due or not (everyone or avail[self.current]):  # a fresh draw
            if everyone:
                cdf = self.cdf
                self.current = self._pick if self._pick is not None else int(sample_index(cdf, u))
            else:
                q = self.plan.probabilities * avail
                cdf = cumulative(q / q.sum())
                self.current = int(sample_index(cdf, u))
            self.sampled[t] = True
            self._drawn = cdf
        self.selections[t] = self.current
        return self.current

    def record(self, reward: float, terminated: bool = False) -> bool:
        """Account the reward of this tick's transition; True when the episode is over."""
        reward = float(reward)
        if not math.isfinite(reward):
            raise ValueError(f'reward must be finite, got {reward}')
        self.ret, self.discount = accumulate_return(self.ret, self.discount, reward, self.gamma)
        self.rewards[self.t] = reward
        self.t += 1
        self.terminated = bool(terminated)
        self.done = self.terminated or self.t >= self.T
        return self.done

    def tell(self, learner):
        """Give the finished episode to the learner; returns its update record (or None)."""
        masked = not self.available[:self.t].all()
        return learner.tell([self.ret], selections=self.selections[None], rewards=self.rewards[None],
                            sampled=self.sampled[None],
                            available=self.available[None] if masked else None)
