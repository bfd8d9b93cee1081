"""GET3D's tri-plane generator in pure torch, exact to GET3D's own code (see docs/GET3D.md).

    from tow3d_warp.generator import load_get3d_checkpoint
    G = load_get3d_checkpoint("shapenet_car.pt", dmtet_scale=1.0)          # 0.8 for chair/table
    ws_geo, ws_tex = G.map(z_geo, z_tex, truncation_psi=0.7)
    planes = G.synthesize(ws_geo, ws_tex)                                    # channel-last tri-planes
    q = G.query(ws_geo, ws_tex, points, planes)                              # sdf, deformation, rgb ...
    m = G.mesh(ws_geo, ws_tex)                                               # verts, faces, per-vertex rgb
"""

from .checkpoint import CheckpointError, check_state_dict, expected_shapes, infer_config, load_get3d_checkpoint
from .checkpoint import read_state_dict
from .config import DMTET_SCALE, GeneratorConfig
from .network import (
    SAMPLERS,
    GeneratedMesh,
    GET3DGenerator,
    GridGeometry,
    PointGeometry,
    PointQuery,
    TextureImage,
    TriPlanes,
    center_boundary_indices,
    normalize_points,
    resolve_sampler,
    scale_tet_vertices,
    shape_bounds,
    split_planes,
)

__all__ = [
    "GeneratorConfig",
    "DMTET_SCALE",
    "GET3DGenerator",
    "TriPlanes",
    "PointGeometry",
    "PointQuery",
    "GridGeometry",
    "TextureImage",
    "GeneratedMesh",
    "SAMPLERS",
    "normalize_points",
    "shape_bounds",
    "scale_tet_vertices",
    "center_boundary_indices",
    "split_planes",
    "resolve_sampler",
    "CheckpointError",
    "load_get3d_checkpoint",
    "read_state_dict",
    "infer_config",
    "expected_shapes",
    "check_state_dict",
]
