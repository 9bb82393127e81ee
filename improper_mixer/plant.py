"""Interfaces between the learner's rollouts and a plant model (no ROS here).

A plant is a *batch* of independent environments stepped together. Its randomness comes in as
arrays of uniform doubles (see :mod:`improper_mixer.streams`): ``start_noise_dim`` of them per
episode start and ``step_noise_dim`` per step, so the same numbers can be replayed by a
simulator node one tick at a time.

A base controller is a deterministic map from a batch of states to a batch of actions. Stochastic
controllers (the finite MDPs' K(s, a)) return the action *distribution*; the plant then draws the
action with its own step noise, which keeps every random draw inside one stream.
"""
from __future__ import annotations

from typing import Protocol, Sequence, runtime_checkable

import numpy as np

__all__ = ['BatchPlant', 'Controller', 'noise_stride', 'check_controllers']


@runtime_checkable
class BatchPlant(Protocol):
    """A batch of environments with explicit noise.

    Attributes
    ----------
    state_dim, action_dim : int
        Sizes of one environment's state and action vectors.
    start_noise_dim, step_noise_dim : int
        Uniform doubles consumed by :meth:`reset` (per env) and :meth:`step` (per env and step).
    state_names : sequence of str
        Names of the state entries (used for messages and plots).
    neutral_action : ndarray, shape (action_dim,)
        The action applied when no controller may act (the mixer's default safe command).
    """

    state_dim: int
    action_dim: int
    start_noise_dim: int
    step_noise_dim: int
    state_names: Sequence[str]
    neutral_action: np.ndarray

    def reset(self, noise: np.ndarray, episodes: np.ndarray | None = None) -> np.ndarray:
        """Start len(noise) episodes; ``noise`` has shape (B, start_noise_dim). Returns states (B, state_dim).

        ``episodes`` gives each environment's global episode index, for plants whose parameters
        follow a schedule over episodes (the non-stationary queues).
        """

    def step(self, actions: np.ndarray, noise: np.ndarray):
        """Apply actions (B, action_dim); ``noise`` has shape (B, step_noise_dim).

        Returns ``(states, rewards, terminated)`` with shapes (B, state_dim), (B,), (B,).
        ``rewards`` is the reward of the transition just taken.
        """

    # Optional: ``compiled_ticks(controllers)`` -> a compiled loop over all ticks of a rollout, or
    # None. Offered by plants that never terminate, for the controller classes they know
    # (sim_nodes.queues, sim_nodes.path_graph); see improper_mixer.compiled for the contract.


@runtime_checkable
class Controller(Protocol):
    """A base controller: ``act(states (B, state_dim)) -> actions (B, action_dim)``."""

    name: str

    def act(self, states: np.ndarray) -> np.ndarray: ...


def noise_stride(plant: BatchPlant, episode_length: int) -> int:
    """Doubles one episode of at most ``episode_length`` steps draws from the plant stream."""
    return int(plant.start_noise_dim + episode_length * plant.step_noise_dim)


def check_controllers(controllers, plant: BatchPlant | None = None) -> list:
    """Validate a controller list: non-empty, unique names, each with an ``act`` method."""
    controllers = list(controllers)
    if not controllers:
        raise ValueError('controllers must name at least one base controller, got an empty list')
    names = [getattr(c, 'name', None) for c in controllers]
    if any(not isinstance(n, str) or not n for n in names):
        raise ValueError(f'every controller needs a non-empty string name, got {names}')
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f'controller names must be unique, duplicated: {dup}')
    for c in controllers:
        if not callable(getattr(c, 'act', None)):
            raise ValueError(f'controller {c.name!r} has no act(states) method')
    return controllers
