"""Compiled tick loops for plants whose model and base controllers are known, with numba.

Why: :func:`improper_mixer.rollout.rollout` runs each tick as a handful of numpy calls on the whole
batch. For the queueing plants a tick is so little arithmetic (a few thousand additions and
comparisons at the paper's batch of 2,000 episodes) that numpy's per-call overhead is most of
the time: the two-queue and path-graph rollouts ran at 0.37x and 0.32x a bare ``plant.step``
loop. A loop over ticks and episodes compiled to machine code does the same arithmetic without
that overhead.

A plant's compiled loop covers only "act, step, record the reward": the controller draws (inverse
CDF of the selection uniforms), termination bookkeeping and discounted returns are done by
:func:`rollout` for both paths (see the last paragraph for those). A plant opts in with a method
``compiled_ticks(controllers)`` (see :class:`improper_mixer.plant.BatchPlant`; only plants that
never terminate) that returns a callable ``ticks(step_noise, drawn, dwell_ticks, rewards)``:
``step_noise`` (B, T, d) is each episode's noise as it lies in the stream, ``drawn`` (B, draws)
the controller index of every draw, and the call fills the tick-major ``rewards`` (T, B) and
advances the plant's state as T calls of ``step`` would. ``compiled_ticks`` returns None when some
controller has no kernel (a user's own controller class, or a subclass that may act otherwise),
and :func:`rollout` then runs the numpy loop. The compiled loop performs the same floating-point
operations as ``act`` and ``step`` on each row (test/test_compiled.py checks the rollouts bit for
bit against the numpy loop), so results do not depend on which path ran.

Two steps of every rollout are compiled for any plant, by the same rule: the controller draws
(:func:`improper_mixer.rollout.draw_controllers`, the rule of
:func:`improper_mixer.policy.sample_index`) and the discounted returns
(:func:`improper_mixer.rollout.discounted_returns`, the sums of ``accumulate_return``).

numba is imported on first use only: the ROS nodes, which step one environment per message,
never load it. ``IMPROPER_MIXER_COMPILED=0`` in the environment, or :func:`disabled`, forces the
numpy loop (the benchmark measures both; the parity tests compare them).
"""
from __future__ import annotations

import contextlib
import importlib.util
import os

__all__ = ['available', 'disabled', 'njit']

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
