"""Golden hashes: the packed swept volumes of every preset family, per generator revision.

A changed hash means the generator computes other voxels: bump ``factory.spec.GENERATOR`` and
record the new hashes here (``python tests/test_golden.py`` prints them). Checked on the CPU
always and on CUDA where present: the two agree bit for bit."""

import hashlib
import sys

import numpy as np
import pytest

from factory.pipeline import Generator
from factory.spec import GENERATOR, BuildSpec

N = 6  # samples 0..N-1 of seed 0 at the preset's Table II dt
CASES = [("kuka20", "overlap", False), ("kuka80", "overlap", False), ("baxter", "overlap", False),
         ("sawyer", "overlap", False), ("sawyer", "center", False), ("sawyer", "overlap", True),
         ("ur5", "overlap", False), ("mico", "overlap", False), ("planar", "overlap", False),
         ("pr", "overlap", False), ("cl", "overlap", False)]
GOLDEN = {
    3: {
        ('kuka20', 'overlap', False): 'a18e64b1e4481687',
        ('kuka80', 'overlap', False): '57e126bcb907d785',
        ('baxter', 'overlap', False): '0e5080eda1a55ab0',
        ('sawyer', 'overlap', False): '6d2506be7b978772',
        ('sawyer', 'center', False): '04e75a488f6eb8b0',
        ('sawyer', 'overlap', True): '7007eca297dfd8a6',
        ('ur5', 'overlap', False): 'e405cca0fda2ac29',
        ('mico', 'overlap', False): '33b77e403016c339',
        ('planar', 'overlap', False): '50d04966bf19db98',
        ('pr', 'overlap', False): 'ed4ee1dd926ae4d5',
        ('cl', 'overlap', False): '42588ddf940623b8',
    },
}


def packed_hash(robot: str, semantics: str, certified: bool, device: str = "cpu") -> str:
    spec = BuildSpec(robot=robot, samples=N, semantics=semantics, certified=certified)
    packed = Generator(spec, device).compute(0, N)[2]
    return hashlib.sha256(np.ascontiguousarray(packed).tobytes()).hexdigest()[:16]


@pytest.mark.parametrize("robot, semantics, certified", CASES)
def test_golden_hashes(robot, semantics, certified, device):
    assert packed_hash(robot, semantics, certified, device) == GOLDEN[GENERATOR][(robot, semantics, certified)]


if __name__ == "__main__":
    for case in CASES:
        print(f"        {case!r}: {packed_hash(*case, *sys.argv[1:2])!r},", flush=True)
