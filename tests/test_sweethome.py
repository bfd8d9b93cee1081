"""The Sweet Home 3D furniture catalogs (Debian sweethome3d-furniture): catalog, category mapping, split, meshes,
samples, credits. The tests that read the package skip when it is missing (`make test` installs it through
scripts/install-system-deps.sh where it can)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tow3d_warp.data import SDFSamples
from tow3d_warp.data import sweethome as sh

needs_package = pytest.mark.skipif(
    not sh.is_available(),
    reason="Debian package sweethome3d-furniture not installed (/usr/share/sweethome3d/furniture): "
           "run scripts/install-system-deps.sh as root, or apt-get install -y sweethome3d-furniture")

CHAIR = "Scopia#chair"  # small (1776 faces), two materials, one textured without UVs, modelRotation given


@pytest.fixture(scope="module")
def entries():
    return sh.catalog()


# ---------------------------------------------------------------------------------------------------------------
# without the package


def test_missing_package_names_the_install_command(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"apt-get install -y sweethome3d-furniture.*install-system-deps\.sh"):
        sh.catalog(root=tmp_path)
    assert not sh.is_available(tmp_path)


def test_properties_parser():
    text = ("# comment\n! also a comment\nid#1=Kator Legaz#chair\nname#1 = Caf\\u00e9 chair\n"
            "tags#1=Seat, \\\n    Outdoor\nkey:value\nempty=\n")
    p = sh.parse_properties(text)
    assert p == {"id#1": "Kator Legaz#chair", "name#1": "Café chair", "tags#1": "Seat, Outdoor", "key": "value",
                 "empty": ""}


@pytest.mark.parametrize("name, sh3d_category, tags, expected", [
    ("Armchair", "Living room", ("Seat",), "chair"),
    ("Bar stool", "Living room", ("Chair", "Seat"), "chair"),
    ("Class seat", "Office", ("Chair",), "chair"),
    ("Wheelchair", "Miscellaneous", (), None),
    ("Baby high chair", "Kitchen", ("Seat",), None),
    ("Bench", "Exterior", (), None),
    ("Corner sofa", "Living room", ("Couch", "Seat"), None),
    ("Desk", "Office", (), "table"),
    ("Round table", "Living room", (), "table"),
    ("Bedside table", "Bedroom", (), None),
    ("Table tennis", "Miscellaneous", (), None),
    ("Desk lamp", "Lights", (), None),
    ("Ford Focus", "Vehicles", ("Car",), "car"),
    ("Smart car", "Vehicles", ("SCPTS",), "car"),
    ("Truck", "Vehicles", ("Car",), None),
    ("City bus", "Vehicles", (), None),
    ("Car model", "Bedroom", ("Toy",), None),
    ("Sitting girl", "Characters", (), None),
])
def test_category_mapping(name, sh3d_category, tags, expected):
    assert sh._our_category(name, sh3d_category, tags) == expected


# ---------------------------------------------------------------------------------------------------------------
# the catalog


@needs_package
def test_catalog_counts_and_fields(entries):
    assert len(entries) >= 800  # 820 in 1.8-1
    counts = {c: sum(e.category == c for e in entries) for c in sh.CATEGORIES}
    # 1.8-1: 63 chairs, 44 tables, 13 cars
    assert 57 <= counts["chair"] <= 70 and 40 <= counts["table"] <= 50 and 12 <= counts["car"] <= 16, counts
    assert len({e.id for e in entries}) == len(entries)
    assert sh.catalog(category="car") == [e for e in entries if e.category == "car"]
    for e in entries:
        assert e.model.endswith(".obj") and e.name and e.creator
        assert e.license in ("CC0-1.0", "CC-BY-3.0", "CC-BY-3.0-US")
        assert e.is_cc0 == e.catalog.endswith("BlendSwap-CC-0.sh3f")
    focus = sh.find("Blend Swap CC-BY#fordFocus")
    assert focus.category == "car" and focus.creator == "Ruff" and focus.license == "CC-BY-3.0"
    assert focus.source == "https://www.blendswap.com/blends/view/76275"
    assert focus.credit.startswith('"Ford Focus" by Ruff (Blend Swap CC-BY, Sweet Home 3D furniture library), '
                                   'CC BY 3.0 https://creativecommons.org/licenses/by/3.0/')
    assert "eTeks" in sh.find(CHAIR).credit
    with pytest.raises(ValueError, match="category must be one of chair, table, car or None, got 'sofa'"):
        sh.catalog(category="sofa")


@needs_package
def test_heldout_split_is_fixed_and_in_range(entries):
    assert sh.heldout_rule(entries) == sh.HELDOUT_IDS  # the frozen list still follows the documented rule
    ids = {e.id for e in entries}
    assert sh.HELDOUT_IDS <= ids
    for cat in sh.CATEGORIES:
        members = [e for e in entries if e.category == cat]
        held = [e for e in members if sh.split(e) == "heldout"]
        assert 0.15 <= len(held) / len(members) <= 0.20, (cat, len(held), len(members))
        # variants of one model never straddle the split
        for fam in {sh.family(e) for e in members}:
            assert len({sh.split(e) for e in members if sh.family(e) == fam}) == 1
    assert all(e.category is not None for e in entries if e.id in sh.HELDOUT_IDS)
    assert [sh.split(e) for e in entries] == [sh.split(e.id) for e in entries]
    assert sh.split("Blend Swap CC-0#oakChair") == "train" and sh.split("Scopia#chair") == "heldout"


@needs_package
def test_credits_markdown(entries):
    md = sh.credits()
    assert md.startswith("### chair (")
    assert "### table (" in md and "### car (" in md
    lines = [line for line in md.splitlines() if line.startswith("- ")]
    n_by = sum(e.category is not None and not e.is_cc0 for e in entries)
    assert len(lines) == n_by
    assert "CC0" not in md and "CC BY 3.0" in md
    assert len(sh.credits("car", include_cc0=True).splitlines()) >= 14


# ---------------------------------------------------------------------------------------------------------------
# meshes and samples


@needs_package
def test_chair_loads_normalised_with_colours(tmp_path):
    entry = sh.find(CHAIR)
    sh.clear_cache()
    mesh = sh.load_mesh(entry, cache_dir=tmp_path)
    assert list(tmp_path.glob("*.npz"))  # the disk cache was written
    v = np.asarray(mesh.vertices)
    lo, hi = v.min(0), v.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-6)
    assert abs((hi - lo).max() - 0.9) < 1e-5 and np.abs(v).max() <= 0.45 + 1e-6
    assert np.argmax(hi - lo) == 1  # y up: a chair is taller than it is wide or deep
    # the back is behind the seat: chairs face +z
    top = v[:, 1] > lo[1] + 0.7 * (hi[1] - lo[1])
    assert v[top, 2].mean() < -0.05
    rgb = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(float) / 255
    assert rgb.shape == (len(v), 3) and len(np.unique(rgb, axis=0)) > 1 and rgb.std(0).max() > 0.05
    try:
        import PIL  # noqa: F401
    except ImportError:
        pass
    else:  # the wooden frame is textured (wood_bump.jpg, mean brown) over Kd 0.11 grey: the texture wins
        assert (rgb[:, 0] - rgb[:, 2] > 0.1).mean() > 0.5
    # a second load from the disk cache (memory cache cleared) gives the same arrays
    sh.clear_cache()
    again = sh.load_mesh(entry, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.vertices, mesh.vertices)
    np.testing.assert_array_equal(again.visual.vertex_colors, mesh.visual.vertex_colors)


@needs_package
def test_z_up_model_is_turned_upright():
    mesh = sh.load_mesh(sh.find("Scopia#armchair1"), cache_dir=None)  # modelRotation 1 0 0 / 0 0 1 / 0 -1 0
    ext = mesh.extents
    assert ext[1] == pytest.approx(0.9, abs=1e-5) and ext[1] > ext[0]


@needs_package
def test_mesh_shape_samples():
    shape = sh.MeshShape(sh.find(CHAIR), cache_dir=None)
    assert shape.name == CHAIR and shape.category == "chair" and shape.label == "Chair"
    assert shape.split == "heldout" and "Scopia" in shape.credit
    data = shape.sample(3000, 6000, generator=torch.Generator().manual_seed(0))
    assert isinstance(data, SDFSamples) and len(data) == 9000
    assert data.points.dtype == data.sdf.dtype == data.rgb.dtype == torch.float32
    surf, uni = data.sdf[:3000], data.sdf[3000:]
    # |sdf| of a jittered surface point is at most its jitter (N(0, 0.01) per axis)
    assert float(surf.abs().median()) < 0.012 and float(surf.abs().max()) < 0.06
    assert 0.2 < float((surf > 0).float().mean()) < 0.8
    assert float((uni > 0).float().mean()) < 0.15  # a chair fills little of the cube
    p = data.points[3000:]
    assert float(p.abs().max()) <= 0.5
    assert bool((uni[(p.abs() > 0.46).any(1)] < 0).all())  # outside the 0.45 cube: outside the shape
    assert float(data.rgb.min()) >= 0 and float(data.rgb.max()) <= 1 and float(data.rgb.std(0).max()) > 0.05
    same = shape.sample(3000, 6000, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(same.points, data.points)
    torch.testing.assert_close(same.sdf, data.sdf)
    exact = shape.sample(500, 0, generator=torch.Generator().manual_seed(1), surface_std=0.0)
    assert float(exact.sdf.abs().max()) < 1e-5
    with pytest.raises(ValueError, match="n_uniform must be a non-negative int, got -1"):
        shape.sample(10, -1)


@needs_package
def test_solid_sign_fills_car_cabin():
    entry = sh.find("Scopia#suv")
    solid, winding = sh.MeshShape(entry, cache_dir=None), sh.MeshShape(entry, cache_dir=None, sign="winding")
    assert solid.sign == "solid" and winding.sign == "winding"
    p = torch.rand(20000, 3, generator=torch.Generator().manual_seed(2)) - 0.5
    s, rgb = solid.sdf_and_color(p)
    w, _ = winding.sdf_and_color(p)
    torch.testing.assert_close(s.abs(), w.abs())
    assert bool((s[w > 0] > 0).all())  # solid only adds inside points
    assert float((s > 0).float().mean()) > 1.2 * float((w > 0).float().mean())
    with pytest.raises(ValueError, match="sign must be 'winding' or 'solid', got 'x'"):
        sh.MeshShape(entry, sign="x")
