"""The generators of cars never trained on (kittishape.sim.blocks; the training lofts drawn
beyond their ranges): closed cars in their box, seeded, unlike the training cars, and simulated
sequences whose truth rebuilds them."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.neighbours.search import chamfer_np, nn_sq_np
from kittishape.sim.blocks import CABIN, CABINS, generate_block_car, generate_rounded_car
from kittishape.sim.shapes import _draw, generate_car, ground_truth_points


@pytest.mark.parametrize("kind", ["blocks", "rounded"])
@pytest.mark.parametrize("cabin", CABINS)
def test_block_cars_are_closed_parts_filling_their_box(cabin, kind):
    make = generate_rounded_car if kind == "rounded" else generate_block_car
    for seed in range(3):
        car = make(seed, cabin=cabin)
        assert car.style == f"{kind}-{cabin}"
        d = np.array(car.dims)
        np.testing.assert_allclose(car.vertices.min(0), -d / 2, atol=1e-9)
        np.testing.assert_allclose(car.vertices.max(0), d / 2, atol=1e-9)
        for k in np.unique(car.part):
            v, t = car.parts(k)
            edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), 1)
            _, count = np.unique(edges, axis=0, return_counts=True)
            assert (count == 2).all()  # closed: every edge between two triangles
            tri = v[t]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            assert np.einsum("ij,ij->i", tri[:, 0], n).sum() > 0  # outward winding
        for k in (0, CABIN):  # the convex blocks: every face points away from the centre
            v, t = car.parts(k)
            tri = v[t]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            assert (np.einsum("ij,ij->i", n, tri.mean(1) - v.mean(0)) > 0).all()
        assert car.glass.any() and not car.glass[car.part != CABIN].any()


def test_block_cars_are_seeded():
    a, a2, b = generate_block_car(1), generate_block_car(1), generate_block_car(2)
    np.testing.assert_array_equal(a.vertices, a2.vertices)
    assert a.dims != b.dims
    assert {generate_block_car(s).style for s in range(30)} == {f"blocks-{c}" for c in CABINS}


def test_rounded_cars_are_the_block_cars_with_their_edges_rounded():
    """The same seed's car, sharp and rounded: the same box and kind of cabin, each block in
    the same bounds, its corners cut off."""
    for seed in range(4):
        sharp, round_ = generate_block_car(seed), generate_rounded_car(seed)
        assert sharp.dims == round_.dims and sharp.style[6:] == round_.style[7:]
        for k in (0, CABIN):
            v, _ = sharp.parts(k)
            r, _ = round_.parts(k)
            np.testing.assert_allclose(r.min(0), v.min(0), atol=1e-9)
            np.testing.assert_allclose(r.max(0), v.max(0), atol=1e-9)
            assert np.median(np.sqrt(nn_sq_np(v, r))) > 0.02 * sharp.dims[2]


@pytest.mark.parametrize("make, margin", [(generate_block_car, 1.4),
                                          (lambda s: generate_car(s, beyond=True), 1.2)])
def test_other_cars_lie_outside_the_training_cars(make, margin):
    """A block car, or a loft beyond the training ranges, is further from its nearest training
    car than a new training car is (normalised CD to the nearest of eight), by a clear margin."""
    def points(car):
        return ground_truth_points(car, 512, seed=0) / math.sqrt(sum(x * x for x in car.dims))

    ref = [points(generate_car(1000 + k)) for k in range(8)]

    def nearest(p):
        return min(chamfer_np(p, r) for r in ref)

    new_training = [nearest(points(generate_car(2000 + k))) for k in range(5)]
    other = [nearest(points(make(3000 + k))) for k in range(5)]
    assert np.median(other) > margin * np.median(new_training)


def test_beyond_draws_lie_in_the_bands_outside_the_training_range():
    rng = np.random.default_rng(0)
    v = _draw(rng, 2.0, 4.0, 4000, beyond=True)
    assert ((v >= 1.0) & (v <= 2.0) | (v >= 4.0) & (v <= 5.0)).all()
    assert 0.45 < (v < 3.0).mean() < 0.55
    assert (_draw(rng, 2.0, 4.0, 4000, beyond=True, limits=(1.5, 4.5)) >= 1.5).all()
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    assert _draw(a, 2.0, 4.0) == b.uniform(2.0, 4.0)  # the training cars' draws, unchanged


def test_beyond_cars_are_the_training_lofts_in_their_box():
    """The same seed gives the same box and style as the training car, in the box, another
    shape."""
    for seed in range(12):
        car, train = generate_car(seed, beyond=True), generate_car(seed)
        assert car.dims == train.dims and car.style == f"beyond-{train.style}"
        d = np.array(car.dims)
        assert (car.vertices.min(0) >= -d / 2 - 1e-9).all()
        assert (car.vertices.max(0) <= d / 2 + 1e-9).all()
        assert not np.array_equal(car.vertices, train.vertices)


@pytest.mark.parametrize("kind", ["blocks", "rounded", "beyond"])
def test_simulate_blocks_stores_cars_that_the_truth_rebuilds(tmp_path, kind):
    from kittishape.research.fuse_truth import DenseTruth

    res = CliRunner().invoke(cli, ["simulate", "--seq", "2", "--out", str(tmp_path), "--frames",
                                   "2", "--cars", "2", "--generator", kind, "-q"])
    assert res.exit_code == 0, res.output
    shapes = tmp_path / "training" / "shapes" / "0002"
    scene = json.loads((shapes / "scene.json").read_text())
    car = scene["cars"][0]
    assert car["generator"] == kind and car["style"].startswith(f"{kind}-")
    stored = np.load(shapes / f"{car['track_id']:04d}.npy")
    truth = DenseTruth(shapes, n=4096)
    assert truth.car(car["track_id"]).style == car["style"]
    dense = truth.points(car["track_id"])
    diag = math.sqrt(sum(d * d for d in car["dims_lwh"]))
    assert np.sqrt(nn_sq_np(stored, dense)).mean() < 0.01 * diag


def test_simulate_refuses_meshes_with_another_generator(tmp_path):
    res = CliRunner().invoke(cli, ["simulate", "--seq", "1", "--out", str(tmp_path),
                                   "--meshes", str(tmp_path), "--generator", "blocks"])
    assert res.exit_code == 2 and "exclude" in res.output


def test_the_cli_offers_every_generator():
    from kittishape.cli.simulate import GENERATORS as OFFERED

    from kittishape.sim.blocks import GENERATORS

    assert OFFERED == GENERATORS
