import numpy as np
import pytest

from arm import load_arm_model


@pytest.fixture(scope="session")
def arm():
    return load_arm_model()


@pytest.fixture()
def rng():
    return np.random.default_rng(12345)


def random_q(arm, rng, n=None, margin=0.05):
    lo, hi = arm.q_min_rad + margin, arm.q_max_rad - margin
    return rng.uniform(lo, hi, size=(7,) if n is None else (n, 7))
