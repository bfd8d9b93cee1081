"""Procedural chairs, tables and cars (tow3d_warp.data.procedural): seeds, parameters, SDF sign and exactness,
samples, bounds, extracted meshes, parameter edits and error messages."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from tow3d_warp.data import SDFSamples
from tow3d_warp.data import procedural as P
from tow3d_warp.data.procedural import (
    CATEGORIES,
    EDITABLE,
    FLOOR,
    HALF_EXTENT,
    PARAM_RANGES,
    ChairParams,
    ProceduralShape,
    edit_range,
    edit_shape,
    handle_point,
    handle_points,
    make_shape,
    params_from_dict,
    sample_edit,
    sample_params,
)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """The SDF is many small vectorised ops; on a shared CPU intra-op threads mostly wait for each other."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _gen(seed: int = 0, device="cpu") -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed)


def _uniform(n: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    return (torch.rand((n, 3), generator=_gen(seed), dtype=dtype) - 0.5)


def _inside_point(shape: ProceduralShape) -> list[float]:
    p = shape.params
    if shape.category == "chair":
        return [0.0, FLOOR["chair"] + p.leg_length + p.seat_thickness / 2, 0.0]  # seat centre
    if shape.category == "table":
        return [0.0, FLOOR["table"] + p.height - p.top_thickness / 2, 0.0]  # top centre
    return [0.0, FLOOR["car"] + p.ground_clearance + p.body_height / 2, 0.0]  # body centre


# ----------------------------------------------------------------------------------------------------------------
# seeds and parameters


@pytest.mark.parametrize("category", CATEGORIES)
def test_deterministic_by_seed_and_seeds_differ(category):
    assert sample_params(category, 3) == sample_params(category, 3)
    assert sample_params(category, 3) != sample_params(category, 4)
    pts = _uniform(2000)
    a, b, c = make_shape(category, 3), make_shape(category, 3), make_shape(category, 4)
    assert a.name == f"{category}-seed3" and a.category == category and a.params == sample_params(category, 3)
    torch.testing.assert_close(a.sdf(pts), b.sdf(pts), rtol=0, atol=0)
    torch.testing.assert_close(a.color(pts), b.color(pts), rtol=0, atol=0)
    assert float((a.sdf(pts) - c.sdf(pts)).abs().max()) > 1e-3
    assert sample_params(category, np.int64(3)) == sample_params(category, 3)


@pytest.mark.parametrize("category", CATEGORIES)
def test_params_json_round_trip(category):
    for seed in range(10):
        p = sample_params(category, seed)
        d = json.loads(json.dumps(p.to_dict()))
        q = type(p).from_dict(d)
        assert q == p and params_from_dict(category, d) == p
        shape = make_shape(category, seed)
        again = ProceduralShape.from_dict(json.loads(json.dumps(shape.to_dict())))
        assert again.name == shape.name and again.params == shape.params
    with pytest.raises(ValueError, match="unknown keys"):
        type(p).from_dict({**p.to_dict(), "colour": 1})
    with pytest.raises(ValueError, match="missing keys"):
        type(p).from_dict({k: v for k, v in p.to_dict().items() if k != EDITABLE[category][0]})


def test_params_ranges_and_types():
    for category in CATEGORIES:
        for seed in range(50):
            p = sample_params(category, seed)
            for name, rng in PARAM_RANGES[category].items():
                v = getattr(p, name)
                if isinstance(rng[0], str):
                    assert v in rng
                else:
                    assert rng[0] - 1e-12 <= v <= rng[1] + 1e-12, (category, seed, name, v, rng)
            for v in p.to_dict().values():
                assert type(v) in (float, int, bool, str, list)


def test_with_changes():
    p = sample_params("chair", 1)
    q = p.with_changes(back_height=0.3)
    assert q.back_height == 0.3 and q.seat_width == p.seat_width and p.back_height != 0.3
    assert {k for k in p.to_dict() if p.to_dict()[k] != q.to_dict()[k]} == {"back_height"}
    with pytest.raises(TypeError, match="no parameter"):
        p.with_changes(back_hieght=0.3)
    with pytest.raises(ValueError, match="must be > 0"):
        p.with_changes(seat_width=-0.1)
    with pytest.raises(ValueError, match="back_style"):
        p.with_changes(back_style="wicker")
    with pytest.raises(TypeError):
        p.with_changes(has_arms=1)
    shape = make_shape("chair", 1).with_changes(back_height=0.3)
    assert shape.params == q and shape.name.startswith("chair-seed1+back_height=")


# ----------------------------------------------------------------------------------------------------------------
# errors


def test_error_messages():
    with pytest.raises(ValueError) as e:
        make_shape("sofa", 0)
    assert str(e.value) == "unknown category 'sofa'; choose from chair, table, car"
    with pytest.raises(ValueError, match=r"^unknown category 'sofa'; choose from chair, table, car$"):
        sample_params("sofa", 0)
    with pytest.raises(ValueError, match=r"^unknown category 'sofa'; choose from chair, table, car$"):
        ProceduralShape("sofa", sample_params("chair", 0))
    for bad in (1.5, "3", None, True):
        with pytest.raises(TypeError) as e:
            make_shape("chair", bad)
        assert str(e.value) == f"seed must be an int, got {type(bad).__name__}"
    with pytest.raises(ValueError, match="seed must be >= 0"):
        sample_params("car", -1)
    with pytest.raises(TypeError, match="params for a table must be TableParams"):
        ProceduralShape("table", sample_params("chair", 0))
    shape = make_shape("table", 0)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        shape.sdf(torch.zeros(4, 2))
    with pytest.raises(TypeError, match="points must be a torch.Tensor"):
        shape.sdf(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="'back_height' is not an editable table parameter"):
        edit_shape(shape, "back_height", 0.3)


# ----------------------------------------------------------------------------------------------------------------
# signed distance


@pytest.mark.parametrize("category", CATEGORIES)
def test_sign_inside_and_outside(category):
    corners = torch.tensor([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    for seed in range(20):
        shape = make_shape(category, seed)
        s = shape.sdf(torch.tensor([_inside_point(shape)]))
        assert float(s) > 0.005, (category, seed, float(s))
        assert bool((shape.sdf(corners) < -0.05).all())
        # the shape is mirror-symmetric in x
        pts = _uniform(500, seed)
        torch.testing.assert_close(shape.sdf(pts), shape.sdf(pts * torch.tensor([-1.0, 1.0, 1.0])))


@pytest.mark.parametrize("category", CATEGORIES)
def test_one_lipschitz(category):
    for seed in range(2):
        shape = make_shape(category, seed)
        a = _uniform(10000, seed, torch.float64)
        for scale in (1e-3, 1e-2, 0.1, 0.5):
            b = a + scale * torch.randn(a.shape, generator=_gen(seed + 7), dtype=torch.float64)
            gap = (shape.sdf(a) - shape.sdf(b)).abs() - (a - b).norm(dim=1)
            assert float(gap.max()) <= 1e-9, (category, seed, scale, float(gap.max()))
        # near-surface pairs straddling parts, in float32 too
        surf = shape.surface_points(2000, _gen(seed))
        b = surf + 0.02 * torch.randn(surf.shape, generator=_gen(seed + 1))
        gap = (shape.sdf(surf) - shape.sdf(b)).abs() - (surf - b).norm(dim=1)
        assert float(gap.max()) <= 1e-5
        # and the gradient has norm <= 1 (== 1 almost everywhere outside)
        q = _uniform(5000, seed + 3).requires_grad_(True)
        s = shape.sdf(q)
        (g,) = torch.autograd.grad(s.sum(), q)
        n = g.norm(dim=1)
        assert bool(torch.isfinite(n).all()) and float(n.max()) <= 1 + 1e-4
        assert float((n[s.detach() < -1e-3] - 1).abs().max()) < 1e-3


@pytest.mark.parametrize("category", ["chair", "table"])
def test_exact_outside(category):
    """Unions of exact primitives are exact outside: one gradient step of length -sdf lands on the surface."""
    shape = make_shape(category, 5)
    p = _uniform(60000, 2, torch.float64)
    s = shape.sdf(p)
    p = p[(s < 0) & (s > -0.08)]
    q = shape.project(p, iterations=1)
    err = shape.sdf(q).abs()
    assert float(err.max()) < 1e-9


def test_primitives_against_brute_force():
    rng = np.random.default_rng(0)
    # a random convex polygon (hull of random points), extruded and rounded, vs a dense sampling of its boundary
    ang = np.sort(rng.uniform(0, 2 * np.pi, 7))
    poly = np.stack([0.2 * np.cos(ang), 0.15 * np.sin(ang)], 1)
    prim = P._poly(poly, 0.1, 0.02, center=(0.05, -0.02, 0.03), rot=P._frame_y((0.3, 0.8, 0.2)))
    part = P._Part("p", prim, (0.5, 0.5, 0.5))
    prog = P._Compiled([part], [], torch.device("cpu"), torch.float64)
    x = torch.tensor(rng.uniform(-0.45, 0.45, (1500, 3)))
    got = prog.part_distances(x.T.contiguous())[0].numpy()
    # reference: local coords, 2D polygon distance by dense boundary samples, then the rounded extrusion
    loc = (x.numpy() - prim.center) @ prim.rot.T
    t = np.linspace(0, 1, 800, endpoint=False)
    edge_pts = np.concatenate([poly[i] + t[:, None] * (poly[(i + 1) % 7] - poly[i]) for i in range(7)])
    d2 = np.sqrt(((loc[:, None, :2] - edge_pts[None]) ** 2).sum(-1)).min(1)
    e, w = np.roll(poly, -1, 0) - poly, loc[:, None, :2] - poly[None]
    inside = np.all(e[None, :, 0] * w[..., 1] - e[None, :, 1] * w[..., 0] > 0, 1)
    d2 = np.where(inside, -d2, d2)
    dz = np.abs(loc[:, 2]) - 0.1
    ref = np.hypot(np.maximum(d2, 0), np.maximum(dz, 0)) + np.minimum(np.maximum(d2, dz), 0) - 0.02
    assert np.abs(got - ref).max() < 2e-4  # the dense sampling's resolution
    # box, cylinder, torus, capsule against closed forms written differently
    box = P._box((0.1, 0.0, -0.05), (0.2, 0.1, 0.15), 0.0, P._rot_x(0.3))
    cyl = P._cyl((0.0, 0.1, 0.0), 0.12, 0.2, 0.0, P._frame_y((1.0, 1.0, 0.0)))
    tor = P._Prim("torus", (0.0, 0.0, 0.1), np.eye(3), (0.2, 0.05))
    cap = P._capsule((-0.1, -0.2, 0.0), (0.2, 0.1, 0.1), 0.04)
    prog = P._Compiled([P._Part(str(i), g, (0, 0, 0)) for i, g in enumerate((box, cyl, tor, cap))], [],
                       torch.device("cpu"), torch.float64)
    got = prog.part_distances(x.T.contiguous()).numpy()
    xn = x.numpy()

    def local(g):
        return (xn - g.center) @ g.rot.T

    q = local(box)
    half = np.array([0.2, 0.1, 0.15])
    outside = np.linalg.norm(q - np.clip(q, -half, half), axis=1)
    ref_box = np.where(outside > 0, outside, -np.min(half - np.abs(q), axis=1))
    q = local(cyl)
    rad, hh = np.hypot(q[:, 0], q[:, 2]), np.abs(q[:, 1])
    out = np.hypot(np.maximum(rad - 0.12, 0), np.maximum(hh - 0.2, 0))
    ref_cyl = np.where(out > 0, out, -np.minimum(0.12 - rad, 0.2 - hh))
    q = local(tor)
    ref_tor = np.hypot(np.hypot(q[:, 0], q[:, 2]) - 0.2, q[:, 1]) - 0.05
    a, b = np.array([-0.1, -0.2, 0.0]), np.array([0.2, 0.1, 0.1])
    seg = a + np.linspace(0, 1, 4001)[:, None] * (b - a)
    ref_cap = np.sqrt(((xn[:300, None] - seg[None]) ** 2).sum(-1)).min(1) - 0.04
    np.testing.assert_allclose(got[0], ref_box, atol=1e-9)
    np.testing.assert_allclose(got[1], ref_cyl, atol=1e-9)
    np.testing.assert_allclose(got[2], ref_tor, atol=1e-9)
    np.testing.assert_allclose(got[3, :300], ref_cap, atol=1e-5)


def test_dtype_and_device_follow_points(device):
    shape = make_shape("car", 2)
    pts = _uniform(3000, 1, torch.float64)
    s64, c64 = shape.sdf_and_color(pts)
    assert s64.dtype == torch.float64 and c64.dtype == torch.float64 and s64.shape == (3000,)
    s32, c32 = shape.sdf_and_color(pts.float().to(device))
    assert s32.dtype == torch.float32 and s32.device == torch.device(device) and c32.shape == (3000, 3)
    torch.testing.assert_close(s32.cpu().double(), s64, atol=1e-5, rtol=0)
    agree = (c32.cpu().double() - c64).abs().amax(1) < 1e-5
    assert float(agree.float().mean()) > 0.99  # colours may differ only on float32 ties between parts
    assert float(c64.min()) >= 0 and float(c64.max()) <= 1
    big = _uniform(100_000, 3).to(device)  # many chunks give the same as one pass
    torch.testing.assert_close(shape.sdf(big), torch.cat([shape.sdf(c) for c in big.split(30_000)]))


# ----------------------------------------------------------------------------------------------------------------
# samples


@pytest.mark.parametrize("category", CATEGORIES)
def test_surface_projection_and_samples(category):
    shape = make_shape(category, 1)
    # projection lands on the zero set: from outside all points (the sampler's case), from inside nearly all
    p = _uniform(40000, 5)
    s = shape.sdf(p)
    q = shape.project(p[(s <= 0) & (s > -0.03)])
    assert float(shape.sdf(q).abs().max()) < 1e-4
    q = shape.project(p[(s > 0) & (s < 0.03)])
    assert float((shape.sdf(q).abs() < 1e-3).float().mean()) > 0.97
    # samples
    data = shape.sample(6000, 2000, generator=_gen(3), surface_std=0.01)
    assert isinstance(data, SDFSamples) and len(data) == 8000
    assert data.points.dtype == data.sdf.dtype == data.rgb.dtype == torch.float32
    near, uni = data.sdf[:6000], data.points[6000:]
    # thin parts and convex edges bias the jittered values slightly outwards (inside, |sdf| <= half thickness)
    assert float(near.abs().max()) < 0.06 and abs(float(near.mean())) < 3e-3
    assert 0.006 < float(near.abs().mean()) < 0.01  # about std * sqrt(2 / pi) = 0.008
    assert float(uni.abs().max()) <= 0.5
    assert float(data.rgb.min()) >= 0 and float(data.rgb.max()) <= 1
    torch.testing.assert_close(data.sdf, shape.sdf(data.points))
    again = shape.sample(6000, 2000, generator=_gen(3))
    torch.testing.assert_close(again.points, data.points, rtol=0, atol=0)
    # every part gets surface samples: the surface colours include each part's colour
    surf = shape.surface_points(8000, _gen(4))
    b = shape.bounds().float()
    assert bool(((surf >= b[0] - 1e-4) & (surf <= b[1] + 1e-4)).all())
    rgb = shape.color(surf)
    for part in shape._parts:
        if part.name in ("rim", "spoiler") or part.bands:
            continue
        col = torch.tensor(part.color)
        assert bool(((rgb - col).abs().amax(1) < 1e-6).any()), part.name


def test_sdf_samples_container():
    pts = torch.zeros(5, 3)
    s = SDFSamples(pts, torch.zeros(5), torch.zeros(5, 3))
    assert len(SDFSamples.cat([s, s])) == 10 and s.to("cpu").points.shape == (5, 3)
    with pytest.raises(TypeError, match="float32"):
        SDFSamples(pts.double(), torch.zeros(5), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="SDFSamples needs"):
        SDFSamples(pts, torch.zeros(4), torch.zeros(5, 3))


# ----------------------------------------------------------------------------------------------------------------
# bounds


@pytest.mark.parametrize("category", CATEGORIES)
def test_bounds_inside_045_cube_over_200_seeds(category):
    worst = 0.0
    for seed in range(200):
        shape = make_shape(category, seed)
        b = shape.bounds()
        worst = max(worst, float(b.abs().max()))
        assert shape.is_consistent()
    assert worst <= HALF_EXTENT
    # the analytic bounds contain the shape: nothing is inside outside them
    for seed in range(5):
        shape = make_shape(category, seed)
        b = shape.bounds().float()
        p = _uniform(50000, seed)
        out = ((p < b[0] - 1e-4) | (p > b[1] + 1e-4)).any(1)
        assert bool((shape.sdf(p[out]) < 0).all())


# ----------------------------------------------------------------------------------------------------------------
# meshes


@pytest.mark.parametrize("category", CATEGORIES)
def test_mesh_watertight_and_volume(category):
    for seed in (0, 1):
        shape = make_shape(category, seed)
        mesh = shape.mesh(48)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0
        assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
        b = shape.bounds().float()
        p = b[0] + (b[1] - b[0]) * torch.rand((400_000, 3), generator=_gen(seed))
        mc = float((shape.sdf(p) > 0).float().mean()) * float((b[1] - b[0]).prod())
        assert abs(mesh.volume - mc) < 0.1 * mc, (category, seed, mesh.volume, mc)


# ----------------------------------------------------------------------------------------------------------------
# edits


def test_back_height_edit_moves_handle_as_predicted():
    for seed in range(6):
        shape = make_shape("chair", seed)
        old = shape.params.back_height
        new = old + (0.05 if old < 0.33 else -0.05)
        e = edit_shape(shape, "back_height", new)
        h, t = torch.tensor(e.handle), torch.tensor(e.target)
        assert abs(float(shape.sdf(h[None]))) < 2e-3 and abs(float(e.edited.sdf(t[None]))) < 2e-3
        # the top of the back moves along the tilted back by the change
        tilt = shape.params.back_tilt
        want = (new - old) * torch.tensor([0.0, math.cos(tilt), -math.sin(tilt)])
        torch.testing.assert_close(t - h, want.float(), atol=1e-6, rtol=0)
        assert e.edited.params == shape.params.with_changes(back_height=new)
        # the seat did not move
        seat = torch.tensor([_inside_point(shape)])
        torch.testing.assert_close(shape.sdf(seat), e.edited.sdf(seat))


@pytest.mark.parametrize("category", CATEGORIES)
def test_every_editable_parameter_handle_on_surface(category):
    for seed in range(4):
        shape = make_shape(category, seed)
        for name in EDITABLE[category]:
            lo, hi = edit_range(shape, name, steps=16)
            cur = getattr(shape.params, name)
            assert lo <= cur <= hi
            for value in (lo, hi):
                e = edit_shape(shape, name, value)
                assert e.edited.is_consistent()
                assert abs(float(shape.sdf(torch.tensor([e.handle])))) < 2e-3
                assert abs(float(e.edited.sdf(torch.tensor([e.target])))) < 2e-3
                assert e.target == handle_point(category, e.edited.params, name)
                # every point of the parameter's handle set: the main handle first, all on the surface before
                # and after the edit
                hs, ts = handle_points(category, shape.params, name), handle_points(category, e.edited.params, name)
                assert hs[0] == e.handle and ts[0] == e.target and len(hs) == len(ts)
                assert shape.sdf(torch.tensor(hs)).abs().max() < 2e-3
                assert e.edited.sdf(torch.tensor(ts)).abs().max() < 2e-3
        e1, e2 = sample_edit(shape, 9), sample_edit(shape, 9)
        assert e1.name == e2.name and e1.new_value == e2.new_value and e1.name in EDITABLE[category]
        json.dumps(e1.to_dict())


def test_edit_predictions_per_family():
    chair = make_shape("chair", 2)
    e = chair.edit("leg_length", chair.params.leg_length - 0.04)
    np.testing.assert_allclose(np.subtract(e.target, e.handle), [0, -0.04, 0], atol=1e-12)
    table = make_shape("table", 2)
    e = table.edit("top_width", table.params.top_width - 0.1)
    np.testing.assert_allclose(np.subtract(e.target, e.handle), [-0.05, 0, 0], atol=1e-12)
    e = table.edit("height", table.params.height + 0.05)
    np.testing.assert_allclose(np.subtract(e.target, e.handle), [0, 0.05, 0], atol=1e-12)
    car = make_shape("car", 2)
    e = car.edit("roof_height", car.params.roof_height + 0.02)
    np.testing.assert_allclose(np.subtract(e.target, e.handle), [0, 0.02, 0], atol=1e-12)
    e = car.edit("length", car.params.length - 0.06)
    np.testing.assert_allclose(np.subtract(e.target, e.handle), [0, 0, -0.03], atol=1e-12)


def test_handle_points_say_the_whole_edit():
    """handle_points: a point on every part a parameter moves, each moving as that part does."""
    def motion(category, shape, name, value):
        e = shape.edit(name, value)
        return np.subtract(handle_points(category, e.edited.params, name), handle_points(category, shape.params, name))

    chair = make_shape("chair", 2)
    # longer legs lift the seat front and the back top alike
    np.testing.assert_allclose(motion("chair", chair, "leg_length", chair.params.leg_length - 0.04),
                               [[0, -0.04, 0]] * 2, atol=1e-12)
    np.testing.assert_allclose(motion("chair", chair, "seat_width", chair.params.seat_width + 0.02),
                               [[0.01, 0, 0], [-0.01, 0, 0]], atol=1e-12)
    assert len(handle_points("chair", chair.params, "back_height")) == 1
    table = make_shape("table", 2)
    # a narrower top: both side edges move in; a higher table: its top centre and both side edges move up
    np.testing.assert_allclose(motion("table", table, "top_width", table.params.top_width - 0.1),
                               [[-0.05, 0, 0], [0.05, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(motion("table", table, "height", table.params.height + 0.05),
                               [[0, 0.05, 0]] * 3, atol=1e-12)
    car = make_shape("car", 2)
    np.testing.assert_allclose(motion("car", car, "length", car.params.length - 0.06),
                               [[0, 0, -0.03], [0, 0, 0.03]], atol=1e-12)
    np.testing.assert_allclose(motion("car", car, "body_height", car.params.body_height + 0.01),
                               [[0, 0.01, 0]] * 2, atol=1e-12)
    with pytest.raises(ValueError, match="'legs' is not an editable chair parameter; choose from back_height, "
                                         "leg_length, seat_width, back_tilt"):
        handle_points("chair", chair.params, "legs")


# ----------------------------------------------------------------------------------------------------------------
# colours


def test_part_colours():
    chair = make_shape("chair", 1)
    p = chair.params
    top = torch.tensor([[0.0, FLOOR["chair"] + p.leg_length + p.seat_thickness, 0.0]])
    torch.testing.assert_close(chair.color(top)[0], torch.tensor(p.seat_color))
    car = make_shape("car", 0)
    c = car.params
    xw = c.width / 2 - c.wheel_width / 2 - 0.008
    tyre_bottom = torch.tensor([[xw, FLOOR["car"], c.length / 2 - c.front_overhang]])
    torch.testing.assert_close(car.color(tyre_bottom)[0], torch.tensor(c.tyre_color))
    roof = torch.tensor([handle_point("car", c, "roof_height")])
    torch.testing.assert_close(car.color(roof)[0], torch.tensor(c.paint_color))
    # a side window: on the cabin side, halfway up the greenhouse, in front of the B-pillar
    yt = FLOOR["car"] + c.ground_clearance + c.body_height
    win = torch.tensor([[c.cabin_width_ratio * c.width / 2 - c.tumblehome / 2, yt + c.roof_height / 2,
                         roof[0, 2] - 0.06]])
    win = car.project(win)
    torch.testing.assert_close(car.color(win)[0], torch.tensor(c.glass_color))
    # chair/ChairParams exported and typed
    assert isinstance(chair.params, ChairParams)
