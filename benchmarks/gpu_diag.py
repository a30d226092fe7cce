"""Diagnostics for the CUDA occupancy path (one process per case so a CUDA fault stays local).

    python benchmarks/gpu_diag.py ROBOT CASE SAMPLES [DEVICE]

CASE: base (overlap, default layout), sparse / dense (that layout), center,
certified / center-certified (the certified time mode), median / lbvh (another BVH builder),
bd64 / bd128 (CUDA block size of the module's launches), profile (base, then Warp's per-kernel
CUDA timings). DEVICE cpu gives the CPU figures and hashes to compare with. The timing
starts after a 2-sample warm-up (module load, the links' lookups).
"""
import hashlib
import os
import sys
import time

import torch
import warp as wp

import kernels.occupancy
from factory.bench import _pose_batches
from factory.pipeline import Generator
from factory.spec import BuildSpec
from kernels import pack_bits, swept_occupancy
from kernels.occupancy import LinkMeshes

robot, case, samples = sys.argv[1], sys.argv[2], int(sys.argv[3])
dev = sys.argv[4] if len(sys.argv) > 4 else "cuda:0"
wp.config.verify_cuda = case == "verify" or bool(os.environ.get("VERIFY_CUDA"))
gen = Generator(BuildSpec(robot=robot, samples=1, certified=case.endswith("certified")), dev, batch=samples)
meshes = gen.meshes
if case in ("median", "lbvh"):  # another BVH builder (timing; lbvh may overflow the stack)
    meshes = LinkMeshes([(m.vertices, m.faces) for m in gen.robot.meshes], device=gen.device, bvh=case)
if case.startswith("bd"):
    wp.set_module_options({"block_dim": int(case[2:])}, module=kernels.occupancy)
sem = "center" if case.startswith("center") else gen.spec.semantics
layout = case if case in ("sparse", "dense") else "auto"
(P, pad), = _pose_batches(gen, 0, samples)
torch.cuda.synchronize() if dev != "cpu" else None
occ = swept_occupancy(meshes, P[:2], gen.grid, sem)
wp.synchronize_device(gen.device)
if case == "profile":
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
t0 = time.perf_counter()
occ = swept_occupancy(meshes, P, gen.grid, sem, pad=pad, layout=layout)
packed = pack_bits(occ).numpy()
dt = time.perf_counter() - t0
if case == "profile":
    wp.timing_print(wp.timing_end())
faces = [len(m.faces) for m in gen.robot.meshes]
print(f"| {robot} | {case} | {samples} | {gen.steps} | {len(faces)} | {sum(faces)} | "
      f"{sum(gen.robot.closed)} | {samples / dt:.1f} | {packed.sum()} | "
      f"{hashlib.sha1(packed.tobytes()).hexdigest()[:12]} |", flush=True)
