"""The evaluation pipeline on a tiny (untrained) run and synthetic windows, through the report."""

import dataclasses
import json
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from contactjax.config import (
    Config,
    DataConfig,
    EvalConfig,
    ModelConfig,
    ObjectConfig,
    ODEConfig,
    OODConfig,
    PartConfig,
    RenderConfig,
)
from contactjax.data.shards import pool_from_record
from contactjax.data.windows import gather_windows
from contactjax.eval import evaluate as ev
from contactjax.eval import probes as pr
from contactjax.eval import report as rp
from contactjax.eval import runs as rn
from contactjax.eval import simulate as sm
from contactjax.eval import splits as sp
from contactjax.eval import sums as su
from contactjax.eval import windows as wn
from contactjax.eval.results import Variant

H, K, HW = 4, 3, 16


class _State(NamedTuple):
    params: dict
    opt_state: dict
    step: jax.Array


def _config(kind: str, seed: int) -> Config:
    cfg = Config(
        data=DataConfig(n_traj=4, n_frames=K - 1 + H + 1, K=K, H=H, batch_size=3, shard_traj=4,
                        eval_traj=0),
        render=RenderConfig(width=HW, height=HW, chunk=16),
        model=ModelConfig(kind=kind, latent_dim=2, enc_channels=(4,), dec_channels=(4,),
                          mlp_width=8, mlp_depth=1, classifier_width=8),
        ode=ODEConfig(method="rk4", rk4_substeps=1, max_steps=64),
    )
    return cfg.replace(train=dataclasses.replace(cfg.train, seed=seed))


def _windows(n: int, seed: int) -> wn.WindowSet:
    """n synthetic windows: a pool of n trajectories of exactly one window each (t_0 = K-1)."""
    rng = np.random.default_rng(seed)
    T = K + H
    masks = {}
    for s, off in (("m", 2), ("e", 9)):
        m = np.zeros((n, T, HW, HW), np.uint8)
        for i in range(n):
            for t in range(H + 1):
                x0 = off + (i + t) % 4
                m[i, K - 1 + t, 3:8, x0:x0 + 5] = 1
        masks[s] = m
    masks["e"][0, K - 1 + 2] = 0  # an empty object mask at window time 2
    rec = {"rgb": rng.integers(0, 256, (n, T, HW, HW, 3), dtype=np.uint8),
           "depth": (0.8 + 0.1 * rng.random((n, T, HW, HW))).astype(np.float16),
           "mask_m": masks["m"], "mask_e": masks["e"],
           "flow_m": rng.normal(size=(n, T, HW, HW, 2)).astype(np.float16),
           "flow_e": rng.normal(size=(n, T, HW, HW, 2)).astype(np.float16),
           "contact": (rng.random((n, T)) > 0.5).astype(np.uint8),
           "ctrl": rng.uniform(-1, 1, (n, T, 5)).astype(np.float32),
           "status": np.zeros(n, np.int32), "visible": np.ones((n, T), np.uint8)}
    pool = jax.device_put(pool_from_record(rec, ("rgb", "depth"), 0.025))
    targets = rng.normal(0, 0.05, (n, H + 1, 9)).astype(np.float32)
    return wn.WindowSet(pool=pool, traj=np.arange(n, dtype=np.int32),
                        t0=np.full(n, K - 1, np.int32), data=_config("residual", 0).data,
                        targets=targets)


def _gathered(ws: wn.WindowSet):
    """All windows of a set as one numpy Batch (the test's independent view of them)."""
    return jax.tree.map(np.asarray, gather_windows(ws.pool, ws.traj, ws.t0, ws.data))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from contactjax.model.model import ModelSpec, init_params
    from contactjax.train.checkpoint import save_checkpoint, write_config

    root = tmp_path_factory.mktemp("runs")
    out = []
    for kind, seed in (("residual", 0), ("blackbox", 1)):
        cfg = _config(kind, seed)
        params = init_params(jax.random.key(seed), ModelSpec.from_config(cfg))
        d = root / f"{kind}_{seed}"
        write_config(d, cfg)
        save_checkpoint(d, _State(params, {}, jnp.asarray(7)), cfg)
        out.append((d, params))
    return root, out


ECFG = EvalConfig(horizon_s=H * 0.025, n_traj=5, batch_size=3, fit_traj=4, fit_starts=1,
                     baselines=("hold", "dmdc", "sindyc"))


@pytest.fixture(scope="module")
def results(runs):
    root, dirs = runs
    fit = _windows(6, 0)
    splits = {"in_distribution": _windows(5, 1), "ood": _windows(5, 2)}
    out = []
    for d, _ in dirs:
        run = rn.load_run(d)
        out.append((run, ev.evaluate_run(run, ECFG, splits, fit)))
    return out, splits


def test_load_run_restores_parameters(runs):
    _, dirs = runs
    d, params = dirs[0]
    run = rn.load_run(d)
    assert run.kind == "residual" and run.seed == 0 and run.step == 7
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), run.params, params)
    assert all(jax.tree.leaves(same))
    assert jax.tree.structure(run.params) == jax.tree.structure(params)


def test_load_run_reads_the_best_checkpoint_on_request(runs, tmp_path):
    from contactjax.train.checkpoint import read_config, save_checkpoint, write_config

    src, params = runs[1][0]
    cfg = read_config(src)
    write_config(tmp_path, cfg)
    save_checkpoint(tmp_path, _State(params, {}, jnp.asarray(7)), cfg)
    with pytest.raises(FileNotFoundError, match="best.ckpt does not exist"):
        rn.load_run(tmp_path, checkpoint="best")
    doubled = jax.tree.map(lambda a: 2 * a, params)
    save_checkpoint(tmp_path, _State(doubled, {}, jnp.asarray(5)), cfg, eval_loss=0.25)
    best = rn.load_run(tmp_path, checkpoint="best")
    assert best.step == 5 and best.checkpoint == "best"
    assert all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)),
                                            best.params, doubled)))
    assert rn.load_run(tmp_path).step == 7  # "latest" is untouched
    with pytest.raises(ValueError, match="which: expected one of"):
        rn.load_run(tmp_path, checkpoint="last")


def test_metrics_against_an_independent_recomputation(results):
    run, res = results[0][0]
    splits = results[1]
    ws = splits["in_distribution"]
    spec = run.spec
    batch = _gathered(ws)
    x = np.asarray(su.encode_times(run.params, spec, jnp.asarray(batch.frames)))
    x_hat, status = su.model_rollout(run.params, spec, jnp.asarray(x[:, 0]),
                                     jnp.asarray(batch.u), batch.dt, 1, False)
    assert int(status) == 0
    from contactjax.model.model import decode

    dec = decode(run.params, spec, x_hat)
    ph = res.row("in_distribution", Variant("residual")).per_horizon
    err = np.sum((np.asarray(x_hat) - x) ** 2, axis=-1).mean(axis=0)
    np.testing.assert_allclose(ph["latent_err"], err, rtol=1e-4, atol=1e-9)
    assert ph["latent_err"][0] == 0.0
    # persistence: its error is the encoded trajectory's own displacement from x(t_0)
    hold = res.row("in_distribution", Variant("residual", None, "hold")).per_horizon["latent_err"]
    np.testing.assert_allclose(hold, np.sum((x - x[:, :1]) ** 2, axis=-1).mean(axis=0),
                               rtol=1e-4, atol=1e-9)
    # the same error split by the ground-truth contact label at each window time
    e_w = np.sum((np.asarray(x_hat) - x) ** 2, axis=-1)
    c = batch.contact
    for name, w in (("latent_err_contact", c), ("latent_err_free", 1.0 - c)):
        want = np.where(w.sum(0) > 0, (e_w * w).sum(0) / np.maximum(w.sum(0), 1e-12), np.nan)
        np.testing.assert_allclose(ph[name], want, rtol=1e-4, atol=1e-9)
    pred = np.asarray(dec["mask_e"]) > 0
    gt = batch.mask_e > 0
    inter = (pred & gt).sum(axis=(-2, -1))
    union = (pred | gt).sum(axis=(-2, -1))
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0).mean(axis=0)
    np.testing.assert_allclose(ph["iou_e"], iou, rtol=1e-5)
    # flow errors skip the empty object mask of window 0 at time 2
    d = np.linalg.norm(np.asarray(dec["flow_e"]) - batch.flow_e, axis=-1)
    m = batch.mask_e
    epe = (d * m).sum(axis=(-2, -1)) / np.maximum(m.sum(axis=(-2, -1)), 1)
    has = m.sum(axis=(-2, -1)) > 0
    ref = (epe * has).sum(axis=0) / has.sum(axis=0)
    np.testing.assert_allclose(ph["epe_e"], ref, rtol=1e-4)
    sc = res.row("in_distribution", Variant("residual")).scalars
    assert sc["n_windows"] == 5 and sc["diverged_fraction"] == 0.0
    scale = np.mean(np.sum((x.reshape(-1, x.shape[-1]) - x.reshape(-1, x.shape[-1]).mean(0)) ** 2,
                           axis=-1))
    assert sc["latent_scale"] == pytest.approx(scale, rel=1e-4)
    np.testing.assert_allclose(ph["latent_err_rel"], err / scale, rtol=1e-3, atol=1e-9)


def test_variants_and_baselines_present(results):
    res = [r for _, r in results[0]]
    assert {r.split for r in res[0].rows} == {"in_distribution", "ood"}
    labels = lambda ev_, split: {r.variant.label for r in ev_.rows if r.split == split}
    assert labels(res[0], "ood") == {"residual", "residual (hard gate)", "hold @ residual",
                                     "DMDc @ residual", "SINDYc @ residual"}
    assert labels(res[1], "ood") == {"blackbox", "hold @ blackbox", "DMDc @ blackbox",
                                     "SINDYc @ blackbox"}
    hard = res[0].row("ood", Variant("residual", "hard"))
    assert hard.variant.learned and hard.variant.gate == "hard"
    assert res[0].row("ood", Variant("residual", None, "dmdc")).variant.baseline == "dmdc"
    for r in res:
        for row in r.rows:
            e0 = row.per_horizon["latent_err"][0]
            # every rollout starts at x0; a baseline fitted to these random latents may
            # diverge on every window, and then has no defined value at all
            assert e0 == 0.0 or (math.isnan(e0) and row.scalars["diverged_fraction"] == 1)
            assert row.variant.model == r.kind
        for split in ("in_distribution", "ood"):
            assert r.row(split, Variant(r.kind)).scalars["diverged_fraction"] == 0.0
    np.testing.assert_allclose(res[0].horizons_s, np.arange(H + 1) * 0.025, rtol=1e-6)


def test_variant_fields_and_labels():
    assert Variant("blackbox").label == "blackbox"
    assert Variant("residual", "hard").label == "residual (hard gate)"
    assert Variant("residual", None, "edmdc").label == "eDMDc @ residual"
    with pytest.raises(ValueError, match="Variant.gate='firm'"):
        Variant("residual", "firm")
    with pytest.raises(ValueError, match="a baseline has no gate"):
        Variant("residual", "soft", "dmdc")
    with pytest.raises(ValueError, match="Variant.baseline='koopman'"):
        Variant("residual", None, "koopman")


def test_diverged_rollouts_are_excluded_and_counted(results):
    run, _ = results[0][0]
    ws = results[1]["in_distribution"]
    b = jax.tree.map(jnp.asarray, _gathered(ws))
    t = jnp.asarray(ws.targets)
    x = su.encode_times(run.params, run.spec, b.frames)
    probe = pr.fit_linear_probe(np.asarray(x).reshape(-1, 4), ws.targets.reshape(-1, 9))
    x_bad = x.at[1, 3].set(jnp.inf)
    s = su.rollout_sums(run.params, run.spec, b, t, x, x_bad, probe, jnp.ones(5))
    assert float(s["finite"]) == 4 and float(s["windows"]) == 5
    np.testing.assert_allclose(s["latent_err"], 0.0)
    assert float(s["latent_err/w"][0]) == 4
    _, sc = su.finish_rollout({k: np.asarray(v) for k, v in s.items()}, 1.0)
    assert sc["diverged_fraction"] == pytest.approx(0.2)
    none = su.rollout_sums(run.params, run.spec, b, t, x, x_bad, probe, jnp.zeros(5))
    ph, _ = su.finish_rollout({k: np.asarray(v) for k, v in none.items()}, 1.0)
    assert math.isnan(ph["iou_e"][0])
    # no window left: no contact score either (not the empty confusion matrix's 0 / 1)
    for k in ("contact_acc", "contact_precision", "contact_recall", "contact_f1"):
        assert all(math.isnan(v) for v in ph[k]), k


def test_report_builds_from_tiny_runs(results, tmp_path):
    res = [r for _, r in results[0]]
    paths = rp.write_report(tmp_path, res, meta={"test": "tiny"}, plot_metrics=("latent_err",))
    data = json.loads(paths["json"].read_text())
    rows = {(r["split"], r["label"]): r for r in data["aggregate"]["rows"]}
    mine = rows[("in_distribution", "residual")]
    assert (mine["model"], mine["gate"], mine["baseline"]) == ("residual", "soft", None)
    assert mine["n_seeds"] == 1 and rows[("in_distribution", "blackbox")]["n_seeds"] == 1
    val = res[0].row("in_distribution", Variant("residual")).per_horizon["iou_e"][H]
    assert mine["per_horizon"]["iou_e"]["mean"][H] == pytest.approx(val)
    assert mine["per_horizon"]["iou_e"]["lo"][H] is None  # one seed: no interval
    text = paths["report"].read_text()
    assert "rollout_residual.gif" in text and "| residual (hard gate) |" in text
    assert "1 seed: no interval" in text
    assert [p.name for p in paths["plots"]] == ["in_distribution_latent_err.png",
                                                "ood_latent_err.png"]
    assert [p.name for p in paths["videos"]] == ["rollout_residual.gif", "rollout_blackbox.gif"]


def test_evaluate_runs_stores_each_run_and_resumes(runs, tmp_path, monkeypatch):
    root, _ = runs
    fit = _windows(6, 0)
    splits = {"in_distribution": _windows(5, 1), "ood": _windows(5, 2)}
    monkeypatch.setattr(ev, "fit_windows", lambda run, ecfg, cache: fit)
    monkeypatch.setattr(ev, "split_windows", lambda run, ecfg, cache: splits)
    calls = []
    real = ev.evaluate_run
    monkeypatch.setattr(ev, "evaluate_run", lambda *a, **k: calls.append(1) or real(*a, **k))
    first = ev.evaluate_runs([root], ECFG, tmp_path, progress=False)
    assert len(calls) == 2 and len(list((tmp_path / "per_run").glob("*.json"))) == 2
    report = first["json"].read_text()
    # a second call (e.g. after an interrupted evaluation) reuses both stored results, video too
    second = ev.evaluate_runs([root], ECFG, tmp_path, progress=False)
    assert len(calls) == 2 and second["json"].read_text() == report
    assert (tmp_path / "videos" / "rollout_residual.gif").exists()
    # another EvalConfig, or resume=False, evaluates again
    ev.evaluate_runs([root], dataclasses.replace(ECFG, hard_gate=False), tmp_path,
                     progress=False)
    assert len(calls) == 4
    ev.evaluate_runs([root], ECFG, tmp_path, progress=False, resume=False)
    assert len(calls) == 6


def test_pose_targets_from_record_read_the_scene_joints():
    from contactjax.config import SimConfig
    from contactjax.sim.scene import build_scene

    sim = SimConfig()
    m = build_scene(sim).model
    q = np.zeros((1, 2, m.nq), np.float32)
    adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "object0")]
    q[..., adr:adr + 3] = (0.1, -0.05, 0.02)
    yaw = 0.4
    q[..., adr + 3:adr + 7] = (math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
    for i, name in enumerate(("x", "y", "z", "yaw", "finger")):
        q[..., m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = 0.1 * (i + 1)
    y = sm.pose_targets_from_record({"qpos": q}, sim)
    # the default object is a box: its image repeats every 180 deg of yaw, the probe reads 2 yaw
    np.testing.assert_allclose(y[0, 0], [0.1, -0.05, math.cos(2 * yaw), math.sin(2 * yaw), 0.1,
                                         0.2, 0.3, 0.4, 0.5], atol=1e-6)


def test_make_windows_matches_the_data_stage_reader():
    from contactjax.data.shards import windows_from_record

    rng = np.random.default_rng(5)
    n, t = 3, 12
    rec = {"rgb": rng.integers(0, 255, (n, t, HW, HW, 3), dtype=np.uint8),
           "depth": rng.random((n, t, HW, HW)).astype(np.float16),
           "mask_m": (rng.random((n, t, HW, HW)) > 0.5).astype(np.uint8),
           "mask_e": (rng.random((n, t, HW, HW)) > 0.5).astype(np.uint8),
           "flow_m": rng.normal(size=(n, t, HW, HW, 2)).astype(np.float16),
           "flow_e": rng.normal(size=(n, t, HW, HW, 2)).astype(np.float16),
           "contact": (rng.random((n, t)) > 0.5).astype(np.uint8),
           "visible": np.ones((n, t), np.uint8), "ctrl": rng.random((n, t, 5)).astype(np.float32),
           "status": np.array([0, 2, 0], np.int32)}
    cfg = _config("residual", 0)
    cfg = cfg.replace(data=dataclasses.replace(cfg.data, stride=2, H=2, n_frames=t))
    targets = rng.random((n, t, 9)).astype(np.float32)
    ws = wn.make_windows(rec, cfg, 2, targets)
    np.testing.assert_array_equal(ws.traj, [0, 0, 2, 2])  # trajectory 1 is flagged
    np.testing.assert_array_equal(ws.t0, [4, 7, 4, 7])  # starts in [(K-1)S, T-1-HS] = [4, 7]
    ref = windows_from_record(rec, ws.traj, ws.t0, cfg.data, cfg.render.channels, 0.025)
    got = _gathered(ws)
    for f in ("frames", "mask_e", "flow_m", "u", "contact"):
        np.testing.assert_allclose(getattr(got, f), getattr(ref, f), rtol=1e-6)
    np.testing.assert_allclose(ws.controls(), ref.u, rtol=1e-6)
    np.testing.assert_array_equal(ws.targets[1], targets[0, [7, 9, 11]])
    with pytest.raises(ValueError, match="flagged"):
        wn.make_windows(dict(rec, status=np.ones(n, np.int32)), cfg, 1, targets)


def test_split_configs_and_ood():
    cfg = _config("residual", 0)
    e = EvalConfig(horizon_s=2.0, starts_per_traj=1)
    sc = sp.split_configs(cfg, e)
    assert sc["in_distribution"].data.H == 80  # 2 s / 25 ms
    assert sc["in_distribution"].data.n_frames == (K - 1 + 80) + 1
    assert sc["ood"].sim.objects[0].friction_range == e.ood.friction_range
    assert sc["ood"].render == cfg.render and sc["ood"].sim.timestep == cfg.sim.timestep
    assert "ood" not in sp.split_configs(cfg, dataclasses.replace(e, ood=None))
    # an object of fixed scale (a mesh, or a compound with mesh parts) keeps its size
    mesh_t = ObjectConfig(kind="compound", size_range=(0.04, 0.04), parts=(
        PartConfig("mesh", pos=(0.0, 0.0, 0.0), mesh_file="t.obj"),))
    ood = sp.ood_sim_config(dataclasses.replace(cfg.sim, objects=(mesh_t,)), e.ood)
    assert ood.objects[0].size_range == (0.04, 0.04)
    assert ood.objects[0].mass_range == e.ood.mass_range
    # longer training trajectories: held-out windows start anywhere training windows could
    long = cfg.replace(data=dataclasses.replace(cfg.data, n_frames=30, stride=2))
    d = sp.split_configs(long, dataclasses.replace(e, starts_per_traj=3))["in_distribution"].data
    train_hi = 30 - 1 - H * 2
    assert d.H == 40 and d.n_frames == train_hi + 40 * 2 + 1
    from contactjax.data.windows import start_range
    assert start_range(d.n_frames, d) == ((K - 1) * 2, train_hi)


def test_errors(tmp_path, runs):
    with pytest.raises(ValueError, match="horizon_s"):
        EvalConfig(horizon_s=0.0)
    with pytest.raises(ValueError, match="baselines"):
        EvalConfig(baselines=("koopman",))
    with pytest.raises(ValueError, match="baselines"):
        EvalConfig(baselines=("dmdc", "dmdc"))
    with pytest.raises(ValueError, match="edmd_dictionary"):
        EvalConfig(edmd_dictionary="fourier")
    with pytest.raises(ValueError, match="n_traj"):
        EvalConfig(n_traj=0)
    with pytest.raises(ValueError, match="hard_gate"):
        EvalConfig(hard_gate=1)
    with pytest.raises(ValueError, match="friction_range"):
        OODConfig(friction_range=(0.5, 0.1))
    run = rn.load_run(runs[1][0][0])
    with pytest.raises(ValueError, match="pass fit_ws"):
        ev.evaluate_run(run, ECFG, {"in_distribution": _windows(2, 3)})
    with pytest.raises(ValueError, match="at least one split"):
        ev.evaluate_run(run, ECFG, {})
    with pytest.raises(FileNotFoundError, match="no config.json"):
        rn.expand_run_dirs([tmp_path])
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        rn.load_run(tmp_path)
