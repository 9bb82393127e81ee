"""Compiled loops (numba) and the same-float rules they share with the numpy and per-tick paths.

The same-float rules
    Three paths must compute the same floats: the mixer node, one tick at a time; the offline
    batch in numpy (:func:`improper_mixer.rollout.rollout`); and the compiled loops here. Two rules
    are written once, here, each next to its compiled twin:

    * the controller draw, :func:`sample_index`: the controller index m with cdf[m-1] <= u <
      cdf[m] counted as the number of entries of cdf[:-1] that are <= u, a u >= cdf[-1] (possible
      only by rounding) going to the last index of positive probability. Twin:
      :func:`draw_controllers_loop`, uniform by uniform;
    * the discounted return, :func:`accumulate_return`: ``ret + discount * reward``, then
      ``discount * gamma``, tick after tick (never a dot product with gamma**t, never fused).
      Twin: :func:`discounted_returns_loop`.

    A third rule belongs to every base controller: a state row gives the same action whether it
    is acted on alone or in a batch of any size, i.e. ``act`` is computed row-wise with the same
    operations for every row (``k[0] * s[:, 0] + k[1] * s[:, 1] + ...``, not ``states @ K.T``,
    whose BLAS kernel sums in a batch-size-dependent order). The mixer acts on batches of one,
    the offline rollouts on thousands; test/test_controller_contract.py checks every registered
    controller class against this rule.

Compiled tick loops
    :func:`improper_mixer.rollout.rollout` runs each tick as a handful of numpy calls on the
    whole batch; for the queueing plants a tick is so little arithmetic that numpy's per-call
    overhead dominates (the README's benchmark table has the figures). A plant's compiled loop
    covers only "act, step, record the reward": the controller draws and the discounted returns
    are the two rules above, for every plant. A plant opts in with a method
    ``compiled_ticks(controllers)`` (see :class:`improper_mixer.plant.BatchPlant`; only plants
    that never terminate) that returns a callable ``ticks(step_noise, drawn, dwell_ticks,
    rewards)``: ``step_noise`` (B, T, d) is each episode's noise as it lies in the stream,
    ``drawn`` (B, draws) the controller index of every draw, and the call fills the tick-major
    ``rewards`` (T, B) and advances the plant's state as T calls of ``step`` would.
    ``compiled_ticks`` returns None when some controller has no kernel (a user's own controller
    class, or a subclass that may act otherwise), and :func:`rollout` then runs the numpy loop.
    The compiled loop performs the same floating-point operations as ``act`` and ``step`` on each
    row (test/test_compiled.py checks the rollouts bit for bit against the numpy loop), so
    results do not depend on which path ran.

numba is imported on first use only: the ROS nodes, which step one environment per message,
never load it. ``IMPROPER_MIXER_COMPILED=0`` in the environment, or :func:`disabled`, forces the
numpy loop (the benchmark measures both; the parity tests compare them).
"""
from __future__ import annotations

import contextlib
import importlib.util
import os

import numpy as np

__all__ = ['available', 'disabled', 'njit', 'sample_index', 'draw_controllers_loop', 'accumulate_return',
           'discounted_returns_loop']

_forced_off = 0  # depth of nested disabled() blocks
_installed = None  # whether numba can be imported (looked up on first use)
_switched_off = os.environ.get('IMPROPER_MIXER_COMPILED', '1') == '0'  # read at import
_compiled = {}


def available() -> bool:
    """True if compiled tick loops may be used: numba is installed and not switched off."""
    global _installed
    if _forced_off or _switched_off:
        return False
    if _installed is None:  # looked up once: find_spec costs more than a small rollout's arithmetic
        _installed = importlib.util.find_spec('numba') is not None
    return _installed


@contextlib.contextmanager
def disabled():
    """Run the numpy loop inside this block (nested blocks are fine)."""
    global _forced_off
    _forced_off += 1
    try:
        yield
    finally:
        _forced_off -= 1


def njit(fn):
    """``fn`` compiled by numba (nopython, cached on disk next to its module), once per process.

    Compilation happens per argument layout on the first call; ``cache=True`` keeps the machine
    code in ``__pycache__`` so later processes load it instead of compiling again.
    """
    kernel = _compiled.get(fn)
    if kernel is None:
        import numba
        kernel = _compiled[fn] = numba.njit(cache=True, nogil=True)(fn)
    return kernel


# -- the same-float rules and their compiled twins ------------------------------------------------
def sample_index(cdf, u) -> np.ndarray:
    """Invert a cumulative table: the controller index m with cdf[m-1] <= u < cdf[m] (the draw rule).

    ``cdf`` has shape (..., M) and ``u`` shape (...) of uniforms in [0, 1). Counting the entries
    of cdf[:-1] that are <= u is the same inverse-CDF draw whether it runs on one episode (the
    mixer node) or on a batch (offline rollouts), so both pick the same index from the same u.
    Rounding that leaves cdf[-1] slightly below 1 can never produce an index past M-1, and a u
    beyond the table's last step (possible only through that rounding) goes to the last index of
    positive probability, never to trailing zero-probability (masked) controllers. Compiled
    twin: :func:`draw_controllers_loop`.
    """
    cdf = np.asarray(cdf, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    # counted one table column at a time: a sum over a short last axis is numpy's slow path
    idx = (u >= cdf[..., 0]).astype(np.int64) if cdf.shape[-1] > 1 else np.zeros(u.shape, dtype=np.int64)
    for k in range(1, cdf.shape[-1] - 1):
        idx += u >= cdf[..., k]
    # Only a u >= cdf[-1] (< 1 by rounding) can land on a trailing zero-probability entry: send it
    # to the last index whose cdf step is positive (M-1 if the table has no step at all).
    over = u >= cdf[..., -1]
    if np.any(over):
        steps = np.diff(cdf, axis=-1, prepend=0.0) > 0
        last = cdf.shape[-1] - 1 - np.argmax(steps[..., ::-1], axis=-1)
        idx = np.where(over, np.minimum(idx, last), idx)
    return idx


def draw_controllers_loop(cdf, uniforms):
    """:func:`sample_index` of uniforms (B, K) against each row's table cdf (B, M), uniform by
    uniform (compiled with :func:`njit` by :func:`improper_mixer.rollout.draw_controllers`)."""
    b, m = cdf.shape
    out = np.empty(uniforms.shape, dtype=np.int64)
    for i in range(b):
        last = m - 1  # the last index whose cdf step is positive (m - 1 if there is none)
        while last > 0 and not cdf[i, last] - cdf[i, last - 1] > 0:
            last -= 1
        if last == 0 and not cdf[i, 0] > 0:
            last = m - 1
        for k in range(uniforms.shape[1]):
            u = uniforms[i, k]
            index = 0
            for j in range(m - 1):
                index += u >= cdf[i, j]
            if u >= cdf[i, m - 1]:
                index = min(index, last)
            out[i, k] = index
    return out


def accumulate_return(ret, discount, reward, gamma):
    """One tick of the discounted return: ret + discount * reward, and the next discount (the return rule).

    The mixer calls this per tick with scalars; :func:`improper_mixer.rollout.discounted_returns`
    applies it to a whole batch, row by row, and its compiled twin
    :func:`discounted_returns_loop` performs the same two operations in the same order, so all
    produce the same floating-point return.
    """
    return ret + discount * reward, discount * gamma


def discounted_returns_loop(rewards, gamma):
    """:func:`accumulate_return` over the rows of (T, B) rewards, compiled: ret + discount * r,
    then discount * gamma (no fused multiply-add: numba does not contract them)."""
    ret = np.zeros(rewards.shape[1])
    discount = 1.0
    for t in range(rewards.shape[0]):
        for i in range(rewards.shape[1]):
            ret[i] = ret[i] + discount * rewards[t, i]
        discount = discount * gamma
    return ret
