"""The runtime's numpy ensembler gives the same actions as the training contract's
``policy.inference.TemporalEnsembler`` (skipped until the trainer is in the tree)."""

import numpy as np
import pytest

pytest.importorskip("policy.inference")
from controller.policy_runtime import TemporalEnsembler as Ours
from policy.inference import TemporalEnsembler as Theirs


def test_runtime_ensembler_matches_the_contract() -> None:
    rng = np.random.default_rng(0)
    a, b = Ours(8, 0.01), Theirs(8, 0.01)
    for _ in range(30):
        c = rng.standard_normal((8, 7))
        np.testing.assert_allclose(a.update(c), b.update(c), rtol=1e-6, atol=1e-6)
