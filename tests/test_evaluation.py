"""Metrics against hand-made grids, EDT distances on a hand-built case, tau_c, torch == numpy,
and a report from a tiny trained checkpoint."""

import math

import numpy as np
import pytest
import torch

from evaluation import (
    ErrorDistances,
    ThresholdCounts,
    best_f1,
    conservative,
    counts_numpy,
    error_distances,
    metrics_from_counts,
    surface,
    tau_balance,
)


def test_known_answer_metrics():
    truth = np.array([[1, 1, 1, 1, 0, 0, 0, 0, 0, 0]], bool)
    pred = np.array([[0.9, 0.8, 0.6, 0.2, 0.7, 0.1, 0.0, 0.0, 0.3, 0.0]], np.float32)
    c = ThresholdCounts(taus=[0.25, 0.5, 0.75])
    c.update(pred, truth)
    m = c.metrics()
    # tau 0.5: on = {0,1,2,4}: TP 3, FP 1, FN 1, TN 5
    np.testing.assert_array_equal(m["tp"], [3, 3, 2])
    np.testing.assert_array_equal(m["fp"], [2, 1, 0])
    np.testing.assert_array_equal(m["fn"], [1, 1, 2])
    assert m["accuracy"][1] == 0.8 and m["precision"][1] == 0.75 and m["recall"][1] == 0.75
    assert m["f1"][1] == pytest.approx(0.75)
    assert m["fp_rel"][0] == 0.5 and m["fn_rel"][2] == 0.5 and m["volume_error_rel"][2] == -0.5
    assert best_f1(m) == (pytest.approx(0.75), 0.5)


def test_torch_path_equals_numpy_reference(rng, device):
    dev = "cuda" if device.startswith("cuda") else "cpu"
    truth = rng.random((7, 333)) < 0.3
    pred = np.clip(truth * 0.6 + rng.normal(0.2, 0.25, truth.shape), 0, 1).astype(np.float32)
    pred[0, :20] = 0.5  # values exactly on a tau
    pred[1, :20] = 0.0
    a = ThresholdCounts()
    a.update(torch.from_numpy(pred).to(dev), torch.from_numpy(truth).to(dev))
    ref = counts_numpy(pred, truth)
    for k in ("tp", "fp", "fn", "tn"):
        np.testing.assert_array_equal(a.counts()[k], ref[k], err_msg=k)


def test_tau_c_on_constructed_data():
    tau = np.linspace(0, 1, 11)
    m = {"tau": tau, "fp_rel": 0.8 - 0.8 * tau, "fn_rel": 0.2 * tau}  # equal at tau = 0.8
    assert tau_balance(m) == pytest.approx(0.8)
    m = {"tau": tau, "fp_rel": np.maximum(0.45 - tau, 0), "fn_rel": np.full(11, 0.05)}
    assert tau_balance(m) == pytest.approx(0.4)
    assert math.isnan(tau_balance({"tau": tau, "fp_rel": tau + 1, "fn_rel": tau * 0}))


def test_conservative_point():
    c = {"tp": np.array([1000, 999, 990]), "fn": np.array([0, 1, 10]),
         "fp": np.array([500, 100, 10]), "tn": np.array([0, 400, 490])}
    m = metrics_from_counts(c, [0.1, 0.3, 0.5])
    r = conservative(m, fn_max=0.001)
    assert r["tau"] == 0.3 and r["precision"] == pytest.approx(999 / 1099)
    assert conservative(metrics_from_counts({**c, "fn": np.array([5, 6, 10])}, [0.1, 0.3, 0.5]))["tau"] is None


def test_error_distances_hand_built():
    truth = np.zeros((9, 9, 9), bool)
    truth[2:7, 2:7, 2:7] = True  # a 5^3 cube: surface = its outer shell, centre (4,4,4) inside
    s = surface(truth)
    assert s.sum() == 5 ** 3 - 3 ** 3 and not s[4, 4, 4] and s[2, 4, 4]
    pred = truth.copy()
    pred[4, 4, 4] = False        # FN 2 voxels from the shell
    pred[2, 2, 2] = False        # FN on the shell: 0
    pred[4, 4, 8] = True         # FP: nearest shell voxel (4,4,6): 2
    pred[8, 8, 8] = True         # FP: nearest (6,6,6): sqrt(12)
    pred[7, 4, 4] = True         # FP touching: 1
    fp, fn = error_distances(pred, truth)
    np.testing.assert_allclose(sorted(fp), [1.0, 2.0, math.sqrt(12)])
    np.testing.assert_allclose(sorted(fn), [0.0, 2.0])
    d = ErrorDistances()
    d.update(pred[None], truth[None])
    s = d.summary()
    assert s["fp"]["count"] == 3 and s["fp"]["within1_pct"] == pytest.approx(100 / 3)
    assert s["fp"]["within3_pct"] == pytest.approx(200 / 3) and s["fp"]["max"] == pytest.approx(math.sqrt(12))
    assert s["fn"]["within1_pct"] == 50.0 and s["fn"]["within3_pct"] == 100.0


def test_report_from_tiny_checkpoint(tiny_store, tmp_path):
    import matplotlib.image

    from training import TrainConfig, train
    from training.evaluate import evaluate

    train(TrainConfig(dataset=tiny_store, out=str(tmp_path / "run"), epochs=3, hidden=(32, 64),
                      batch=8, lr=3e-3, device="cpu", progress=False))
    row = evaluate(str(tmp_path / "run"), device="cpu", progress=False)
    folder = tmp_path / "run" / "eval"
    assert row["eval_samples"] == 12 and 0 <= row["best_f1_pct"] <= 100
    assert row["collision_queries"] == 12 * 64 and 0 <= row["collision_missed_pct_best"] <= 100
    text = (folder / "report.md").read_text()
    assert "Ours beside the paper" in text and "error distance" in text.lower()
    assert "## Collision queries" in text and "768 queries" in text
    pngs = sorted(folder.glob("*.png"))
    assert {p.name for p in pngs} >= {"f1.png", "accuracy.png", "fp_fn.png", "error_distance.png",
                                      "examples.png"}
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = matplotlib.image.imread(p)
        assert img.shape[0] > 100 and img[..., :3].std() > 0.01, p.name
    lines = (folder / "metrics.csv").read_text().splitlines()
    assert len(lines) == 102 and lines[0].startswith("tau,accuracy")
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert row["training_seconds"] == float(log[-1].split(",")[log[0].split(",").index("elapsed_seconds")])


def test_training_times_read_the_whole_run_log(tmp_path):
    from training.evaluate import training_times

    elapsed = [2.0, 4.5, 7.0, 9.25]
    (tmp_path / "log.csv").write_text("epoch,step,train_loss,eval_loss,elapsed_seconds\n" + "".join(
        f"{e},{10 * e},0.1,0.2,{t}\n" for e, t in enumerate(elapsed)))
    # best.pt written after epoch 1 (the best) and never again: its history stops there
    ck = {"best_epoch": 1, "history": [{"epoch": e, "elapsed_seconds": t} for e, t in enumerate(elapsed[:2])]}
    assert training_times(ck, tmp_path) == {"training_seconds_to_best": 4.5, "training_seconds": 9.25}
    assert training_times(ck, tmp_path / "best.pt")["training_seconds"] == 9.25
    alone = tmp_path / "moved"
    alone.mkdir()
    assert training_times(ck, alone / "best.pt") == {"training_seconds_to_best": 4.5, "training_seconds": 4.5}
    assert training_times({"history": []}, alone) == {}


def test_tf32_matmuls_sets_and_restores_the_flags():
    import torch

    from training.evaluate import tf32_matmuls

    flags = torch.backends.cuda.matmul, torch.backends.cudnn
    before = [f.allow_tf32 for f in flags]
    try:
        for f in flags:
            f.allow_tf32 = False
        with tf32_matmuls("cuda", True):
            assert [f.allow_tf32 for f in flags] == [True, True]
        assert [f.allow_tf32 for f in flags] == [False, False]
        with pytest.raises(RuntimeError), tf32_matmuls("cuda", True):
            raise RuntimeError("restored on errors too")
        assert [f.allow_tf32 for f in flags] == [False, False]
        with tf32_matmuls("cpu", True):  # other devices: untouched
            assert [f.allow_tf32 for f in flags] == [False, False]
    finally:
        for f, b in zip(flags, before):
            f.allow_tf32 = b


def test_comparison_table_shows_the_accelerators_latency():
    from evaluation import comparison_table

    row = {"robot": "sawyer", "best_f1_pct": 82.2, "tau_best_f1": 0.41, "tau_c": 0.409,
           "latency_ms_cpu": 36.087, "latency_ms_cuda": 0.2321}
    last = comparison_table([row]).splitlines()[-1].split("|")
    assert last[-2].strip() == "0.232 (1.8)"
    del row["latency_ms_cuda"]
    assert comparison_table([row]).splitlines()[-1].split("|")[-2].strip() == "36.087 (1.8)"


def test_error_distances_in_worker_processes_equal_serial(rng):
    truth = np.zeros((6, 10, 9, 8), bool)
    truth[:, 2:8, 2:7, 1:6] = True
    pred = truth ^ (rng.random(truth.shape) < 0.08)
    a, b = ErrorDistances(), ErrorDistances(workers=2)
    for s in (slice(0, 3), slice(3, 6)):
        a.update(pred[s], truth[s])
        b.update(pred[s], truth[s])
    assert a.summary() == b.summary()
    assert a.summary()["fp"]["count"] == int((pred & ~truth).sum())


def test_obstacles_are_seeded_boxes_and_clusters_inside_the_grid():
    from evaluation import make_obstacles

    shape = (10, 9, 8)
    a, b = make_obstacles(shape, 20, seed=3), make_obstacles(shape, 20, seed=3)
    assert len(a) == 20 and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert any(not np.array_equal(x, y) for x, y in zip(a, make_obstacles(shape, 20, seed=4)))
    for s in a[:10]:  # boxes: a whole block of 1-4 voxels a side
        ijk = np.stack(np.unravel_index(s, shape), 1)
        side = ijk.max(0) - ijk.min(0) + 1
        assert (1 <= side).all() and (side <= 4).all() and len(s) == side.prod()
    for s in a[10:]:  # clusters: at most 8 voxels
        assert 1 <= len(s) <= 8
    assert all(((0 <= s) & (s < 720)).all() for s in a)
    flat = make_obstacles((1, 30, 30), 6, seed=0)  # a planar grid: boxes one voxel thick
    assert all((np.unravel_index(s, (1, 30, 30))[0] == 0).all() for s in flat)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_collision_rates_equal_a_brute_force_reference(backend):
    """Missed collisions and false alarms at several taus against a direct loop over pairs and
    obstacle sets (is any obstacle voxel on in the truth; in the prediction above tau)."""
    from evaluation import CollisionCounts

    rng = np.random.default_rng(0)
    shape, n = (8, 7, 6), 40
    truth = rng.random((n, 336)) < 0.3
    prob = np.clip(truth * 0.6 + rng.random((n, 336)) * 0.5, 0, 1).astype(np.float32)
    cc = CollisionCounts(shape, count=16, seed=1)
    for b in range(0, n, 16):  # in batches
        p, t = prob[b:b + 16], truth[b:b + 16]
        cc.update(*(map(torch.from_numpy, (p, t)) if backend == "torch" else (p, t)))
    for tau in (0.1, 0.5, 0.9):
        hits = missed = alarms = free = 0
        for i in range(n):
            for s in cc.sets:
                mask = np.zeros(336, bool)
                mask[s] = True
                true_hit, said = (truth[i] & mask).any(), ((prob[i] > tau) & mask).any()
                hits += true_hit
                free += not true_hit
                missed += true_hit and not said
                alarms += said and not true_hit
        r = cc.rates(tau)
        assert (r["collisions"], r["missed"], r["false_alarms"], r["queries"]) == (hits, missed, alarms, n * 16)
        assert r["missed_pct"] == pytest.approx(100 * missed / hits)
        assert r["false_alarm_pct"] == pytest.approx(100 * alarms / free)
    exact = CollisionCounts(shape, count=16, seed=1)
    exact.update(truth.astype(np.float32), truth)  # the truth as prediction: no error at any tau
    assert exact.rates(0.5)["missed"] == 0 and exact.rates(0.5)["false_alarms"] == 0
    with pytest.raises(ValueError, match="Expected prob and truth"):
        exact.update(prob[:, :10], truth[:, :10])
