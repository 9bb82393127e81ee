"""Unit tests of improper_mixer.streams: the offline block view equals the node's tick view."""
from __future__ import annotations

import numpy as np
import pytest

from improper_mixer.streams import (LEARNER, PLANT, SELECTION, BlockStream, EpisodeStream,
                                    seed_sequence)


def node_block(seed, stream, k, start_dim, step_dim, ticks, trial=0):
    """What a simulator node draws for its k-th reset: start(k), draw(start), draw(step) per tick."""
    es = EpisodeStream(seed, stream, start_dim + ticks * step_dim, trial)
    es.start(k)
    parts = [es.draw(start_dim)] + [es.draw(step_dim) for _ in range(ticks)]
    return np.concatenate(parts)


@pytest.mark.parametrize('start_dim,step_dim,ticks', [(1, 2, 7), (0, 1, 30), (4, 3, 5), (2, 0, 3)])
@pytest.mark.parametrize('keys', [
    [0, 1, 2, 3],            # contiguous from the start
    [2, 5, 9],               # non-contiguous, skipping blocks
    [7, 3, 3, 8, 3, 1],      # unordered with repeats (common random numbers)
])
def test_block_stream_equals_episode_stream_ticks(start_dim, step_dim, ticks, keys):
    stride = start_dim + ticks * step_dim
    bs = BlockStream(11, PLANT, stride, trial=2)
    blocks = bs.blocks(keys)
    assert blocks.shape == (len(keys), stride)
    for row, k in zip(blocks, keys):
        np.testing.assert_array_equal(row, node_block(11, PLANT, k, start_dim, step_dim, ticks, trial=2))
    assert bs.next_block == max(keys) + 1


def test_selection_stream_one_uniform_per_tick():
    # The mixer's view: stride = episode_length, one uniform per tick from block noise_key.
    T = 25
    bs = BlockStream(3, SELECTION, T)
    first = bs.blocks([0, 1])
    later = bs.blocks([4, 4, 6])  # successive calls continue after the consumed blocks
    for k, row in zip([0, 1, 4, 4, 6], np.vstack([first, later])):
        es = EpisodeStream(3, SELECTION, T)
        es.start(k)
        ticks = np.array([es.draw(1)[0] for _ in range(T)])
        np.testing.assert_array_equal(row, ticks)
    np.testing.assert_array_equal(later[0], later[1])  # repeated key: identical numbers


def test_successive_calls_equal_one_call():
    a = BlockStream(5, PLANT, 9)
    b = BlockStream(5, PLANT, 9)
    whole = a.blocks(np.arange(10))
    pieces = np.vstack([b.blocks([0, 1, 2]), b.blocks([3]), b.blocks([5, 4]), b.blocks(np.arange(6, 10))])
    np.testing.assert_array_equal(whole[[0, 1, 2, 3, 5, 4, 6, 7, 8, 9]], pieces)


def test_next_blocks_are_the_next_indices_in_order():
    a, b = BlockStream(6, PLANT, 5), BlockStream(6, PLANT, 5)
    out = np.full((3, 5), np.nan)
    assert a.next_blocks(3, out=out) is out
    np.testing.assert_array_equal(out, b.blocks([0, 1, 2]))
    a.blocks([7])  # a jump, then the next blocks continue after it
    np.testing.assert_array_equal(a.next_blocks(2), b.blocks([8, 9]))
    assert a.next_block == b.next_block == 10
    with pytest.raises(ValueError, match='C-contiguous'):
        a.next_blocks(2, out=np.empty((5, 2)).T)
    assert a.next_block == 10  # a refused call draws nothing


def test_consumed_blocks_raise():
    bs = BlockStream(0, PLANT, 4)
    bs.blocks([0, 3])
    with pytest.raises(ValueError, match='already consumed'):
        bs.blocks([2])
    with pytest.raises(ValueError, match='already consumed'):
        bs.blocks([5, 3])  # any index below next_block, even mixed with new ones
    # after a refusal the stream is unchanged: block 4 is still the next one
    np.testing.assert_array_equal(bs.blocks([4])[0], node_block(0, PLANT, 4, 4, 0, 0))


def test_episode_stream_random_access_and_reuse():
    es = EpisodeStream(9, PLANT, 6)
    es.start(3)
    x = es.draw(6)
    es.start(1)
    y = es.draw(6)
    es.start(3)
    np.testing.assert_array_equal(es.draw(6), x)  # restarting an episode replays it
    assert not np.array_equal(x, y)
    assert es.episode == 3
    # drawing past the block runs on into the next block
    es.start(1)
    np.testing.assert_array_equal(es.draw(12), np.concatenate([y, BlockStream(9, PLANT, 6).blocks([2])[0]]))


def test_episode_stream_checkpoint_restore():
    es = EpisodeStream(4, SELECTION, 10)
    es.start(2)
    es.draw(3)
    state = es.state()
    rest = es.draw(7)
    other = EpisodeStream(4, SELECTION, 10)
    other.restore(2, state)
    np.testing.assert_array_equal(other.draw(7), rest)
    fresh = EpisodeStream(4, SELECTION, 10)
    assert fresh.state() is None
    with pytest.raises(RuntimeError, match='start'):
        fresh.draw(1)


def test_streams_seeds_and_trials_are_independent():
    stride = 50
    draws = {(s, st, tr): BlockStream(s, st, stride, tr).blocks([0])[0]
             for s in (0, 1) for st in (PLANT, SELECTION, LEARNER) for tr in (0, 1)}
    values = list(draws.values())
    for i in range(len(values)):
        for j in range(i + 1, len(values)):
            assert not np.array_equal(values[i], values[j])
    # and each is reproducible
    np.testing.assert_array_equal(BlockStream(1, SELECTION, stride, 1).blocks([0])[0], draws[(1, SELECTION, 1)])
    # all draws are uniforms in [0, 1)
    allv = np.concatenate(values)
    assert allv.min() >= 0.0 and allv.max() < 1.0


def test_zero_stride_and_empty_requests():
    bs = BlockStream(0, PLANT, 0)
    assert bs.blocks([0, 1, 2]).shape == (3, 0)
    bs = BlockStream(0, PLANT, 3)
    assert bs.blocks([]).shape == (0, 3)
    assert bs.next_block == 0


def test_invalid_arguments():
    with pytest.raises(ValueError, match='seed'):
        seed_sequence(-1, PLANT)
    with pytest.raises(ValueError, match='stride'):
        BlockStream(0, PLANT, -1)
    with pytest.raises(ValueError, match='stride'):
        EpisodeStream(0, PLANT, -1)
    with pytest.raises(ValueError, match='episode'):
        EpisodeStream(0, PLANT, 3).start(-1)
