"""`kittishape evaluate`: the paper's tables, the decomposed errors, the real-data pose table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.methods import METHODS
from kittishape.model.config import PRESETS
from kittishape.model.io import save_weights
from kittishape.model.network import TemporalCompletionNet
from kittishape.research.eval_errors import pose_errors
from kittishape.research.evaluate import EvalConfig, evaluate, format_tables, write_results
from kittishape.sim.pose_error import draw_disturbance
from kittishape.sim.shapes import generate_car

FRAMES = [1, 2, 3]
BASELINES = ["template", "accumulate", "accumulate-icp", "raw"]


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("w") / "tiny.safetensors"
    save_weights(TemporalCompletionNet(PRESETS["tiny"]), p, {"stage": 0})
    return p


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory) -> Path:
    """A folder with one OBJ mesh (a procedural car written out, in other units)."""
    d = tmp_path_factory.mktemp("meshes")
    car = generate_car(5)
    v = car.vertices * 10.0  # units differ per file: the loader rescales
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in car.triangles]
    (d / "car5.obj").write_text("\n".join(lines) + "\n")
    return d


@pytest.fixture(scope="module")
def tables(sim_data, tiny_weights, mesh_dir) -> dict:
    return evaluate(EvalConfig(
        data=str(sim_data), weights=str(tiny_weights), shapes=2, draws=1, frames=3,
        ablation_frames=2, inputs=(128, 64), batch_size=4, meshes=str(mesh_dir)), quiet=True)


def test_decomposed_tables_have_every_row_and_column(tables):
    methods = list(METHODS)
    expect = {
        "errors_shape_cd": [*methods, "floor"],
        "errors_centre_m": ["tracker", *methods],
        "errors_yaw_deg": ["tracker", *methods],
        "errors_rot_deg": ["tracker", *methods],
        "errors_e2e_cd": [*methods, "true-shape@tracker", "floor"],
    }
    for name, rows in expect.items():
        t = tables[name]
        assert list(t.columns) == [*FRAMES, "mean", "median"], name
        want = [(s, e, m) for s in ("procedural", "meshes") for e in ("kitti", "paper")
                for m in rows]
        assert list(t.index) == want, name
        assert np.isfinite(t.to_numpy()).all(), name
    cd = tables["errors_e2e_cd"]
    for s in ("procedural", "meshes"):
        for e in ("kitti", "paper"):
            assert cd.loc[(s, e, "floor"), "mean"] < cd.loc[(s, e, "true-shape@tracker"), "mean"]
    # methods that do not align keep the tracker's box: the tracker's pose errors exactly
    for name in ("errors_centre_m", "errors_yaw_deg"):
        t = tables[name]
        for m in ("template", "accumulate", "raw"):
            np.testing.assert_allclose(t.xs(m, level="method").to_numpy(),
                                       t.xs("tracker", level="method").to_numpy())
    per_car = tables["errors_per_car"]
    assert ("meshes", "kitti", "car5") in per_car.index
    rec = tables["errors_records"]
    assert set(rec.method) == {*methods, "tracker", "true-shape@tracker", "floor"}


def test_paper_tables_still_there_with_every_baseline(tables):
    fr = tables["frames"]
    names = list(dict.fromkeys(fr.index.get_level_values("method")))
    assert names == ["temporal", "no_temporal", "no_refine", *BASELINES]
    assert list(tables["inputs"].index) == [64, 128]
    assert {"cd_aligned", "emd_aligned", "rot_err", "cd_aligned_icp", "rot_err_icp"} <= set(
        tables["alignment"].columns)


def test_results_written_and_printed(tables, tmp_path: Path):
    cfg = EvalConfig(data="x", shapes=2)
    paths = write_results(tables, tmp_path, cfg)
    names = {p.name for p in paths}
    assert {"errors_e2e_cd.csv", "errors_records.csv", "frames.csv", "config.json"} <= names
    assert (tmp_path / "cd_over_frames.png").is_file()
    text = format_tables(tables)
    assert "end-to-end CD" in text and "per mesh" in text and "refined-box yaw" in text


def test_pose_errors_of_a_known_box():
    rng = np.random.default_rng(0)
    r, t = draw_disturbance(rng, 1)
    r, t = r[0], t[0]
    assert pose_errors(r, t, r, t, 4.5) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    # the tracker's own box (identity alignment) against a pure shift of the truth
    c, yaw, rot = pose_errors(np.eye(3), np.zeros(3), np.eye(3), np.array([0.02, 0, 0]), 4.5)
    assert c == pytest.approx(0.09) and yaw == 0.0 and rot == 0.0


def test_real_pose_table_on_a_tiny_sequence(tiny_root: Path, tiny_weights):
    from kittishape.methods import make_method
    from kittishape.research.eval_real import real_pose_table

    methods = {n: make_method(n, weights=tiny_weights) for n in ("raw", "accumulate-icp",
                                                                   "temporal")}
    t = real_pose_table(tiny_root, "gt", methods, seq=3, n_points=128)
    assert list(t.index) == ["tracker", "raw", "accumulate-icp", "temporal"]
    assert (t.matched == 8).all()  # 2 cars x 4 frames, matched by the tracker box
    assert t.loc["tracker", "centre_mean_m"] == pytest.approx(0.0, abs=1e-6)
    assert t.loc["raw", "centre_mean_m"] == pytest.approx(0.0, abs=1e-4)  # the box, unchanged


def test_shipped_weights_and_template_run_the_decomposed_evaluation(sim_data):
    t = evaluate(EvalConfig(data=str(sim_data), shapes=1, draws=1, frames=2, ablations=False,
                            errors=("kitti",)), quiet=True)
    e2e = t["errors_e2e_cd"]
    assert list(e2e.index.get_level_values("method")) == [*METHODS, "true-shape@tracker",
                                                          "floor"]


def test_user_errors(tmp_path: Path):
    runner = CliRunner()
    for args, msg in ((["--shapes", "0"], "nothing to evaluate"),
                      (["--meshes", str(tmp_path / "none")], "meshes folder not found"),
                      (["--real-root", str(tmp_path)], "needs --real-tracks")):
        res = runner.invoke(cli, ["evaluate", "--data", str(tmp_path), *args])
        assert res.exit_code == 2, res.output
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and msg in lines[0], res.output
    res = runner.invoke(cli, ["evaluate", "--error", "kitti,bogus"])
    assert res.exit_code == 2 and "comma-separated" in res.output


def test_floor_only_where_the_generator_still_makes_the_stored_car(sim_data, tmp_path: Path):
    import shutil

    from kittishape.research.eval_errors import procedural_cars

    assert all(c.gt2 is not None for c in procedural_cars(sim_data, 2, 2))
    stale = tmp_path / "stale"
    shutil.copytree(sim_data, stale)
    f = stale / "test" / "shard_0000.npz"
    z = dict(np.load(f))
    z["gt"] = z["gt"] * 1.01  # as if made by another car generator
    np.savez(f, **z)
    from kittishape.datasets import simcars

    simcars._load_shard.cache_clear()
    notes = []
    assert all(c.gt2 is None for c in procedural_cars(stale, 2, 2, note=notes.append))
    assert "not remade" in notes[0]


def test_offline_variants_score_the_second_pass(sim_data, tiny_weights):
    """``accumulate:offline`` shows the whole tracklet's stack from frame 1 on, so its frame-1
    shape CD equals the online stack's at the last frame; ``temporal:offline`` differs from
    online (its second pass starts from the final memory); an unknown variant is one line."""
    from kittishape.errors import UserError

    t = evaluate(EvalConfig(
        data=str(sim_data), weights=str(tiny_weights), shapes=2, draws=1, frames=3,
        ablations=False, errors=("kitti",), batch_size=4,
        methods=("temporal", "temporal:offline", "accumulate", "accumulate:offline")),
        quiet=True)
    rec = t["errors_records"]
    def cd(method: str, frame: int) -> np.ndarray:
        r = rec[(rec.method == method) & (rec.frame == frame)].sort_values("car")
        return r.shape_cd.to_numpy()
    # the stacks hold the same points; their 2048-point resamples differ by the draw
    np.testing.assert_allclose(cd("accumulate:offline", 1), cd("accumulate", 3), rtol=0.25)
    assert (cd("accumulate:offline", 1) < 0.8 * cd("accumulate", 1)).all()
    assert not np.allclose(cd("temporal:offline", 2), cd("temporal", 2))
    with pytest.raises(UserError, match="no variant"):
        evaluate(EvalConfig(data=str(sim_data), shapes=1, draws=1, frames=2, ablations=False,
                            errors=("kitti",), methods=("raw:align2",)), quiet=True)
