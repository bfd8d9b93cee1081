"""Writing generated meshes and images: .usdc/.usda (usd-core, displayColor primvar), .obj/.glb/.ply (trimesh)
and PNG (a small zlib + struct writer, no imaging library).

Every writer is atomic: it writes a temporary file in the destination folder and renames it over the target at
the end, so a failure leaves no partial file behind.
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np
import torch

__all__ = ["MESH_EXTENSIONS", "ExportError", "check_output_path", "atomic_path", "write_mesh", "write_usd",
           "write_png", "png_bytes", "read_png_size", "vertex_normals", "render_preview", "tile_images",
           "contact_sheet"]

#: mesh formats :func:`write_mesh` writes, by file extension
MESH_EXTENSIONS = (".usdc", ".usda", ".usd", ".obj", ".glb", ".ply")


class ExportError(ValueError):
    """The output path cannot be written (unknown extension, missing or unwritable folder)."""


def check_output_path(path, extensions=MESH_EXTENSIONS) -> Path:
    """Validate an output path before any costly work: a known extension and a writable, existing folder."""
    path = Path(os.fspath(path))
    ext = path.suffix.lower()
    if ext not in extensions:
        raise ExportError(f"{path}: unknown output extension {ext or '(none)'!r}; expected one of "
                          f"{', '.join(extensions)}")
    folder = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise ExportError(f"{path}: is a folder")
    if not folder.is_dir():
        raise ExportError(f"{path}: folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ExportError(f"{path}: folder {str(folder)!r} is not writable")
    return path


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path in ``path``'s folder with the same extension; rename it to ``path`` when the block
    succeeds, remove it when it fails."""
    path = Path(os.fspath(path))
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=folder)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _numpy(verts, faces, colors):
    v = verts.detach().cpu().double().numpy() if isinstance(verts, torch.Tensor) else np.asarray(verts, np.float64)
    f = faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError("faces index outside verts")
    c = None
    if colors is not None:
        c = colors.detach().cpu().double().numpy() if isinstance(colors, torch.Tensor) else np.asarray(colors, float)
        if c.shape != v.shape:
            raise ValueError(f"colors must have shape {v.shape} (one RGB per vertex), got {c.shape}")
        c = np.clip(c, 0.0, 1.0)
    return v, f, c


def write_usd(path, verts, faces, colors=None, *, prim_name: str = "Mesh", meters_per_unit: float = 1.0) -> None:
    """A USD stage (.usdc binary or .usda text, by extension) with ``/World/<prim_name>``: a Mesh with points,
    faceVertexCounts, faceVertexIndices, extent and (with ``colors`` (V, 3) in [0, 1]) a vertex-interpolated
    ``primvars:displayColor``. Y up, defaultPrim /World."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    v, f, c = _numpy(verts, faces, colors)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, Sdf.Path("/World").AppendChild(prim_name))
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.reshape(-1).astype(np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    if len(v):
        lo, hi = v.min(0), v.max(0)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    if c is not None:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                                     UsdGeom.Tokens.vertex)
        pv.Set(Vt.Vec3fArray.FromNumpy(c.astype(np.float32)))
    stage.GetRootLayer().Save()


def _write_trimesh(path: Path, fmt: str, v, f, c) -> None:
    import trimesh

    kwargs = {}
    if c is not None:
        rgba = np.concatenate([np.round(c * 255), np.full((len(c), 1), 255)], 1).astype(np.uint8)
        kwargs["vertex_colors"] = rgba
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False, **kwargs)
    data = mesh.export(file_type=fmt)
    with open(path, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)


def write_mesh(path, verts, faces, colors=None) -> Path:
    """Write a triangle mesh with optional per-vertex colours (V, 3) in [0, 1] (clamped), format by extension
    (:data:`MESH_EXTENSIONS`), atomically. Raises :class:`ExportError` for a bad path."""
    path = check_output_path(path)
    v, f, c = _numpy(verts, faces, colors)
    ext = path.suffix.lower()
    with atomic_path(path) as tmp:
        if ext in (".usdc", ".usda", ".usd"):
            write_usd(tmp, v, f, c)
        else:
            _write_trimesh(tmp, ext[1:], v, f, c)
    return path


# --------------------------------------------------------------------------------------------------------------
# PNG


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bytes(image) -> bytes:
    """PNG file bytes of an (H, W, 3) or (H, W, 4) image, uint8 or float in [0, 1] (clamped), row 0 at the TOP."""
    a = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"image must have shape (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.dtype != np.uint8:
        a = np.round(np.clip(a.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)
    h, w, ch = a.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), a.reshape(h, w * ch)], axis=1)  # filter byte 0 per row
    header = struct.pack(">IIBBBBB", w, h, 8, 6 if ch == 4 else 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
            + _chunk(b"IEND", b""))


def write_png(path, image) -> Path:
    """Write an image as PNG (see :func:`png_bytes`), atomically."""
    path = check_output_path(path, (".png",))
    data = png_bytes(image)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


def read_png_size(path) -> tuple[int, int]:
    """(width, height) from a PNG file's IHDR chunk."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: not a PNG file")
    return struct.unpack(">II", head[16:24])


# --------------------------------------------------------------------------------------------------------------
# previews


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh (outward for outward-oriented faces)."""
    f = faces.long()
    fn = torch.linalg.cross(verts[f[:, 1]] - verts[f[:, 0]], verts[f[:, 2]] - verts[f[:, 0]])
    vn = torch.zeros_like(verts).index_add_(0, f.reshape(-1), fn.repeat_interleave(3, 0))
    return vn / vn.norm(dim=1, keepdim=True).clamp_min(1e-12)


def render_preview(verts: torch.Tensor, faces: torch.Tensor, colors: torch.Tensor, resolution: int = 192, *,
                   azimuth_deg: float = 40.0, elevation_deg: float = 25.0, radius: float = 1.6,
                   background=(0.93, 0.93, 0.91)) -> torch.Tensor:
    """A lit 3/4 view of a vertex-coloured mesh with the project's rasterizer: (H, W, 3) float in [0, 1], row 0
    at the TOP (ready for :func:`png_bytes`), composited on a light background. Colours (V, 3) in [0, 1] are
    shaded with a head light and a key light from above (Lambert, 35 % ambient)."""
    from .ops import orbit_cameras, render

    bg = torch.tensor(background, dtype=verts.dtype, device=verts.device)
    if verts.shape[0] == 0 or faces.shape[0] == 0:
        return bg.expand(resolution, resolution, 3).clone().cpu()
    mvp, eye = orbit_cameras(1, radius=radius, elevation_deg=elevation_deg, azimuth_offset_deg=azimuth_deg,
                             dtype=verts.dtype, device=verts.device)
    n = vertex_normals(verts, faces)
    head = eye[0] / eye[0].norm()
    key = torch.tensor([0.3, 1.0, 0.4], dtype=verts.dtype, device=verts.device)
    key = key / key.norm()
    shade = 0.35 + 0.45 * (n @ head).clamp_min(0) + 0.3 * (n @ key).clamp_min(0)
    lit = (colors.clamp(0, 1) * shade[:, None]).clamp(0, 1)
    with torch.no_grad():
        rgba = render(verts.contiguous(), faces.contiguous(), lit.contiguous(), mvp, resolution)[0]
    rgb, alpha = rgba[..., :3], rgba[..., 3:].clamp(0, 1)
    img = rgb + (1 - alpha) * bg  # colour is premultiplied by coverage
    return img.flip(0).clamp(0, 1).cpu()


def tile_images(images, cols: int = 4, gap: int = 4, background=(1.0, 1.0, 1.0)) -> torch.Tensor:
    """Tiles (H, W, 3) of one size on a grid of ``cols`` columns with ``gap`` pixels between them."""
    images = list(images)
    if not images:
        raise ValueError("tile_images needs at least one image")
    h, w, _ = images[0].shape
    rows = (len(images) + cols - 1) // cols
    out = torch.empty(rows * h + (rows + 1) * gap, cols * w + (cols + 1) * gap, 3)
    out[:] = torch.tensor(background)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        y, x = gap + r * (h + gap), gap + c * (w + gap)
        out[y:y + h, x:x + w] = im
    return out


def contact_sheet(model, seeds, resolution: int = 192, truncation_psi: float | None = None,
                  cols: int = 4) -> torch.Tensor:
    """(H, W, 3) image of ``model`` (a :class:`tow3d_warp.models.TrainedModel`) at each seed, one tile per seed:
    the extracted mesh with its generated vertex colours (``(rgb + 1) / 2``, clamped), lit 3/4 view."""
    tiles = []
    for seed in seeds:
        mesh = model.mesh(int(seed), truncation_psi)
        colors = ((mesh.rgb + 1.0) / 2.0).clamp(0.0, 1.0)
        tiles.append(render_preview(mesh.verts, mesh.faces, colors, resolution))
    return tile_images(tiles, cols)
