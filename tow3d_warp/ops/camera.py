"""Camera helpers producing OpenGL-convention matrices (right-handed view, camera looks down -z)."""

from __future__ import annotations

import math

import torch


def look_at(eye, center, up=(0.0, 1.0, 0.0), *, dtype=torch.float32, device=None) -> torch.Tensor:
    """World-to-camera matrix ``(4, 4)`` for a camera at ``eye`` looking at ``center`` (OpenGL: -z forward).

    ``eye``/``center``/``up`` are length-3 sequences or tensors; a tensor input gives the dtype and device.
    """
    eye = torch.as_tensor(eye, dtype=dtype, device=device)
    dtype, device = eye.dtype, eye.device
    center = torch.as_tensor(center, dtype=dtype, device=device)
    up = torch.as_tensor(up, dtype=dtype, device=device)
    f = center - eye
    if float(f.norm()) == 0.0:
        raise ValueError("look_at: eye and center coincide")
    f = f / f.norm()
    s = torch.linalg.cross(f, up)
    if float(s.norm()) < 1e-8:
        raise ValueError("look_at: up is parallel to the viewing direction")
    s = s / s.norm()
    u = torch.linalg.cross(s, f)
    m = torch.eye(4, dtype=dtype, device=device)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -(m[:3, :3] @ eye)
    return m


def perspective(fovy_deg: float, aspect: float = 1.0, near: float = 0.1, far: float = 10.0, *,
                dtype=torch.float32, device=None) -> torch.Tensor:
    """OpenGL perspective projection ``(4, 4)`` with vertical field of view ``fovy_deg`` in degrees."""
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy must lie in (0, 180) degrees, got {fovy_deg}")
    if not 0.0 < near < far:
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    t = 1.0 / math.tan(math.radians(fovy_deg) / 2.0)
    m = torch.zeros(4, 4, dtype=dtype, device=device)
    m[0, 0] = t / aspect
    m[1, 1] = t
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2.0 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def orbit_cameras(n_views: int = 6, radius: float = 1.2, elevation_deg: float = 20.0, fovy_deg: float = 49.1,
                  near: float = 0.1, far: float = 10.0, azimuth_offset_deg: float = 0.0, target=(0.0, 0.0, 0.0), *,
                  dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """``n_views`` cameras evenly spaced in azimuth on a circle around ``target`` (y up).

    Defaults follow GET3D's ShapeNet renders (fovy 49.1 degrees, radius 1.2). Returns ``(mvp (B, 4, 4),
    eye (B, 3))``.
    """
    if n_views < 1:
        raise ValueError(f"n_views must be >= 1, got {n_views}")
    proj = perspective(fovy_deg, 1.0, near, far, dtype=dtype, device=device)
    target = torch.as_tensor(target, dtype=dtype, device=device)
    el = math.radians(elevation_deg)
    mvps, eyes = [], []
    for i in range(n_views):
        az = math.radians(azimuth_offset_deg + 360.0 * i / n_views)
        eye = target + radius * torch.tensor(
            [math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)], dtype=dtype, device=device)
        mvps.append(proj @ look_at(eye, target, dtype=dtype, device=device))
        eyes.append(eye)
    return torch.stack(mvps), torch.stack(eyes)
