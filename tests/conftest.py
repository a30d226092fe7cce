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


TINY_URDF = """<robot name="tiny">
  <link name="base"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
  <link name="l1"><visual><origin xyz="0.15 0 0"/><geometry><box size="0.3 0.06 0.06"/></geometry></visual></link>
  <link name="l2"><visual><origin xyz="0.12 0 0"/><geometry><box size="0.24 0.05 0.05"/></geometry></visual></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
</robot>
"""


def tiny_spec(path, samples=60, **kw):
    """A two-link arm in an 8 x 8 x 6 grid of 0.08 m voxels: a store small enough to train on
    in CI."""
    from factory.spec import BuildSpec

    urdf = {"path": str(path), "base": "base", "tip": ["l2"], "shape": [12, 12, 8], "voxel": 0.06,
            "origin": [-0.36, -0.36, -0.24], "dt": 0.125}
    base = dict(robot="tiny", samples=samples, shard_size=20, chunk_size=5, urdf=urdf,
                eval_fraction=0.2)
    base.update(kw)
    return BuildSpec(**base)


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory):
    """Path of a complete 60-sample store of the tiny arm (48 train, 12 eval)."""
    from factory.build import build

    root = tmp_path_factory.mktemp("tiny")
    urdf = root / "tiny.urdf"
    urdf.write_text(TINY_URDF)
    return build(tiny_spec(urdf), str(root / "tiny.zarr"), device="cpu", progress=False).path


def table_rows(text: str) -> list[list[str]]:
    """The cells of every row of the Markdown tables in ``text`` (header rows included,
    separator rows not), stripped of their padding."""
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not set(line) <= set("|:- "):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows
