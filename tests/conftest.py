import numpy as np
import pytest
from hypothesis import settings

from cpppms_ocp import CpppmsModel, Params

# seeded property tests: the same examples on every run and machine
settings.register_profile("seeded", derandomize=True, database=None)
settings.load_profile("seeded")


@pytest.fixture(scope="session")
def params() -> Params:
    return Params()


@pytest.fixture(scope="session")
def model(params) -> CpppmsModel:
    return CpppmsModel(params)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


def random_poses(rng: np.random.Generator, n: int, h1=(0.33, 0.46)) -> np.ndarray:
    """Poses spread over the paper's workspace (alpha in +-pi/2, beta, gamma in +-pi/3)."""
    return np.column_stack(
        [
            rng.uniform(-np.pi / 2, np.pi / 2, n),
            rng.uniform(-np.pi / 3, np.pi / 3, n),
            rng.uniform(-np.pi / 3, np.pi / 3, n),
            rng.uniform(*h1, n),
        ]
    )
