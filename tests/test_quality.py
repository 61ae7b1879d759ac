"""The quality score per output and its calibration (issue 20 item 3): ranking, the held-out
figures, the feature choice across fit sets, fuse-eval's usage errors."""

from __future__ import annotations

import numpy as np
import pytest

from kittishape.products.fuse import FrameInput, fuse
from tests.helpers import car_points, run


def test_quality_ranks_a_shifted_output_below_the_right_ones():
    from kittishape.products.quality import frame_features, load_calibration

    truth = car_points(7)
    rng = np.random.default_rng(3)
    frames, rows = [], []
    for k in range(10):
        out = truth[rng.choice(len(truth), 2048, replace=False)] + rng.normal(0, 0.004,
                                                                              (2048, 3))
        if k == 4:
            out = out + [0.08, 0.03, 0.0]  # a wrong output: shifted by 8% of the diagonal
        obs = truth[truth[:, 1] > 0.12][rng.choice(200, 150, replace=False)]
        frames.append(FrameInput(k, out, obs, 150))
        rows.append({"frame": str(k), "n_points": "150", "align_rx": "0", "align_ry": "0",
                     "x": "1.0", "z": "15.0"})
    fused = fuse(frames)
    x = frame_features(rows, [f.output for f in frames], {}, fused)
    q, cd = load_calibration().score_frames(x)
    assert q[4] < np.delete(q, 4).min()
    assert cd[4] > np.delete(cd, 4).max()


def test_a_feature_beyond_the_calibration_sets_range_is_taken_at_its_end():
    """An output far outside what the model was fitted on (the crops themselves have no
    unseen part: the log of a zero share) gets the prediction of the fit set's extreme, not
    a linear extrapolation to a CD of zero; inside the range nothing changes; a model read
    from a calibration without the range extrapolates as before."""
    from kittishape.products.quality import LinearModel, fit

    rng = np.random.default_rng(2)
    x = rng.uniform(-3.0, 0.0, (200, 1))
    model = fit(x, np.exp(2.0 + x[:, 0] + rng.normal(0, 0.1, 200)), ("log_unseen",))
    edge = model.predict_log_cd(np.array([[x.min()]]))
    np.testing.assert_allclose(model.predict_log_cd(np.array([[-40.0]])), edge)
    inside = x[:5]
    np.testing.assert_allclose(model.predict_log_cd(inside), model.bias + (
        (inside - model.mean) / model.std) @ model.weights)
    old = model.to_dict()
    del old["lo"], old["hi"]
    assert LinearModel.from_dict(old).predict_log_cd(np.array([[-40.0]]))[0] < edge[0] - 20


def _synthetic_results(seed: int = 0) -> list:
    """Tracklets of four sequences whose log CD follows the crop points' log, with noise."""
    from kittishape.products.quality import FRAME_FEATURES
    from kittishape.research.fuse_eval import TrackletResult

    rng = np.random.default_rng(seed)
    col = FRAME_FEATURES.index("log_points")
    out = []
    for g in range(4):
        for t in range(3):
            x = rng.normal(0, 1, (12, len(FRAME_FEATURES)))
            cd = np.exp(1.0 - 0.8 * x[:, col] + rng.normal(0, 0.3, 12))
            out.append(TrackletResult(f"run/{g:04d}", f"{g}-{t}", False, cd, x,
                                      float(cd.mean()), float(cd.mean()), float(cd.mean())))
    return out


def test_held_out_quality_never_sees_the_sequence_it_predicts():
    from kittishape.research.fuse_eval import held_out, quality_figures

    res = _synthetic_results()
    preds = held_out(res, res)
    assert quality_figures(res, preds=preds)["rho"] > 0.6  # the signal, each in its place
    scrambled = _synthetic_results()
    for r in scrambled:
        if r.group == "run/0001":  # its truth changed: only the others' fits see it
            r.frame_cd = r.frame_cd[::-1].copy()
    again = held_out(scrambled, scrambled)
    for r, (a, _), (b, _) in zip(res, preds, again):
        if r.group == "run/0001":
            np.testing.assert_array_equal(a, b)
        else:
            assert not np.allclose(a, b)


def test_features_chosen_across_fit_sets_are_the_ones_that_carry():
    """Two kinds of car: a feature that predicts CD on both, and one that predicts it on the
    first kind only (backwards on the second). Leave-one-sequence-out, fitted on both, can lean
    on the second; across the fit sets only the one that carries is kept."""
    from kittishape.research.fuse_eval import _select_across

    rng = np.random.default_rng(0)
    n = 400
    sets = np.repeat([0, 1], n)
    log_cd = rng.normal(0, 1, 2 * n)
    carries = log_cd + rng.normal(0, 1.0, 2 * n)
    kind_only = np.where(sets == 0, log_cd, -log_cd) + rng.normal(0, 0.3, 2 * n)
    x = np.c_[kind_only, carries]
    names = ("kind_only", "carries")
    chosen, rho, _ = _select_across(x, np.exp(log_cd), sets, names, max_k=2)
    assert chosen == ("carries",) and rho > 0.5


def _two_kinds(seed: int = 0) -> tuple[list, list[int]]:
    """Two kinds of car (fit sets 0 and 1, three sequences each). A car's level follows its
    crop points on both kinds; its frames' offsets follow their agreement, the other way round
    on kind 1 (a feature that ranks one kind's frames and not the other's)."""
    from kittishape.products.quality import FRAME_FEATURES
    from kittishape.research.fuse_eval import TrackletResult

    rng = np.random.default_rng(seed)
    pts, agr = FRAME_FEATURES.index("log_points"), FRAME_FEATURES.index("log_agreement")
    out, sets = [], []
    for kind in (0, 1):
        for g in range(3):
            for t in range(4):
                x = rng.normal(0, 0.05, (15, len(FRAME_FEATURES)))
                x[:, pts] += rng.normal(0, 1)  # the car: how well it is seen, all frames
                x[:, agr] = rng.normal(0, 1, 15)
                log_cd = -x[:, pts] + (0.5 if kind == 0 else -0.5) * x[:, agr]
                cd = np.exp(log_cd + rng.normal(0, 0.1, 15))
                out.append(TrackletResult(f"k{kind}/{g:04d}", f"{g}-{t}", False, cd, x,
                                          float(cd.mean()), float(cd.mean()),
                                          float(cd.mean())))
                sets.append(kind)
    return out, sets


def test_a_two_part_score_takes_the_level_and_the_offset_from_their_own_models(tmp_path):
    """The level (the tracklet mean) is the model fitted across kinds; the ranking within a
    tracklet is the first kind's model; written and read back, the predictions stay."""
    from kittishape.products.quality import FRAME_FEATURES, load_calibration, select
    from kittishape.research.fuse_eval import calibrate, quality_figures, write_calibration

    res, sets = _two_kinds()
    one, _ = calibrate(res, sets)
    two, info = calibrate(res, sets, within_set=0)
    assert "log_agreement" in info["within_features"]
    for r in res:
        a, b = one.frame_log_cd(r.x), two.frame_log_cd(r.x)
        assert abs(a.mean() - b.mean()) < 1e-9
        w = two.within.predict_log_cd(select(r.x, FRAME_FEATURES, two.within.features))
        np.testing.assert_allclose(b - b.mean(), w - w.mean(), atol=1e-9)
    kind0 = [r for r, s in zip(res, sets) if s == 0]
    assert (quality_figures(kind0, two)["rho_within_tracklet_median"]
            > quality_figures(kind0, one)["rho_within_tracklet_median"] + 0.3)
    back = load_calibration(write_calibration(two, info, tmp_path / "cal.json"))
    for r in res[:5]:
        np.testing.assert_allclose(back.frame_log_cd(r.x), two.frame_log_cd(r.x), rtol=1e-12)
        assert back.score_tracklet(r.x, back.frame_log_cd(r.x)) == pytest.approx(
            two.score_tracklet(r.x, two.frame_log_cd(r.x)))


def test_a_two_part_score_can_keep_the_offset_features_it_is_given():
    """Given its features, the offset is the least-squares fit of the first kind on them (as
    a calibration fitted on that kind alone): nothing chosen; an unknown name is refused."""
    from kittishape.errors import UserError
    from kittishape.products.quality import FRAME_FEATURES, fit, select
    from kittishape.research.fuse_eval import calibrate

    res, sets = _two_kinds(1)
    want = ("log_points", "log_agreement")
    cal, info = calibrate(res, sets, within_set=0, within_features=want)
    kind0 = [r for r, s in zip(res, sets) if s == 0]
    alone = fit(select(np.concatenate([r.x for r in kind0]), FRAME_FEATURES, want),
                np.concatenate([r.frame_cd for r in kind0]), want)
    assert cal.within.features == want == tuple(info["within_features"])
    np.testing.assert_allclose(cal.within.weights, alone.weights)
    with pytest.raises(UserError, match="unknown quality feature"):
        calibrate(res, sets, within_set=0, within_features=("log_agreemnt",))


def test_fuse_eval_refuses_held_out_without_a_fit_and_an_empty_report(tmp_path):
    res = run("fuse-eval", "--held-out", tmp_path)
    assert res.exit_code == 2 and "--held-out needs --fit" in res.output
    res = run("fuse-eval")
    assert res.exit_code == 2 and "nothing to report" in res.output
    res = run("fuse-eval", "--fit", tmp_path, "--within-features", "log_points", "--report",
              tmp_path)
    assert res.exit_code == 2 and "--within-features needs --select two-part" in res.output
    res = run("fuse-eval", "--fit", tmp_path, "--fit", tmp_path, "--select", "two-part",
              "--within-features", "log_pints", "--report", tmp_path)
    assert res.exit_code == 2 and "unknown quality feature(s): log_pints" in res.output
    for how in ("fit-sets", "two-part"):
        res = run("fuse-eval", "--fit", tmp_path, "--select", how, "--held-out", tmp_path)
        assert res.exit_code == 2 and f"--select {how} needs two --fit runs" in res.output


def test_unseen_share_is_the_part_of_the_car_no_crop_saw():
    """Crops of one flank leave the other half of the output unseen; crops all round leave
    none of it."""
    from kittishape.products.quality import FRAME_FEATURES, SEEN_RADIUS, frame_features

    truth = car_points(5)
    rng = np.random.default_rng(1)
    col = FRAME_FEATURES.index("log_unseen")
    unseen = {}
    for name, keep in (("one flank", truth[:, 1] > 0.0), ("all round", np.ones(len(truth), bool))):
        frames, rows = [], []
        for k in range(6):
            out = truth[rng.choice(len(truth), 2048, replace=False)]
            side = truth[keep]
            obs = side[rng.choice(len(side), 600, replace=False)]
            frames.append(FrameInput(k, out, obs, 600))
            rows.append({"frame": str(k), "n_points": "600", "align_rx": "0", "align_ry": "0",
                         "x": "1.0", "z": "10.0"})
        x = frame_features(rows, [f.output for f in frames], {}, fuse(frames))
        unseen[name] = np.exp(x[:, col])
    out = frames[0].output
    far_side = (out[:, 1] < -SEEN_RADIUS).mean()  # beyond the radius of every flank point
    assert np.all(unseen["one flank"] > 0.8 * far_side)
    assert np.all(unseen["all round"] < 0.05)
