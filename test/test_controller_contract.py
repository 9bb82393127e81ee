"""The same-float contract of base controllers, over every controller the plant registry knows.

The mixer node acts on one state at a time, the offline rollouts on thousands at once; the
faithful transport (test_run.py: graph == offline, bit for bit) holds only if a controller's
action for a state row does not depend on the batch around it (improper_mixer/compiled.py, "The
same-float rules"). Checked here for every example controller of every registered controller
kind and every controller of every scenario file, on states its plant's spec calls typical.
"""
from __future__ import annotations

import numpy as np
import pytest

from improper_mixer import plants, scenarios

RULE = ('same-float rule (improper_mixer/compiled.py): a controller must give a state row the same action, '
        'bit for bit, whether it acts on the row alone or in a batch of any size; compute act() row-wise with '
        'the same operations for every row (e.g. k[0]*s[:, 0] + k[1]*s[:, 1] + ..., not states @ K.T, whose '
        'BLAS summation order depends on the batch), or the mixer (batches of 1) and the offline rollouts '
        '(batches of 1000s) diverge')
ROWS = (0, 1, 2, 499, 998, 999)


def contract_violations(controller, states) -> list:
    """Rows whose action alone (and in a small batch) differs from their action in the whole batch."""
    states = np.asarray(states, dtype=np.float64)
    full = np.asarray(controller.act(states))
    bad = []
    for i in ROWS:
        alone = np.asarray(controller.act(states[i:i + 1]))[0]
        if alone.shape != full[i].shape or not np.array_equal(alone, full[i]):
            bad.append((i, 'batch of 1', alone.tolist(), full[i].tolist()))
    small = np.asarray(controller.act(states[:7]))
    for i in range(7):
        if not np.array_equal(small[i], full[i]):
            bad.append((i, 'batch of 7', small[i].tolist(), full[i].tolist()))
    # the same row among other random rows: its action must not change either
    mixed = states[::-1].copy()
    other = np.asarray(controller.act(mixed))
    for i in ROWS:
        if not np.array_equal(other[len(states) - 1 - i], full[i]):
            bad.append((i, 'another batch of 1000', other[len(states) - 1 - i].tolist(), full[i].tolist()))
    return bad


def _accepts(controller, states) -> bool:
    try:
        controller.act(states)
    except (ValueError, IndexError):  # a controller of another size of its plant family (2 queues vs
        return False                  # 4 links, a 10-state table vs a 5-state MDP)
    return True


def _cases():
    cases = []
    for name, spec in sorted(plants.registered_plants().items()):
        for kind in spec.controllers:
            for c in kind.examples():
                cases.append(pytest.param(spec.name, None, c, id=f'{spec.name}-{kind.kind}-{c.name}'))
    for scenario in scenarios.SCENARIOS:
        sc = scenarios.load_scenario(scenario)
        for c in sc.build_controllers():
            cases.append(pytest.param(sc.plant['plant'], sc.plant, c, id=f'{scenario}-{c.name}'))
    return cases


def test_every_controller_kind_has_examples():
    for kind, c in plants.registered_controller_kinds().items():
        assert c.examples(), f'controller kind {kind!r} lists no example controllers for the contract test'


@pytest.mark.parametrize('plant_name,plant_params,controller', _cases())
def test_a_row_gives_the_same_floats_in_a_batch_of_1_and_of_1000(plant_name, plant_params, controller):
    spec = plants.plant_spec(plant_name)
    plant = spec.build(plant_params or {'plant': plant_name})
    states = spec.states(np.random.default_rng(7), 1000, plant)
    if not _accepts(controller, states):
        pytest.skip(f'{controller.name} drives another size of {plant_name} (checked with its own plant)')
    bad = contract_violations(controller, states)
    assert not bad, f'{controller.name} ({type(controller).__name__}) breaks the {RULE}; rows: {bad[:3]}'


def test_every_example_controller_is_checked_on_some_plant():
    """No example escapes the contract through the size-mismatch skip above."""
    specs = plants.registered_plants().values()
    for spec in specs:
        for kind in spec.controllers:
            for c in kind.examples():
                ok = any(_accepts(c, s.states(np.random.default_rng(0), 1000)) for s in specs if kind in s.controllers)
                assert ok, f'{c.name} of kind {kind.kind} accepts the states of none of its plants'


class _MatmulFeedback:
    """u = states @ (-K).T: what a newcomer might write; BLAS sums a batch in another order."""

    name = 'matmul'

    def __init__(self, gain):
        self.k = -np.asarray(gain, dtype=np.float64).reshape(1, 4)

    def act(self, states):
        return np.asarray(states, dtype=np.float64) @ self.k.T


def test_the_contract_catches_a_matrix_product_controller():
    spec = plants.plant_spec('cartpole')
    states = spec.states(np.random.default_rng(7), 1000)
    from sim_nodes.cartpole import cartpole_gain
    bad = contract_violations(_MatmulFeedback(cartpole_gain('lqr_minus_delta')), states)
    if not bad:
        pytest.skip('this BLAS sums a (1000, 4) @ (4, 1) product row by row: the example cannot show the failure')
    assert bad[0][1] in ('batch of 1', 'batch of 7', 'another batch of 1000')
