"""``factory verify``: checksums and completeness of every shard, and recomputation.

    bad = verify("datasets/sawyer.zarr", recompute=16)   # list of problems, [] when clean
"""

from __future__ import annotations

import numpy as np

from .store import open_dataset

__all__ = ["verify"]


def verify(path: str, recompute: int = 0, device: str = "auto", seed: int = 0,
           quiet: bool = False) -> list[str]:
    ds = open_dataset(path)
    spec = ds.spec
    records = ds.records()
    problems, unbuilt, bad = [], [], set()
    for k in range(spec.num_shards):
        a, b = spec.shard_range(k)
        if k not in records:
            unbuilt.append(k)
            continue
        if not ds.shard_ok(k, records[k]):
            what = "checksum mismatch: corrupted"
        elif "union_sha256" in records[k] and not ds.union_ok(k, records[k]):
            what = "its union (space usage) is damaged"
        else:
            continue
        bad.add(k)
        problems.append(f"shard {k} (samples {a}..{b - 1}): {what}; 'factory build' with the same "
                        "arguments rewrites it")
    if recompute > 0:
        from .pipeline import Generator

        done = [k for k in ds.complete_shards() if k not in bad]
        if not done:
            raise ValueError(f"{path}: no intact shard to recompute samples of")
        pool = np.concatenate([np.arange(*spec.shard_range(k)) for k in done])
        rng = np.random.default_rng(seed)
        picks = np.sort(rng.choice(pool, size=min(recompute, len(pool)), replace=False))
        try:
            gen = Generator(spec, device)
        except ValueError as exc:
            raise ValueError(f"{path}: cannot recompute: {exc}") from None
        for i in picks:
            c0, c1, packed = gen.compute(int(i), 1)
            same = (np.array_equal(c0[0], ds.c0[int(i)]) and np.array_equal(c1[0], ds.c1[int(i)])
                    and np.array_equal(packed[0], ds.occupancy[int(i)]))
            if not same:
                problems.append(f"sample {int(i)}: recomputed on {gen.device} differs from the store")
    if not quiet:
        for p in problems:
            print(p)
        ok = len([k for k in records if 0 <= k < spec.num_shards and k not in bad])
        left = f", {len(unbuilt)} not yet built ('factory build' resumes)" if unbuilt else ""
        print(f"{path}: {'OK' if not problems else f'{len(problems)} problem(s)'}: "
              f"{ok} of {spec.num_shards} shards recorded and OK{left}"
              + (f", {min(recompute, len(picks))} samples recomputed" if recompute else ""))
    return problems + [f"shard {k}: not yet built" for k in unbuilt]
