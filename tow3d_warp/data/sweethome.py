"""Real chairs, tables and cars: the Sweet Home 3D furniture library (Debian package ``sweethome3d-furniture``).

    from tow3d_warp.data import sweethome as sh
    entries = sh.catalog()                               # all 820 entries; e.category is "chair"/"table"/"car"/None
    chairs = [e for e in entries if e.category == "chair" and sh.split(e) == "train"]
    mesh = sh.load_mesh(chairs[0])                       # trimesh.Trimesh, normalised, uint8 RGBA vertex colours
    shape = sh.MeshShape(chairs[0])
    data = shape.sample(200_000, 50_000, generator=g)    # SDFSamples (sdf > 0 inside, rgb in [0, 1])
    print(sh.credits())                                  # markdown list of the CC-BY credits (docs/MODELS.md)

Install: ``apt-get install -y sweethome3d-furniture`` (``scripts/install-system-deps.sh`` does it idempotently).
It puts five zip catalogs (``*.sh3f``) with 820 textured OBJ models under ``/usr/share/sweethome3d/furniture``
(``TOW3D_SWEETHOME_DIR`` or ``root=`` point elsewhere). Each catalog's ``PluginFurnitureCatalog.properties`` (Java
properties, ISO-8859-1) lists ``id#N``, ``name#N``, ``category#N``, ``tags#N``, ``creator#N``, ``model#N``,
``modelRotation#N``, ``width#N`` / ``depth#N`` / ``height#N`` (cm) and more; ``LICENSE.TXT`` gives the licence.

Licences. ``BlendSwap-CC-0`` is CC0 1.0 (no attribution required). The others are CC BY 3.0 and must be credited:
``BlendSwap-CC-BY`` (CC BY 3.0, per-model Blend Swap authors; the model folders' licence files give the Blend Swap
page, kept as ``source``), ``KatorLegaz`` (CC BY 3.0 US, Andrew Kator & Jennifer Legaz), ``Reallusion`` (CC BY 3.0
US) and ``Scopia`` (CC BY 3.0, attribution to Emmanuel Puybaret / eTeks and Scopia Visual Interfaces Systems,
s.l.). :func:`credits` writes the list; :attr:`CatalogEntry.credit` is one line.

Category mapping (our categories from SH3D's room categories, names and tags; package 1.8-1 counts):

- ``"car"`` (13): SH3D category ``Vehicles`` with the tag ``Car`` or a name with car/sedan/beetle, minus names with
  truck/bus/lift (so: sedans, hatchbacks, an SUV, a van and a smart car; not the trucks, buses, fork lift,
  bicycles, scooters, motorbike, stroller, skateboard, nor the toy "Car model" filed under Bedroom).
- ``"chair"`` (63): a name with chair, stool or "seat" as a word (chairs, armchairs, stools, bar stools, deck/beach
  /relax lounge chairs, a class seat), minus wheelchair, baby high chair and "Armchair ottoman"; SH3D
  ``Characters`` (people sitting) excluded. Benches and sofas are NOT chairs (ShapeNet files them separately).
- ``"table"`` (44): a name with "table" or "desk" as a word, minus lamps, fans, game tables (table tennis, pool,
  football), bedside, changing and dressing tables (cabinets rather than tables).

Everything else has ``category=None``.

Held-out split (fixed; training must never see these). Per category, variants of one model form a family
(:data:`FAMILIES`: concept sedan 01 v1/v2, concept sedan 02 / 02 sport, technical table 1/2, the four Scopia wooden
office tables); families are ordered by ``sha1(family key)`` and taken in that order until ``round(0.175 n)``
entries are held out (n the category's size): 11 of 63 chairs (17.5 %), 8 of 44 tables (18.2 %), 2 of 13 cars
(15.4 %). The result is frozen in :data:`HELDOUT_IDS` (a test checks it still equals the rule on the installed
catalog); :func:`split` reads the constant only. Held out:

- chair: Blend Swap CC-0#relaxChair, Blend Swap CC-0#stool, Blend Swap CC-BY#childChair,
  Blend Swap CC-BY#foldingChair, Blend Swap CC-BY#fotel, Kator Legaz#bar-stool, Scopia#beach_chair, Scopia#chair,
  Scopia#children_chair, Scopia#kids_desk_chair, Scopia#white_kitchen_chair
- table: Blend Swap CC-0#desk, Blend Swap CC-BY#coffeeTable, Kator Legaz#folding-table, Scopia#black_table,
  Scopia#desk_table, Scopia#ext_table, Scopia#kids_desk_table, Scopia#table4
- car: Scopia#peugeot-308, Scopia#smart-car

Geometry. The models are y-up (Java3D); ``modelRotation`` (a row-major 3x3 matrix, ``v' = M v``), where given, is
applied first (it turns the few z-up models upright and the front to +z). SH3D then stretches a model to the
catalog's width x height x depth; we do not (the catalog sizes differ from some models' own proportions by up to
1.9x, and the artist's proportions are the better shape prior). Then the bounding box is centred at the origin and
scaled uniformly so its largest extent is 0.9 (the cube of half-extent 0.45 in the unit-cube world). Cars all lie
along z; the ones whose nose points to -z are turned 180 degrees about y (:data:`CAR_TURN`, checked by eye on side
views) so every car faces +z, the same front as the procedural shapes and the SH3D convention for furniture.

Colour per vertex, in [0, 1] (sRGB as stored): for a textured material (``map_Kd``), the texture sampled at the
vertex UV after a box downscale to at most 64x64 texels (a robust local mean: these are mostly wood, fabric and
metal patterns), or the texture's mean colour where the part has no UVs; otherwise the material's diffuse colour
``Kd``. (SH3D also draws textured parts with the texture, not ``Kd``.) Scene parts are concatenated with their
transforms. Needs Pillow for the textures; without it textured parts fall back to ``Kd`` (with a warning).

Signed distance (:class:`MeshShape`): :func:`tow3d_warp.ops.sdf.mesh_sdf`, positive inside, with
``sign="solid"`` by default: inside where the generalised winding number exceeds 0.5 OR (almost) no ray escapes
the mesh. Many of these models are built of two-sided thin panels (car bodies, some desks and cabinets-like
tables), whose cavities the winding number rightly calls outside; for training solid shapes the cavity behind the
windows belongs inside (on the 13 cars the inside volume grows by a factor 1.0-1.6). ``sign="winding"``
keeps the winding number alone.

Caching: loaded meshes are kept in memory; :func:`load_mesh` also keeps a processed copy (npz) under
``~/.cache/tow3d_warp/sweethome`` (``TOW3D_CACHE_DIR``/sweethome, or ``cache_dir=``; ``cache_dir=None`` disables),
keyed by the catalog file's size and mtime and :data:`LOADER_VERSION`.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import re
import tempfile
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import SDFSamples

FURNITURE_DIR = Path("/usr/share/sweethome3d/furniture")
CATEGORIES = ("chair", "table", "car")
HALF_EXTENT = 0.45
HELDOUT_FRACTION = 0.175
LOADER_VERSION = 1  # bump when load_mesh's output changes (invalidates the disk cache)
INSTALL_HINT = ("install the Debian package with `apt-get install -y sweethome3d-furniture` (as root; "
                "scripts/install-system-deps.sh does it), or point TOW3D_SWEETHOME_DIR at a folder of .sh3f catalogs")

# variants of one model: held out (or trained on) together
FAMILIES = {
    "Kator Legaz#concept-sedan-01v1": "concept-sedan-01",
    "Kator Legaz#concept-sedan-01v2": "concept-sedan-01",
    "Kator Legaz#concept-sedan-02": "concept-sedan-02",
    "Kator Legaz#concept-sedan-02-sport": "concept-sedan-02",
    "Blend Swap CC-0#technicalTable1": "technicalTable",
    "Blend Swap CC-0#technicalTable2": "technicalTable",
    "Scopia#wooden_office_alder_table": "wooden_office_table",
    "Scopia#wooden_office_pear_table": "wooden_office_table",
    "Scopia#wooden_office_pear_table_rect": "wooden_office_table",
    "Scopia#wooden_office_teak_table": "wooden_office_table",
}

HELDOUT_IDS = frozenset({
    # chair (11 of 63)
    "Blend Swap CC-0#relaxChair", "Blend Swap CC-0#stool", "Blend Swap CC-BY#childChair",
    "Blend Swap CC-BY#foldingChair", "Blend Swap CC-BY#fotel", "Kator Legaz#bar-stool", "Scopia#beach_chair",
    "Scopia#chair", "Scopia#children_chair", "Scopia#kids_desk_chair", "Scopia#white_kitchen_chair",
    # table (8 of 44)
    "Blend Swap CC-0#desk", "Blend Swap CC-BY#coffeeTable", "Kator Legaz#folding-table", "Scopia#black_table",
    "Scopia#desk_table", "Scopia#ext_table", "Scopia#kids_desk_table", "Scopia#table4",
    # car (2 of 13)
    "Scopia#peugeot-308", "Scopia#smart-car",
})

# cars whose nose points to -z after modelRotation: turned 180 degrees about y
CAR_TURN = frozenset()

# per-catalog licence: (SPDX-style id, URL, attribution required by the catalog's LICENSE.TXT or None)
_LICENSES = {
    "BlendSwap-CC-0": ("CC0-1.0", "https://creativecommons.org/publicdomain/zero/1.0/", None),
    "BlendSwap-CC-BY": ("CC-BY-3.0", "https://creativecommons.org/licenses/by/3.0/", None),
    "KatorLegaz": ("CC-BY-3.0-US", "https://creativecommons.org/licenses/by/3.0/us/",
                   "Andrew Kator & Jennifer Legaz"),
    "Reallusion": ("CC-BY-3.0-US", "https://creativecommons.org/licenses/by/3.0/us/", "Reallusion"),
    "Scopia": ("CC-BY-3.0", "https://creativecommons.org/licenses/by/3.0/",
               "Emmanuel Puybaret / eTeks and Scopia Visual Interfaces Systems, s.l. (www.scopia.es)"),
}


# ================================================================================================================
# catalog


@dataclass(frozen=True)
class CatalogEntry:
    """One piece of furniture of a ``.sh3f`` catalog."""

    id: str                      # catalog-unique, e.g. "Scopia#chair"
    name: str                    # display name, e.g. "Chair"
    category: str | None         # ours: "chair", "table", "car" or None
    sh3d_category: str           # SH3D's, e.g. "Living room"
    tags: tuple[str, ...]
    creator: str
    license: str                 # "CC0-1.0", "CC-BY-3.0" or "CC-BY-3.0-US" (else the catalog's own words)
    license_url: str
    attribution: str | None      # what the catalog's licence asks to be credited, where it names someone
    source: str | None           # the model's Blend Swap page, where its folder names one
    catalog: str                 # path of the .sh3f file
    catalog_name: str            # e.g. "Scopia catalog"
    model: str                   # OBJ path inside the zip (no leading slash)
    model_rotation: tuple[float, ...] | None  # row-major 3x3, v' = M v
    size_cm: tuple[float, float, float]       # the catalog's width (x), height (y), depth (z)

    @property
    def is_cc0(self) -> bool:
        return self.license == "CC0-1.0"

    @property
    def credit(self) -> str:
        """One line: "Name" by creator (catalog), licence [, attribution] [, source]."""
        parts = [f'"{self.name}" by {self.creator} ({self.catalog_name}, Sweet Home 3D furniture library)',
                 f"{_license_label(self.license)} {self.license_url}"]
        if self.attribution and self.attribution != self.creator:
            parts.append(f"© {self.attribution}")
        if self.source:
            parts.append(f"source {self.source}")
        return ", ".join(parts)


def _license_label(spdx: str) -> str:
    return {"CC0-1.0": "CC0 1.0", "CC-BY-3.0": "CC BY 3.0", "CC-BY-3.0-US": "CC BY 3.0 US"}.get(spdx, spdx)


def furniture_dir(root=None) -> Path:
    """The folder of ``.sh3f`` catalogs: ``root``, else ``$TOW3D_SWEETHOME_DIR``, else the Debian location.
    Raises FileNotFoundError (with the install command) when it holds no catalog."""
    path = Path(root if root is not None else os.environ.get("TOW3D_SWEETHOME_DIR") or FURNITURE_DIR)
    if not path.is_dir() or not any(path.glob("*.sh3f")):
        raise FileNotFoundError(f"no Sweet Home 3D furniture catalogs (*.sh3f) in {path}: {INSTALL_HINT}")
    return path


def is_available(root=None) -> bool:
    try:
        furniture_dir(root)
    except FileNotFoundError:
        return False
    return True


_ESCAPE = re.compile(r"\\(u[0-9a-fA-F]{4}|.)")


def _unescape(value: str) -> str:
    def repl(m):
        s = m.group(1)
        if s[0] == "u" and len(s) == 5:
            return chr(int(s[1:], 16))
        return {"t": "\t", "n": "\n", "r": "\r", "f": "\f"}.get(s, s)

    return _ESCAPE.sub(repl, value)


def parse_properties(text: str) -> dict[str, str]:
    """Java ``.properties``: comments (# !), ``key=value`` / ``key: value`` / ``key value``, backslash line
    continuations and escapes (\\uXXXX, \\t, ...)."""
    out: dict[str, str] = {}
    logical: list[str] = []
    pending = ""
    for raw in text.splitlines():
        line = raw.lstrip() if pending else raw.strip()
        if not pending and (not line or line[0] in "#!"):
            continue
        trailing = len(line) - len(line.rstrip("\\"))
        if trailing % 2 == 1:  # an odd number of backslashes continues the line
            pending += line[:-1]
            continue
        logical.append(pending + line)
        pending = ""
    if pending:
        logical.append(pending)
    for line in logical:
        m = re.match(r"((?:\\.|[^=:\s\\])+)\s*[=:\s]\s*(.*)$", line)
        if m is None:
            out[_unescape(line.strip())] = ""
            continue
        out[_unescape(m.group(1))] = _unescape(m.group(2).rstrip())
    return out


def _our_category(name: str, sh3d_category: str, tags: tuple[str, ...]) -> str | None:
    """The mapping documented in the module docstring."""
    n = name.lower()
    low_tags = {t.lower() for t in tags}
    if sh3d_category == "Characters":
        return None
    if sh3d_category == "Vehicles":
        if re.search(r"truck|bus|lift", n):
            return None
        if "car" in low_tags or re.search(r"\bcar\b|sedan|beetle", n):
            return "car"
        return None
    if re.search(r"wheelchair|high chair|ottoman", n):
        return None
    if re.search(r"chair|stool|\bseat\b", n):
        return "chair"
    if re.search(r"lamp|fan\b|tennis|football|pool|bedside|changing|dressing", n):
        return None
    if re.search(r"\btable\b|\bdesk\b", n):
        return "table"
    return None


_BLENDSWAP = re.compile(r"blendswap\.com/blends/view/(\d+)")


def _license_of(stem: str, zf: zipfile.ZipFile, header: dict[str, str]) -> tuple[str, str, str | None]:
    if stem in _LICENSES:
        return _LICENSES[stem]
    try:  # an unknown catalog: read its licence text
        text = zf.read("LICENSE.TXT").decode("latin-1")
    except KeyError:
        text = header.get("license", "")
    if "Zero" in text or "Public domain" in text:
        return _LICENSES["BlendSwap-CC-0"]
    if "Attribution 3.0 United States" in text:
        return ("CC-BY-3.0-US", "https://creativecommons.org/licenses/by/3.0/us/", None)
    if "Attribution 3.0" in text:
        return ("CC-BY-3.0", "https://creativecommons.org/licenses/by/3.0/", None)
    return (header.get("license", "see LICENSE.TXT in " + stem), "", None)


def _read_catalog(path: Path) -> list[CatalogEntry]:
    with zipfile.ZipFile(path) as zf:
        props = parse_properties(zf.read("PluginFurnitureCatalog.properties").decode("latin-1"))
        header = {k: v for k, v in props.items() if "#" not in k}
        lic, url, attribution = _license_of(path.stem, zf, header)
        names = zf.namelist()
        license_files: dict[str, list[str]] = {}  # model folder (first two path parts) -> its licence files
        blend_dirs: dict[str, str] = {}  # model folder -> a numeric subfolder (the Blend Swap blend number)
        for n in names:
            parts = n.split("/")
            if len(parts) < 3:
                continue
            key = "/".join(parts[:2])
            if "licen" in parts[-1].lower():
                license_files.setdefault(key, []).append(n)
            if parts[2].isdigit():  # a file or folder named by the blend number
                blend_dirs.setdefault(key, parts[2])
        entries = []
        numbers = sorted({int(k.split("#", 1)[1]) for k in props if re.fullmatch(r"id#\d+", k)})
        for i in numbers:
            def get(key, default=""):
                return props.get(f"{key}#{i}", default)

            model = get("model").lstrip("/")
            if not model:
                continue
            tags = tuple(t.strip() for t in get("tags").split(",") if t.strip())
            rotation = None
            if get("modelRotation"):
                rotation = tuple(float(x) for x in get("modelRotation").split())
                if len(rotation) != 9:
                    raise ValueError(f"{path.name}: modelRotation#{i} has {len(rotation)} numbers, expected 9")
            source = None
            key = "/".join(model.split("/")[:2])
            for lf in license_files.get(key, []):
                m = _BLENDSWAP.search(zf.read(lf).decode("latin-1", errors="replace"))
                if m:
                    source = f"https://www.blendswap.com/blends/view/{m.group(1)}"
                    break
            if source is None and key in blend_dirs and "blendswap" in key.lower():
                source = f"https://www.blendswap.com/blends/view/{blend_dirs[key]}"
            size = tuple(float(get(k, "nan") or "nan") for k in ("width", "height", "depth"))
            entries.append(CatalogEntry(
                id=get("id"), name=get("name"), category=_our_category(get("name"), get("category"), tags),
                sh3d_category=get("category"), tags=tags, creator=get("creator") or "unknown", license=lic,
                license_url=url, attribution=attribution, source=source, catalog=str(path),
                catalog_name=header.get("name", path.stem), model=model, model_rotation=rotation, size_cm=size))
    return entries


_CATALOG_CACHE: dict[tuple, list[CatalogEntry]] = {}


def catalog(root=None, category: str | None = None) -> list[CatalogEntry]:
    """Every entry of every ``.sh3f`` catalog under :func:`furniture_dir` (sorted by catalog file, then catalog
    order), optionally only one of our categories. Raises FileNotFoundError naming the install command when the
    package is missing."""
    if category is not None and category not in CATEGORIES:
        raise ValueError(f"category must be one of {', '.join(CATEGORIES)} or None, got {category!r}")
    folder = furniture_dir(root)
    files = sorted(folder.glob("*.sh3f"))
    key = tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files)
    if key not in _CATALOG_CACHE:
        _CATALOG_CACHE[key] = [e for f in files for e in _read_catalog(f)]
    entries = _CATALOG_CACHE[key]
    return [e for e in entries if category is None or e.category == category]


def find(entry_id: str, root=None) -> CatalogEntry:
    """The entry with this id (e.g. ``"Scopia#chair"``)."""
    for e in catalog(root):
        if e.id == entry_id:
            return e
    raise KeyError(f"no catalog entry with id {entry_id!r}")


# ================================================================================================================
# held-out split


def family(entry_or_id) -> str:
    """The variant family of an entry (its id unless listed in :data:`FAMILIES`)."""
    eid = entry_or_id if isinstance(entry_or_id, str) else entry_or_id.id
    return FAMILIES.get(eid, eid)


def heldout_rule(entries) -> frozenset[str]:
    """The rule that produced :data:`HELDOUT_IDS`: per category, families ordered by sha1 of the family key, taken
    until ``round(HELDOUT_FRACTION * n)`` entries are held out."""
    out = set()
    for cat in CATEGORIES:
        members = [e for e in entries if e.category == cat]
        target = round(HELDOUT_FRACTION * len(members))
        fams: dict[str, list[str]] = {}
        for e in members:
            fams.setdefault(family(e), []).append(e.id)
        held = 0
        for key in sorted(fams, key=lambda k: hashlib.sha1(k.encode()).hexdigest()):
            if held >= target:
                break
            out.update(fams[key])
            held += len(fams[key])
    return frozenset(out)


def split(entry) -> str:
    """``"heldout"`` for the fixed held-out entries (:data:`HELDOUT_IDS`), ``"train"`` for every other entry."""
    eid = entry if isinstance(entry, str) else entry.id
    return "heldout" if eid in HELDOUT_IDS else "train"


# ================================================================================================================
# meshes


def _default_cache_dir() -> Path:
    base = os.environ.get("TOW3D_CACHE_DIR")
    return (Path(base) if base else Path.home() / ".cache" / "tow3d_warp") / "sweethome"


_DEFAULT = object()
_MESH_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
_TEXTURE_TEXELS = 64


def _image_colors(image, uv: np.ndarray | None) -> np.ndarray | None:
    """(n, 3) colours in [0, 1] of a PIL image at UVs (after a box downscale), or its mean colour (1, 3)."""
    img = image.convert("RGB")
    w, h = img.size
    if w > _TEXTURE_TEXELS or h > _TEXTURE_TEXELS:
        from PIL import Image

        img = img.resize((min(w, _TEXTURE_TEXELS), min(h, _TEXTURE_TEXELS)), Image.BOX)
    pix = np.asarray(img, dtype=np.float64) / 255.0  # (H, W, 3), row 0 at the top
    if uv is None:
        return pix.reshape(-1, 3).mean(0, keepdims=True)
    hh, ww = pix.shape[:2]
    uv = np.nan_to_num(np.asarray(uv, dtype=np.float64))
    x = np.floor((uv[:, 0] % 1.0) * ww).astype(np.int64) % ww  # repeat wrapping, as OBJ viewers do
    y = np.floor(((1.0 - uv[:, 1]) % 1.0) * hh).astype(np.int64) % hh
    return pix[y, x]


def _geometry_colors(geom, warned: list) -> np.ndarray:
    """(V, 3) colours in [0, 1] of one trimesh geometry (see the module docstring)."""
    n = len(geom.vertices)
    visual = geom.visual
    kind = getattr(visual, "kind", None)
    if kind == "texture" or hasattr(visual, "material"):
        mat = getattr(visual, "material", None)
        image = getattr(mat, "image", None)
        if image is None:
            image = getattr(mat, "baseColorTexture", None)
        diffuse = getattr(mat, "diffuse", None)
        if diffuse is None:
            diffuse = getattr(mat, "baseColorFactor", None)
        uv = getattr(visual, "uv", None)
        if image is not None:
            try:
                c = _image_colors(image, uv if uv is not None and len(uv) == n else None)
                return np.broadcast_to(c, (n, 3)).copy()
            except Exception as exc:  # a broken texture: fall back to Kd
                warned.append(f"texture unreadable ({exc})")
        if diffuse is not None:
            d = np.asarray(diffuse, dtype=np.float64).reshape(-1)[:3]
            d = d / 255.0 if d.max() > 1.0 or np.asarray(diffuse).dtype == np.uint8 else d
            return np.broadcast_to(d, (n, 3)).copy()
        return np.full((n, 3), 0.7)
    if kind in ("vertex", "face"):
        return np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
    return np.full((n, 3), 0.7)


def _textured_without_pillow(obj_dir: Path) -> bool:
    try:
        import PIL  # noqa: F401
    except ImportError:
        return any("map_kd" in p.read_text(errors="replace").lower() for p in obj_dir.rglob("*.mtl"))
    return False


def _load_raw(entry: CatalogEntry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (float64, model units), faces (int64) and colours (float64 in [0, 1]) of the entry's OBJ."""
    import trimesh

    folder = entry.model.rsplit("/", 1)[0] + "/" if "/" in entry.model else ""
    with zipfile.ZipFile(entry.catalog) as zf, tempfile.TemporaryDirectory(prefix="tow3d_sh3d_") as tmp:
        for n in zf.namelist():
            if n.startswith(folder) and not n.endswith("/"):
                target = Path(tmp, n).resolve()
                if not str(target).startswith(str(Path(tmp).resolve())):
                    continue  # no path escapes
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(zf.read(n))
        obj = Path(tmp, entry.model)
        if not obj.is_file():
            raise FileNotFoundError(f"{entry.id}: {entry.model} is not in {entry.catalog}")
        if _textured_without_pillow(obj.parent):
            warnings.warn(f"{entry.id}: Pillow is not installed, textured parts get their diffuse colour Kd "
                          "(pip install pillow)", stacklevel=3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = trimesh.load(str(obj), force="scene", process=False)
        verts, faces, colors, warned = [], [], [], []
        offset = 0
        for node in scene.graph.nodes_geometry:
            transform, name = scene.graph[node]
            geom = scene.geometry[name]
            if not hasattr(geom, "faces") or len(geom.faces) == 0:
                continue
            v = np.asarray(geom.vertices, dtype=np.float64)
            v = v @ transform[:3, :3].T + transform[:3, 3]
            verts.append(v)
            faces.append(np.asarray(geom.faces, dtype=np.int64) + offset)
            colors.append(_geometry_colors(geom, warned))
            offset += len(v)
    if not verts:
        raise ValueError(f"{entry.id}: {entry.model} holds no triangles")
    if warned:
        warnings.warn(f"{entry.id}: {'; '.join(sorted(set(warned)))}", stacklevel=3)
    return np.concatenate(verts), np.concatenate(faces), np.clip(np.concatenate(colors), 0.0, 1.0)


def normalise(entry: CatalogEntry, verts: np.ndarray) -> np.ndarray:
    """modelRotation, the car turn, then centre the bounding box and scale its largest extent to ``2 HALF_EXTENT``."""
    v = np.asarray(verts, dtype=np.float64)
    if entry.model_rotation is not None:
        v = v @ np.asarray(entry.model_rotation, dtype=np.float64).reshape(3, 3).T
    if entry.id in CAR_TURN:
        v = v * np.array([-1.0, 1.0, -1.0])
    lo, hi = v.min(0), v.max(0)
    extent = float((hi - lo).max())
    if not math.isfinite(extent) or extent <= 0:
        raise ValueError(f"{entry.id}: degenerate bounding box {lo} .. {hi}")
    return (v - (lo + hi) / 2) * (2 * HALF_EXTENT / extent)


def _cache_file(entry: CatalogEntry, cache_dir: Path) -> Path:
    st = os.stat(entry.catalog)
    key = f"{LOADER_VERSION}|{entry.catalog}|{st.st_size}|{st.st_mtime_ns}|{entry.id}|{entry.model}"
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", entry.id)[:60]
    return cache_dir / f"{safe}-{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"


def load_arrays(entry: CatalogEntry, cache_dir=_DEFAULT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised ``(verts float32 (V, 3), faces int32 (F, 3), colors float32 (V, 3) in [0, 1])``, from the memory
    cache, the disk cache, or the zip."""
    mem_key = (entry.catalog, entry.id, entry.model, LOADER_VERSION)
    if mem_key in _MESH_CACHE:
        return _MESH_CACHE[mem_key]
    if cache_dir is _DEFAULT:
        cache_dir = _default_cache_dir()
    path = None if cache_dir is None else _cache_file(entry, Path(cache_dir))
    arrays = None
    if path is not None and path.is_file():
        try:
            with np.load(path) as z:
                arrays = (z["verts"], z["faces"], z["colors"])
        except Exception:
            arrays = None  # a broken cache file: rebuild it
    if arrays is None:
        v, f, c = _load_raw(entry)
        arrays = (normalise(entry, v).astype(np.float32), f.astype(np.int32), c.astype(np.float32))
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                buf = io.BytesIO()
                np.savez(buf, verts=arrays[0], faces=arrays[1], colors=arrays[2])
                tmp = path.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_bytes(buf.getvalue())
                os.replace(tmp, path)
            except OSError:
                pass  # read-only home: memory cache only
    for a in arrays:
        a.setflags(write=False)
    _MESH_CACHE[mem_key] = arrays
    return arrays


def clear_cache() -> None:
    """Forget the in-memory catalogs and meshes (the disk cache stays)."""
    _CATALOG_CACHE.clear()
    _MESH_CACHE.clear()


def load_mesh(entry: CatalogEntry, cache_dir=_DEFAULT):
    """The entry's model as one ``trimesh.Trimesh`` (``process=False``): y up, bounding box centred at the origin,
    largest extent 0.9, cars facing +z, uint8 RGBA per-vertex colours (see the module docstring). A fresh object
    each call (the arrays behind it are cached)."""
    import trimesh

    v, f, c = load_arrays(entry, cache_dir)
    rgba = np.concatenate([np.round(c * 255), np.full((len(c), 1), 255)], 1).astype(np.uint8)
    return trimesh.Trimesh(vertices=v.astype(np.float64), faces=f.astype(np.int64), vertex_colors=rgba,
                           process=False)


# ================================================================================================================
# samples


class MeshShape:
    """A catalog model as a training shape: SDF (positive inside; generalised winding number, so the many
    non-watertight models work, plus closed cavities with the default ``sign="solid"``) and colour samples through
    :func:`tow3d_warp.ops.sdf.mesh_sdf`.

    ``name`` is the unique entry id (sample caches key on it); ``label`` the display name; ``credit`` one line."""

    def __init__(self, entry: CatalogEntry, cache_dir=_DEFAULT, sign: str = "solid"):
        if not isinstance(entry, CatalogEntry):
            raise TypeError(f"entry must be a CatalogEntry, got {type(entry).__name__}")
        if sign not in ("winding", "solid"):
            raise ValueError(f"sign must be 'winding' or 'solid', got {sign!r}")
        self.sign = sign
        self.entry = entry
        self.name = entry.id
        self.label = entry.name
        self.category = entry.category
        self.credit = entry.credit
        self.split = split(entry)
        self._cache_dir = cache_dir
        self._arrays = None
        self._tri = None
        self._sdf = {}

    def __repr__(self) -> str:
        return f"MeshShape({self.name!r}, category={self.category!r}, split={self.split!r})"

    def arrays(self):
        if self._arrays is None:
            self._arrays = load_arrays(self.entry, self._cache_dir)
        return self._arrays

    def mesh(self):
        """The normalised ``trimesh.Trimesh`` with vertex colours."""
        return load_mesh(self.entry, self._cache_dir)

    def _query(self, device: torch.device):
        from ..ops.sdf import MeshSDF

        key = str(device)
        if key not in self._sdf:
            v, f, c = self.arrays()
            self._sdf[key] = MeshSDF(torch.tensor(v, device=device), torch.tensor(f, device=device),
                                     torch.tensor(c, device=device), sign=self.sign)
        return self._sdf[key]

    def sdf_and_color(self, points: torch.Tensor):
        """``(sdf (N,), rgb (N, 3))`` float32 at float32 points (positive inside, rgb of the closest surface point)."""
        sdf, _, rgb = self._query(points.device)(points.detach().to(torch.float32))
        return sdf, rgb.clamp(0.0, 1.0)

    def _triangles(self):
        if self._tri is None:
            v, f, _ = self.arrays()
            tri = torch.tensor(v, dtype=torch.float64)[torch.tensor(f, dtype=torch.int64)]  # (F, 3, 3)
            area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1)
            self._tri = (tri, area)
        return self._tri

    def surface_points(self, n: int, generator: torch.Generator | None = None, *, device=None) -> torch.Tensor:
        """``n`` area-weighted uniform points on the mesh surface, float32 (drawn with ``generator``, on its device,
        then moved to ``device``)."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"n_surface must be a non-negative int, got {n!r}")
        gen_device = generator.device if generator is not None else torch.device("cpu")
        device = torch.device(device) if device is not None else gen_device
        if n == 0:
            return torch.zeros((0, 3), dtype=torch.float32, device=device)
        tri, area = self._triangles()
        face = torch.multinomial(area.to(gen_device), n, replacement=True, generator=generator).cpu()
        r = torch.rand((n, 2), generator=generator, device=gen_device, dtype=torch.float64).cpu()
        s = r[:, :1].sqrt()
        w = torch.cat([1 - s, s * (1 - r[:, 1:]), s * r[:, 1:]], 1)  # uniform barycentrics
        p = (w[:, :, None] * tri[face]).sum(1)
        return p.to(torch.float32).to(device)

    def sample(self, n_surface: int, n_uniform: int, generator: torch.Generator | None = None,
               surface_std: float = 0.01, *, device=None) -> SDFSamples:
        """Training samples: ``n_surface`` area-weighted surface points jittered by ``N(0, surface_std)``, then
        ``n_uniform`` uniform points in ``[-0.5, 0.5]^3``, with their SDF (> 0 inside) and colour (of the closest
        surface point), float32. ``device`` defaults to the generator's (else cpu)."""
        if isinstance(n_uniform, bool) or not isinstance(n_uniform, int) or n_uniform < 0:
            raise ValueError(f"n_uniform must be a non-negative int, got {n_uniform!r}")
        if isinstance(surface_std, bool) or not isinstance(surface_std, (int, float)) or not surface_std >= 0:
            raise ValueError(f"surface_std must be a non-negative number, got {surface_std!r}")
        gen_device = generator.device if generator is not None else torch.device("cpu")
        device = torch.device(device) if device is not None else gen_device
        surf = self.surface_points(n_surface, generator, device=gen_device)
        near = surf + float(surface_std) * torch.randn(surf.shape, generator=generator, device=gen_device)
        uni = torch.rand((n_uniform, 3), generator=generator, device=gen_device) - 0.5
        points = torch.cat([near, uni]).to(torch.float32).to(device)
        sdf, rgb = self.sdf_and_color(points)
        return SDFSamples(points, sdf.float(), rgb.float())


# ================================================================================================================
# credits


def credits(category: str | None = None, root=None, include_cc0: bool = False) -> str:
    """Markdown list crediting the CC-BY models of our categories (one category, or all three), grouped by
    category, for docs/MODELS.md. ``include_cc0`` also lists the CC0 models (credit is courteous, not required)."""
    cats = CATEGORIES if category is None else (category,)
    if category is not None and category not in CATEGORIES:
        raise ValueError(f"category must be one of {', '.join(CATEGORIES)} or None, got {category!r}")
    entries = catalog(root)
    lines = []
    for cat in cats:
        chosen = [e for e in entries if e.category == cat and (include_cc0 or not e.is_cc0)]
        if not chosen:
            continue
        lines.append(f"### {cat} ({len(chosen)} models)")
        lines.append("")
        for e in sorted(chosen, key=lambda e: (e.catalog_name, e.name.lower(), e.id)):
            lines.append(f"- {e.credit} [`{e.id}`{', held out' if split(e) == 'heldout' else ''}]")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"
