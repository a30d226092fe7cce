"""Voxels per sample that change between two checkouts' generators, every preset at its grid.

    python benchmarks/revision_diff.py --old /path/to/older/checkout --samples 256

Computes samples 0..N-1 (seed 0, the preset's Table II dt, default semantics) with this
checkout's kernels and with the older checkout's, each in its own process on the CPU, and
prints per preset the voxels on in either, the voxels that differ and the samples they are in.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1]
_CHILD = """
import sys, numpy as np, torch, warp as wp
torch.set_num_threads(1)
wp.config.quiet = True
from factory.pipeline import Generator
from factory.spec import BuildSpec
robot, n, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
np.save(out, Generator(BuildSpec(robot=robot, samples=n), "cpu").compute(0, n)[2])
"""


def _compute(root: Path, robot: str, n: int, out: str) -> np.ndarray:
    env = {**os.environ, "PYTHONPATH": str(root)}
    subprocess.run([sys.executable, "-c", _CHILD, robot, str(n), out], cwd=root, env=env,
                   check=True, stdout=subprocess.DEVNULL)
    return np.load(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", type=Path, required=True, help="root of the older checkout")
    ap.add_argument("--samples", type=int, default=256, help="samples per preset (default: 256)")
    ap.add_argument("--robot", action="append", help="presets (default: all)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count(), help="processes (default: all cores)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(HERE))
    from robots import PRESETS

    robots = args.robot or list(PRESETS)
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(args.jobs) as pool:
        n = {r: args.samples if r != "kuka80" else max(1, args.samples // 4) for r in robots}
        futs = {(r, k): pool.submit(_compute, root, r, n[r], f"{tmp}/{r}-{k}.npy")
                for r in robots for k, root in (("new", HERE), ("old", args.old.resolve()))}
        print("| robot | samples | voxels on (new) | voxels changed | per sample | samples changed |")
        print("|---|---:|---:|---:|---:|---:|")
        for r in robots:
            new, old = (np.unpackbits(futs[r, k].result(), axis=1) for k in ("new", "old"))
            diff = new != old
            print(f"| {r} | {n[r]} | {int(new.sum()):,} | {int(diff.sum()):,} | "
                  f"{diff.sum() / n[r]:.3f} | {int(diff.any(1).sum())} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
