import numpy as np
import pytest
import warp as wp

wp.config.quiet = True


def _devices():
    wp.init()
    devs = ["cpu"]
    if wp.get_cuda_device_count() > 0:
        devs.append("cuda:0")
    return devs


DEVICES = ["cpu", "cuda:0"]


@pytest.fixture(params=DEVICES)
def device(request):
    if request.param not in _devices():
        pytest.skip("no CUDA device")
    return request.param


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def random_pose(rng, spread=0.3) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3] = random_rotation(rng)
    P[:3, 3] = rng.uniform(-spread, spread, 3)
    return P
