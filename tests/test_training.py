"""The trainer on a tiny store: loss falls, epochs cover the split exactly once, no evaluation
sample is trained on, resume equals an uninterrupted run, DDP (gloo) equals the data split."""

import csv
import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import table_rows
from torch.utils.data import DataLoader

from factory.kinematics import box_travel
from factory.store import open_dataset
from training import (
    DeviceSplit,
    StoreStream,
    TrainConfig,
    collate,
    load_checkpoint,
    pack_bits_torch,
    train,
    unpack_bits_torch,
)
from training.models import build_model

SMALL = dict(hidden=(32, 64), batch=8, progress=False, device="cpu")


def test_unpack_bits_torch_matches_store(tiny_store):
    ds = open_dataset(tiny_store)
    packed = torch.from_numpy(ds.occupancy[0:6])
    got = unpack_bits_torch(packed, 12 * 12 * 8).numpy().astype(bool)
    np.testing.assert_array_equal(got, ds.occupancy_grids(slice(0, 6)).reshape(6, -1))
    assert torch.equal(pack_bits_torch(torch.from_numpy(got)), packed)
    odd = torch.rand(5, 13, generator=torch.Generator().manual_seed(2)) < 0.5  # not whole bytes
    assert torch.equal(pack_bits_torch(odd), torch.from_numpy(np.packbits(odd.numpy(), axis=1)))
    assert torch.equal(unpack_bits_torch(pack_bits_torch(odd), 13, torch.bool), odd)


@pytest.mark.parametrize("workers", [0, 2])
def test_epoch_yields_each_training_sample_once(tiny_store, workers):
    s = StoreStream(tiny_store, "train", seed=3, buffer_chunks=2)
    seen = []
    for epoch in (0, 1):
        s.set_epoch(epoch)
        rows = torch.cat([r for _, _, r in DataLoader(s, batch_size=7, num_workers=workers,
                                                      collate_fn=collate)]).tolist()
        assert sorted(rows) == list(range(48)), "every train row exactly once, no eval row"
        seen.append(rows)
    assert seen[0] != seen[1], "order is reshuffled per epoch"
    ev = StoreStream(tiny_store, "eval", shuffle=False)
    rows = torch.cat([r for _, _, r in DataLoader(ev, batch_size=5, collate_fn=collate)]).tolist()
    assert rows == list(range(48, 60))


@pytest.mark.parametrize("workers", [0, 2])
def test_batched_stream_equals_collated_samples(tiny_store, workers):
    """The batched stream yields exactly the batches a DataLoader collates from samples."""
    s = StoreStream(tiny_store, "train", seed=5, buffer_chunks=1)
    s.set_epoch(1)
    want = list(DataLoader(s, batch_size=7, num_workers=workers, collate_fn=collate))
    got = list(DataLoader(s.batched(7), batch_size=None, num_workers=workers))
    assert len(got) == len(want) > 2
    for (xw, pw, rw), (xg, pg, rg) in zip(want, got):
        assert torch.equal(xw, xg) and torch.equal(pw, pg) and torch.equal(rw, rg)


@pytest.mark.parametrize("workers", [0, 2])
def test_grouped_device_batches_are_the_batched_streams(tiny_store, workers):
    """Workers handing over groups of batches change no batch: per worker, the batches of
    ``batched``, unpacked to the store's grids."""
    ds = open_dataset(tiny_store)
    s = StoreStream(tiny_store, "train", seed=4, buffer_chunks=1)
    s.set_epoch(2)
    want = [(x, p, r) for x, p, r in DataLoader(s.batched(5), batch_size=None, num_workers=workers)]
    got = list(s.device_batches("cpu", 5, workers, group_bytes=3 * 5 * ds.occupancy.shape[1]))
    if workers:  # the workers' streams interleave per group, not per batch
        want, got = (sorted(b, key=lambda t: t[2][0].item()) for b in (want, got))
    assert len(got) == len(want) > 3
    for (xw, _pw, rw), (xg, yg, rg) in zip(want, got):
        assert torch.equal(xw, xg) and torch.equal(rw, rg)
        np.testing.assert_array_equal(yg.numpy().astype(bool),
                                      ds.occupancy_grids(rw.numpy()).reshape(len(rw), -1))


def test_persistent_workers_follow_the_epoch(tiny_store):
    """device_batches keeps its workers across epochs; each epoch is still that epoch's: the
    batches a fresh stream set to it gives, every training row once."""
    s = StoreStream(tiny_store, "train", seed=6, buffer_chunks=1)
    orders = []
    for epoch in (0, 1, 2):
        s.set_epoch(epoch)
        got = list(s.device_batches("cpu", 5, workers=2))
        fresh = StoreStream(tiny_store, "train", seed=6, buffer_chunks=1)
        fresh.set_epoch(epoch)
        want = list(fresh.device_batches("cpu", 5, workers=2))
        assert len(got) == len(want)
        for (xw, yw, rw), (xg, yg, rg) in zip(want, got):
            assert torch.equal(xw, xg) and torch.equal(yw, yg) and torch.equal(rw, rg)
        orders.append(torch.cat([r for _, _, r in got]).tolist())
        assert sorted(orders[-1]) == list(range(48))
    assert len(s._loaders) == 1, "one loader, its workers kept"
    assert orders[0] != orders[1] != orders[2]


@pytest.mark.parametrize("workers", [0, 2])
def test_bench_streams_a_whole_epoch(tiny_store, workers):
    """The data-path benchmark times every training sample of an epoch (or of its first
    ``limit``), once."""
    from training.bench import stream_rates

    n, first, later = stream_rates(tiny_store, "cpu", 5, workers)
    assert n == 48
    assert 0 < first < float("inf") and 0 < later < float("inf")
    assert stream_rates(tiny_store, "cpu", 5, workers, limit=20)[0] == 20  # a large split: its first rows


def test_bench_train_rows_and_json(tiny_store, tmp_path):
    """factory bench --robot R --train STORE: the kernel rows and the training rows in one JSON
    file (with --compile, the compiled step's beside the op-by-op one); each data path's ratio is
    its rate over the step's, prediction rows in ms and pairs/s."""
    import subprocess
    import sys

    out = tmp_path / "b.json"
    r = subprocess.run([sys.executable, "-m", "factory", "bench", "--robot", "planar", "--device", "cpu",
                        "--naive", "0", "--samples", "2", "--train", tiny_store, "--batch", "4",
                        "--steps", "3", "--loader-workers", "0", "--compile", "eager", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["figure"].startswith("kernel rate, planar") and rows[0]["card"].startswith("CPU")
    step = rows[1]
    name = open_dataset(tiny_store).robot.name
    assert step["figure"] == f"training step, paper network, {name}, batch 4" and step["value"] > 0
    ratio = rows[2]["value"] / step["value"]
    assert rows[2]["figure"] == (f"training step, forward compiled (--compile eager), paper network, {name}, "
                                 f"batch 4 ({ratio:.2f}x op by op)") and rows[2]["value"] > 0
    paths = [x for x in rows if "x_training" in x]
    assert [x["figure"].split(",")[0] for x in paths] == [
        "in-memory device split (shuffled", "Zarr stream", "Zarr stream"]
    for x in paths:
        assert x["x_training"] == pytest.approx(x["value"] / step["value"])
    assert [x["unit"] for x in rows[-2:]] == ["ms", "pairs/s"] and all(x["value"] > 0 for x in rows[-2:])
    assert [r[0] for r in table_rows(r.stdout)][-2:] == [x["figure"] for x in rows[-2:]]


def test_inputs_are_the_stores_normalized_pairs(tiny_store):
    ds = open_dataset(tiny_store)
    x, packed, row = next(iter(StoreStream(tiny_store, "train", seed=0)))
    lo, hi = np.array([-3.0, -1.5]), np.array([3.0, 1.5])
    want = np.concatenate([2 * (ds.c0[row] - lo) / (hi - lo) - 1, 2 * (ds.c1[row] - lo) / (hi - lo) - 1])
    np.testing.assert_allclose(x.numpy(), want, atol=1e-6)
    np.testing.assert_array_equal(packed.numpy(), ds.occupancy[row])


@pytest.mark.parametrize("world", [2, 3])
def test_ranks_partition_the_split(tiny_store, world):
    """DDP ranks: disjoint, together every training row exactly once."""
    rows = []
    for r in range(world):
        s = StoreStream(tiny_store, "train", seed=1, rank=r, world=world)
        rows.append([int(i) for _, _, i in s])
        assert len(rows[-1]) == len(s) > 0
    assert sorted(sum(rows, [])) == list(range(48))
    d_rows = [torch.cat([i for _, _, i in DeviceSplit(tiny_store, "train", "cpu", 1, rank=r, world=2)
                         .batches(8, epoch=0)]).tolist() for r in range(2)]
    assert sorted(d_rows[0] + d_rows[1]) == list(range(48))



@pytest.mark.parametrize("batch", [3, 7])
def test_device_split_blocks_give_the_per_batch_batches(tiny_store, batch):
    """Gathering several batches per block changes no batch: equal to one block per batch, and
    the targets are the store's grids of the rows served."""
    ds = open_dataset(tiny_store)
    one = DeviceSplit(tiny_store, "train", "cpu", seed=2)
    one.block_bytes = 1  # a block per batch
    many = DeviceSplit(tiny_store, "train", "cpu", seed=2)
    many.block_bytes = 4 * 12 * 12 * 8 * 10  # blocks of 9 (batch 3) or 7 (batch 7) samples
    a, b = list(one.batches(batch, epoch=1)), list(many.batches(batch, epoch=1))
    assert len(a) == len(b) == -(-48 // batch)
    for (xa, ya, ra), (xb, yb, rb) in zip(a, b):
        assert torch.equal(xa, xb) and torch.equal(ya, yb) and torch.equal(ra, rb)
        want = ds.occupancy_grids(ra.numpy()).reshape(len(ra), -1)
        np.testing.assert_array_equal(yb.numpy().astype(bool), want)
    assert sorted(torch.cat([r for _, _, r in b]).tolist()) == list(range(48))


def test_device_split_same_batches_on_each_device(tiny_store, device):
    """The device's split (64 MB blocks on CUDA, one batch at a time on the CPU) serves the CPU's
    batches, and its unpacked targets are the store's grids."""
    ds = open_dataset(tiny_store)
    ref = list(DeviceSplit(tiny_store, "train", "cpu", seed=5).batches(5, epoch=3))
    got = list(DeviceSplit(tiny_store, "train", device, seed=5).batches(5, epoch=3))
    assert len(got) == len(ref) == -(-48 // 5)
    for (xa, ya, ra), (xb, yb, rb) in zip(ref, got):
        assert xb.device.type == torch.device(device).type and rb.device.type == "cpu"
        assert torch.equal(xa, xb.cpu()) and torch.equal(ya, yb.cpu()) and torch.equal(ra, rb.cpu())
        want = ds.occupancy_grids(rb.cpu().numpy()).reshape(len(rb), -1)
        np.testing.assert_array_equal(yb.cpu().numpy().astype(bool), want)


@pytest.mark.parametrize("model, in_memory", [("paper", "yes"), ("conv", "no"), ("kin", "no"), ("box", "yes"),
                                              ("implicit", "no")])
def test_loss_falls(tiny_store, tmp_path, model, in_memory, device):
    """The trainer learns the tiny store on each device (fused Adam and TF32 on CUDA)."""
    s = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / model), model=model, epochs=8,
                          lr=3e-3, in_memory=in_memory, **{**SMALL, "device": device}))
    import csv

    rows = list(csv.DictReader(open(tmp_path / model / "log.csv")))
    assert len(rows) == 8 == s["epochs"]
    assert float(rows[-1]["train_loss"]) < 0.7 * float(rows[0]["train_loss"])
    ck = load_checkpoint(tmp_path / model)
    assert ck["epoch"] == s["best_epoch"] and ck["dataset"]["spec"]["robot"] == "tiny"
    assert (tmp_path / model / "curve.png").stat().st_size > 1000



def test_graphed_training_steps_equal_eager_ones_cuda(tiny_store, tmp_path):
    """--cuda-graph: steps replayed from a CUDA graph (after the op-by-op warm-up, an epoch's last,
    short batch op by op) train as op-by-op steps do: every epoch's losses and the last weights
    equal, bit for bit; a run resumed from the graphed run's checkpoint steps on as before."""
    import csv

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    base = dict(dataset=tiny_store, epochs=3, lr=3e-3, in_memory="yes", **{**SMALL, "batch": 7, "device": "cuda:0"})
    runs = {g: train(TrainConfig(out=str(tmp_path / str(g)), cuda_graph=g, **base)) for g in (False, True)}
    assert runs[True]["steps"] == runs[False]["steps"] == 3 * 7  # 6 of 7 samples, 1 of 6, an epoch
    logs = [[(r["train_loss"], r["eval_loss"]) for r in csv.DictReader(open(tmp_path / str(g) / "log.csv"))]
            for g in (False, True)]
    assert logs[0] == logs[1]
    states = [load_checkpoint(tmp_path / str(g) / "last.pt")["model_state"] for g in (False, True)]
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    more = {g: train(TrainConfig(out=str(tmp_path / str(g)), cuda_graph=g, resume=True, **{**base, "epochs": 5}))
            for g in (False, True)}
    assert more[True]["best_eval_loss"] == more[False]["best_eval_loss"]


@pytest.mark.parametrize("model", ["paper", "implicit"])
def test_compiled_training_forward_trains_as_op_by_op(tiny_store, tmp_path, model):
    """--compile eager (torch.compile's tracing without its compiler; implicit breaks the trace
    at Warp's launches): every epoch's losses and the last weights equal op by op's bit for bit,
    the checkpoint is the plain module's (it loads into one); the setting is in the run's model
    key, so a resume without it is refused; with --cuda-graph it is refused in one line."""
    import csv

    from training.trainer import CheckpointError

    base = dict(dataset=tiny_store, epochs=2, lr=3e-3, in_memory="yes", model=model, **{**SMALL, "batch": 7},
                **({"loss": "bce", "queries": 16} if model == "implicit" else {}))
    from torch._dynamo.utils import counters

    graphs = {}
    for c in ("off", "eager"):
        torch._dynamo.reset()
        counters.clear()
        train(TrainConfig(out=str(tmp_path / c), compile=c, **base))
        graphs[c] = counters["stats"]["unique_graphs"]
    assert graphs["off"] == 0 and graphs["eager"] >= 1  # the forward went through torch.compile, only when asked
    logs = [[(r["train_loss"], r["eval_loss"]) for r in csv.DictReader(open(tmp_path / c / "log.csv"))]
            for c in ("off", "eager")]
    assert logs[0] == logs[1] and len(logs[0]) == 2
    states = [load_checkpoint(tmp_path / c / "last.pt")["model_state"] for c in ("off", "eager")]
    assert list(states[0]) == list(states[1]) and all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    with pytest.raises(CheckpointError, match="made with"):
        train(TrainConfig(out=str(tmp_path / "eager"), resume=True, **{**base, "epochs": 3}))
    with pytest.raises(ValueError, match="choose one"):
        TrainConfig(dataset=tiny_store, compile="inductor", cuda_graph=True)


def test_inductor_compiled_training_is_close_to_op_by_op(tiny_store, tmp_path):
    """--compile (inductor, a compiled forward of fused kernels): the paper network's losses
    within float32 rounding of op by op's, epoch by epoch; without the C++ compiler inductor calls
    on the CPU, refused in one line before the run's folder exists."""
    import csv

    from torch._inductor import config

    with config.patch({"cpp.cxx": (None, "no-such-c++")}):
        with pytest.raises(ValueError, match=r"needs a C\+\+ compiler \(no-such-c\+\+ not found"):
            train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "none"), compile="inductor", **SMALL))
    assert not (tmp_path / "none").exists()

    base = dict(dataset=tiny_store, epochs=2, lr=3e-3, in_memory="yes", **{**SMALL, "batch": 7})
    for c in ("off", "inductor"):
        train(TrainConfig(out=str(tmp_path / c), compile=c, **base))
    logs = [[(float(r["train_loss"]), float(r["eval_loss"])) for r in csv.DictReader(open(tmp_path / c / "log.csv"))]
            for c in ("off", "inductor")]
    np.testing.assert_allclose(logs[1], logs[0], rtol=1e-4)


def test_graphable_says_why_a_run_steps_op_by_op(tiny_store):
    """Where a CUDA graph cannot replay a run's steps, the line names why: no CUDA device, several
    ranks, a changing learning rate, a model that draws per-step queries."""
    from training.trainer import graphable

    net = build_model("paper", 2, (12, 12, 8), (8, 8))
    cfg = TrainConfig(dataset=tiny_store, cuda_graph=True)
    assert graphable(cfg, net, "cpu", 1) == "a CUDA device"
    assert graphable(cfg, net, "cuda:0", 2) == "one process"
    for sched in (dict(schedule="cosine"), dict(warmup=100)):
        assert graphable(TrainConfig(dataset=tiny_store, **sched), net, "cuda:0", 1) == "a constant learning rate"
    assert graphable(TrainConfig(dataset=tiny_store, model="implicit"), net, "cuda:0", 1) == \
        "fixed inputs (implicit draws its queries or rows per step)"
    assert graphable(cfg, net, "cuda:0", 1) is None


def test_best_checkpoint_holds_the_best_epochs_parameters(tiny_store, tmp_path):
    """best.pt is written with last.pt, not at each improvement: its parameters must still be the
    best epoch's, i.e. give the best evaluation loss when recomputed from the store."""
    s = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "b"), epochs=10, lr=3e-2, save_every=4,
                          in_memory="yes", **SMALL))
    ck = load_checkpoint(tmp_path / "b")
    assert ck["epoch"] == s["best_epoch"] < s["last_epoch"] and "optimizer_state" not in ck
    model = build_model("paper", 2, (12, 12, 8), SMALL["hidden"])
    model.load_state_dict(ck["model_state"])
    tot = n = 0
    with torch.no_grad():
        for x, y, _ in DeviceSplit(tiny_store, "eval", "cpu", seed=0).batches(8):
            tot += float(torch.nn.functional.mse_loss(model(x), y)) * len(x)
            n += len(x)
    assert n == 12 and tot / n == pytest.approx(s["best_eval_loss"], rel=1e-5)
    last = load_checkpoint(tmp_path / "b" / "last.pt")
    assert last["epoch"] == 9 and "optimizer_state" in last

@pytest.mark.parametrize("in_memory", ["yes", "no"])
def test_eval_loss_takes_the_first_eval_rows(tiny_store, tmp_path, in_memory):
    """``eval_rows``: each epoch's eval loss is the loss over the eval split's first N rows (the
    store's own, recomputed here from the run's last parameters), the whole split with 0 or with
    N at least its size; a negative N is refused in one line."""
    from training.trainer import EVAL_ROWS

    ds = open_dataset(tiny_store)
    rows = ds.split()[1]  # 12 eval rows, in store order
    ((x_all, y_all, at),) = DeviceSplit(tiny_store, "eval", "cpu").batches(len(rows))
    assert at.tolist() == list(rows)
    assert torch.equal(y_all, unpack_bits_torch(torch.as_tensor(ds.rows("occupancy", rows.start, rows.stop)),
                                                math.prod(ds.grid_shape)))
    for eval_rows, n in ((5, 5), (0, 12), (40, 12)):
        run = tmp_path / f"{in_memory}-{eval_rows}"
        s = train(TrainConfig(dataset=tiny_store, out=str(run), epochs=2, eval_rows=eval_rows, in_memory=in_memory,
                              **SMALL))
        model = build_model("paper", 2, (12, 12, 8), SMALL["hidden"])
        model.load_state_dict(load_checkpoint(run / "last.pt")["model_state"])
        with torch.no_grad():
            want = float(torch.nn.functional.mse_loss(model(x_all[:n]), y_all[:n]))
        logged = [float(r["eval_loss"]) for r in csv.DictReader(open(run / "log.csv"))]
        assert s["last_epoch"] == 1 and logged[-1] == pytest.approx(want, rel=1e-5), (eval_rows, logged, want)
    assert TrainConfig(dataset=tiny_store).eval_rows == EVAL_ROWS == 10_000
    with pytest.raises(ValueError, match=r"Expected --eval-rows >= 0 \(0: the whole eval split\). Got -1"):
        TrainConfig(dataset=tiny_store, eval_rows=-1)


def test_resume_equals_uninterrupted(tiny_store, tmp_path):
    full = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "full"), epochs=6, **SMALL))
    part = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "part"), epochs=3, **SMALL))
    assert part["last_epoch"] == 2
    done = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "part"), epochs=6, resume=True,
                             **SMALL))
    assert done["steps"] == full["steps"] and done["best_eval_loss"] == full["best_eval_loss"]
    a = load_checkpoint(tmp_path / "full" / "last.pt")["model_state"]
    b = load_checkpoint(tmp_path / "part" / "last.pt")["model_state"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_time_budget_stops_within_an_epoch(tiny_store, tmp_path):
    """A budget that is over before training starts still takes one step, then stops: the same
    budget binds every model whatever its epoch's length; an epoch's rate counts the samples it saw."""
    s = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "t"), epochs=5, max_minutes=1e-9,
                          in_memory="yes", **SMALL))
    assert s["stopped"] == "time budget" and s["epochs"] == 1 and s["steps"] == 1
    import csv

    row, = csv.DictReader(open(tmp_path / "t" / "log.csv"))
    assert float(row["train_samples_per_s"]) == pytest.approx(8 / float(row["epoch_seconds"]))
    full = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "f"), epochs=1, in_memory="yes", **SMALL))
    assert full["steps"] == 48 // 8


def test_schedule_warms_up_then_follows_the_cosine_to_the_nearer_horizon():
    from training.trainer import Schedule

    cfg = TrainConfig(dataset="x", lr=1.0, schedule="cosine", warmup=10, optimizer="adamw")
    s = Schedule(cfg, total_steps=110)
    assert [s(0), s(4), s(9)] == pytest.approx([0.1, 0.5, 1.0])
    assert [s(10), s(60), s(110), s(500)] == pytest.approx([1.0, 0.5, 0.0, 0.0])
    timed = Schedule(cfg, total_steps=10**9, budget_s=100.0)
    assert [timed(10, 0.0), timed(10, 50.0), timed(10, 100.0)] == pytest.approx([1.0, 0.5, 0.0])
    assert Schedule(cfg, total_steps=110, budget_s=1e9)(60, 1.0) == pytest.approx(0.5)  # steps nearer
    flat = Schedule(TrainConfig(dataset="x", lr=0.5, warmup=2), total_steps=5)
    assert [flat(0), flat(1), flat(2), flat(99)] == [0.25, 0.5, 0.5, 0.5]


def test_bf16_recipe_is_float32_where_bfloat16_is_not_native(tiny_store, tmp_path):
    """amp=bf16 on a CPU without native bfloat16 (emulated there, several times slower) trains
    bit for bit as amp=off, and its summary says off; on one with it, the forward is bfloat16."""
    from training.compare import VARIANTS
    from training.trainer import _autocast, bf16_native

    native = bf16_native("cpu")
    kw = {**SMALL, **VARIANTS["fc"], "batch": 8, "epochs": 2, "device": "cpu"}
    with _autocast(TrainConfig(dataset=tiny_store, **kw), "cpu"):
        dtype = torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3)).dtype
    assert dtype == (torch.bfloat16 if native else torch.float32)
    a = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "bf16"), **kw))
    b = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "off"), **{**kw, "amp": "off"}))
    assert (a["amp"], b["amp"]) == ("bf16" if native else "off", "off")
    if not native:
        pa, pb = (load_checkpoint(tmp_path / r / "last.pt")["model_state"] for r in ("bf16", "off"))
        for k, v in pa.items():
            torch.testing.assert_close(v, pb[k], rtol=0, atol=0)


def test_cpu_card_names_the_processor_its_cores_and_native_bfloat16():
    """A CPU figure's card says what ran it: the model of /proc/cpuinfo, the cores this process
    may use, and whether the bf16 recipes' autocast was taken there (it is what moves their rate)."""
    import os
    import re
    from pathlib import Path

    from factory.devices import card

    name = card("cpu")
    cpuinfo = Path("/proc/cpuinfo")
    models = re.findall(r"^model name\s*:\s*(.+?)\s*$", cpuinfo.read_text(), re.M) if cpuinfo.exists() else []
    if models:
        assert name.startswith(f"CPU {models[0]}, ")
    assert f", {len(os.sched_getaffinity(0))} cores" in name
    native = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert name.endswith(", native bfloat16") == native


def test_fc_recipe_trains_and_resumes_bit_identically(tiny_store, tmp_path):
    """Ours (logits, BCE, AdamW, warm-up and cosine, bfloat16 autocast): the loss falls, the
    optimizer ran at the schedule's rate, and a resumed run ends where an uninterrupted one does."""
    import csv

    from training.compare import VARIANTS
    from training.trainer import Schedule

    recipe = {**VARIANTS["fc"], "batch": 8, "warmup": 4, "lr": 3e-3}
    kw = {**SMALL, **recipe, "epochs": 6, "decay_epochs": 6}
    full = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "full"), **kw))
    rows = list(csv.DictReader(open(tmp_path / "full" / "log.csv")))
    assert float(rows[-1]["train_loss"]) < 0.7 * float(rows[0]["train_loss"])
    last = load_checkpoint(tmp_path / "full" / "last.pt")
    cfg = TrainConfig(dataset=tiny_store, **kw)
    assert full["steps"] == 6 * 6 and last["config"]["model_key"]["decay_epochs"] == 6
    assert last["optimizer_state"]["param_groups"][0]["lr"] == pytest.approx(Schedule(cfg, 36)(35))
    train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "part"), **{**kw, "epochs": 3}))
    with pytest.raises(Exception, match="made with"):  # the horizon is part of the run
        train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "part"), resume=True, **{**kw, "decay_epochs": 9}))
    done = train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "part"), resume=True, **kw))
    assert done["best_eval_loss"] == full["best_eval_loss"]
    b = load_checkpoint(tmp_path / "part" / "last.pt")["model_state"]
    for k, v in last["model_state"].items():
        torch.testing.assert_close(v, b[k], rtol=0, atol=0)


def test_cli_recipe_with_flags_winning(tiny_store, tmp_path):
    """factory train --recipe fc: the recipe's model and settings, a flag given beside it wins."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "factory", "train", tiny_store, "--recipe", "fc", "--batch", "4",
                        "--epochs", "1", "--hidden", "8", "--device", "cpu", "--no-progress", "--eval-rows", "0",
                        "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    got = load_checkpoint(tmp_path / "r" / "last.pt")["config"]
    assert (got["model"], got["batch"], got["loss"], got["optimizer"], got["schedule"], got["amp"]) == \
        ("fc", 4, "bce", "adamw", "cosine", "bf16")
    assert got["eval_rows"] is None  # 0: the whole eval split


def test_compare_writes_one_row_per_model_and_regenerates(tiny_store, tmp_path):
    """factory compare: each variant trained by its recipe for the budget and evaluated; the
    table from the folder alone (factory report writes it again, identically); a rerun with one
    more variant trains only that one."""
    import subprocess
    import sys

    out = tmp_path / "reports" / "cmp"

    def run(*variants, minutes="0.01"):
        cmd = [sys.executable, "-m", "factory", "compare", tiny_store, "--minutes", minutes, "--hidden", "16",
               "--device", "cpu", "--no-progress", "--out", str(out)]
        for v in variants:
            cmd += ["--variant", v]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=600)

    def ok(r):
        assert r.returncode == 0, r.stderr[-2000:]

    ok(run("paper"))
    stamp = (out / "runs" / "paper" / "summary.json").stat().st_mtime_ns
    ok(run("fc", "rule"))
    assert (out / "runs" / "paper" / "summary.json").stat().st_mtime_ns == stamp
    settings = (out / "compare.json").read_text()
    r = run("conv", minutes="0.02")  # another budget over the folder: refused, nothing touched
    assert r.returncode != 0 and "minutes: 0.01 there vs 0.02 asked" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert (out / "compare.json").read_text() == settings and not (out / "runs" / "conv").exists()
    text = (out / "comparison.md").read_text()
    assert "48 training and 12 eval samples; fully connected widths [16] for every model." in text
    from factory.spec import GENERATOR

    store_line = next(ln for ln in text.splitlines() if ln.startswith("The store: "))
    assert ", 60 samples, seed " in store_line and store_line.endswith(f"generator revision {GENERATOR}.")
    rows = {r[0]: r for r in table_rows(text)}
    for v in ("paper", "fc"):
        ev = json.loads((out / v / "summary.json").read_text())
        assert rows[f"[{v}]({v}/report.md)"][4] == f"{ev['best_f1_pct']:.2f} ({ev['tau_best_f1']:.2f})"
        assert json.loads((out / v / "run.json").read_text())["command"].startswith("factory compare")
    assert load_checkpoint(out / "runs" / "fc" / "last.pt")["config"]["optimizer"] == "adamw"
    assert rows["[rule](rule/report.md)"][1:4] == ["0", "untrained", "0"]  # implicit's geometry rule, untrained
    assert text.splitlines()[0].endswith(", 0.01 min of training each (rule: untrained, none)")
    (out / "comparison.md").unlink()
    r = subprocess.run([sys.executable, "-m", "factory", "report"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and (out / "comparison.md").read_text() == text, r.stderr[-2000:]


def test_train_refusals(tiny_store, tmp_path):
    from training import CheckpointError

    train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "r"), epochs=1, **SMALL))
    with pytest.raises(CheckpointError, match="already holds a run"):
        train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "r"), epochs=1, **SMALL))
    with pytest.raises(CheckpointError, match="made with"):
        train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "r"), epochs=2, resume=True,
                          **{**SMALL, "batch": 4}))
    with pytest.raises(ValueError, match="--loss mse"):
        TrainConfig(dataset=tiny_store, model="paper", loss="bce")
    with pytest.raises(ValueError, match="logits"):
        TrainConfig(dataset=tiny_store, model="fc", loss="mse")
    with pytest.raises(ValueError, match="--weight-decay needs --optimizer adamw"):
        TrainConfig(dataset=tiny_store, weight_decay=0.1)
    with pytest.raises(ValueError, match="--schedule one of"):
        TrainConfig(dataset=tiny_store, schedule="linear")


def test_cli_errors(tiny_store, tmp_path):
    import subprocess
    import sys

    def cli(*a):
        return subprocess.run([sys.executable, "-m", "factory", *a], capture_output=True, text=True)

    r = cli("train", str(tmp_path / "nothing.zarr"))
    assert r.returncode == 1 and r.stderr.count("\n") == 1, r.stderr
    import shutil

    part = tmp_path / "partial.zarr"
    shutil.copytree(tiny_store, part)
    (part / "records" / "000002.json").unlink()  # as if the build were stopped before shard 2
    r = cli("train", str(part))
    assert r.returncode == 1 and "2 of 3 shards done" in r.stderr, r.stderr


def test_paper_models_shapes():
    m = build_model("paper", 7, (80, 80, 80))
    assert m(torch.zeros(2, 14)).shape == (2, 80 ** 3)
    assert [l.out_features for l in m.fc if isinstance(l, torch.nn.Linear)] == [125, 250, 500, 1000]
    m = build_model("paper", 8, (26, 26, 26))
    assert [l.out_features for l in m.net if isinstance(l, torch.nn.Linear)] == [500, 1000, 2000, 4000, 26 ** 3]
    assert isinstance(m.net[-1], torch.nn.ReLU)
    c = build_model("conv", 9, (41, 50, 3))
    assert c(torch.zeros(3, 18)).shape == (3, 41 * 50 * 3)


@pytest.mark.parametrize("recipe", [[], ["--recipe", "fc", "--warmup", "2", "--max-minutes", "5"]])
def test_torchrun_ddp_on_cpu(tiny_store, tmp_path, recipe):
    """The same command under torchrun: two gloo ranks train one model, rank 0 writes it (also
    with ours, whose cosine follows the time budget: the ranks agree on the elapsed time)."""
    import json
    import subprocess
    import sys

    out = tmp_path / "ddp"
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
                        "-m", "factory", "train", tiny_store, "--out", str(out), "--device", "cpu",
                        "--hidden", "32", "64", "--epochs", "4", "--batch", "8", "--lr", "3e-3",
                        "--no-progress", *recipe], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["epochs"] == 4
    h = load_checkpoint(out / "last.pt")["history"]
    assert h[-1]["train_loss"] < h[0]["train_loss"]


STUDY_ARGS = ["--samples", "10", "--steps", "3", "--epochs", "2", "--hidden", "16", "32", "--device",
              "cpu", "--no-progress"]


@pytest.fixture(scope="module")
def tiny_studies(tmp_path_factory):
    """Both studies at 10 samples per robot, every robot of Table I (built once per module)."""
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("studies")
    for study in ("resolution", "robots"):
        cmd = [sys.executable, "-m", "factory", "study", study, "--out", str(root / study), *STUDY_ARGS]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr[-3000:]
    return root


@pytest.mark.parametrize("study", ["resolution", "robots"])
def test_study_runs_end_to_end_and_resumes(tiny_studies, study):
    import shutil
    import subprocess
    import sys

    from training.study import STUDIES

    out = tiny_studies / study
    text = (out / "report.md").read_text()
    firsts = [r[:1] for r in table_rows(text)]
    for name in STUDIES[study]:
        assert [name] in firsts and (out / name / "report.md").exists()
        assert json.loads((out / name / "run.json").read_text())["card"].startswith("cpu")
    assert (out / "f1.png").stat().st_size > 1000
    # Fig. 3 from every run's log, whose lowest evaluation loss is the epoch its summary kept
    assert (out / "eval_loss.png").stat().st_size > 1000 and "![eval_loss.png](eval_loss.png)" in text
    for name in STUDIES[study]:
        log = np.genfromtxt(out / "runs" / name / "log.csv", delimiter=",", names=True)
        best = json.loads((out / "runs" / name / "summary.json").read_text())["best_epoch"]
        assert np.atleast_1d(log["epoch"])[np.argmin(np.atleast_1d(log["eval_loss"]))] == best
    stamp = {p: p.stat().st_mtime_ns for p in out.glob("*/summary.json")}
    shutil.rmtree(out / "data")  # finished robots need no store (folders copied without data/)
    cmd = [sys.executable, "-m", "factory", "study", study, "--out", str(out), *STUDY_ARGS]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert stamp == {p: p.stat().st_mtime_ns for p in out.glob("*/summary.json")}, "finished steps are skipped"
    assert not list((out / "data").glob("*.zarr")), "no store is rebuilt for a finished robot"


def test_report_regenerates_studies_and_combines_them(tiny_studies, tmp_path):
    """``factory report`` writes each study's report.md again from its folder alone (the same
    text the study wrote), and the combined report over both: every robot of Table I once, the
    trends' Spearman rho recomputed here from the per-robot summaries, both figures."""
    import shutil
    import subprocess
    import sys

    from scipy import stats

    from evaluation import paper

    dirs = [tmp_path / "robots", tmp_path / "resolution"]
    for d in dirs:
        shutil.copytree(tiny_studies / d.name, d, ignore=shutil.ignore_patterns("data", "*.pt"))
    written = {d: (d / "report.md").read_text() for d in dirs}
    for d in dirs:
        (d / "report.md").unlink()
        (d / "f1.png").unlink()
    out = tmp_path / "combined"
    r = subprocess.run([sys.executable, "-m", "factory", "report", *map(str, dirs), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    for d in dirs:
        assert (d / "report.md").read_text() == written[d] and (d / "f1.png").stat().st_size > 1000
    text = (out / "report.md").read_text()
    firsts = [r[0] for r in table_rows(text)]
    for name in paper.TABLE_I:
        assert firsts.count(name) == 1, name
    assert "kuka10 (robots)" in text  # the first folder wins

    def summary(name):
        d = dirs[0] if name in paper.BASE_SET else dirs[1]
        return json.loads((d / name / "summary.json").read_text())

    res = [summary(n) for n in paper.RESOLUTION_SET]
    rho = stats.spearmanr([1000, 3375, 8000, 15625, 27000, 512000], [s["best_f1_pct"] for s in res]).statistic
    assert f"Spearman rho = {rho:.2f} over 6 robots" in text
    base = [summary(n) for n in paper.BASE_SET]
    rho = stats.spearmanr([s["space_usage_pct"] for s in base], [s["best_f1_pct"] for s in base]).statistic
    assert f"Spearman rho = {rho:.2f} over 10 robots" in text
    for f in ("f1_vs_space_usage.png", "f1_vs_grid_size.png"):
        assert (out / f).stat().st_size > 5000
    r = subprocess.run([sys.executable, "-m", "factory", "report", str(tmp_path), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith(("Warp", " "))]
    assert r.returncode != 0 and len(lines) == 1 and "not a study folder" in lines[0], r.stderr
    # no folders named: every study under reports/, the figures page and the index again
    work = tmp_path / "project"
    for d in [*dirs, out]:
        shutil.copytree(d, work / "reports" / d.name)
    (work / "reports" / "combined" / "report.md").unlink()
    (work / "docs" / "figures").mkdir(parents=True)
    (work / "docs" / "figures" / "a.json").write_text(json.dumps(
        {"command": "factory bench", "commit": "abc1234 + uncommitted changes", "date": "2026-12-16",
         "rows": [{"figure": "kernel rate, x", "value": 12345.6, "unit": "samples/s", "card": "CPU x"}]}))
    r = subprocess.run([sys.executable, "-m", "factory", "report"], cwd=work, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (["kernel rate, x", "12,346 samples/s", "CPU x", "`abc1234` + uncommitted changes", "`factory bench`"]
            in table_rows((work / "docs" / "figures.md").read_text()))
    index = (work / "reports" / "README.md").read_text()
    for name in ("robots", "resolution", "combined"):
        assert f"[{name}]({name}/report.md)" in index
    again = (work / "reports" / "combined" / "report.md").read_text()
    assert all([r[0] for r in table_rows(again)].count(name) == 1 for name in paper.TABLE_I)
    assert (work / "reports" / "robots" / "report.md").read_text() == written[dirs[0]]


def test_study_jobs_from_a_stdin_script_run_here_and_are_recorded_so(tmp_path):
    """A study asked for ``--jobs 2`` by a script read from standard input (whose ``__main__`` a
    spawned process cannot run again) runs its robots in this process, says so once, and records
    each evaluation as alone on the card (``jobs`` 1: nothing to time again)."""
    import subprocess
    import sys

    args = ["study", "resolution", "--samples", "10", "--steps", "3", "--epochs", "2", "--hidden", "16", "32",
            "--device", "cpu", "--out", str(tmp_path / "s"), "--no-progress", "--jobs", "2", "--robot", "kuka10"]
    script = f"import sys\nfrom factory.cli import main\nsys.exit(main({args!r}))\n"
    r = subprocess.run([sys.executable, "-"], input=script, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count("the study's robots one at a time in this process, not 2 processes") == 1
    assert json.loads((tmp_path / "s" / "kuka10" / "run.json").read_text())["jobs"] == 1
    assert not (tmp_path / "s" / "kuka10" / "timing.json").exists()


def test_study_jobs_and_settings_refusal(tmp_path):
    """Two robots at once (``--jobs 2``) give what one robot at a time gives; a rerun over the
    folder with other settings is refused in one line naming the difference, changing nothing; one
    asking for ``--cuda-graph`` (how the steps run) is not another setting."""
    import subprocess
    import sys

    def study(out, *extra, samples="10", robots=("kuka10", "kuka15")):
        cmd = [sys.executable, "-m", "factory", "study", "resolution", "--samples", samples, "--steps",
               "3", "--epochs", "2", "--hidden", "16", "32", "--device", "cpu", "--out", str(out),
               "--no-progress", *extra] + [a for r in robots for a in ("--robot", r)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=900)

    r1, r2 = study(tmp_path / "one", robots=("kuka10",)), study(tmp_path / "two", "--jobs", "2")
    assert r1.returncode == 0 and r2.returncode == 0, (r1.stderr[-2000:], r2.stderr[-2000:])
    a, b = (json.loads((tmp_path / d / "kuka10" / "summary.json").read_text()) for d in ("one", "two"))
    assert a["best_f1_pct"] == b["best_f1_pct"] and a["space_usage_pct"] == b["space_usage_pct"]
    assert ["kuka15"] in [r[:1] for r in table_rows((tmp_path / "two" / "report.md").read_text())]
    # jobs sharing the device: each network timed again alone afterwards, and the report shows that timing
    assert [json.loads((tmp_path / d / "kuka10" / "run.json").read_text())["jobs"] for d in ("one", "two")] == [1, 2]
    assert not (tmp_path / "one" / "kuka10" / "timing.json").exists()
    timing = json.loads((tmp_path / "two" / "kuka10" / "timing.json").read_text())
    assert timing["alone"] and timing["latency_ms_cpu"] > 0
    row = next(r for r in table_rows((tmp_path / "two" / "report.md").read_text()) if r[0] == "kuka10")
    assert row[-1].startswith(f"{timing['latency_ms_cpu']:.3f}"), row
    page = (tmp_path / "two" / "kuka10" / "report.md").read_text()  # the robot's own page says the same
    assert next(r for r in table_rows(page) if r[0] == "kuka10") == row and "Prediction timed again alone" in page
    assert [r[1] for r in table_rows(page) if r[0] == "latency_ms_cpu"] == [f"{timing['latency_ms_cpu']:.4g}"]
    # a report over evaluations timed beside other jobs and not yet again alone names them in a line
    import shutil

    from training.study import study_report

    assert "shared the card" not in (tmp_path / "two" / "report.md").read_text()
    shutil.copytree(tmp_path / "two", tmp_path / "shared")
    (tmp_path / "shared" / "kuka10" / "timing.json").unlink()
    said = [ln for ln in study_report(tmp_path / "shared").read_text().splitlines() if "shared the card" in ln]
    assert len(said) == 1 and " of kuka10: " in said[0] and "--jobs 2)" in said[0], said
    r = study(tmp_path / "shared", robots=("kuka15",))  # kuka10 not asked for: timed again alone all the same
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((tmp_path / "shared" / "kuka10" / "timing.json").read_text())["alone"]
    assert "shared the card" not in (tmp_path / "shared" / "report.md").read_text()
    # the training table names the card of the prediction figures (timing.json's) beside the training's
    retimed = json.loads((tmp_path / "shared" / "kuka10" / "timing.json").read_text())
    (tmp_path / "shared" / "kuka10" / "timing.json").write_text(json.dumps({**retimed, "card": "another card"}))
    trained_on = json.loads((tmp_path / "shared" / "kuka10" / "run.json").read_text())["card"]
    row = [r for r in table_rows(study_report(tmp_path / "shared").read_text()) if r[0] == "kuka10"][-1]
    assert row[7:9] == ["another card", trained_on], row
    stamp = {p: p.stat().st_mtime_ns for p in (tmp_path / "two").rglob("*") if p.is_file()}
    for r, word in ((study(tmp_path / "two", samples="12"), "samples: 10 there vs 12 asked"),
                    (study(tmp_path / "two", "--model", "conv"), "model: 'paper' there vs 'conv' asked")):
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith(("Warp", " "))]
        assert r.returncode != 0 and len(lines) == 1 and word in lines[0], r.stderr
    assert stamp == {p: p.stat().st_mtime_ns for p in (tmp_path / "two").rglob("*") if p.is_file()}
    # --cuda-graph changes how steps run, not what they compute: a resume with it is no other setting
    summaries = {p: p.stat().st_mtime_ns for p in (tmp_path / "two").rglob("summary.json")}
    r = study(tmp_path / "two", "--cuda-graph")
    assert r.returncode == 0, r.stderr[-2000:]
    assert summaries == {p: p.stat().st_mtime_ns for p in (tmp_path / "two").rglob("summary.json")}


def test_study_trains_ours_beside_for_as_long(tmp_path):
    """``--ours kin``: on each robot's store, kin under its recipe for the seconds the paper's
    network trained there, evaluated, reported beside it; a rerun trains nothing again and one
    asking for another model beside is refused."""
    import subprocess
    import sys

    out = tmp_path / "robots"
    cmd = [sys.executable, "-m", "factory", "study", "robots", "--robot", "ur3", "--ours", "kin",
           "--out", str(out), *STUDY_ARGS]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    paper_run = json.loads((out / "runs" / "ur3" / "summary.json").read_text())
    ck = load_checkpoint(out / "runs" / "ur3-kin" / "last.pt")
    assert ck["config"]["model"] == "kin" and ck["config"]["optimizer"] == "adamw"
    assert ck["config"]["max_minutes"] == paper_run["seconds"] / 60
    ours = json.loads((out / "ur3-kin" / "summary.json").read_text())
    paper_eval = json.loads((out / "ur3" / "summary.json").read_text())
    text = (out / "report.md").read_text()
    row = next(r for r in table_rows(text) if r[0] == "[ur3](ur3-kin/report.md)")
    assert row[1:4] == [f"{paper_eval['best_f1_pct']:.1f} ({paper_eval['tau_best_f1']:.2f})",
                        f"{ours['best_f1_pct']:.1f} ({ours['tau_best_f1']:.2f})",
                        f"{ours['best_f1_pct'] - paper_eval['best_f1_pct']:+.1f}"]
    assert "kin beside it on the same store for as long." in text and "not yet run beside" not in text
    import shutil

    from training.study import study_report

    shutil.copytree(out, tmp_path / "partial")  # paper finished on ur3, kin not yet: the report says so
    (tmp_path / "partial" / "ur3-kin" / "summary.json").unlink()
    partial = study_report(tmp_path / "partial").read_text()
    assert "kin not yet run beside paper on: ur3." in partial
    assert not any(r[0] == "[ur3](ur3-kin/report.md)" for r in table_rows(partial))
    r = subprocess.run([sys.executable, "-m", "factory", "report", str(out), "--out", str(tmp_path / "both")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    combined = table_rows((tmp_path / "both" / "report.md").read_text())
    assert ["[ur3](../robots/ur3-kin/report.md)", *row[1:]] in combined
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("summary.json")}
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=900).returncode == 0
    assert stamp == {p: p.stat().st_mtime_ns for p in out.rglob("summary.json")}
    r = subprocess.run([*cmd[:cmd.index("kin")], "fc", *cmd[cmd.index("kin") + 1:]], capture_output=True,
                       text=True, timeout=900)
    assert r.returncode != 0 and "ours: 'kin' there vs 'fc' asked" in r.stderr
    # the folder records what each model trains with, and a resume trains with that, not with a default
    # changed since (here kin's lr, as if its default had been 0.004 when the folder began)
    from training.compare import VARIANTS
    from training.trainer import recipe

    settings = json.loads((out / "study.json").read_text())
    assert settings["recipes"] == {"paper": recipe(VARIANTS["paper"]), "kin": recipe(VARIANTS["kin"])}
    assert f"- kin: loss bce, batch {VARIANTS['kin']['batch']}, lr {VARIANTS['kin']['lr']}," in text
    settings["recipes"]["kin"]["lr"] = 0.004
    (out / "study.json").write_text(json.dumps(settings))
    shutil.rmtree(out / "runs" / "ur3-kin")
    shutil.rmtree(out / "ur3-kin")
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=900).returncode == 0
    assert load_checkpoint(out / "runs" / "ur3-kin" / "last.pt")["config"]["lr"] == 0.004
    assert json.loads((out / "study.json").read_text())["recipes"]["kin"]["lr"] == 0.004
    # an older folder without recipes records today's and goes on
    del settings["recipes"]
    (out / "study.json").write_text(json.dumps(settings))
    assert subprocess.run(cmd, capture_output=True, text=True, timeout=900).returncode == 0
    assert json.loads((out / "study.json").read_text())["recipes"]["kin"] == recipe(VARIANTS["kin"])


def test_predictor_answers_what_training_fed_and_refuses_bad_motions(tiny_store, tmp_path):
    """``Predictor``: for the store's own eval motions, the probabilities the network gives the
    inputs the training data path makes of them (``DeviceSplit``), bit for bit; occupancy is
    probability > tau, a collision is a predicted voxel in the obstacles; a joint outside its
    limits, a wrong shape and a wrong obstacle grid are refused in one line."""
    from factory import open_dataset
    from training import DeviceSplit, Predictor, TrainConfig, probabilities, train
    from training.evaluate import load_model

    run = tmp_path / "run"
    train(TrainConfig(dataset=tiny_store, out=str(run), epochs=2, hidden=(8, 8), device="cpu", progress=False))
    ds = open_dataset(tiny_store)
    rows = ds.split()[1]
    c0, c1 = ds.rows("c0", rows.start, rows.stop), ds.rows("c1", rows.start, rows.stop)
    model, _ = load_model(run, "cpu")
    x = DeviceSplit(tiny_store, "eval", "cpu").x
    with torch.no_grad():
        want = probabilities(model, model(x)).reshape(len(x), *ds.grid_shape)
    p = Predictor(run, device="cpu")
    got = p.probabilities(c0, c1)
    assert got.shape == (len(rows), *ds.grid_shape) and torch.equal(got, want)
    assert torch.equal(p.probabilities(c0[3], c1[3]), want[3:4])  # one motion as (dof,) vectors
    tau = float(want.median())
    occ = p.occupancy(c0, c1, tau)
    assert torch.equal(occ, want > tau) and 0 < occ.sum() < occ.numel()
    obstacles = np.zeros(ds.grid_shape, bool)
    obstacles.flat[int(np.flatnonzero(occ[0].numpy())[0])] = True
    hits = p.collides(c0, c1, obstacles, tau)
    assert hits.tolist() == [bool((o.numpy() & obstacles).any()) for o in occ] and hits[0]
    lo, hi = np.asarray(p.robot.lower), np.asarray(p.robot.upper)
    bad = c1.astype(np.float64).copy()
    bad[2, 1] = hi[1] + 0.01 * (hi[1] - lo[1])
    for args, words in (((c0, bad), f"c1[2]: joint {p.robot.joint_names[1]} = "),
                        ((c0[:, :-1], c1), f"Expected c0 of shape (B, {p.robot.dof})"),
                        ((c0[:0], c1[:0]), "at least one motion")):
        with pytest.raises(ValueError, match=re.escape(words)):
            p.probabilities(*args)
    with pytest.raises(ValueError, match="Expected obstacles as a bool grid"):
        p.collides(c0, c1, obstacles.astype(np.uint8), tau)


def test_predictor_on_another_grid(tmp_path):
    """``Predictor(grid=...)`` of a model trained on a center store: a grid-locked one answers its
    own voxels repeated onto a grid twice as fine (numpy's repeat of its answers), an implicit one
    answers that grid's voxels (its own grid again: its answers there); a model trained on an
    overlap store, or asked a grid that does not cut its voxels, is refused in one line."""
    from conftest import TINY_URDF, tiny_spec

    from factory.build import build
    from training import Predictor, TrainConfig, train

    urdf = tmp_path / "tiny.urdf"
    urdf.write_text(TINY_URDF)
    store = build(tiny_spec(urdf, semantics="center"), str(tmp_path / "c.zarr"), device="cpu", progress=False).path
    paper, implicit = tmp_path / "paper", tmp_path / "implicit"
    train(TrainConfig(dataset=store, out=str(paper), epochs=1, hidden=(8, 8), device="cpu", progress=False))
    train(TrainConfig(dataset=store, out=str(implicit), epochs=1, hidden=(8, 8), device="cpu", progress=False,
                      model="implicit", loss="bce"))
    own = Predictor(paper, device="cpu")
    g = own.robot.grid
    fine = {"shape": [2 * n for n in g["shape"]], "voxel": g["voxel"] / 2, "origin": g["origin"]}
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(own.robot.lower), np.asarray(own.robot.upper)
    c0, c1 = (lo + (hi - lo) * rng.random((3, own.robot.dof)) for _ in range(2))
    coarse = own.probabilities(c0, c1).numpy()
    refined = Predictor(paper, device="cpu", grid=fine)
    assert refined.shape == tuple(fine["shape"])
    want = coarse.repeat(2, axis=1).repeat(2, axis=2).repeat(2, axis=3)
    np.testing.assert_array_equal(refined.probabilities(c0, c1).numpy(), want)
    queried = Predictor(implicit, device="cpu", grid=fine)
    assert queried.probabilities(c0, c1).shape == (3, *fine["shape"])
    same = Predictor(implicit, device="cpu", grid=dict(g))
    assert torch.equal(same.probabilities(c0, c1), Predictor(implicit, device="cpu").probabilities(c0, c1))
    odd = {**fine, "shape": [n + 1 for n in fine["shape"]]}
    with pytest.raises(ValueError, match="answers only on its grid"):
        Predictor(paper, device="cpu", grid=odd)
    overlap = build(tiny_spec(urdf), str(tmp_path / "o.zarr"), device="cpu", progress=False).path
    train(TrainConfig(dataset=overlap, out=str(tmp_path / "o"), epochs=1, hidden=(8, 8), device="cpu",
                      progress=False))
    with pytest.raises(ValueError, match="trained on a center store"):
        Predictor(tmp_path / "o", device="cpu", grid=fine)


def test_predictor_graphed_on_cuda_equals_op_by_op(tiny_store, tmp_path):
    """On CUDA a Predictor replays each batch size from its CUDA graph: the answers op by op, bit
    for bit, for two sizes asked in turn, an answer kept intact by the next call."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    from factory import open_dataset
    from training import Predictor, TrainConfig, train

    run = tmp_path / "run"
    train(TrainConfig(dataset=tiny_store, out=str(run), epochs=2, hidden=(8, 8), device="cpu", progress=False))
    ds = open_dataset(tiny_store)
    c0, c1 = ds.rows("c0", 0, 12), ds.rows("c1", 0, 12)
    graphed, eager = Predictor(run, device="cuda"), Predictor(run, device="cuda", graphed=False)
    assert graphed.graphed and not eager.graphed
    first = graphed.probabilities(c0, c1)
    for n in (12, 5, 12, 5):
        assert torch.equal(graphed.probabilities(c0[:n], c1[:n]), eager.probabilities(c0[:n], c1[:n]))
    assert torch.equal(first, eager.probabilities(c0, c1)) and len(graphed._graphs) == 2


def test_evaluate_refuses_another_robot_and_an_empty_eval_split(tiny_store, tmp_path):
    """A model scored on another robot's store of the same grid shape and joint count, or on
    an empty eval split (which once reported F1 100 %), is refused in one line."""
    from conftest import TINY_URDF, tiny_spec

    from factory.build import build
    from training import CheckpointError, TrainConfig, train
    from training.evaluate import evaluate

    run = tmp_path / "run"
    train(TrainConfig(dataset=tiny_store, out=str(run), epochs=1, hidden=(8, 8), device="cpu", progress=False))
    urdf = tmp_path / "tiny.urdf"
    urdf.write_text(TINY_URDF)
    other = build(tiny_spec(urdf, robot="other"), str(tmp_path / "other.zarr"), device="cpu", progress=False)
    with pytest.raises(CheckpointError, match="trained for robot 'tiny'"):
        evaluate(str(run), other.path, out=str(tmp_path / "e1"), device="cpu", progress=False)
    empty = build(tiny_spec(urdf, eval_fraction=0.0), str(tmp_path / "empty.zarr"), device="cpu", progress=False)
    with pytest.raises(CheckpointError, match="eval split holds 0 samples"):
        evaluate(str(run), empty.path, out=str(tmp_path / "e2"), device="cpu", progress=False)
    assert not (tmp_path / "e1").exists() and not (tmp_path / "e2").exists()
    row = evaluate(str(run), tiny_store, out=str(tmp_path / "e3"), device="cpu", progress=False, timing=False)
    assert 0 <= row["best_f1_pct"] <= 100


def test_a_training_set_size_reads_the_first_rows_of_the_train_split(tiny_store):
    import itertools

    train_rows, _ = open_dataset(tiny_store).split()
    split = DeviceSplit(tiny_store, "train", "cpu", limit=5)
    rows = sorted(r for _, _, rr in split.batches(2, 0) for r in rr.tolist())
    assert len(split) == 5 and rows == list(range(train_rows.start, train_rows.start + 5))
    stream = StoreStream(tiny_store, "train", limit=7, buffer_chunks=2)
    got = sorted(int(r) for _, _, r in itertools.islice(iter(stream), 100))
    assert got == list(range(train_rows.start, train_rows.start + 7))
    with pytest.raises(ValueError, match="train size in"):
        DeviceSplit(tiny_store, "train", "cpu", limit=len(train_rows) + 1)


def test_data_scale_margins_are_best_f1_differences_at_shared_sizes():
    """The report's margin lines: each trained model's best F1 minus the paper network's at the
    sizes both ran, in the rows' order, and its training rate over the paper network's where
    both have one; untrained models and sizes the paper lacks left out."""
    from training.datascale import _margin_lines

    rows = [{"model": "paper", "size": 10, "best_f1_pct": 70.0, "rate": 20000.0},
            {"model": "paper", "size": 100, "best_f1_pct": 80.5, "rate": 24000.0},
            {"model": "rule", "size": None, "best_f1_pct": 96.0, "rate": None},
            {"model": "implicit", "size": 10, "best_f1_pct": 95.25, "rate": 3000.0},
            {"model": "implicit", "size": 100, "best_f1_pct": 80.0, "rate": 12000.0},
            {"model": "implicit", "size": 1000, "best_f1_pct": 97.0, "rate": 14000.0}]
    rate = "- implicit over paper, training samples/s (median epoch): 0.15x at 10"
    assert _margin_lines(rows) == ["", "- implicit minus paper, best F1: +25.2 points at 10, -0.5 points at 100",
                                   rate + ", 0.50x at 100"]
    rows[4]["rate"] = None  # a run without its epochs' log: no multiple there
    assert _margin_lines(rows)[2] == rate
    assert _margin_lines(rows[2:]) == []


def test_data_scale_study_scores_every_size_on_one_eval_set(tmp_path):
    """``factory study data``: one store of the largest size plus the eval set; every (model,
    size) trained on that many rows and scored on the same eval rows; the report has a row and
    a point each; a rerun trains nothing again."""
    import subprocess
    import sys

    out = tmp_path / "reports" / "data-scale"
    cmd = [sys.executable, "-m", "factory", "study", "data", "--robot", "kuka10", "--sizes", "16", "8",
           "--models", "paper", "rule", "--eval-samples", "8", "--max-minutes", "0.01", "--steps", "3",
           "--hidden", "16", "32", "--device", "cpu", "--out", str(out), "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    ds = open_dataset(str(out / "data" / "kuka10.zarr"))
    assert len(ds) == 24 and ds.split() == (range(8, 24), range(0, 8))  # the eval rows first
    ds_rows = ds.occupancy[:]
    for n in (8, 16):
        ck = load_checkpoint(out / "runs" / f"paper-{n}" / "last.pt")
        assert ck["config"]["train_samples"] == n
        ev = json.loads((out / f"paper-{n}" / "summary.json").read_text())
        assert ev["eval_samples"] == 8 and ev["dataset"] == str(out / "data" / "kuka10.zarr")
    text = (out / "report.md").read_text()
    training, operating = text.split("Conservative operating point")  # its table: a row a run too
    sizes = [r[1] for r in table_rows(training) if r[0] == "paper"]
    assert sizes == ["8", "16"]
    # the rule takes no step: scored once, on the same eval rows, one row for every size
    assert [r[1:4] for r in table_rows(training) if r[0] == "rule"] == [["any", "0", "untrained"]]
    assert [r[:2] for r in table_rows(operating)[1:]] == [["paper", "8"], ["paper", "16"], ["rule", "any"]]
    # the work a pair takes: the paper network's two flops a multiply-add of 14 -> 16 -> 32 -> voxels;
    # the rule's distance-field lookups (implicit's reach)
    head, *body = table_rows(operating)
    assert head[-3:] == ["GFLOP a pair", "TFLOP/s batched", "M lookups a pair"]
    macs = 14 * 16 + 16 * 32 + 32 * ds.robot.voxels
    assert [r[-3] for r in body[:2]] == [f"{2 * macs / 1e9:.3f}"] * 2 and [r[-1] for r in body] == ["-", "-", "0.0"]
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["paper-16", "paper-8", "rule"]
    assert json.loads((out / "rule" / "summary.json").read_text())["eval_samples"] == 8
    assert (out / "f1_vs_size.png").stat().st_size > 5000
    stamp = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0 and stamp == {p: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json")}
    (out / "report.md").unlink()  # factory report writes it again from the folder
    r = subprocess.run([sys.executable, "-m", "factory", "report"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and (out / "report.md").read_text() == text, r.stderr[-2000:]
    assert "[data-scale](data-scale/report.md)" in (tmp_path / "reports" / "README.md").read_text()
    # a committed copy without runs/ (checkpoints, logs) and data/: the same report from it alone
    import shutil

    from training.datascale import data_scale_report

    kept = tmp_path / "kept"
    shutil.copytree(out, kept, ignore=lambda d, names: [n for n in names if Path(d) == out and n in ("runs", "data")])
    (kept / "report.md").unlink()
    assert data_scale_report(kept).read_text() == text
    # a run trained on another card (a later window's): the table names each row's card
    run = kept / "paper-16" / "run.json"
    run.write_text(json.dumps({**json.loads(run.read_text()), "card": "cuda:0 (NVIDIA H200)"}))
    here = json.loads((kept / "paper-8" / "run.json").read_text())["card"]
    head, *body = table_rows(data_scale_report(kept).read_text().split("Conservative operating point")[0])
    assert head[-1] == "card" and [(r[:2], r[-1]) for r in body] == [
        (["paper", "8"], here), (["paper", "16"], "cuda:0 (NVIDIA H200)"), (["rule", "any"], here)]

    # another budget over the folder: refused in one line, nothing touched
    other = [*cmd[:cmd.index("--max-minutes") + 1], "0.02", *cmd[cmd.index("--max-minutes") + 2:]]
    r = subprocess.run(other, capture_output=True, text=True, timeout=900)
    assert r.returncode != 0 and "max_minutes: 0.01 there vs 0.02 asked" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    # a larger size later, on a fresh machine (no store): its store has the same eval rows first,
    # so only the new size trains and the report keeps the earlier ones beside it; it trains with the
    # recipe the folder recorded (here as if the paper recipe's default lr had changed since: 0.005 there)
    from training.compare import VARIANTS
    from training.trainer import recipe

    settings = json.loads((out / "study.json").read_text())
    assert settings["recipes"] == {m: recipe(VARIANTS[m]) for m in ("paper", "rule")}
    assert "queries" not in settings["recipes"]["rule"]  # the rule takes no training step: none drawn
    settings["recipes"]["paper"]["lr"] = 0.005
    (out / "study.json").write_text(json.dumps(settings))
    shutil.rmtree(out / "data")
    bigger = [*cmd[:cmd.index("--sizes") + 1], "32", *cmd[cmd.index("--sizes") + 3:]]
    r = subprocess.run(bigger, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert stamp == {p: p.stat().st_mtime_ns for p in out.glob("runs/*/summary.json") if "32" not in p.parent.name}
    big = open_dataset(str(out / "data" / "kuka10.zarr"))
    assert len(big) == 40 and big.split()[1] == range(0, 8)
    np.testing.assert_array_equal(big.occupancy[:24], ds_rows)
    assert json.loads((out / "study.json").read_text())["sizes"] == [8, 16, 32]
    assert load_checkpoint(out / "runs" / "paper-32" / "last.pt")["config"]["lr"] == 0.005
    assert json.loads((out / "study.json").read_text())["recipes"]["paper"]["lr"] == 0.005
    assert "- paper: loss mse, batch 100, lr 0.005, optimizer adam," in (out / "report.md").read_text()
    grown = (out / "report.md").read_text().split("Conservative operating point")[0]
    assert [r[1] for r in table_rows(grown) if r[0] == "paper"] == ["8", "16", "32"]


def test_kin_keypoints_are_the_link_box_corners_placed_by_yourdfpy():
    """The kin model's inputs: every link's box corners at 5 poses of the joint-space line,
    against an independent FK (yourdfpy on the preset's URDF), in grid coordinates."""
    import itertools

    import yourdfpy

    from factory import BuildSpec
    from factory.kinematics import Keypoints
    from robots import load_robot, sample_pairs

    robot = load_robot("ur3")
    kp = Keypoints(BuildSpec(robot="ur3", samples=10), poses=5)
    c0, c1 = sample_pairs(robot, seed=5, start=0, count=3)
    x = np.concatenate([(c - robot.lower) / (robot.upper - robot.lower) * 2 - 1 for c in (c0, c1)], axis=1)
    got = kp(torch.from_numpy(x).float()).double().numpy().reshape(3, 5, len(robot.link_names), 8, 3)
    g = robot.grid
    half = np.asarray(g.shape) * g.voxel / 2
    urdf = yourdfpy.URDF.load(str(robot.tree.path), build_scene_graph=True, load_meshes=False)
    for b, k in itertools.product(range(3), range(5)):
        q = c0[b] + k / 4 * (c1[b] - c0[b])
        urdf.update_cfg({**{n: 0.0 for n in urdf.actuated_joint_names}, **dict(zip(robot.joint_names, q))})
        for i, (link, mesh) in enumerate(zip(robot.link_names, robot.meshes)):
            T = urdf.get_transform(link, robot.spec.base)
            corners = np.array(list(itertools.product(*np.asarray(mesh.bounds).T)))
            want = (corners @ T[:3, :3].T + T[:3, 3] - (np.asarray(g.origin) + half)) / half
            np.testing.assert_allclose(np.sort(got[b, k, i], axis=0), np.sort(want, axis=0), atol=2e-5)
    with pytest.raises(ValueError, match="inputs of shape"):
        kp(torch.zeros(2, 5))


def test_kin_model_trains_evaluates_and_needs_the_spec(tiny_store, tmp_path):
    """kin under its recipe: trained, reloaded from best.pt (its FK rebuilt from the
    checkpoint's spec: the same outputs as the network it saved), scored."""
    from training import CheckpointError
    from training.compare import VARIANTS
    from training.evaluate import evaluate, load_model
    from training.models import KIN_POSES, build_model

    run = tmp_path / "kin"
    train(TrainConfig(dataset=tiny_store, out=str(run), epochs=3, hidden=(16, 16), device="cpu",
                      progress=False, **{**VARIANTS["kin"], "batch": 8, "warmup": 2}))
    model, ck = load_model(run)
    ds = open_dataset(tiny_store)
    again = build_model("kin", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec)
    again.load_state_dict(ck["model_state"])
    x = torch.rand(4, 2 * ds.robot.dof) * 2 - 1
    torch.testing.assert_close(model(x), again.eval()(x), rtol=0, atol=0)
    row = evaluate(str(run), tiny_store, out=str(tmp_path / "e"), device="cpu", progress=False, timing=False)
    assert 0 <= row["best_f1_pct"] <= 100
    with pytest.raises(ValueError, match="needs the store's build spec"):
        build_model("kin", ds.robot.dof, ds.robot.shape)
    # the poses are recorded: a run with 3 reloads with 3; a checkpoint without the field
    # (kin before it existed) is rebuilt with the 5 it had, and resumes with --poses 5 alone
    assert ck["config"]["poses"] == KIN_POSES == model.keypoints.poses
    for poses in (3, 5):
        out = tmp_path / f"kin{poses}"
        train(TrainConfig(dataset=tiny_store, out=str(out), epochs=1, hidden=(16, 16), device="cpu", progress=False,
                          poses=poses, **{**VARIANTS["kin"], "batch": 8, "warmup": 2}))
        if poses == 5:
            for name in ("best.pt", "last.pt"):
                old = load_checkpoint(out / name)
                del old["config"]["poses"], old["config"]["model_key"]["poses"]
                torch.save(old, out / name)
        assert load_model(out)[0].keypoints.poses == poses
    again = dict(dataset=tiny_store, out=str(tmp_path / "kin5"), epochs=2, hidden=(16, 16), device="cpu",
                 progress=False, resume=True, **{**VARIANTS["kin"], "batch": 8, "warmup": 2})
    with pytest.raises(CheckpointError, match="made with"):
        train(TrainConfig(**again, poses=KIN_POSES))
    train(TrainConfig(**again, poses=5))
    assert len(list(csv.DictReader(open(tmp_path / "kin5" / "log.csv")))) == 2
    with pytest.raises(ValueError, match="--poses is the kin, box and implicit models"):
        TrainConfig(dataset=tiny_store, model="fc", poses=3)


def test_box_model_is_zero_outside_the_box_sweep(tiny_store, tmp_path):
    """box under its recipe, reloaded from best.pt: occupancy exactly 0 wherever the links' box
    sweep is off, a sweep that holds every true voxel; its poses and boxes per link are
    recorded (a checkpoint from before the boxes field reloads with one box a link)."""
    from factory.kinematics import BoxSweep
    from training.compare import VARIANTS
    from training.data import normalizer
    from training.evaluate import load_model
    from training.models import BOX_PER_LINK, OUTSIDE, probabilities

    run = tmp_path / "box"
    train(TrainConfig(dataset=tiny_store, out=str(run), epochs=2, hidden=(16, 16), device="cpu", progress=False,
                      poses=3, **{**VARIANTS["box"], "batch": 8, "warmup": 2}))
    model, ck = load_model(run)
    assert ck["config"]["model"] == "box" and model.keypoints.poses == 3
    assert ck["config"]["boxes_per_link"] == BOX_PER_LINK == model._boxes("cpu").per_link
    old = load_checkpoint(run / "best.pt")
    del old["config"]["boxes_per_link"], old["config"]["model_key"]["boxes_per_link"]
    torch.save(old, tmp_path / "old.pt")
    assert load_model(tmp_path / "old.pt")[0]._boxes("cpu").per_link == 1
    with pytest.raises(ValueError, match="--boxes-per-link is the box model's"):
        TrainConfig(dataset=tiny_store, model="kin", boxes_per_link=2)
    ds = open_dataset(tiny_store)
    off, scale = normalizer(ds)
    c0, c1, packed = ds.verified_rows(0, ds.spec.samples)
    x = torch.from_numpy(np.concatenate([(c0 - off) * scale, (c1 - off) * scale], 1))
    inside = BoxSweep(ds.spec)(x)
    truth = unpack_bits_torch(torch.from_numpy(packed), inside.shape[1]).bool()
    with torch.no_grad():
        out = model(x)
    p = probabilities(model, out)
    assert not (truth & ~inside).any() and (~inside).any()
    assert (out[~inside] == OUTSIDE).all() and (p[~inside] == 0).all() and (p[inside] > 0).all()


@pytest.mark.parametrize("poses, every", [(3, 4), (5, 2), (9, 1), (4, None), (7, None)])
def test_implicit_takes_keypoints_and_boxes_from_one_fk(tiny_store, poses, every):
    """Where the keypoints' poses are every s-th of the boxes' (the store's 9 here; s a power of
    two: the same dyadic fractions of the joint-space line), implicit runs one FK for both, and
    its keypoints and boxes are those of an FK each, bit for bit; where they do not nest, one each."""
    ds = open_dataset(tiny_store)
    torch.manual_seed(0)
    model = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec, poses=poses).eval()
    assert model.boxes.poses == 9 and model.keypoints.every(model.boxes.poses) == every
    x = torch.rand(7, 2 * ds.robot.dof) * 2 - 1
    kp, boxes = model._kinematics(x)
    assert torch.equal(kp, model.keypoints(x))
    assert all(torch.equal(a, b) for a, b in zip(boxes, model.boxes(x)))
    # the keypoints are the link boxes' corners at the keypoints' own poses
    corners = model.keypoints._fk.points(model.keypoints.path(x))
    centre, half = model.keypoints._on(x.device)[2:4]
    assert torch.equal(kp, ((corners - centre) / half).reshape(len(x), -1))


def test_implicit_compiles_around_its_warp_launches(tiny_store):
    """torch.compile traces implicit's forward whole but for its Warp launches (the reach kernel,
    called as it is), once its distance fields exist: the same answers as eager, bit for bit
    (the eager backend runs the traced ops), for all voxels and for queried ones."""
    import torch._dynamo as dynamo

    ds = open_dataset(tiny_store)
    torch.manual_seed(0)
    model = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec).eval()
    x = torch.rand(3, 2 * ds.robot.dof) * 2 - 1
    q = torch.randint(model.voxels, (3, 5))
    with torch.no_grad():
        want, want_q = model(x), model(x, q)
        dynamo.reset()
        seen = dynamo.explain(model)(x)
        assert seen.graph_break_count >= 1
        assert all("torch.compiler.disable" in b.reason for b in seen.break_reasons), seen.break_reasons
        compiled = torch.compile(model, backend="eager")
        assert torch.equal(compiled(x), want) and torch.equal(compiled(x, q), want_q)
    dynamo.reset()


def test_implicit_answers_every_voxel_and_any_block_of_its_workspace(tiny_store):
    """implicit: all voxels equal every voxel queried, a query set equals those columns, and a
    grid that is a block of the training grid (same voxel, origin whole voxels in) answers what
    the training grid answers at that block's voxels (the frame and the C order of at_grid)."""
    ds = open_dataset(tiny_store)
    torch.manual_seed(0)
    model = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec, poses=3).eval()
    x = torch.rand(5, 2 * ds.robot.dof) * 2 - 1
    g = ds.robot.grid
    X, Y, Z = g["shape"]
    with torch.no_grad():
        full = model(x)
        idx = torch.tensor([0, 7, 7, X * Y * Z - 1, 123])
        torch.testing.assert_close(model(x, idx), full[:, idx])
        torch.testing.assert_close(model(x, torch.arange(X * Y * Z)), full)
        own = torch.randint(X * Y * Z, (5, 9), generator=torch.Generator().manual_seed(1))  # each sample its own
        torch.testing.assert_close(model(x, own), full.gather(1, own), rtol=1e-5, atol=1e-5)
        lo, shape = (2, 3, 1), (4, 5, 3)
        block = {"shape": list(shape), "voxel": g["voxel"],
                 "origin": [o + i * g["voxel"] for o, i in zip(g["origin"], lo)]}
        part = model.at_grid(block)(x)
        want = full.reshape(5, X, Y, Z)[:, 2:6, 3:8, 1:4].reshape(5, -1)
        assert model.voxels == part.shape[1] == 60
        torch.testing.assert_close(part, want, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(model.at_grid(g)(x), full, rtol=0, atol=0)
    # its Fourier features: pi, 2 pi, ... over the box, each (but pi) with >= 4 training voxels a period
    per_period = torch.tensor([X, Y, Z], dtype=torch.float32)[:, None] * math.pi / model.octaves
    assert torch.equal(model.octaves[:, 0], torch.full((3,), math.pi)) and (per_period[:, 1:] >= 4).all()
    from training.models import _octaves

    flat = _octaves((1, 100, 100))  # planar's grid: one voxel across x, pi .. 16 pi along y and z
    assert torch.equal(flat > 0, torch.tensor([[True] + [False] * 4, [True] * 5, [True] * 5]))


def test_near_surface_queries_draw_their_share_by_the_surface():
    """implicit's training voxels: the first IMPLICIT_NEAR_SURFACE of each sample's lie within
    one voxel (26 neighbours) of a voxel of the other value, by a loop over the neighbours; the
    rest are uniform over the grid (far voxels among them); a sample with no surface draws in
    range; the same generator seed draws the same voxels."""
    from training.models import IMPLICIT_NEAR_SURFACE
    from training.trainer import near_surface_queries

    shape = (6, 7, 5)
    i, j, k = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    y = np.stack([(i - 2) ** 2 + (j - 3) ** 2 + (k - 2) ** 2 <= r * r for r in (1.5, 2.5, 0)]).astype(np.float32)
    y[2] = 0  # no surface
    near = np.zeros_like(y, dtype=bool)
    for d in itertools.product((-1, 0, 1), repeat=3):
        lo = [max(0, -o) for o in d]
        hi = [n - max(0, o) for n, o in zip(shape, d)]
        here = (slice(None), *[slice(a, b) for a, b in zip(lo, hi)])
        there = (slice(None), *[slice(a + o, b + o) for a, b, o in zip(lo, hi, d)])
        near[here] |= y[here] != y[there]
    near = near.reshape(3, -1)
    draw = lambda: near_surface_queries(torch.from_numpy(y).view(3, -1), shape, 400,  # noqa: E731
                                        torch.Generator().manual_seed(5))
    idx = draw()
    k = round(400 * IMPLICIT_NEAR_SURFACE)
    assert idx.shape == (3, 400) and 0 < k < 400
    assert ((idx >= 0) & (idx < math.prod(shape))).all()
    for b in (0, 1):
        assert near[b][idx[b, :k].numpy()].all() and not near[b][idx[b, k:].numpy()].all()
    assert torch.equal(idx, draw())


def test_implicit_reach_is_each_links_least_mesh_distance_over_the_motion(tiny_store):
    """implicit's per-voxel geometry: each link's least signed distance (training voxels) from a
    voxel centre to the link's mesh over the motion's poses, from its distance field; the
    reference puts each centre in the link frames of the robot's own FK (float64,
    ``link_poses``) and asks the mesh there (kernels.signed_distance). Within a voxel of a link
    the field interpolates (cells of ~0.3 voxels here); farther out it never underestimates.
    Its bound between the poses lies below it, and below the distance at four times the poses."""
    import copy

    from factory.pipeline import robot_for
    from kernels import LinkMeshes, signed_distance
    from robots.model import link_poses
    from training.models import IMPLICIT_REACH_POSES

    ds = open_dataset(tiny_store)
    model = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec, poses=4)
    model.reach_cap = None  # every distance computed (the capped reach: the next test)
    x = torch.rand(3, 2 * ds.robot.dof, generator=torch.Generator().manual_seed(2)) * 2 - 1
    with torch.autocast("cpu", dtype=torch.bfloat16):  # as trained: the geometry stays float32
        boxes = model.boxes(x)
        got, bound = (r.double() for r in model._reach(boxes, model.points, box_travel(*boxes)))  # (B, V, L)
    r = copy.copy(robot_for(ds.spec, "cpu")).to("cpu", torch.float64)
    lo, span = torch.tensor(r.lower), torch.tensor(r.upper - r.lower)
    q = lo + (x.double().view(3, 2, -1) + 1) / 2 * span
    K = model.boxes.poses  # the tiny store's 9 poses, fewer than IMPLICIT_REACH_POSES
    assert K == model.keypoints.store_poses == 9 < IMPLICIT_REACH_POSES and model.keypoints.poses == 4
    g = ds.robot.grid
    axes = [g["origin"][d] + (np.arange(g["shape"][d]) + 0.5) * g["voxel"] for d in range(3)]
    centres = torch.tensor(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
    lm = LinkMeshes([(m.vertices, m.faces) for m in r.meshes])

    def least(poses):  # each link's least mesh distance over that many poses, voxels: (B, V, L)
        T = link_poses(r, r.interpolate(q[:, 0], q[:, 1], poses))  # (B, K, L, 4, 4)
        local = torch.einsum("bklji,bkljv->bvkli", T[..., :3, :3],
                             (centres.T[None, None, None] - T[..., :3, 3:]))  # R^T (p - t): (B, V, K, L, 3)
        d = torch.stack([torch.from_numpy(signed_distance(lm, n, local[..., n, :].reshape(-1, 3).numpy()))
                         .double().view(local.shape[:3]) for n in range(len(r.meshes))], -1)
        return (d / g["voxel"]).amin(2)

    want = least(K)
    assert got.shape == want.shape == (3, math.prod(g["shape"]), len(r.meshes))
    near = want < 1.0
    assert (want <= 0).any() and near.float().mean() > 0.03
    torch.testing.assert_close(got[near], want[near], rtol=0, atol=0.15)
    assert (got >= want - 1e-3).all() and (got <= want + 1.0).all()
    # the bound between the poses: below the reach, and below the distance at 4x the poses too
    dense = least(4 * (K - 1) + 1)
    assert (bound <= got).all() and (bound < got - 0.05).any()
    near = dense < 1.0
    assert (dense < want - 0.05).any() and (bound[near] <= dense[near] + 0.15).all()


def _capped_reach_case(tiny_store, device="cpu"):
    """The tiny arm's implicit model on ``device``, three motions' boxes and travel, and the
    voxel centres: shared by all, and each motion's own 500 (about the grid's, jittered)."""
    ds = open_dataset(tiny_store)
    model = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec, poses=4).to(device)
    g = torch.Generator().manual_seed(5)
    x = (torch.rand(3, 2 * ds.robot.dof, generator=g) * 2 - 1).to(device)
    boxes = model.boxes(x)
    shared = model.points * model.to_voxels
    own = shared[torch.randint(0, len(shared), (3, 500), generator=g).to(device)]
    own = own + (torch.rand(3, 500, 3, generator=g).to(device) - 0.5) * 4
    return model, x, boxes, box_travel(*boxes), (shared, own)


def _capped_reach_agrees(model, boxes, travel, points, cap) -> float:
    """Asserts what a capped field_reach promises against the uncapped one (below the cap the
    same floats, above it at most the distance and at least the cap, each point's least over the
    links the same); returns the share of (point, link, pose) lookups it made."""
    import warp as wp

    from factory.kinematics import field_reach

    fields = model.boxes.fields(points.device)
    full, full_bound = field_reach(boxes[0], boxes[1], points, fields, travel)
    got, bound = field_reach(boxes[0], boxes[1], points, fields, travel, cap=cap)
    for a, b in ((got, full), (bound, full_bound)):
        assert torch.equal(a.clamp(max=cap), b.clamp(max=cap))
        assert (a <= b).all() and (a >= b.clamp(max=cap)).all()
    assert torch.equal(got.amin(-1), full.amin(-1))
    assert (full > cap).float().mean() > 0.2  # there is something to skip
    # the count of lookups, through the kernel's own interface
    from factory.kinematics import _reach_arrays
    from kernels import field_reach as kernel_reach

    c, a, p, out, stream = _reach_arrays(*boxes[:2], points)
    looked = wp.zeros(1, dtype=int, device=str(points.device))
    flat = [wp.from_torch(t.contiguous().view(-1)) for t in (out, travel, torch.empty_like(out),
                                                             torch.empty(out.shape[:2], device=points.device))]
    kernel_reach(c, a, p, flat[0], fields, poses=boxes[0].shape[1], per_motion=points.ndim == 3, travel=flat[1],
                 bound=flat[2], cap=cap, ceiling=flat[3], evaluated=looked, stream=stream)
    assert torch.equal(out, got)
    if points.is_cuda:  # the count is Warp's array, written on PyTorch's stream
        torch.cuda.synchronize(points.device)
    return int(looked.numpy()[0]) / (out.numel() * boxes[0].shape[1])


def test_capped_reach_is_exact_where_it_matters_and_skips_the_rest(tiny_store):
    """kernels.field_reach with a cap: below it each link's reach and its bound are the uncapped
    floats, above it between the cap and the distance, and each voxel's least over the links (the
    geometry rule's) is exact; the poses that cannot come under the cap are not looked up (from
    the distance at the last pose looked up less the travel since, or from how far the voxel lies
    outside the field's box). The implicit model (its reach capped at REACH_CAP, where its inputs
    saturate) answers every voxel and every query bit for bit as with every distance computed,
    each sample's own queries too (their reach asked in grid order and put back)."""
    import warp as wp

    from training.models import REACH_CAP

    model, x, boxes, travel, (shared, own) = _capped_reach_case(tiny_store)
    for points in (shared, own):
        assert _capped_reach_agrees(model, boxes, travel, points, 1.0) < 0.75  # 0.70 and 0.69 (9 poses, 3 links)
        assert _capped_reach_agrees(model, boxes, travel, points, 3.0) < 0.85  # 0.78
    with torch.no_grad():
        for layer in model.decoder:  # an untrained decoder's last layer is zero: give it weights
            if isinstance(layer, torch.nn.Linear):
                torch.nn.init.normal_(layer.weight, std=0.3)
        own = torch.randint(0, model.voxels, (len(x), 300), generator=torch.Generator().manual_seed(6))
        capped = model(x), model(x, torch.arange(0, model.voxels, 7)), model(x, own)
        model.reach_cap = None
        full = model(x), model(x, torch.arange(0, model.voxels, 7)), model(x, own)
    assert REACH_CAP == 8.0 and capped[0].std() > 0.1
    for a, b in zip(capped, full):
        assert torch.equal(a, b)
    from kernels import Fields, field_reach

    arr = [wp.zeros(2 * 4 * 2, dtype=t) for t in (wp.vec3, wp.mat33)]
    out, pts, fields = wp.zeros(2 * 5 * 2, dtype=float), wp.zeros(5, dtype=wp.vec3), Fields([(-np.ones(3), np.ones(3),
                                                                                              np.ones((2, 2, 2)))] * 2)
    moving = dict(travel=wp.zeros(2 * 3 * 2, dtype=float), bound=wp.zeros_like(out))
    for kw, msg in ((dict(cap=1.0), "cap and ceiling both or neither"),
                    (dict(cap=1.0, ceiling=wp.zeros(10, dtype=float)), "travel and bound with a cap"),
                    (dict(cap=0.0, ceiling=wp.zeros(10, dtype=float), **moving), "a cap above 0. Got 0.0"),
                    (dict(cap=1.0, ceiling=wp.zeros(9, dtype=float), **moving), "a ceiling of 10 floats. Got 9")):
        with pytest.raises(ValueError, match=msg):
            field_reach(*arr, pts, out, fields, poses=4, **kw)


def test_capped_reach_on_cuda_is_the_uncapped_below_the_cap(tiny_store):
    """The capped reach's promises on CUDA, and implicit's answers there bit for bit with its
    reach capped (its default, ``REACH_CAP``) and uncapped."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    from training.models import REACH_CAP

    model, x, boxes, travel, (shared, own) = _capped_reach_case(tiny_store, "cuda")
    for points in (shared, own):
        assert _capped_reach_agrees(model, boxes, travel, points, 1.0) < 0.75
    assert model.reach_cap == REACH_CAP
    with torch.no_grad():
        for layer in model.decoder:
            if isinstance(layer, torch.nn.Linear):
                torch.nn.init.normal_(layer.weight, std=0.3)
        capped = model(x)
        model.reach_cap = None
        assert torch.equal(capped, model(x))


def test_untrained_implicit_answers_its_geometry_rule(tiny_store):
    """implicit's logit is its decoder's plus slope * (threshold - least reach); the decoder's
    last layer starts at zero, so an untrained model answers the rule alone: the store's
    semantics' threshold (overlap: in the asked grid's voxel widths), and on the tiny store's
    volumes that rule is most of the answer (F1 against the truth)."""
    from evaluation import ThresholdCounts
    from training.data import DeviceSplit
    from training.models import PRIOR_SLOPE, PRIOR_THRESHOLDS, probabilities

    ds = open_dataset(tiny_store)
    assert ds.spec.semantics == "overlap"
    model = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec, poses=3).eval()
    counts = ThresholdCounts()
    with torch.no_grad():
        for x, y, _ in DeviceSplit(tiny_store, "eval", "cpu").batches(64):
            boxes = model.boxes(x)
            d = model._reach(boxes, model.points, box_travel(*boxes))[0].amin(-1)
            out = model(x)
            torch.testing.assert_close(out, PRIOR_SLOPE * (PRIOR_THRESHOLDS["overlap"] - d), rtol=0, atol=1e-5)
            counts.update(probabilities(model, out), y)
        g = ds.robot.grid
        fine = model.at_grid({"shape": [2 * n for n in g["shape"]], "voxel": g["voxel"] / 2, "origin": g["origin"]})
        boxes = fine.boxes(x)
        d = fine._reach(boxes, fine.points, box_travel(*boxes))[0].amin(-1)
        torch.testing.assert_close(fine(x), PRIOR_SLOPE * (PRIOR_THRESHOLDS["overlap"] / 2 - d), rtol=0, atol=1e-5)
    f1 = float(counts.metrics()["f1"][np.searchsorted(counts.taus, 0.5)])
    assert f1 > 0.8, f1
    spec = {**ds.spec.to_dict(), "semantics": "center"}
    center = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), spec)
    assert center.threshold.item() == PRIOR_THRESHOLDS["center"] == 0.0


def test_rule_recipe_keeps_and_scores_the_untrained_implicit(tiny_store, tmp_path):
    """--recipe rule (epochs 0): no step is taken; the model as built is saved as the best and
    last checkpoint, its eval loss logged as epoch 0 (equal to the loss computed here over the
    eval split), and a run of it resumed changes nothing."""
    import dataclasses

    import torch.nn.functional as F

    from training.data import DeviceSplit
    from training.evaluate import load_model
    from training.options import VARIANTS

    cfg = TrainConfig(dataset=tiny_store, out=str(tmp_path / "rule"), device="cpu", hidden=(16, 16), poses=3,
                      progress=False, **{**VARIANTS["rule"], "amp": "off"})
    s = train(cfg)
    assert (s["epochs"], s["steps"], s["stopped"], s["best_epoch"]) == (0, 0, "untrained", 0)
    ds = open_dataset(tiny_store)
    torch.manual_seed(cfg.seed)
    fresh = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec, poses=3)
    model, ck = load_model(tmp_path / "rule")
    for k, v in fresh.state_dict().items():
        torch.testing.assert_close(model.state_dict()[k], v, rtol=0, atol=0)
    total, count = 0.0, 0
    with torch.no_grad():
        for x, y, _ in DeviceSplit(tiny_store, "eval", "cpu").batches(5):
            total += float(F.binary_cross_entropy_with_logits(fresh.eval()(x), y)) * len(x)
            count += len(x)
    assert count == 12 and ck["best_loss"] == pytest.approx(total / count, rel=1e-5)
    log_rows = (tmp_path / "rule" / "log.csv").read_text().splitlines()
    assert len(log_rows) == 2 and float(log_rows[1].split(",")[3]) == ck["best_loss"]
    stamp = (tmp_path / "rule" / "best.pt").stat().st_mtime_ns
    assert train(dataclasses.replace(cfg, resume=True))["stopped"] == "untrained"
    assert (tmp_path / "rule" / "best.pt").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="--epochs >= 0"):
        TrainConfig(dataset=tiny_store, epochs=-1)


def test_implicit_geometry_settles_voxels_as_the_store_does(tiny_store):
    """implicit's geometry against the store's truth (the generator's sweeps, at the store's own
    9 poses, which implicit's reach takes): an overlap voxel that some link's mesh reaches
    within 1/2 voxel of its centre at a pose is on; one that the bound between the poses keeps
    every link beyond sqrt(3)/2 voxel of its centre is off (each past the fields' error); the
    two settle most voxels, and the voxels between are left to the decoder."""
    from training.data import DeviceSplit

    ds = open_dataset(tiny_store)
    model = build_model("implicit", ds.robot.dof, ds.robot.shape, (16, 16), ds.spec, poses=3).eval()
    margin, settled, total = 0.15, 0, 0
    with torch.no_grad():
        for x, y, _ in DeviceSplit(tiny_store, "eval", "cpu").batches(64):
            boxes = model.boxes(x)
            d, bound = model._reach(boxes, model.points, box_travel(*boxes))
            on, off = d.amin(-1) <= 0.5 - margin, bound.amin(-1) > math.sqrt(3) / 2 + margin
            assert (y[on] == 1).all() and (y[off] == 0).all() and on.any()
            settled, total = settled + int((on | off).sum()), total + y.numel()
    assert settled > 0.7 * total, settled / total


def test_box_travel_is_the_farthest_corners_chord():
    """box_travel: a box translated by v travels |v|; turned by an angle a about its centre, its
    corners' chord 2 sin(a / 2) times their distance from the centre."""
    half = torch.tensor([1.0, 2.0, 3.0]).expand(1, 3, 1, 3)
    centre = torch.zeros(1, 3, 1, 3)
    centre[0, 1, 0] = torch.tensor([3.0, 4.0, 0.0])  # pose 0 -> 1: a translation of 5
    a = 0.3
    turn = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    axes = torch.stack([torch.eye(3), torch.eye(3), turn]).view(1, 3, 1, 3, 3)
    centre[0, 2, 0] = centre[0, 1, 0]  # pose 1 -> 2: a turn about z in place
    t = box_travel(centre, axes, half)
    assert t.shape == (1, 2, 1)
    torch.testing.assert_close(t[0, :, 0], torch.tensor([5.0, 2 * math.sin(a / 2) * math.sqrt(1 + 4)]))


def test_link_fields_are_the_meshes_signed_distances(tiny_store):
    """BoxPoses.fields: each link's signed distance to its mesh in its box's frame, in voxels.
    The tiny arm's links are boxes, so their field reach equals their box reach (box_reach,
    checked against numpy) within the trilinear interpolation's error; and at the fields' own
    nodes the values are the meshes' signed distances (kernels.signed_distance)."""
    from factory.kinematics import BoxPoses, Keypoints, box_reach, field_reach
    from kernels import LinkMeshes, signed_distance

    ds = open_dataset(tiny_store)
    kp = Keypoints(ds.spec, poses=4)
    boxes = BoxPoses(kp)
    x = torch.rand(3, 2 * ds.robot.dof, generator=torch.Generator().manual_seed(3)) * 2 - 1
    g = ds.robot.grid
    axes = [(np.arange(n) + 0.5 - n / 2) for n in g["shape"]]  # voxel centres about the grid's centre, voxels
    points = torch.tensor(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3), dtype=torch.float32)
    centre, R, half = boxes(x)
    want = box_reach(centre, R, half, points)
    got = field_reach(centre, R, points, boxes.fields("cpu"))
    near = want < 1.0  # within the fields' grids (1 voxel past each box): trilinear, cells of ~0.3 voxels
    assert (want < 0).any() and near.float().mean() > 0.05
    torch.testing.assert_close(got[near], want[near], rtol=0, atol=0.1)
    # farther out, the nearest grid point's value plus the way there: never below the distance
    assert (got >= want - 1e-4).all() and (got <= want + 1.0).all()
    meshes = kp._cpu.meshes
    lm = LinkMeshes([(m.vertices, m.faces) for m in meshes])
    for n, (lo, hi, v) in enumerate(boxes._grids):
        assert max(v.shape) == 24 and np.allclose(hi, -lo) and np.allclose(hi, boxes._half[n].numpy() + 1.0)
        nodes = np.stack(np.meshgrid(*[np.linspace(lo[d], hi[d], v.shape[d]) for d in range(3)], indexing="ij"), -1)
        centre_m = np.asarray(meshes[n].bounds, np.float64).mean(0)
        direct = signed_distance(lm, n, centre_m + nodes.reshape(-1, 3) * g["voxel"]) / g["voxel"]
        np.testing.assert_allclose(v.reshape(-1), direct, rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="Expected one box a link for the links' distance fields. Got 4"):
        BoxPoses(kp, per_link=4).fields("cpu")


def test_implicit_trains_resumes_and_scores_another_grid_of_center_stores(tmp_path):
    """implicit under its recipe, its voxels a step drawn from (seed, step): a resumed run ends
    where an uninterrupted one does. Scored on a center store whose grid is a block of the
    training grid, it gets the score of its own answers at that block on the training grid
    (whose truth there is the block's truth); a grid-locked model on a grid twice as fine gets
    the score of its answers repeated; an overlap store or another robot is refused."""
    from conftest import TINY_URDF, tiny_spec

    from evaluation import ThresholdCounts
    from factory.build import build
    from training import CheckpointError
    from training.compare import VARIANTS
    from training.data import DeviceSplit
    from training.evaluate import evaluate, load_model
    from training.models import IMPLICIT_NEAR_SURFACE, IMPLICIT_QUERIES, probabilities

    urdf = tmp_path / "tiny.urdf"
    urdf.write_text(TINY_URDF)
    spec = tiny_spec(urdf, semantics="center")
    store = build(spec, str(tmp_path / "c.zarr"), device="cpu", progress=False).path
    g = spec.urdf
    block = {**g, "shape": [4, 5, 3], "origin": [o + i * g["voxel"] for o, i in zip(g["origin"], (2, 3, 1))]}
    small = build(tiny_spec(urdf, semantics="center", urdf=block), str(tmp_path / "b.zarr"), device="cpu",
                  progress=False).path
    recipe = dict(dataset=store, hidden=(16, 16), device="cpu", progress=False, poses=3, queries=256,
                  **{**VARIANTS["implicit"], "batch": 8, "warmup": 2})
    flat = {**recipe, "schedule": "constant"}  # a cosine's horizon is the run's epochs
    train(TrainConfig(out=str(tmp_path / "full"), epochs=3, **flat))
    train(TrainConfig(out=str(tmp_path / "part"), epochs=2, **flat))
    train(TrainConfig(out=str(tmp_path / "part"), epochs=3, resume=True, **flat))
    a, b = (load_checkpoint(tmp_path / r / "last.pt")["model_state"] for r in ("full", "part"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    model, ck = load_model(tmp_path / "full")
    assert ck["config"]["queries"] == 256 and TrainConfig(dataset=store, model="implicit").queries == IMPLICIT_QUERIES
    with pytest.raises(ValueError, match="--queries is the implicit model's"):
        TrainConfig(dataset=store, model="kin", queries=256)
    assert ck["config"]["near_surface"] == IMPLICIT_NEAR_SURFACE
    with pytest.raises(ValueError, match="--near-surface is the implicit model's"):
        TrainConfig(dataset=store, model="kin", near_surface=0.5)
    with pytest.raises(ValueError, match=r"Expected --near-surface in \[0, 1\]. Got 1.5"):
        TrainConfig(dataset=store, model="implicit", near_surface=1.5)
    counts = ThresholdCounts()
    big = DeviceSplit(store, "eval", "cpu").batches(64)
    for (x, y, _), (xs, ys, _) in zip(big, DeviceSplit(small, "eval", "cpu").batches(64)):
        assert torch.equal(x, xs)
        cut = (slice(None), slice(2, 6), slice(3, 8), slice(1, 4))
        torch.testing.assert_close(y.reshape(-1, 12, 12, 8)[cut].reshape(len(y), -1), ys, rtol=0, atol=0)
        with torch.no_grad():
            counts.update(probabilities(model, model(x)).reshape(-1, 12, 12, 8)[cut].reshape(len(x), -1), ys)
    row = evaluate(str(tmp_path / "full"), small, out=str(tmp_path / "e"), device="cpu", progress=False,
                   timing=False, obstacles=0)
    assert row["best_f1_pct"] == pytest.approx(100 * float(counts.metrics()["f1"].max()), abs=1e-6)
    assert "trained on grid 12x12x8" in (tmp_path / "e" / "report.md").read_text()
    # a grid-locked model on a grid cutting each voxel in 2^3: its own answers repeated (nearest)
    fine = build(tiny_spec(urdf, semantics="center", urdf={**g, "shape": [24, 24, 16], "voxel": 0.03}),
                 str(tmp_path / "f.zarr"), device="cpu", progress=False).path
    train(TrainConfig(dataset=store, out=str(tmp_path / "paper"), epochs=1, **SMALL))
    paper, _ = load_model(tmp_path / "paper")
    counts = ThresholdCounts()
    for (x, _, _), (xf, yf, _) in zip(DeviceSplit(store, "eval", "cpu").batches(64),
                                      DeviceSplit(fine, "eval", "cpu").batches(64)):
        assert torch.equal(x, xf)
        with torch.no_grad():
            p = probabilities(paper, paper(x)).reshape(-1, 12, 12, 8).numpy()
        counts.update(torch.from_numpy(p.repeat(2, 1).repeat(2, 2).repeat(2, 3).reshape(len(x), -1)), yf)
    row = evaluate(str(tmp_path / "paper"), fine, out=str(tmp_path / "pf"), device="cpu", progress=False,
                   timing=False, obstacles=0)
    assert row["best_f1_pct"] == pytest.approx(100 * float(counts.metrics()["f1"].max()), abs=1e-6)
    assert 0 <= evaluate(str(tmp_path / "full"), fine, out=str(tmp_path / "if"), device="cpu", progress=False,
                         timing=False, obstacles=0)["best_f1_pct"] <= 100
    with pytest.raises(CheckpointError, match="trained for 2 joints and grid"):  # a block: no refinement
        evaluate(str(tmp_path / "paper"), small, out=str(tmp_path / "pb"), device="cpu", progress=False)
    overlap = build(tiny_spec(urdf, urdf=block), str(tmp_path / "o.zarr"), device="cpu", progress=False).path
    with pytest.raises(CheckpointError, match="on another grid only between center stores"):
        evaluate(str(tmp_path / "full"), overlap, out=str(tmp_path / "e2"), device="cpu", progress=False)
    other = tmp_path / "other.urdf"
    other.write_text(TINY_URDF.replace('upper="3.0"', 'upper="2.0"'))  # j1's limits differ
    wrong = build(tiny_spec(other, semantics="center", urdf={**block, "path": str(other)}),
                  str(tmp_path / "w.zarr"), device="cpu", progress=False).path
    with pytest.raises(CheckpointError, match="another robot"):
        evaluate(str(tmp_path / "full"), wrong, out=str(tmp_path / "e3"), device="cpu", progress=False)
    # factory compare --also: a column per other store, "-" where a model cannot answer there
    from training.compare import compare, compare_report

    cmp = tmp_path / "cmp"
    page = compare(store, 0.01, str(cmp), "cpu", variants=("paper", "implicit"), hidden=(16,), progress=False,
                   also=(fine, small))
    text = page.read_text()
    header, *body = table_rows(text)
    rows = {r[0]: r for r in body}
    assert header[-2:] == ["best F1 % on f", "best F1 % on b"]
    for v in ("paper", "implicit"):
        m = json.loads((cmp / f"{v}-on-f" / "summary.json").read_text())
        cell = f"[{m['best_f1_pct']:.2f} ({m['tau_best_f1']:.2f})]({v}-on-f/report.md)"
        assert rows[f"[{v}]({v}/report.md)"][-2] == cell
    assert rows["[paper](paper/report.md)"][-1] == "-" and not (cmp / "paper-on-b").exists()
    assert (cmp / "implicit-on-b" / "summary.json").exists()
    page.unlink()
    assert compare_report(cmp).read_text() == text


def test_box_sweeps_kept_per_row_are_the_sweep(tiny_store, device):
    """box keeps each store row's sweep (packed, on the device) once computed: read back it is
    the sweep of that row, in any batch and order; rows past the budget are swept, not kept."""
    from factory.kinematics import BoxSweep
    from training.models import SweepCache

    split = DeviceSplit(tiny_store, "train", device, seed=0)
    x, rows = split.x, torch.arange(len(split.x)) + split.start
    boxes = BoxSweep(open_dataset(tiny_store).spec, device)
    want = boxes(x)
    assert want.device == x.device and want.any() and (~want).any()
    cache = SweepCache(boxes, want.shape[1], device)
    assert cache.max_rows > len(x)  # the default budget holds the split
    order = torch.randperm(len(x), generator=torch.Generator().manual_seed(1))
    for b in (order[:7], order[5:30], order, order[:7]):
        assert torch.equal(cache(x[b.to(x.device)], rows[b]), want[b.to(x.device)])
    assert len(cache) == len(x) and cache.packed.device == x.device
    small = SweepCache(boxes, want.shape[1], device, budget=cache.row_bytes * int(rows[10]))
    assert torch.equal(small(x[:10], rows[:10]), want[:10]) and len(small) == 10
    assert torch.equal(small(x[5:20], rows[5:20]), want[5:20]) and len(small) == 10


def test_box_trains_the_same_with_its_sweeps_kept(tiny_store, tmp_path, monkeypatch):
    """The trainer hands box its batches' store rows, so box keeps their sweeps; training so ends
    on the same parameters as sweeping at every step."""
    from training import models
    from training.compare import VARIANTS
    from training.trainer import _forward

    split = DeviceSplit(tiny_store, "train", "cpu", seed=0)
    model = build_model("box", 2, (12, 12, 8), (16, 16), spec=open_dataset(tiny_store).spec, poses=3)
    x, _, rows = next(split.batches(16, epoch=0))
    with torch.no_grad():
        out = _forward(model, x, rows)
    assert len(model._caches["cpu"]) == 16 and torch.equal(out, model(x))

    cfg = dict(dataset=tiny_store, epochs=2, hidden=(16, 16), device="cpu", progress=False, poses=3,
               in_memory="yes", **{**VARIANTS["box"], "batch": 8, "warmup": 2})
    train(TrainConfig(out=str(tmp_path / "kept"), **cfg))
    monkeypatch.setattr(models, "CACHE_CPU_BYTES", 0)
    train(TrainConfig(out=str(tmp_path / "swept"), **cfg))
    a = load_checkpoint(tmp_path / "kept" / "last.pt")["model_state"]
    b = load_checkpoint(tmp_path / "swept" / "last.pt")["model_state"]
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_differences_from_the_paper_name_their_size_and_known_cause():
    """A figure 5 points or more from the paper's is listed with its signed size; mico's space
    usage with its measured cause, a figure without one as not measured; close ones are not."""
    from training.study import CAUSE_FIGURES, difference_lines

    rows = {"mico": {"space_usage_pct": 48.7, "best_f1_pct": 58.0},
            "pr": {"space_usage_pct": 69.0, "best_f1_pct": 79.6},
            "ur3": {"space_usage_pct": 39.3, "best_f1_pct": 70.0}}
    lines = difference_lines(rows)
    assert len(lines) == 2, lines
    assert lines[0].startswith("- mico: space usage 48.7 % against the paper's 35.1 % (+13.6 points). Most likely")
    assert "35.4 %" in lines[0] and "{" not in lines[0]
    assert lines[1] == "- pr: best F1 79.6 % against the paper's 97.3 % (-17.7 points). Cause not measured."
    assert difference_lines({"ur3": rows["ur3"]})[0].startswith("- None")
    # the figures the cause quotes are those of the committed measurement it cites
    doc = json.loads((Path(__file__).parents[1] / "docs/figures/31-space-usage-center-cpu.json").read_text())
    measured = {f"{r['robot']}_center": r["value"] for r in doc["rows"]}
    assert CAUSE_FIGURES == {k: measured[k] for k in CAUSE_FIGURES}
    few = difference_lines({"ur3": {"space_usage_pct": 30.0}}, {"ur3": 3000})
    assert few == ["- ur3: space usage 30.0 % against the paper's 42.3 % (-12.3 points). Measured on 3,000 "
                   "samples: a union of fewer than Table I's 100,000 covers less."]
    # a best F1 whose training did not end by early stop says so, with the paper's training time
    budget = difference_lines(rows, training={"pr": {"stopped": "time budget", "epochs": 31, "seconds": 6.2}})
    assert budget[1] == ("- pr: best F1 79.6 % against the paper's 97.3 % (-17.7 points). Its training ended by "
                         "its time budget after 31 epochs (6 s; the paper's took 3100 s), not by early stop: "
                         "not yet the network's F1 on these data.")
    # trained to early stop, with our space usage off the paper's: the part of the F1 difference
    # that the other robots' F1-against-usage line predicts (here F1 = 40 + usage / 2 exactly)
    line = {"ur3": (30.0, 55.0), "ur5": (50.0, 65.0), "baxter": (70.0, 75.0)}
    trend = {n: {"space_usage_pct": u, "best_f1_pct": f} for n, (u, f) in line.items()}
    trend["mico"] = {"space_usage_pct": 48.7, "best_f1_pct": 69.5}
    early = {n: {"stopped": "early stop", "epochs": 400, "seconds": 300.0} for n in trend}
    mico_f1 = [ln for ln in difference_lines(trend, training=early) if ln.startswith("- mico: best F1")]
    assert mico_f1 == ["- mico: best F1 69.5 % against the paper's 56.2 % (+13.3 points). Our mico covers 48.7 % "
                       "of its grid against the paper's 35.1 %; over the other 3 robots here F1 changes +0.50 "
                       "points per point of space usage (least squares), which accounts for +6.8 of the +13.3 "
                       "points."]


def test_prediction_timing_takes_seconds_for_a_slow_model():
    """A model that takes 50 ms a pair (implicit's rule on a CPU takes ~1 s) is timed in
    seconds: the batch grows only while a call takes under seconds / 10, each figure takes at
    least 3 calls and stops near ``seconds``; its figures are the model's own."""
    import time

    from training.evaluate import prediction_timing

    class Slow(torch.nn.Module):
        logits = True

        def forward(self, x):
            time.sleep(0.05 * len(x))
            return torch.zeros(len(x), 8)

    t0 = time.perf_counter()
    t = prediction_timing(Slow(), 3, 8, "cpu", seconds=1.0)
    assert time.perf_counter() - t0 < 15  # the batch of 4096 it asks for would take minutes a call
    assert t["batch_cpu"] == 2  # 1 pair: 50 ms < 100 ms, so 2; 2 pairs: 100 ms, not under
    assert 50 <= t["latency_ms_cpu"] < 80 and 10 < t["pairs_per_s_cpu"] <= 20


def test_prediction_work_counts_each_layers_multiply_adds(tiny_store):
    """``prediction_work``: the paper network's GFLOP a pair is two a multiply-add of its
    layers (each Linear's in x out, from the layers here); implicit's grows by its per-voxel
    layers' (point features, reach, decoder) for each voxel more of the grid it answers, and its
    reach reads voxels x links x poses distance fields; ``prediction_timing`` reports both."""
    from training.evaluate import prediction_timing, prediction_work
    from training.models import build_model

    ds = open_dataset(tiny_store)
    dof = ds.robot.dof
    paper = build_model("paper", dof, ds.robot.shape, (16, 32)).eval()
    macs = sum(m.in_features * m.out_features for m in paper.modules() if isinstance(m, torch.nn.Linear))
    assert prediction_work(paper, dof, "cpu") == {"gflop_per_pair": 2 * macs / 1e9}
    implicit = build_model("implicit", dof, ds.robot.shape, (16, 16), ds.spec, poses=3).eval()
    per_voxel = sum(m.in_features * m.out_features for m in (implicit.point_in, implicit.reach_in, *implicit.decoder)
                    if isinstance(m, torch.nn.Linear))
    g = ds.robot.grid
    work = prediction_work(implicit, dof, "cpu")
    assert work["field_lookups_per_pair"] == ds.robot.voxels * implicit.links * implicit.boxes.poses
    implicit.at_grid({**g, "shape": [s - 1 for s in g["shape"]]})
    fewer = prediction_work(implicit, dof, "cpu")
    assert work["gflop_per_pair"] - fewer["gflop_per_pair"] == pytest.approx(
        2 * per_voxel * (ds.robot.voxels - implicit.voxels) / 1e9, rel=1e-9)
    t = prediction_timing(paper, dof, ds.robot.voxels, "cpu", seconds=0.2)
    assert t["gflop_per_pair"] == 2 * macs / 1e9 and t["pairs_per_s_cpu"] > 0


@pytest.mark.parametrize("name", ["fc", "kin", "implicit"])
def test_graphed_prediction_equals_eager(tiny_store, name):
    """One pair replayed from a CUDA graph (the latency figure's path) gives the eager outputs,
    pair after pair (the graph reads its input buffer anew each replay)."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    from training.evaluate import GraphedPredictor, prediction_timing
    from training.models import build_model, probabilities

    ds = open_dataset(tiny_store)
    torch.manual_seed(0)
    model = build_model(name, ds.robot.dof, ds.robot.shape, (16, 16), ds.spec).cuda().eval()
    predict = GraphedPredictor(model, 1, 2 * ds.robot.dof, "cuda")
    for _ in range(3):
        x = torch.rand(1, 2 * ds.robot.dof, device="cuda") * 2 - 1
        with torch.no_grad():
            torch.testing.assert_close(predict(x), probabilities(model, model(x)))
    t = prediction_timing(model, ds.robot.dof, ds.robot.voxels, "cuda", batch=64, repeats=5)
    assert t["latency_ms_cuda_graph"] > 0 and "graph_error" not in t


def test_committed_reports_regenerate_from_their_tracked_files(tmp_path):
    """``factory report`` over the project's committed reports and figures, from the files git
    tracks alone (a fresh checkout), writes every Markdown page as committed."""
    import os
    import shutil
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    listed = subprocess.run(["git", "ls-files", "reports", "docs/figures", "docs/figures.md"], cwd=root,
                            capture_output=True, text=True)
    if listed.returncode != 0:
        pytest.skip("not a git checkout")
    files = listed.stdout.split()
    for f in files:
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / f, tmp_path / f)
    r = subprocess.run([sys.executable, "-m", "factory", "report"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=600, env={**os.environ, "PYTHONPATH": str(root)})
    assert r.returncode == 0, r.stderr[-2000:]
    pages = [f for f in files if f.endswith(".md")]
    assert len(pages) > 10
    assert [f for f in pages if (tmp_path / f).read_text() != (root / f).read_text()] == []
