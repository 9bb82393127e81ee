"""Seeded random streams laid out in fixed-size blocks, one block per episode.

Why blocks: the offline path rolls out a whole iteration of episodes as one numpy batch, while
the ROS graph plays them one at a time in separate processes (the simulator draws the plant's
noise, the mixer draws the controller-selection uniforms). For a lockstep graph run to reproduce
the offline run number for number, episode k must see the same uniforms in both. Each stream is
one PCG64 sequence of doubles; episode k owns draws [k*stride, (k+1)*stride). The offline path
draws many blocks with a single vectorised call; a node jumps to block k with PCG64.advance
(O(log n)) and then draws one tick at a time. Only uniform doubles are drawn (one 64-bit word
each), so positions are exact; plants turn them into Bernoulli or uniform variates themselves.
"""
from __future__ import annotations

import numpy as np

__all__ = ['PLANT', 'SELECTION', 'LEARNER', 'seed_sequence', 'BlockStream', 'EpisodeStream']

# Stream identifiers (the spawn key), so the same user seed gives independent streams.
PLANT = 1
SELECTION = 2
LEARNER = 3


def seed_sequence(seed: int, stream: int, trial: int = 0) -> np.random.SeedSequence:
    """SeedSequence of one stream of one trial; ``seed`` is the user's integer seed."""
    if int(seed) < 0:
        raise ValueError(f'seed must be a non-negative integer, got {seed}')
    return np.random.SeedSequence(entropy=int(seed), spawn_key=(int(trial), int(stream)))


class BlockStream:
    """Sequential reader of a block stream: the offline path's view.

    Parameters
    ----------
    seed, stream, trial : int
        Identify the stream (see :func:`seed_sequence`).
    stride : int
        Doubles per episode block (>= 0).
    """

    def __init__(self, seed: int, stream: int, stride: int, trial: int = 0):
        if stride < 0:
            raise ValueError(f'stride must be >= 0, got {stride}')
        self.stride = int(stride)
        self._bitgen = np.random.PCG64(seed_sequence(seed, stream, trial))
        self._gen = np.random.Generator(self._bitgen)
        self.next_block = 0

    def next_blocks(self, n: int, out: np.ndarray | None = None) -> np.ndarray:
        """The next ``n`` unread blocks in order, shape (n, stride): ``blocks`` of the next n indices.

        One draw straight into ``out`` (C-contiguous, that shape), without the index checks.
        """
        if out is None:
            out = np.empty((int(n), self.stride))
        elif out.shape != (n, self.stride) or not out.flags.c_contiguous:
            raise ValueError(f'out must be C-contiguous of shape {(n, self.stride)}, got {out.shape}')
        if self.stride:
            self._gen.random(out=out)
        self.next_block += int(n)
        return out

    def blocks(self, episodes, out: np.ndarray | None = None) -> np.ndarray:
        """Blocks for the given episode indices, shape (len(episodes), stride).

        Consecutive indices starting at the next unread block are drawn with one call; any other
        index set is served by jumping, so shared (common-random-number) indices work too.
        ``out`` (C-contiguous, that shape) receives the blocks instead of a new array, e.g. a
        trial's rows of the runner's whole batch.
        """
        episodes = np.asarray(episodes, dtype=np.int64)
        if out is None:
            out = np.empty((episodes.size, self.stride))
        elif out.shape != (episodes.size, self.stride) or not out.flags.c_contiguous:
            raise ValueError(f'out must be C-contiguous of shape {(episodes.size, self.stride)}, got {out.shape}')
        if self.stride == 0 or episodes.size == 0:
            return out
        lo, hi = int(episodes[0]), int(episodes[-1])
        if lo == self.next_block and hi - lo + 1 == episodes.size and (
                episodes.size < 3 or np.array_equal(episodes, np.arange(lo, hi + 1))):
            return self.next_blocks(episodes.size, out)  # the next blocks in order: the common case
        lo, hi = int(episodes.min()), int(episodes.max())
        if lo < self.next_block:
            raise ValueError(f'block {lo} was already consumed (next is {self.next_block})')
        # Jump to the first block wanted, then draw the contiguous range in one call.
        self._bitgen.advance((lo - self.next_block) * self.stride)
        span = self._gen.random((hi - lo + 1, self.stride))
        self.next_block = hi + 1
        np.take(span, episodes - lo, axis=0, out=out)
        return out


class EpisodeStream:
    """Random access by episode, one tick at a time: a node's view of a block stream.

    ``start(k)`` positions the stream at block k; ``draw(n)`` returns the next n doubles of that
    block. Drawing past the block continues into the next one (only a misconfigured stride does
    that), which keeps the process well defined.
    """

    def __init__(self, seed: int, stream: int, stride: int, trial: int = 0):
        if stride < 0:
            raise ValueError(f'stride must be >= 0, got {stride}')
        self.stride = int(stride)
        self._seq = seed_sequence(seed, stream, trial)
        self._gen = None
        self.episode = -1

    def start(self, episode: int) -> None:
        if episode < 0:
            raise ValueError(f'episode must be >= 0, got {episode}')
        bitgen = np.random.PCG64(self._seq)
        bitgen.advance(int(episode) * self.stride)
        self._gen = np.random.Generator(bitgen)
        self.episode = int(episode)

    def draw(self, n: int) -> np.ndarray:
        if self._gen is None:
            raise RuntimeError('EpisodeStream.start(episode) must be called before draw()')
        return self._gen.random(n)

    def state(self) -> dict:
        """Bit generator state (for checkpoints)."""
        return None if self._gen is None else self._gen.bit_generator.state

    def restore(self, episode: int, state: dict | None) -> None:
        self.start(episode)
        if state is not None:
            self._gen.bit_generator.state = state
