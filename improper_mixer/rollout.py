"""Offline rollouts of the improper policy over a batch of plants, at numpy speed.

:func:`rollout` plays B episodes at once: each tick it draws a controller per episode from its
mixture (inverse CDF of a uniform from the selection stream), applies that controller's action,
steps the plant and accumulates the discounted return. :class:`OfflineRunner` drives one or more
learners (one per trial) through iterations, laying every trial's episodes side by side in one
batch. The random numbers come from :mod:`improper_mixer.streams` blocks so that a lockstep ROS
graph, which replays the same blocks one tick at a time, reproduces these runs exactly. Where
numba is installed, the controller draws, the returns and (for the queueing plants) the tick loop
itself run compiled, with the same results bit for bit (:mod:`improper_mixer.compiled`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import compiled
# the same-float rules (one draw rule, one return rule) live next to their compiled twins
from .compiled import accumulate_return, sample_index
from .learners import ask_together, tell_together
from .plant import BatchPlant, check_controllers, noise_stride
from .policy import cumulative
from .streams import PLANT, SELECTION, BlockStream

__all__ = ['EpisodeBatch', 'rollout', 'OfflineRunner', 'accumulate_return', 'discounted_returns',
           'draw_controllers']


@dataclass
class EpisodeBatch:
    """Results of B episodes of at most T ticks."""

    returns: np.ndarray      # (B,) discounted returns
    rewards: np.ndarray      # (B, T) per-tick rewards, 0 after the episode ended
    selections: np.ndarray   # (B, T) controller applied at each tick, -1 after the end
    sampled: np.ndarray      # (B, T) True where the controller was drawn afresh
    lengths: np.ndarray      # (B,) ticks played
    terminated: np.ndarray   # (B,) ended in a terminal state before T ticks

    @property
    def steps(self) -> int:
        return int(self.lengths.sum())


def rollout(plant: BatchPlant, controllers, probabilities, episode_length: int, gamma: float,
            plant_noise, selection_uniforms, dwell_ticks: int = 1, episodes=None) -> EpisodeBatch:
    """Play B episodes of the improper policy.

    Parameters
    ----------
    plant : BatchPlant
    controllers : sequence of Controller, length M
    probabilities : array_like, shape (B, M)
        Each episode's mixture over the controllers.
    episode_length : int
        T, ticks per episode (an episode ends earlier at a terminal state).
    gamma : float
        Discount factor.
    plant_noise : array_like, shape (B, start_noise_dim + T * step_noise_dim)
    selection_uniforms : array_like, shape (B, T)
    dwell_ticks : int
        Draw a controller only every ``dwell_ticks`` ticks and hold it in between (the paper's
        closing suggestion of switching less often than every round).
    episodes : array_like of int, optional
        Global episode indices (for plants with schedules).
    """
    probabilities = np.atleast_2d(np.asarray(probabilities, dtype=np.float64))
    b, m = probabilities.shape
    if len(controllers) != m:
        raise ValueError(f'{len(controllers)} controllers but probabilities have {m} columns')
    if episode_length < 1:
        raise ValueError(f'episode_length must be >= 1, got {episode_length}')
    if dwell_ticks < 1:
        raise ValueError(f'dwell_ticks must be >= 1, got {dwell_ticks}')
    plant_noise = np.asarray(plant_noise, dtype=np.float64)
    if plant_noise.shape != (b, noise_stride(plant, episode_length)):
        raise ValueError(f'plant_noise must have shape {(b, noise_stride(plant, episode_length))}, '
                         f'got {plant_noise.shape}')
    selection_uniforms = np.asarray(selection_uniforms, dtype=np.float64)
    d0, d = plant.start_noise_dim, plant.step_noise_dim

    states = plant.reset(plant_noise[:, :d0], episodes)
    cdf = cumulative(probabilities)
    # Every controller draw of the episode at once: each uniform is compared with its own
    # episode's table (sample_index's rule), so drawing all ticks in one call gives the same
    # indices as one call per tick (the mixer node uses them one tick at a time, from the same
    # uniforms).
    draw_uniforms = selection_uniforms[:, ::dwell_ticks]  # a view: the uniforms of the draw ticks
    drawn = draw_controllers(cdf, draw_uniforms)  # (B, draws)
    # The loop does only what needs the previous tick: act, select, step. Everything that can be
    # derived afterwards (who was still playing, masked rewards, the discounted return,
    # selections) is computed once from the records and the tick each episode ended at.
    rewards = np.zeros((episode_length, b))          # tick-major: contiguous row writes
    # A plant with a compiled loop for these controllers plays all T ticks in one call, with the
    # same operations per row as act and step (improper_mixer.compiled); otherwise numpy does.
    compiled_ticks = getattr(plant, 'compiled_ticks', None)
    ticks = compiled_ticks(controllers) if compiled_ticks is not None else None
    if ticks is not None:
        # each episode's noise as it lies in the stream, (B, T, d): a compiled loop reads it in place
        ticks(plant_noise[:, d0:].reshape(b, episode_length, d), np.ascontiguousarray(drawn, dtype=np.int64),
              dwell_ticks, rewards)
        ended_at, any_ended = np.full(b, episode_length - 1), False  # such plants never terminate
    else:
        step_noise = _tick_major(plant_noise[:, d0:], episode_length, d)
        ended_at, any_ended = _numpy_ticks(plant, controllers, states, step_noise, drawn, dwell_ticks, rewards)
    lengths = ended_at + 1
    draw_tick = np.arange(episode_length) % dwell_ticks == 0
    selections = drawn if dwell_ticks == 1 else np.repeat(drawn, dwell_ticks, axis=1)[:, :episode_length]
    if any_ended:
        # playing[t, i]: episode i had not ended before tick t (its tick-t reward and draw count)
        playing = np.arange(episode_length)[:, None] < lengths
        np.copyto(rewards, 0.0, where=~playing)          # whatever the plant returned after the end
        selections = np.where(playing.T, selections, -1)
        sampled = playing.T & draw_tick
    else:
        sampled = np.broadcast_to(draw_tick, (b, episode_length)).copy()
    ret = discounted_returns(rewards, gamma)
    # rewards as a (B, T) view of the tick-major record (Fortran-ordered; indexing copies as usual)
    return EpisodeBatch(ret, rewards.T, selections, sampled, lengths, lengths < episode_length)


def draw_controllers(cdf, uniforms) -> np.ndarray:
    """Controller indices (B, K) int64 for uniforms (B, K), each row against its own table cdf (B, M).

    :func:`improper_mixer.compiled.sample_index` of ``cdf[:, None, :]`` and ``uniforms``. With numba
    a compiled loop applies the same rule, uniform by uniform (count the entries of cdf[:-1] that
    are <= u; a u >= cdf[-1], possible only by rounding, goes to the last index of positive
    probability), instead of M broadcast comparisons over the whole batch.
    """
    if compiled.available():
        return compiled.njit(compiled.draw_controllers_loop)(np.ascontiguousarray(cdf, dtype=np.float64),
                                                     np.asarray(uniforms, dtype=np.float64))
    return sample_index(cdf[:, None, :], uniforms)


def _numpy_ticks(plant, controllers, states, step_noise, drawn, dwell_ticks: int, rewards):
    """The tick loop of :func:`rollout` in numpy: fills ``rewards`` (T, B) and returns
    ``(ended_at, any_ended)``, the last tick each episode played and whether any ended early."""
    episode_length, b = rewards.shape
    m = len(controllers)
    alive = np.ones(b, dtype=bool)
    ended_at = np.full(b, episode_length - 1)        # last tick played, for those that ended early
    any_ended = False
    groups = None
    first_masks = None  # m == 2: where the first controller applies, for every draw
    if m >= 3:
        # each draw's controller as a small integer (the stable argsort below is then a radix
        # sort) and the bounds of each controller's rows, for every draw at once
        draws = drawn.shape[1]
        chosen_by_draw = np.ascontiguousarray(drawn.T).astype(np.uint8 if m <= 255 else np.int64)
        counts = np.bincount((np.arange(draws)[:, None] * m + chosen_by_draw).ravel(), minlength=draws * m)
        bounds_by_draw = np.zeros((draws, m + 1), dtype=np.int64)
        np.cumsum(counts.reshape(draws, m), axis=1, out=bounds_by_draw[:, 1:])
        bounds_by_draw = bounds_by_draw.tolist()
        row_numbers = np.arange(b)
    for t in range(episode_length):
        if t % dwell_ticks == 0:
            groups = None  # a new draw: regroup the rows (m >= 3)
        if m == 1:
            action = controllers[0].act(states)
        elif m == 2:
            # Both controllers on the whole batch, then each row takes its chosen one's action
            # (a selection: the values are copied unchanged, as stacking and indexing did).
            a0, a1 = controllers[0].act(states), controllers[1].act(states)
            shape = np.shape(a0)
            if np.shape(a1) != shape:
                raise ValueError(f'controllers returned actions of shapes {shape} and {np.shape(a1)}')
            if first_masks is None or first_masks.shape[1:] != shape:
                # Every draw's mask in one call, each in the action's shape and contiguous:
                # np.where with a broadcast (B, 1) mask costs several times one with a full
                # mask, and one repeat for all draws costs less than one per draw.
                first_masks = np.repeat(np.ascontiguousarray(drawn.T == 0), math.prod(shape[1:]),
                                        axis=1).reshape((drawn.shape[1],) + shape)
            action = np.where(first_masks[t // dwell_ticks], a0, a1)
        else:
            # Three or more: each controller acts only on the rows that apply it. A controller's
            # row does not depend on the batch it is computed in (the Controller protocol of
            # plant.py), so these are the same actions as computing every controller on the whole
            # batch and picking, at a fraction of the cost of the expensive ones.
            if groups is None:
                # rows grouped by controller: one stable sort, cheaper than M flatnonzero calls;
                # inverse maps the concatenated outputs back to rows
                order = np.argsort(chosen_by_draw[t // dwell_ticks], kind='stable')
                bounds = bounds_by_draw[t // dwell_ticks]
                groups = [(k, bounds[k], bounds[k + 1]) for k in range(m) if bounds[k + 1] > bounds[k]]
                inverse = np.empty(b, dtype=np.intp)
                inverse[order] = row_numbers
            if len(groups) <= 1:
                action = controllers[groups[0][0] if groups else 0].act(states)
            else:
                # the states gathered once in controller order (ndarray.take: the same gather as
                # fancy indexing at a fraction of the call cost); each controller acts on its
                # contiguous slice
                grouped = np.asarray(states).take(order, axis=0)
                parts = [controllers[k].act(grouped[lo:hi]) for k, lo, hi in groups]
                shapes = {np.shape(a)[1:] for a in parts}
                if len(shapes) != 1:
                    raise ValueError(f'controllers returned actions of different shapes {sorted(shapes)}')
                action = np.concatenate(parts).take(inverse, axis=0)
        states, r, term = plant.step(action, step_noise[t])
        rewards[t] = r
        term = np.asarray(term, dtype=bool)
        if term.any():
            ended_now = term & alive
            ended_at[ended_now] = t
            any_ended = True
            alive &= ~term
            if not alive.any():
                break
    return ended_at, any_ended


def _tick_major(step_noise, episode_length: int, d: int) -> np.ndarray:
    """Episode-major step noise (B, T * d) as T per-tick blocks (T, B, d) of the same numbers.

    The streams lay each episode's noise out tick after tick (what a simulator node reads one
    tick at a time), so a tick's (B, d) slice of the batch is strided: a row every stride
    doubles. Plants compare those slices against their rates several times per step, and on
    strided memory that costs about ten times the contiguous case. When one tick's noise is a
    single 8- or 16-byte item (d = 1 or 2: the queues), the whole batch is reordered by one
    two-dimensional transposing copy, which numpy does at memory speed; wider ticks would need a
    three-dimensional copy that costs more than the strided reads it saves, so they stay views.
    """
    b = step_noise.shape[0]
    if d in (1, 2) and step_noise.strides[-1] == 8:
        item = np.float64 if d == 1 else np.complex128
        per_tick = np.ascontiguousarray(step_noise.view(item).T)  # (T, B) items: one tick each
        return per_tick.view(np.float64).reshape(episode_length, b, d)
    return step_noise.reshape(b, episode_length, d).transpose(1, 0, 2)


def discounted_returns(rewards, gamma: float) -> np.ndarray:
    """sum_t gamma^t r_t of tick-major rewards (T, B), tick by tick with :func:`accumulate_return`.

    The same calls, in the same order, as the mixer node's per-tick loop: the same floats. With
    numba (:mod:`improper_mixer.compiled`) a (T, B) batch is summed by a compiled loop doing the
    same two operations per tick and episode; 2 T numpy calls cost more than the arithmetic.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    if rewards.ndim == 2 and compiled.available():
        return compiled.njit(compiled.discounted_returns_loop)(rewards, float(gamma))
    ret = np.zeros(rewards.shape[1:])
    discount = 1.0
    for row in rewards:
        ret, discount = accumulate_return(ret, discount, row, gamma)
    return ret


class OfflineRunner:
    """Drives learners (one per trial) through iterations of batched rollouts.

    Parameters
    ----------
    plant : BatchPlant
        A plant object; its batch size follows the noise arrays it is given.
    controllers : sequence of Controller
    episode_length, gamma, dwell_ticks : see :func:`rollout`
    seed : int
        The run's seed: trial t uses streams ``(seed, t)``.
    common_random_numbers : bool
        If True, episodes with the same noise key also share the plant's noise block (only
        possible offline; a ROS simulator draws block k for its k-th reset). If False, the plant
        block is the global episode index, exactly as a lockstep simulator node draws it.
    """

    def __init__(self, plant: BatchPlant, controllers, episode_length: int, gamma: float, seed: int = 0,
                 n_trials: int = 1, dwell_ticks: int = 1, common_random_numbers: bool = False):
        self.plant = plant
        self.controllers = check_controllers(controllers)
        self.episode_length = int(episode_length)
        self.gamma = float(gamma)
        self.dwell_ticks = int(dwell_ticks)
        self.common_random_numbers = bool(common_random_numbers)
        stride = noise_stride(plant, self.episode_length)
        self.plant_streams = [BlockStream(seed, PLANT, stride, t) for t in range(n_trials)]
        self.selection_streams = [BlockStream(seed, SELECTION, self.episode_length, t) for t in range(n_trials)]
        self.episodes_done = np.zeros(n_trials, dtype=np.int64)
        self.env_steps = 0
        self.env_steps_per_trial = np.zeros(n_trials, dtype=np.int64)  # plant steps of each trial

    def iterate(self, learners):
        """Run one iteration of every learner; returns the list of their update records."""
        if len(learners) != len(self.plant_streams):
            raise ValueError(f'{len(learners)} learners for {len(self.plant_streams)} trials')
        plans = ask_together(learners)
        bounds = np.zeros(len(learners) + 1, dtype=np.int64)  # trial t owns rows bounds[t]:bounds[t+1]
        bounds[1:] = np.cumsum([len(p) for p in plans])
        b = int(bounds[-1])
        batch = None
        if b:
            # every trial's blocks drawn straight into its rows of the batch (no concatenation)
            pnoise = np.empty((b, self.plant_streams[0].stride))
            unif = np.empty((b, self.episode_length))
            probs = np.empty((b, len(self.controllers)))
            eps = np.empty(b, dtype=np.int64)
            for t, trial_plans in enumerate(plans):
                rows = slice(int(bounds[t]), int(bounds[t + 1]))
                if rows.start == rows.stop:
                    continue
                n = rows.stop - rows.start
                first = int(self.episodes_done[t])
                ids = first + np.arange(n)
                self.episodes_done[t] += n
                keys = trial_plans.noise_keys
                plant_stream = self.plant_streams[t]
                if self.common_random_numbers:
                    plant_stream.blocks(keys, out=pnoise[rows])
                elif plant_stream.next_block == first:  # block k for the trial's k-th episode, in order
                    plant_stream.next_blocks(n, out=pnoise[rows])
                else:  # a runner resumed at a later episode count jumps there
                    plant_stream.blocks(ids, out=pnoise[rows])
                self.selection_streams[t].blocks(keys, out=unif[rows])
                probs[rows] = trial_plans.probabilities
                eps[rows] = ids
            batch = rollout(self.plant, self.controllers, probs, self.episode_length, self.gamma, pnoise, unif,
                            self.dwell_ticks, eps)
            self.env_steps += batch.steps
            owner = np.repeat(np.arange(len(learners)), np.diff(bounds))
            self.env_steps_per_trial += np.bincount(owner, weights=batch.lengths,
                                                    minlength=len(learners)).astype(np.int64)
        if batch is None:
            return [lr.tell([]) for lr in learners]
        # each trial's episodes are one contiguous block of rows: slices, no copies
        return tell_together(learners, bounds, batch.returns, batch.selections, batch.rewards, batch.sampled)
