"""The ToW3D edit engine: point-based dragging of a generated mesh by optimising its latent code.

One engine runs the paper's four variants (ToW3D.tex §3, Table 3):

    (a) Drag3D baseline   EditConfig(structure=False, semantic=False)
    (b) structure only    EditConfig(structure=True,  semantic=False)
    (c) semantic only     EditConfig(structure=False, semantic=True)
    (d) ToW3D             EditConfig(structure=True,  semantic=True)    (the default)

Each iteration:

1. **Drag locally.** Motion supervision: for every handle ``p_i`` a lattice patch ``q`` of geometry tri-plane
   sample points is pulled one small step ``d_i`` toward the target, ``L_motion = mean |F(q).detach() -
   F(q + d_i)|_1``; one Adam step on the optimised latent rows. (A keep-region adds ``w_keep * mean |F(k) -
   F_0(k)|_1`` over lattice points ``k`` inside it, as DragGAN's mask.)
2. **Shove globally** (when structure or semantic is on), on the mesh after step 1:
   * structure adaption: the ``m`` structure points (farthest-point samples of the drag's initial mesh
     vertices, plus the handles) are tracked on the new mesh by the ARAP solver of ``tow3d_warp.ops`` with the
     tracked handles as constraints and a data term pulling every point to its nearest vertex of the new mesh;
     ``L_geo = mean |PF_0(s_i) - PF(s'_i)|_1`` over patched features (a 3^3 lattice of tri-plane samples);
   * semantic preservation: the new mesh, coloured by the texture field, is rendered from ``n_views`` orbit
     views with the Warp rasterizer, embedded by an image encoder, and ``L_sem = sum_v (1 - cos(e_v, e0_v))``;
   * one Adam step (its own optimiser) on ``w_geo L_geo + w_sem L_sem``, each term's gradient first scaled to
     the same length (``shove_balance``; the semantic gradient is otherwise 100-500 times the structure one).
3. **Track** the handles on the updated shape: nearest neighbour, in geometry tri-plane feature space, to each
   handle's INITIAL feature among lattice points within ``search_radius`` of the current handle that lie near
   the current surface (|sdf| <= ``surface_band``), refined on a 4x finer lattice.

The choices the paper leaves open (data term, patch, rows, weights, the two optimisers) are explained with
measurements in docs/METHOD.md.

    session = EditSession(load_default("chair"), seed=3)
    session.set_drag(handles=[[0.0, 0.38, -0.2]], targets=[[0.0, 0.45, -0.25]])
    for state in session.run(EditConfig()):
        print(state.iteration, state.distances.max())
    session.undo()        # back to before that drag, exactly
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Iterator

import torch

from .generator import GET3DGenerator, GeneratedMesh
from .generator.network import TriPlanes
from .geometry import closest_points_on_mesh, farthest_point_sampling, lattice_offsets, nearest_vertices

__all__ = ["EditConfig", "KeepRegion", "EditSession", "IterationState", "SnapResult", "EditError", "METHODS",
           "config_for_method", "parse_overrides"]

METHODS = ("tow3d", "drag3d", "structure-only", "semantic-only")
_STOPPED = object()  # what _far_metric returns when stop() ended its Jacobian part-way
# far_metric_empty's points are grid vertices at least this far from the first shape's surface vertices (the hold's
# lattice covers what is nearer)
EMPTY_GAP = 0.03


class EditError(ValueError):
    """Bad edit input (handles, targets, regions, configs), with a message naming the problem."""


# --------------------------------------------------------------------------------------------------------------
# configuration


def _as_vec3(name: str, value) -> tuple[float, float, float]:
    try:
        t = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise EditError(f"{name} must be three numbers, got {value!r}") from None
    if len(t) != 3:
        raise EditError(f"{name} must be three numbers, got {len(t)}")
    if not all(math.isfinite(v) for v in t):
        raise EditError(f"{name} must be finite, got {t}")
    return t


@dataclass(frozen=True)
class KeepRegion:
    """A region whose geometry features are held at their values before the drag (DragGAN's mask).

    ``KeepRegion.box(center, half_extent)`` (axis-aligned) or ``KeepRegion.sphere(center, radius)``, in the
    generator's (tet-space) coordinates.
    """

    kind: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]  # box half extents, or (r, r, r) for a sphere

    def __post_init__(self):
        if self.kind not in ("box", "sphere"):
            raise EditError(f"keep region kind must be 'box' or 'sphere', got {self.kind!r}")
        object.__setattr__(self, "center", _as_vec3("keep region center", self.center))
        object.__setattr__(self, "size", _as_vec3("keep region size", self.size))
        if min(self.size) <= 0:
            raise EditError(f"keep region size must be positive, got {self.size}")

    @classmethod
    def box(cls, center, half_extent) -> "KeepRegion":
        he = half_extent if hasattr(half_extent, "__len__") else (half_extent,) * 3
        return cls("box", center, he)

    @classmethod
    def sphere(cls, center, radius) -> "KeepRegion":
        return cls("sphere", center, (float(radius),) * 3)

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """(N,) bool: which points (N, 3) lie inside."""
        c = torch.tensor(self.center, dtype=points.dtype, device=points.device)
        s = torch.tensor(self.size, dtype=points.dtype, device=points.device)
        if self.kind == "box":
            return ((points - c).abs() <= s).all(-1)
        return ((points - c) ** 2).sum(-1) <= s[0] ** 2

    def lattice(self, spacing: float, *, dtype=torch.float32, device=None) -> torch.Tensor:
        """Regular sample points inside the region, (N, 3)."""
        c = torch.tensor(self.center, dtype=dtype, device=device)
        s = torch.tensor(self.size, dtype=dtype, device=device)
        axes = [torch.arange(-float(h), float(h) + 1e-9, spacing, dtype=dtype, device=device) for h in self.size]
        g = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) + c
        if self.kind == "sphere":
            g = g[((g - c) ** 2).sum(-1) <= s[0] ** 2]
        return g

    def to_dict(self) -> dict:
        if self.kind == "sphere":
            return {"kind": "sphere", "center": list(self.center), "radius": self.size[0]}
        return {"kind": "box", "center": list(self.center), "half_extent": list(self.size)}

    @classmethod
    def from_dict(cls, d) -> "KeepRegion":
        if not isinstance(d, dict) or "kind" not in d:
            raise EditError(f"keep region must be a dict with 'kind', got {d!r}")
        if d["kind"] == "sphere":
            if set(d) != {"kind", "center", "radius"}:
                raise EditError(f"a sphere keep region has keys kind, center, radius; got {sorted(d)}")
            return cls.sphere(d["center"], d["radius"])
        if d["kind"] == "box":
            if set(d) != {"kind", "center", "half_extent"}:
                raise EditError(f"a box keep region has keys kind, center, half_extent; got {sorted(d)}")
            return cls.box(d["center"], d["half_extent"])
        raise EditError(f"keep region kind must be 'box' or 'sphere', got {d['kind']!r}")


@dataclass(frozen=True)
class EditConfig:
    """Every hyperparameter of an edit. Lengths are in the generator's coordinates (the tet grid spans
    [-0.5, 0.5]^3 for the default models; one tri-plane texel of a 64^2 plane is 1/64 = 0.0156).

    Optimisation
        lr: Adam learning rate of the drag step at the start of a run (the paper's 2e-3).
        lr_boost, lr_max, boost_window, boost_horizon, boost_margin: the drag step's adaptive rate. Every
            ``boost_window`` iterations the run checks its pace: if the largest handle-target distance, falling as
            fast as it did over the last ``boost_window`` iterations, would not get within ``stop_distance`` of the
            target ``boost_margin`` times over (2) by iteration ``boost_horizon`` of the run (at least one window
            ahead; not tied to ``max_iters``, so a longer limit does not change the run), the drag step's rate is
            multiplied by ``lr_boost`` (at most ``lr_max``; a cap below ``lr`` means no boost). Each ``run()``
            call starts again at ``lr``. A drag that keeps its pace keeps the paper's rate; one that stalls (the
            shove holding it, or a slow part of the latent) speeds up. ``lr_boost`` = 1 keeps the rate fixed
            (docs/METHOD.md has the measurement).
        shove_lr: Adam learning rate of the shove step (its own Adam; see docs/METHOD.md).
        rows: (start, stop) of the ws_geo rows optimised; stop None = to the end (Drag3D optimises rows 4:,
            freezing the coarsest block). ws_tex is never optimised (the semantic loss protects appearance).
        max_iters: iteration limit of one run (of each of its attempts when the hold's retry runs, below).
        stop_distance: the run stops once every tracked handle is this close to its target (paper: 1e-3).
    Drag locally
        step_size, step_min: length of the motion-supervision step d_i: ``step_size``, shortened to the
            remaining distance but not below ``step_min`` (at most ``step_size``; 0 shortens it all the way) while
            the handle is farther than ``stop_distance`` from its target. Close to the target a fully shortened step
            pulls too weakly against the shove, and ToW3D's drag stalls a few 1e-3 short (docs/METHOD.md has the
            measurement).
        patch_radius, patch_spacing: the (2 r1 + 1)^3 lattice around each handle (r1, spacing).
        search_radius, search_step: the tracking window r2 and its coarse lattice step (refined 4x finer).
        surface_band: tracking candidates must have |sdf| <= this (on or near the current surface).
        track_project: Newton steps that move the tracked handle back onto the surface after the feature match
            (onto the SDF level set through the initial handle; each at most ``surface_band`` long), so that the
            tracked handle is a surface point, not one up to ``surface_band`` off it; the gap they leave (the Newton
            estimate at the final point) is added to the handle's reported distance, so a handle on no surface
            cannot count as reached (0: off, and no gap is added).
        track_patch_radius, track_patch_spacing: the tracker's descriptor: 0 (the default) compares the point
            feature (DragGAN's); r > 0 compares the features of a (2r + 1)^3 lattice of that spacing around each
            candidate with those around the initial handle (docs/METHOD.md has the measurement behind the default).
        w_sdf: weight of the motion supervision's SDF part: the same step, |S(h + q + d) - sg S(h + q)|, for the SDF
            S the patch's features decode to, with the decoder's rows of the latent held (the term acts through the
            tri-planes only). The feature step alone can carry a part's features to the target while its SDF stays
            below the surface level (a thin part thins to a ridge that the mesh no longer has); this carries the
            surface with the handle. 0: the features only, as DragGAN and Drag3D (docs/METHOD.md has the measurement).
        motion_anchor: a in [0, 1], the motion supervision's reference: the patch's features (and their SDF) that
            the step carries to ``h + q + d`` are ``(1 - a) sg F(h + q) + a F_0(h_0 + q)``, blending the current
            handle's patch (a = 0, DragGAN's) with the drag's initial handle's patch on the first shape (a = 1, a
            fixed template as in FreeDrag). With a = 0 each step carries whatever the features at the tracked
            handle have become, so they drift from the handle's initial feature, the one the tracker looks for,
            and the tracker loses the part; the anchor keeps the carried patch close to it. The default 0.5 finished
            28 of the 30 tune tasks in Drag3D and ToW3D alike, against 22 with 0 (docs/METHOD.md has the measurement).
        snap_tolerance: handles farther than this from the mesh are rejected (they are snapped otherwise).
    Shove globally
        structure, semantic: the two modules (both off = the Drag3D baseline).
        n_structure: m, farthest-point structure points from the drag's initial mesh vertices.
        k_neighbors: the kNN graph of the structure points (paper: 5).
        structure_patch_radius, structure_patch_spacing: the patched feature PF (a 3^3 lattice by default).
        structure_free_radius: "drag locally": structure points within this distance of a drag's path (the
            segment from a handle to its target) do not enter L_geo, and the weight ramps from 0 to 1 between
            one and two radii (0: every structure point counts, as the paper's Eq. 5).
        arap_rounds, arap_iterations, data_weight: structure tracking = ``arap_rounds`` x (project onto the
            new mesh, ``arap_iterations`` local-global ARAP steps with data weight ``data_weight``).
        hold_weight, hold_radius, hold_points, hold_decay: the structure module's **far-field hold** (seventeenth
            session; beyond the paper; docs/METHOD.md has the measurement). ``hold_points`` farthest-point samples
            of the drag's first mesh, each with the structure patch's lattice around it, keep the SDF they had on
            the first shape: the drag step adds ``w * sum_i r_i mean_j |S(p_ij) - S_0(p_ij)| / sum_i r_i``, r_i
            ramping from 0 within ``hold_radius`` of a drag's path to 1 at twice that, so the surface far from the
            drag is held where it was. ``w`` starts at ``hold_weight`` and is multiplied by ``hold_decay`` at every
            pace check of the adaptive rate (``boost_window``) that finds the drag too slow, so a drag that needs
            the far field to give is let through. Only with ``structure`` on. The default 10 (nineteenth session,
            with ``hold_retry``) gains 0.8-0.9 dB PSNR across the suite over no hold; 50 keeps more and finishes
            fewer large drags; 0 turns it off, ToW3D as the paper has it (docs/METHOD.md has the measurements).
        hold_retry: with the hold or the far-field metric (below) on, a run that hits ``max_iters`` without
            reaching its targets starts again from the shape it started from (for a new drag, its first shape)
            without them, for up to ``max_iters`` more iterations; with the metric on it first starts again with
            the metric weakened (``retry_metric``), with both on then with the hold alone, and then, if that too
            hits ``max_iters``, without either (``retry_configs``: twice ``max_iters`` in all with the hold alone,
            three times with the metric alone, four times with both, and ``retry_continue`` more). They block or
            slow edits whose intended change is global (taller, longer legs), and these finish without them. The
            first state of each retry has ``restarted`` set. False: the run stops at ``max_iters``.
        retry_continue: with ``hold_retry``, an attempt with the far-field terms that hits ``max_iters`` first goes
            on from where it stopped, without them, for up to this many iterations (twenty-fourth session; the
            first state of that continuation has ``continued`` set); only if that too falls short does the retry
            ladder start again from the first shape. 0 (the default): no continuation.
        retry_metric: with the far-field metric on and ``hold_retry``, the first retry starts again from the first
            shape with the same terms and ``far_metric`` raised to this (a weaker damping: twenty-seventh session,
            docs/METHOD.md "A weakened metric as the first retry"), before the ladder drops the metric; at or below
            ``far_metric`` (0, say) that rung is skipped, the ladder of the twenty-sixth session. Default 1.0.
        metric_growth: with the far-field metric on, its ``far_metric`` (the damping's ``e``) is multiplied by this
            at every pace check that finds the drag too slow, as the hold's weight is by ``hold_decay``, so a drag
            that needs the far field to give gets a weaker damping during the attempt rather than in a retry
            (twenty-seventh session; docs/METHOD.md, "A weakened metric as the first retry": at 2, on 15 tune drags,
            a third fewer iterations but PSNR lower on 11 and the Hausdorff distance higher on 11). 1 (the
            default): a fixed damping.
        far_metric: the structure module's **far-field metric** (twentieth session; beyond the paper;
            docs/METHOD.md has the measurement). At the start of a drag, J, the Jacobian of the far-field SDF (the
            hold's lattice, each point weighted by the square root of its ramp) with respect to the optimised rows
            of the latent, is taken by forward differences, and both steps' gradients are multiplied by
            ``e (J^T J / m + e I)^-1`` with ``e`` = ``far_metric`` times the mean eigenvalue of ``J^T J / m``: a
            direction of the latent that leaves the far field as it is passes unchanged, one that moves it is
            scaled down by ``e / (lambda + e)``. The steps then use Adam with one second moment for the whole
            tensor (``ScalarAdam``), which keeps that direction (per-coordinate Adam would undo it). Only with
            ``structure`` on and at least one hold point beyond ``hold_radius`` of the drag. On by default since the
            twenty-third session, with ``far_metric_empty`` 0.1 (docs/METHOD.md, "The far-field metric on by
            default": 0.1 then; over the whole suite on the CPU, against the hold alone: +1.0 / +0.5 dB PSNR on the
            tune / held-out drags, Chamfer -7 % / -5 %, the Hausdorff distance -3 % / the same, at half as many
            iterations again and one ground-truth task less); 0.3, a weaker damping, since the twenty-sixth
            (docs/METHOD.md, "A weaker far-field metric by default": against 0.1, PSNR +0.07 / +0.14 dB, Hausdorff
            -2 % / -1 %, Chamfer -3 % / -1 %, 8 % / 16 % fewer iterations, the same tasks finished). 0 turns it off
            (Adam on the plain gradients: ToW3D as the paper has it, with the hold alone, the defaults before).
        far_metric_empty, far_metric_empty_points: J's far field also in **empty space near the surface level**
            (twenty-second session): with ``far_metric_empty`` > 0, up to ``far_metric_empty_points`` grid vertices
            (a farthest-point subset) where the first shape's SDF lies in (-``far_metric_empty``, 0), i.e. just
            outside, that are farther than ``EMPTY_GAP`` from its surface and beyond ``hold_radius`` of the drag add
            one row each (their SDF, weighted by the square root of their ramp). The directions that would lift such
            a near-level plateau over the level - new material far from the drag, which the surface lattice does not
            see - are then damped too. 0.1 is the default (on with the metric); 0 leaves them out. Only with
            ``far_metric`` on.
        n_views, view_resolution, view_radius, view_elevation: the semantic renders (orbit cameras).
        encoder: image encoder name for the semantic loss ("efficientnet-lite0" or "clip").
        w_motion, w_geo, w_sem, w_keep: loss weights (w_sdf: see above).
        shove_balance: how the shove step combines L_geo and L_sem when both are on: "norm" (the default) scales
            each term's gradient to the same length before the weights apply (``balanced_gradient``), "sum" takes
            the gradient of ``w_geo L_geo + w_sem L_sem`` as the paper writes it. With the default models the
            semantic gradient is 100-500 times the structure gradient, so the sum is the semantic term alone
            (docs/METHOD.md has the measurement). The keep term is added unbalanced.
        keep: optional KeepRegion.
        seed: seeds the farthest-point start.
    Speed
        mesh_band: per-iteration mesh extraction re-evaluates the SDF only within this many grid cells of the
            last surface (``generator.band.NarrowBandGrid``); 0 evaluates the whole grid every time.
        mesh_refresh: a whole-grid evaluation at least every this many extractions (and for the last state).
        cuda_graphs: on a CUDA device, replay from CUDA graphs the tri-plane synthesis (forward and backward,
            ``generator.graphs.GraphedSynthesis``), the handle tracking and the structure ARAP solve
            (``graphs.CapturedCall``) and the image encoder (forward and backward, ``graphs.GraphedModule``);
            each checked against its eager code at capture, eager on any failure; no effect on the CPU.
    """

    lr: float = 2e-3
    lr_boost: float = 2.0
    lr_max: float = 8e-3
    boost_window: int = 10
    boost_horizon: int = 200
    boost_margin: float = 2.0
    shove_lr: float = 2e-3
    rows: tuple = (4, None)
    max_iters: int = 200
    stop_distance: float = 1e-3
    step_size: float = 0.01
    step_min: float = 0.005
    patch_radius: int = 2
    patch_spacing: float = 0.004
    search_radius: float = 0.03
    search_step: float = 0.004
    surface_band: float = 0.01
    track_project: int = 2
    track_patch_radius: int = 0
    track_patch_spacing: float = 0.0156
    snap_tolerance: float = 0.03
    structure: bool = True
    semantic: bool = True
    n_structure: int = 256
    k_neighbors: int = 5
    structure_patch_radius: int = 1
    structure_patch_spacing: float = 0.0156
    structure_free_radius: float = 0.0
    arap_rounds: int = 1
    arap_iterations: int = 8
    data_weight: float = 1.0
    hold_weight: float = 10.0
    hold_radius: float = 0.1
    hold_points: int = 512
    hold_decay: float = 0.5
    hold_retry: bool = True
    retry_continue: int = 0
    retry_metric: float = 1.0
    metric_growth: float = 1.0
    far_metric: float = 0.3
    far_metric_empty: float = 0.1
    far_metric_empty_points: int = 2000
    n_views: int = 6
    view_resolution: int = 128
    view_radius: float = 1.6
    view_elevation: float = 20.0
    encoder: str = "efficientnet-lite0"
    w_motion: float = 1.0
    w_geo: float = 1.0
    w_sem: float = 1.0
    w_keep: float = 20.0
    w_sdf: float = 1.0
    motion_anchor: float = 0.5
    shove_balance: str = "norm"
    keep: KeepRegion | None = None
    seed: int = 0
    mesh_band: int = 3
    mesh_refresh: int = 10
    cuda_graphs: bool = True

    def __post_init__(self):
        def pos(name, integer=False, allow_zero=False):
            v = getattr(self, name)
            ok_type = (isinstance(v, int) and not isinstance(v, bool)) if integer else (
                isinstance(v, (int, float)) and not isinstance(v, bool))
            if not ok_type or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
                kind = "integer" if integer else "number"
                raise EditError(f"EditConfig.{name} must be a {'non-negative' if allow_zero else 'positive'} "
                                f"{kind}, got {v!r}")

        for name in ("lr", "lr_max", "boost_margin", "shove_lr", "step_size", "patch_spacing", "search_radius",
                     "search_step", "surface_band", "snap_tolerance", "structure_patch_spacing", "view_radius",
                     "track_patch_spacing", "hold_radius"):
            pos(name)
        for name in ("stop_distance", "data_weight", "w_motion", "w_geo", "w_sem", "w_keep", "structure_free_radius",
                     "w_sdf", "step_min", "hold_weight", "far_metric", "far_metric_empty", "retry_metric"):
            pos(name, allow_zero=True)
        for name in ("max_iters", "patch_radius", "structure_patch_radius", "arap_rounds", "arap_iterations",
                     "mesh_band", "track_project", "track_patch_radius", "retry_continue"):
            pos(name, integer=True, allow_zero=True)
        for name in ("n_structure", "k_neighbors", "n_views", "view_resolution", "mesh_refresh", "boost_window",
                     "boost_horizon", "hold_points", "far_metric_empty_points"):
            pos(name, integer=True)
        if (not isinstance(self.lr_boost, (int, float)) or isinstance(self.lr_boost, bool)
                or not math.isfinite(self.lr_boost) or self.lr_boost < 1):
            raise EditError(f"EditConfig.lr_boost must be a number >= 1 (1: a fixed rate), got {self.lr_boost!r}")
        if (not isinstance(self.motion_anchor, (int, float)) or isinstance(self.motion_anchor, bool)
                or not 0.0 <= self.motion_anchor <= 1.0):
            raise EditError(f"EditConfig.motion_anchor must be a number in [0, 1], got {self.motion_anchor!r}")
        if (not isinstance(self.metric_growth, (int, float)) or isinstance(self.metric_growth, bool)
                or not math.isfinite(self.metric_growth) or self.metric_growth < 1):
            raise EditError(f"EditConfig.metric_growth must be a number >= 1 (1: a fixed damping), got "
                            f"{self.metric_growth!r}")
        if (not isinstance(self.hold_decay, (int, float)) or isinstance(self.hold_decay, bool)
                or not 0.0 < self.hold_decay <= 1.0):
            raise EditError(f"EditConfig.hold_decay must be a number in (0, 1], got {self.hold_decay!r}")
        if self.shove_balance not in ("sum", "norm"):
            raise EditError(f"EditConfig.shove_balance must be 'sum' or 'norm', got {self.shove_balance!r}")
        if self.search_step > self.search_radius:
            raise EditError(f"EditConfig.search_step ({self.search_step}) must not exceed search_radius "
                            f"({self.search_radius})")
        if self.view_resolution < 16:
            raise EditError(f"EditConfig.view_resolution must be >= 16, got {self.view_resolution}")
        rows = tuple(self.rows) if isinstance(self.rows, (tuple, list)) else None
        if rows is None or len(rows) != 2 or not isinstance(rows[0], int) or isinstance(rows[0], bool) or (
                rows[1] is not None and (not isinstance(rows[1], int) or isinstance(rows[1], bool))):
            raise EditError(f"EditConfig.rows must be (start, stop) with int start and int-or-None stop, "
                            f"got {self.rows!r}")
        object.__setattr__(self, "rows", rows)
        if not isinstance(self.structure, bool) or not isinstance(self.semantic, bool):
            raise EditError("EditConfig.structure and EditConfig.semantic must be bools")
        if not isinstance(self.cuda_graphs, bool):
            raise EditError(f"EditConfig.cuda_graphs must be a bool, got {self.cuda_graphs!r}")
        if not isinstance(self.hold_retry, bool):
            raise EditError(f"EditConfig.hold_retry must be a bool, got {self.hold_retry!r}")
        if self.keep is not None and not isinstance(self.keep, KeepRegion):
            if isinstance(self.keep, dict):
                object.__setattr__(self, "keep", KeepRegion.from_dict(self.keep))
            else:
                raise EditError(f"EditConfig.keep must be a KeepRegion or None, got {type(self.keep).__name__}")

    @property
    def hold_retries(self) -> bool:
        """Whether a run that hits ``max_iters`` is run again with less of the far-field hold and metric
        (``hold_retry`` with either on: the structure module and a positive ``hold_weight`` or ``far_metric``;
        ``retry_configs``)."""
        return (self.hold_retry and self.structure and (self.hold_weight > 0 or self.far_metric > 0)
                and self.max_iters > 0)

    @property
    def far_field_terms(self) -> str:
        """The far-field terms that are on, for messages: "far-field hold", "far-field metric", "far-field hold and
        metric" ("" with neither)."""
        on = [n for n, v in (("hold", self.hold_weight), ("metric", self.far_metric)) if self.structure and v > 0]
        return f"far-field {' and '.join(on)}" if on else ""

    @property
    def method(self) -> str:
        """The paper's name for this variant: tow3d, drag3d, structure-only or semantic-only."""
        return {(True, True): "tow3d", (False, False): "drag3d", (True, False): "structure-only",
                (False, True): "semantic-only"}[(self.structure, self.semantic)]

    def replace(self, **changes) -> "EditConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, KeepRegion):
                v = v.to_dict()
            elif isinstance(v, tuple):
                v = list(v)
            d[f.name] = v
        d["method"] = self.method
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "EditConfig":
        if not isinstance(d, dict):
            raise EditError(f"an edit config must be a JSON object, got {type(d).__name__}")
        d = dict(d)
        method = d.pop("method", None)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise EditError(f"unknown EditConfig field(s): {', '.join(unknown)}")
        if "rows" in d and isinstance(d["rows"], list):
            d["rows"] = tuple(d["rows"])
        if method is not None:
            return config_for_method(method, **d)
        return cls(**d)


def config_for_method(method: str, **overrides) -> EditConfig:
    """EditConfig of a named variant: "tow3d", "drag3d", "structure-only" or "semantic-only"."""
    flags = {"tow3d": (True, True), "drag3d": (False, False), "structure-only": (True, False),
             "semantic-only": (False, True)}
    if method not in flags:
        raise EditError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    structure, semantic = flags[method]
    for key, want in (("structure", structure), ("semantic", semantic)):
        if key in overrides and overrides[key] != want:
            raise EditError(f"method {method!r} has {key}={want}, but the config says {key}={overrides[key]}")
    overrides.update(structure=structure, semantic=semantic)
    return EditConfig(**overrides)


def parse_overrides(items, exclude=("keep", "structure", "semantic")) -> dict:
    """``["KEY=VALUE", ...]`` (the CLIs' ``--set``) -> EditConfig field overrides, typed by the field (bools as
    0/1/true/false, ``rows`` as ``START:STOP`` with STOP optional). Fields in ``exclude`` are refused (the CLIs
    set them with their own flags). Raises EditError naming the bad item; values are checked by EditConfig."""
    types = {f.name: str(f.type) for f in dataclasses.fields(EditConfig)}
    out = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or key not in types or key in exclude:
            raise EditError(f"--set expects KEY=VALUE with KEY an EditConfig field (not {', '.join(exclude)}), "
                            f"got {item!r}")
        t = types[key]
        try:
            if t == "bool":
                if value.lower() not in ("0", "1", "true", "false"):
                    raise ValueError(value)
                out[key] = value.lower() in ("1", "true")
            elif t == "int":
                out[key] = int(value)
            elif t == "float":
                out[key] = float(value)
            elif key == "rows":
                a, _, b = value.partition(":")
                out[key] = (int(a), int(b) if b else None)
            else:
                out[key] = value
        except ValueError:
            raise EditError(f"--set {key}: not a valid value: {value!r}") from None
    return out


# --------------------------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class SnapResult:
    """Handles as given, as snapped onto the surface, and the snap distances (n,)."""

    given: torch.Tensor
    snapped: torch.Tensor
    distances: torch.Tensor


@dataclass(frozen=True)
class IterationState:
    """The shape after one iteration (iteration 0 = before any step).

    handles: (n, 3) tracked handle positions; targets: (n, 3); distances: (n,) |handle - target| plus the tracked
    handle's gap to the surface where the tracker could not put it on it (0 otherwise; a bound on how far the
    nearest surface point is from the target, so a handle left floating where a thin part vanished cannot count as
    reached);
    losses: {"motion", "sdf", "keep", "hold", "structure", "semantic", "total"} as evaluated in this iteration
    (structure and semantic are measured on the shape before this iteration's shove step; 0 when the module is
    off; "hold" is the far-field hold before its weight, "total" weighs it with the weight it had);
    mesh: the current GeneratedMesh (detached; None for the intermediate states of ``run(meshes=False)``);
    structure: (m, 3) tracked structure points or None;
    time_s: seconds since the run started; stop_reason: None, "reached", "max_iters" or "stopped";
    lr: the drag step's learning rate used in this iteration (``EditConfig.lr_boost``; None for the first state a
    ``run()`` call yields, the shape it starts from);
    restarted: True for the first state after a retry of the far-field hold or metric (``EditConfig.hold_retry``,
    ``retry_configs``): the run started again, with less of them, from the shape it started from, and this is its
    first step; continued: True for the first state of the continuation of ``EditConfig.retry_continue`` (the
    attempt went on from where it stopped, without the far-field terms).
    """

    iteration: int
    handles: torch.Tensor
    targets: torch.Tensor
    distances: torch.Tensor
    losses: dict
    mesh: GeneratedMesh
    structure: torch.Tensor | None
    time_s: float
    stop_reason: str | None = None
    lr: float | None = None
    restarted: bool = False
    continued: bool = False

    @property
    def max_distance(self) -> float:
        return float(self.distances.max()) if self.distances.numel() else 0.0

    def scalars(self) -> dict:
        """The per-iteration numbers a USD timeline records (``loss_<name>``, max_distance, iteration, time_s and,
        from the first step on, drag_lr: the drag step's rate)."""
        out = {f"loss_{k}": float(v) for k, v in self.losses.items()}
        out.update(max_distance=self.max_distance, iteration=float(self.iteration), time_s=float(self.time_s))
        if self.lr is not None:
            out["drag_lr"] = float(self.lr)
        return out


# --------------------------------------------------------------------------------------------------------------
# the session


@dataclass
class _Drag:
    """Everything fixed at the start of one drag."""

    targets: torch.Tensor
    handles0: torch.Tensor
    snap: SnapResult
    ws_geo0: torch.Tensor
    ws_tex0: torch.Tensor
    mesh0: GeneratedMesh
    planes0: torch.Tensor
    handles: torch.Tensor  # current tracked handles
    sdf0: torch.Tensor  # (n,) SDF at the handles on the first shape (the level the tracker projects onto)
    off_surface: torch.Tensor | None = None  # (n,) the tracked handles' remaining gap to that level set (None: 0)
    structure0: torch.Tensor | None = None
    structure: torch.Tensor | None = None
    graph: torch.Tensor | None = None
    pf0: torch.Tensor | None = None
    emb0: torch.Tensor | None = None
    keep_points: torch.Tensor | None = None
    keep_feat0: torch.Tensor | None = None
    iterations: int = 0
    setup: dict = field(default_factory=dict)


def _generator_of(model) -> tuple[GET3DGenerator, object]:
    if isinstance(model, GET3DGenerator):
        return model, None
    gen = getattr(model, "generator", None)
    if isinstance(gen, GET3DGenerator):
        return gen, model
    raise EditError(f"EditSession needs a GET3DGenerator or a TrainedModel, got {type(model).__name__}")


class EditSession:
    """An interactive edit of one generated shape.

    Args:
        model: a :class:`~tow3d_warp.models.TrainedModel` (``load_default("chair")``) or a GET3DGenerator.
        seed: a non-negative integer seed (the model's truncation psi applies), or
        ws: ``(ws_geo, ws_tex)`` to start from (e.g. a latent fit); exactly one of ``seed``/``ws``.
        truncation_psi: overrides the model's psi for ``seed``.
        encoder: an ImageEncoder for the semantic loss (loaded lazily by name from the config otherwise).

    The device is the generator's. ``set_drag`` -> ``run`` (yields IterationState) -> ``set_drag`` again for a
    new drag from the edited shape; ``undo`` restores the latent from before the last drag exactly.
    """

    def __init__(self, model, seed: int | None = None, *, ws=None, truncation_psi: float | None = None,
                 encoder=None):
        self.generator, self.model = _generator_of(model)
        if (seed is None) == (ws is None):
            raise EditError("give exactly one of seed= or ws=")
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise EditError(f"seed must be a non-negative integer, got {seed!r}")
            if self.model is None:
                raise EditError("seed= needs a TrainedModel (a bare generator has no seed convention); pass ws=")
            ws = self.model.ws(seed, truncation_psi)
        ws_geo, ws_tex = self._check_ws(ws)
        self.seed = seed
        self._ws_geo = ws_geo
        self._ws_tex = ws_tex
        self._undo: list[tuple[torch.Tensor, torch.Tensor, GeneratedMesh | None]] = []
        self._drag: _Drag | None = None
        self._stop = False
        self._encoder = encoder
        self._mesh_cache: GeneratedMesh | None = None
        self._mesh_banded = False  # whether _mesh_cache came from a narrow-band extraction
        self._band = self._band_key = None
        self._graphed = None  # GraphedSynthesis, made on the first CUDA run with cuda_graphs
        self._steps: dict = {}  # the handle tracking as CapturedCall, by its config key (the ARAP solve is per drag)
        self.timings: dict[str, float] | None = None  # set to {} to collect per-phase seconds (profile_edit.py)
        self.generator.ensure_tet_grid()

    # ---------------------------------------------------------------------------------------------- state

    @property
    def device(self) -> torch.device:
        return self._ws_geo.device

    @property
    def ws(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Copies of the current (ws_geo, ws_tex)."""
        return self._ws_geo.clone(), self._ws_tex.clone()

    @property
    def mesh(self) -> GeneratedMesh:
        """The current mesh (no gradients)."""
        if self._mesh_cache is None:
            with torch.no_grad():
                self._mesh_cache = self.generator.mesh(self._ws_geo, self._ws_tex)
        return self._mesh_cache

    @property
    def handles(self) -> torch.Tensor | None:
        return None if self._drag is None else self._drag.handles.clone()

    @property
    def targets(self) -> torch.Tensor | None:
        return None if self._drag is None else self._drag.targets.clone()

    @property
    def has_drag(self) -> bool:
        """Whether a drag is set (``set_drag`` called and not ended by ``commit``/``undo``)."""
        return self._drag is not None

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(lo, hi) of the generator's volume (the tet grid's bounding box)."""
        v = self.generator.tet_verts
        return v.min(0).values.to(self.device), v.max(0).values.to(self.device)

    def _check_ws(self, ws):
        cfg = self.generator.config
        try:
            ws_geo, ws_tex = ws
        except (TypeError, ValueError):
            raise EditError("ws must be a pair (ws_geo, ws_tex)") from None
        out = []
        for name, t, rows in (("ws_geo", ws_geo, cfg.num_ws_geo), ("ws_tex", ws_tex, cfg.num_ws_tex)):
            if not isinstance(t, torch.Tensor):
                raise EditError(f"{name} must be a torch tensor, got {type(t).__name__}")
            if t.dim() == 2:
                t = t.unsqueeze(0)
            if tuple(t.shape) != (1, rows, cfg.w_dim):
                raise EditError(f"{name} must have shape (1, {rows}, {cfg.w_dim}), got {tuple(t.shape)}")
            if not torch.isfinite(t).all():
                raise EditError(f"{name} contains NaN or infinite values")
            out.append(t.detach().to(torch.float32).clone())
        return out

    def _check_points(self, name: str, pts) -> torch.Tensor:
        t = torch.as_tensor(pts, dtype=torch.float32) if not isinstance(pts, torch.Tensor) else pts
        t = t.detach().to(device=self.device, dtype=torch.float32)
        if t.dim() == 1 and t.shape[0] == 3:
            t = t.unsqueeze(0)
        if t.dim() != 2 or t.shape[1] != 3 or t.shape[0] == 0:
            raise EditError(f"{name} must be (n, 3) with n >= 1, got shape {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            bad = int((~torch.isfinite(t)).any(1).nonzero()[0])
            raise EditError(f"{name}[{bad}] is not finite: {t[bad].tolist()}")
        return t

    @contextlib.contextmanager
    def _phase(self, name: str):
        """Accumulate wall time of a phase into ``self.timings`` (synchronising CUDA) when profiling is on."""
        if self.timings is None:
            yield
            return
        sync = torch.cuda.synchronize if self.device.type == "cuda" else (lambda: None)
        sync()
        t = time.perf_counter()
        try:
            yield
        finally:
            sync()
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t

    # ---------------------------------------------------------------------------------------------- drags

    def set_drag(self, handles, targets, *, snap_tolerance: float | None = None) -> SnapResult:
        """Start a new drag from the current shape: handles (n, 3) are snapped onto the current surface,
        targets (n, 3) must lie inside the generator's volume. Returns the SnapResult (snap distances).

        Raises EditError (and changes nothing) for NaN, mismatched counts, a handle farther than
        ``snap_tolerance`` (default EditConfig().snap_tolerance) from the surface, or a target outside the volume.
        """
        h = self._check_points("handles", handles)
        t = self._check_points("targets", targets)
        if h.shape[0] != t.shape[0]:
            raise EditError(f"{h.shape[0]} handles but {t.shape[0]} targets: give one target per handle")
        tol = EditConfig().snap_tolerance if snap_tolerance is None else float(snap_tolerance)
        lo, hi = self.bounds()
        for i in range(t.shape[0]):
            if (t[i] < lo).any() or (t[i] > hi).any():
                raise EditError(f"target {i} at {_fmt(t[i])} lies outside the generator's volume "
                                f"[{_fmt(lo)}, {_fmt(hi)}]")
        mesh = self.mesh
        if mesh.faces.shape[0] == 0:
            raise EditError("the current shape is empty: there is no surface to put handles on")
        snapped, dist, _ = closest_points_on_mesh(h, mesh.verts, mesh.faces)
        for i in range(h.shape[0]):
            if float(dist[i]) > tol:
                raise EditError(f"handle {i} at {_fmt(h[i])} is {float(dist[i]):.4f} from the surface "
                                f"(snap tolerance {tol:g}); pick a point on the mesh")
        snap = SnapResult(h, snapped, dist)
        self._drag = self._begin(snapped, t, snap)
        return snap

    def _begin(self, handles: torch.Tensor, targets: torch.Tensor, snap: SnapResult) -> _Drag:
        g = self.generator
        with torch.no_grad():
            planes0 = g.synthesize(self._ws_geo, None).geo
            sdf0 = g.sdf(self._ws_geo, handles, planes0)[0, :, 0]
        drag = _Drag(targets=targets, handles0=handles.clone(), snap=snap, ws_geo0=self._ws_geo.clone(),
                     ws_tex0=self._ws_tex.clone(), mesh0=self.mesh, planes0=planes0,
                     handles=handles.clone(), sdf0=sdf0)
        self._undo.append((self._ws_geo.clone(), self._ws_tex.clone(), self._mesh_cache))
        return drag

    def commit(self) -> None:
        """Accept the current shape: the drag ends (handles and targets are cleared); the next ``set_drag``
        starts from here. Undo still goes back to before the last drag."""
        self._drag = None

    def undo(self) -> bool:
        """Restore the latent from before the last drag (exactly) and end that drag. False if nothing to undo."""
        if not self._undo:
            return False
        self._ws_geo, self._ws_tex, self._mesh_cache = self._undo.pop()
        self._mesh_banded = False
        self._drag = None
        return True

    def stop(self) -> None:
        """Ask a running ``run`` to stop after the current iteration (safe from another thread). Called while no run
        is in progress (e.g. during ``set_drag``), it ends the next run at its first state."""
        self._stop = True

    # ---------------------------------------------------------------------------------------------- the loop

    def _encoder_for(self, config: EditConfig):
        if self._encoder is None or getattr(self._encoder, "name", None) != config.encoder:
            from .encoders import load_encoder

            self._encoder = load_encoder(config.encoder, device=self.device)
        return self._encoder

    def _rows(self, config: EditConfig) -> tuple[int, int]:
        n = self.generator.config.num_ws_geo
        start, stop = config.rows
        stop = n if stop is None else stop
        if not (0 <= start < stop <= n):
            raise EditError(f"EditConfig.rows {config.rows} must select rows within [0, {n}) of ws_geo")
        return start, stop

    def run(self, config: EditConfig | None = None, *, meshes: bool = True) -> Iterator[IterationState]:
        """Optimise the current drag; yields the state of iteration 0 (the shape as it is) and then one state per
        iteration until every handle is within ``stop_distance`` of its target, ``max_iters`` iterations have
        run in this call, or :meth:`stop` is called (or the caller stops iterating). The last state has a
        ``stop_reason``. The session keeps the latent of the last finished iteration. With the far-field hold (or
        metric) on and ``hold_retry``, an attempt that hits ``max_iters`` yields that state without a stop reason
        and the call starts again from the shape it started from with the next of ``retry_configs(config)`` (up to
        ``max_iters`` more iterations each, numbered on; the first state of each has ``restarted`` set); a stop
        asked for just then ends it on that attempt's state, yielded once more with ``stop_reason`` "stopped".

        ``meshes=False`` skips the per-iteration mesh of the states (their ``mesh`` is None, except iteration 0's
        and the last state's): for callers that only need the result, such as the evaluation, it saves one mesh
        extraction per iteration (most of a Drag3D iteration's time)."""
        config = EditConfig() if config is None else config
        if not isinstance(config, EditConfig):
            raise EditError(f"run() takes an EditConfig, got {type(config).__name__}")
        if self._drag is None:
            raise EditError("no drag set: call set_drag(handles, targets) first")
        start, stop = self._rows(config)
        drag = self._drag
        encoder = self._encoder_for(config) if config.semantic else None
        t0 = time.perf_counter()
        try:
            yield from self._run(config, drag, start, stop, encoder, t0, meshes)
        finally:
            self._stop = False  # a stop() asked for before or during this run ends it; none carries over
            if self._mesh_banded:  # the caller left mid-run: the next .mesh is evaluated on the whole grid
                self._mesh_cache = None
                self._mesh_banded = False

    def _run(self, config: EditConfig, drag: "_Drag", start: int, stop: int, encoder, t0: float,
             meshes: bool = True):
        """One run: the attempt with the config; with the far-field hold or metric on and ``hold_retry``, an attempt
        that hits ``max_iters`` is followed by the next of ``retry_configs(config)`` (the metric weakened, the hold
        alone, then neither; or fewer of them), from the shape this run started from."""
        config = self._metric_config(drag, config)
        attempts = [(c, True) for c in [config] + retry_configs(config)]
        if len(attempts) > 1 and config.retry_continue > 0:  # go on from where the first attempt stopped first
            attempts.insert(1, (config.replace(hold_weight=0.0, far_metric=0.0, max_iters=config.retry_continue),
                                False))
        if len(attempts) > 1:
            self._prepare(drag, config, encoder)  # (the attempt's first step; here so that the structure points exist)
        start_state = self._run_start(drag) if len(attempts) > 1 else None
        state = None
        for n, (cfg, restore) in enumerate(attempts):
            if n > 0:
                # the drag did not reach its targets: the hold (or the metric) kept a far field that it needs to
                # move. Go on without them, or start this run again with less of them (in the end ToW3D as the
                # paper has it).
                yield dataclasses.replace(state, stop_reason=None)
                if self._stop:  # asked to stop while the caller had the last attempt's last state: end on it
                    yield dataclasses.replace(state, stop_reason="stopped")
                    return
                if restore:
                    self._run_restore(drag, start_state)
            last_attempt = n == len(attempts) - 1
            for k, st in enumerate(self._attempt(cfg, drag, start, stop, encoder, t0, meshes)):
                if n > 0 and k == 0 and st.stop_reason is None:
                    continue  # the run's first shape again, shown by the next state's step from it
                if n > 0 and k == 1:
                    st = dataclasses.replace(st, **{"restarted" if restore else "continued": True})
                if not last_attempt and st.stop_reason == "max_iters" and not self._stop:
                    state = st
                    break
                yield st
            else:
                return

    def _run_start(self, drag: "_Drag") -> tuple:
        """What the hold's retry restores: the latent, the tracked handles (and their surface gap), the tracked
        structure points and the mesh at the start of a run (for a new drag, its first shape)."""
        structure = None if drag.structure is None else drag.structure.clone()
        off = None if drag.off_surface is None else drag.off_surface.clone()
        return self._ws_geo.clone(), drag.handles.clone(), off, structure, self._mesh_cache

    def _run_restore(self, drag: "_Drag", saved: tuple) -> None:
        ws, handles, off, structure, mesh = saved
        self._ws_geo = ws.clone()
        drag.handles = handles.clone()
        drag.off_surface = None if off is None else off.clone()
        drag.structure = None if structure is None else structure.clone()
        self._mesh_cache, self._mesh_banded = mesh, False  # (a run starts from a whole-grid mesh: run()'s finally)

    def _attempt(self, config: EditConfig, drag: "_Drag", start: int, stop: int, encoder, t0: float,
                 meshes: bool = True):
        from .ops._bridge import skip_value_checks

        self._prepare(drag, config, encoder)

        g = self.generator
        dev = self.device
        param = self._ws_geo[:, start:stop].clone().requires_grad_(True)
        prefix, suffix = self._ws_geo[:, :start], self._ws_geo[:, stop:]
        metric = None  # the far-field metric's filter: taken after iteration 0 (below)

        def filtered(grad):
            return grad if metric is None else (metric @ grad.reshape(-1)).reshape(grad.shape)

        def ws_geo_now():
            return torch.cat([prefix, param, suffix], 1)

        synth = self._synthesis_for(config)

        patch = lattice_offsets(config.patch_radius, config.patch_spacing, device=dev)
        zero = {"motion": 0.0, "sdf": 0.0, "keep": 0.0, "hold": 0.0, "structure": 0.0, "semantic": 0.0}

        # iteration 0: the shape as it is, with the shove losses measured on it
        losses0 = dict(zero)
        if config.structure or config.semantic:
            with torch.no_grad():
                planes = g.synthesize(ws_geo_now(), self._ws_tex)
                mesh = self.mesh
                if config.structure:
                    drag.structure = self._track_structure(drag, mesh, config)
                    losses0["structure"] = float(self._structure_loss(drag, planes.geo, config))
                if config.semantic:
                    losses0["semantic"] = float(self._semantic_loss(drag, mesh, config, encoder))
        losses0["total"] = sum(losses0.values())
        state = self._state(drag.iterations, drag, losses0, self.mesh, t0)
        reason = self._reason(state.max_distance, config, 0)
        lr_now = config.lr
        hold_w = float(config.hold_weight) if config.structure else 0.0
        distance_history = [state.max_distance]  # the largest handle-target distance after each iteration
        if reason is not None:
            yield dataclasses.replace(state, stop_reason=reason)
            return
        yield state

        # the far-field metric (EditConfig.far_metric): both steps' gradients filtered by it, and an Adam that
        # keeps the filtered direction. Its Jacobian (once per drag) is taken after iteration 0 has been shown, and
        # a stop() asked for meanwhile ends the run on iteration 0 (nothing cached: the next run takes it again)
        if config.structure and config.far_metric > 0:
            metric = self._far_metric(drag, config)
            if metric is _STOPPED:
                yield dataclasses.replace(state, stop_reason="stopped")
                return
        metric_e = config.far_metric  # (grows by metric_growth at the pace checks that find the drag too slow)
        adam = torch.optim.Adam if metric is None else ScalarAdam
        opt = adam([param], lr=config.lr)
        opt_shove = adam([param], lr=config.shove_lr) if (config.structure or config.semantic) else None

        band = self._band_for(config)
        if band is not None:
            band.reset()
        planes_next = None  # tri-planes of the current latent with gradients, from the end of the last iteration
        it = 0
        while True:
            with skip_value_checks():  # the loop checks its own outcome (finite losses and latent)
                it += 1
                losses = dict(zero)
                # ---- step 1: drag locally (motion supervision + keep region)
                if planes_next is None:
                    with self._phase("planes"):
                        planes_geo = synth(ws_geo_now(), None).geo
                else:
                    planes_geo = planes_next.geo
                planes_next = None
                remaining = drag.targets - drag.handles
                dist = remaining.norm(dim=1, keepdim=True)
                # not shorter than step_min near the target (docs/METHOD.md), except for a handle already within the
                # stop distance, which is held where it is
                step = dist.clamp(max=config.step_size)
                floor = step.clamp_min(min(config.step_min, config.step_size))
                step = torch.where(dist > config.stop_distance, floor, step)
                d = remaining / dist.clamp_min(1e-12) * step
                with self._phase("motion"):
                    q = (drag.handles[:, None, :] + patch[None]).reshape(-1, 3)
                    qd = (drag.handles[:, None, :] + patch[None] + d[:, None, :]).reshape(-1, 3)
                    f_q = g.sample_features(planes_geo, q)[0].detach()
                    f_qd = g.sample_features(planes_geo, qd)[0]
                    anchor = config.motion_anchor
                    if anchor > 0:  # the reference patch blended with the initial handle's (docs/METHOD.md)
                        f0_q, s0_q = self._anchor_patch(drag, patch, config)
                        f_ref = (1.0 - anchor) * f_q + anchor * f0_q
                    else:
                        f_ref = f_q
                    loss_motion = (f_ref - f_qd).abs().mean() * drag.handles.shape[0]
                    loss = config.w_motion * loss_motion
                    pending = {"motion": loss_motion.detach()}  # read back once, at the end of the iteration
                    if config.w_sdf > 0:
                        # the same step for the SDF the patch's features decode to, with the decoder's rows of the
                        # latent held: through them the term would move the whole surface (docs/METHOD.md)
                        ws_held = ws_geo_now().detach()
                        with torch.no_grad():
                            s_q = g.sdf_from_features(ws_held, f_q[None])[0]
                            if anchor > 0:
                                s_q = (1.0 - anchor) * s_q + anchor * s0_q
                        s_qd = g.sdf_from_features(ws_held, f_qd[None])[0]
                        loss_sdf = (s_qd - s_q).abs().mean() * drag.handles.shape[0]
                        loss = loss + config.w_sdf * loss_sdf
                        pending["sdf"] = loss_sdf.detach()
                    if drag.keep_points is not None:
                        loss_keep = self._keep_loss(drag, planes_geo)
                        loss = loss + config.w_keep * loss_keep
                        pending["keep"] = loss_keep.detach()
                    hold_used = hold_w
                    if hold_w > 0:  # the structure module's far-field hold (EditConfig)
                        loss_hold = self._hold_loss(drag, planes_geo, ws_geo_now(), config)
                        loss = loss + hold_w * loss_hold
                        pending["hold"] = loss_hold.detach()
                with self._phase("backward"):
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    if metric is not None:
                        param.grad = filtered(param.grad)
                with self._phase("optimiser"):
                    opt.step()
                del planes_geo, loss

                # ---- step 2: shove globally
                if opt_shove is not None:
                    ws_geo = ws_geo_now()
                    with self._phase("planes"):
                        planes = synth(ws_geo, self._ws_tex)
                    with self._phase("mesh"):
                        mesh = self._extract(ws_geo, planes, grad=config.semantic, band=band)
                    terms = []  # (weight, loss) of the shove's structure and semantic terms
                    if config.structure:
                        with self._phase("structure"), torch.no_grad():
                            drag.structure = self._track_structure(drag, mesh, config)
                        with self._phase("structure"):
                            l_geo = self._structure_loss(drag, planes.geo, config)
                        terms.append((config.w_geo, l_geo))
                        pending["structure"] = l_geo.detach()
                    if config.semantic:
                        l_sem = self._semantic_loss(drag, mesh, config, encoder)
                        terms.append((config.w_sem, l_sem))
                        pending["semantic"] = l_sem.detach()
                    keep_loss = self._keep_loss(drag, planes.geo) if drag.keep_points is not None else None
                    if config.shove_balance == "norm" and len(terms) == 2:
                        with self._phase("backward"):
                            grad = balanced_gradient(terms, param, extra=None if keep_loss is None
                                                     else config.w_keep * keep_loss)
                        with self._phase("optimiser"):
                            opt_shove.zero_grad(set_to_none=True)
                            param.grad = filtered(grad)
                            opt_shove.step()
                    else:
                        shove = ws_geo.new_zeros(())
                        for w, loss in terms:
                            shove = shove + w * loss
                        if keep_loss is not None:
                            shove = shove + config.w_keep * keep_loss
                        opt_shove.zero_grad(set_to_none=True)
                        if shove.requires_grad:
                            with self._phase("backward"):
                                shove.backward()
                                if metric is not None:
                                    param.grad = filtered(param.grad)
                            with self._phase("optimiser"):
                                opt_shove.step()
                        del shove
                    del planes, mesh, terms

                # one host synchronisation for the losses and the latent's finiteness
                names = list(pending)
                values = torch.stack([pending[k].double() for k in names]
                                     + [torch.isfinite(param).all().double()]).tolist()
                losses.update(zip(names, values[:-1]))
                losses["total"] = (config.w_motion * losses["motion"] + config.w_sdf * losses["sdf"]
                                   + config.w_keep * losses["keep"] + hold_used * losses["hold"]
                                   + config.w_geo * losses["structure"] + config.w_sem * losses["semantic"])
                if not all(math.isfinite(v) for v in losses.values()) or values[-1] != 1.0:
                    raise FloatingPointError(f"the edit diverged at iteration {drag.iterations + 1} "
                                             f"(losses {losses}); the session keeps the last good state")

                # ---- commit this iteration, track the handles on the new shape. The new latent's tri-planes are
                # computed once, with gradients, and serve the tracking, this state's mesh and the next drag step.
                ws_next = ws_geo_now()
                with self._phase("planes"):
                    planes_next = synth(ws_next, self._ws_tex)
                with torch.no_grad():
                    new_ws = ws_next.detach().clone()
                    geo_now = planes_next.geo.detach()
                    with self._phase("tracking"):
                        drag.handles = self._track_handles(drag, new_ws, geo_now, config)
                    self._ws_geo = new_ws
                    drag.iterations += 1
                dist_now = _distances(drag)
                max_now = float(dist_now.max()) if dist_now.numel() else 0.0
                reason = self._reason(max_now, config, it)
                lr_used = lr_now
                distance_history.append(max_now)
                if reason is None:
                    if hold_w > 0 and pace_short(distance_history, it, config):
                        hold_w *= config.hold_decay
                    if metric is not None and config.metric_growth > 1 and pace_short(distance_history, it, config):
                        # (the filter is a function of e: J's eigenpairs are kept; at 1e6 times the mean eigenvalue
                        # it is the identity to 1e-6, so e grows no further)
                        metric_e = min(metric_e * config.metric_growth, 1e6)
                        metric = self._far_metric(drag, config.replace(far_metric=metric_e))
                    lr_now = boosted_lr(lr_now, distance_history, it, config)
                    if lr_now != lr_used:
                        for group in opt.param_groups:
                            group["lr"] = lr_now
                mesh_now = None
                with torch.no_grad(), self._phase("mesh"):
                    if meshes:
                        mesh_now = self._extract(new_ws, TriPlanes(geo_now, planes_next.tex.detach()), grad=False,
                                                 band=band)
                    if reason is not None and (mesh_now is None or (band is not None and band.since_full > 0)):
                        mesh_now = self.generator.mesh(new_ws, self._ws_tex)  # the last state: the whole grid
                self._mesh_cache = mesh_now
                self._mesh_banded = (mesh_now is not None and reason is None and band is not None
                                     and band.since_full > 0)
                state = self._state(drag.iterations, drag, losses, mesh_now, t0, lr=lr_used)
            if reason is not None:
                planes_next = None
                yield dataclasses.replace(state, stop_reason=reason)
                return
            yield state

    def _reason(self, max_distance: float, config: EditConfig, it: int) -> str | None:
        if max_distance <= config.stop_distance:
            return "reached"
        if self._stop:
            return "stopped"
        if it >= config.max_iters:
            return "max_iters"
        return None

    def _state(self, iteration, drag: _Drag, losses, mesh, t0, lr=None) -> IterationState:
        dist = _distances(drag)
        return IterationState(iteration, drag.handles.clone(), drag.targets.clone(), dist, dict(losses), mesh,
                              None if drag.structure is None else drag.structure.clone(),
                              time.perf_counter() - t0, lr=lr)

    # ---------------------------------------------------------------------------------------------- pieces

    def _prepare(self, drag: _Drag, config: EditConfig, encoder) -> None:
        """Per-drag references that depend on the config (structure points, embeddings, keep region)."""
        g, dev = self.generator, self.device
        key = ("structure", config.n_structure, config.k_neighbors, config.seed, config.structure_patch_radius,
               config.structure_patch_spacing, config.structure_free_radius)
        if config.structure and drag.setup.get("structure") != key:
            from .ops import knn

            v0 = drag.mesh0.verts
            idx = farthest_point_sampling(v0, config.n_structure, start=config.seed % max(1, v0.shape[0]))
            s0 = v0[idx]
            nodes = torch.cat([s0, drag.handles0])  # handles join the graph as constrained nodes
            drag.structure0 = nodes
            drag.structure = nodes.clone()
            drag.graph = knn(nodes, min(config.k_neighbors, nodes.shape[0] - 1)).long()
            offs = lattice_offsets(config.structure_patch_radius, config.structure_patch_spacing, device=dev)
            with torch.no_grad():
                pts = (s0[:, None, :] + offs[None]).reshape(-1, 3)
                drag.pf0 = g.sample_features(drag.planes0, pts)[0].reshape(s0.shape[0], offs.shape[0], -1)
            drag.setup["structure"] = key
            drag.setup["structure_offsets"] = offs
            drag.setup["structure_weights"] = _path_falloff(s0, drag.handles0, drag.targets,
                                                            config.structure_free_radius)
        key = ("semantic", config.encoder, config.n_views, config.view_resolution, config.view_radius,
               config.view_elevation)
        if config.semantic and drag.setup.get("semantic") != key:
            from .ops import orbit_cameras

            mvp, _ = orbit_cameras(config.n_views, radius=config.view_radius, elevation_deg=config.view_elevation,
                                   device=dev)
            drag.setup["mvp"] = mvp
            with torch.no_grad():
                drag.emb0 = encoder(self._views(drag.mesh0, config, mvp))
            drag.setup["semantic"] = key
        key = ("keep", config.keep, config.patch_spacing)
        if drag.setup.get("keep") != key:
            if config.keep is None:
                drag.keep_points = drag.keep_feat0 = None
            else:
                spacing = max(config.patch_spacing * 2, 1.0 / g.config.tri_plane_resolution / 2)
                pts = config.keep.lattice(spacing, device=dev)
                lo, hi = self.bounds()
                pts = pts[((pts >= lo) & (pts <= hi)).all(1)]
                if pts.shape[0] > 8192:
                    pts = pts[torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(0))[:8192]
                              .to(dev)]
                if pts.shape[0] == 0:
                    raise EditError(f"the keep region {config.keep.to_dict()} holds no points of the volume")
                drag.keep_points = pts
                with torch.no_grad():
                    drag.keep_feat0 = g.sample_features(drag.planes0, pts)[0]
            drag.setup["keep"] = key

    def _synthesis_for(self, config: EditConfig):
        """The tri-plane synthesis of the loop's gradient paths: CUDA-graph replay on a GPU (``cuda_graphs``),
        the eager network otherwise (``generator.graphs.GraphedSynthesis``; same values and gradients)."""
        if not config.cuda_graphs or not self._ws_geo.is_cuda:
            return self.generator.synthesize
        if self._graphed is None:
            from .generator.graphs import GraphedSynthesis

            # one per generator, shared by its sessions (the evaluation makes a session per edit; a capture costs
            # warm-up runs and a check)
            self._graphed = getattr(self.generator, "_graphed_synthesis", None)
            if self._graphed is None:
                self._graphed = GraphedSynthesis(self.generator)
                self.generator._graphed_synthesis = self._graphed
        return self._graphed

    def _band_for(self, config: EditConfig):
        """The session's NarrowBandGrid for this config (None when ``mesh_band`` is 0)."""
        if config.mesh_band == 0:
            return None
        key = (config.mesh_band, config.mesh_refresh)
        if self._band_key != key:
            from .generator.band import NarrowBandGrid

            self._band = NarrowBandGrid(self.generator, rings=config.mesh_band, refresh=config.mesh_refresh)
            self._band_key = key
        return self._band

    def _extract(self, ws_geo: torch.Tensor, planes: TriPlanes, *, grad: bool, band=None) -> GeneratedMesh:
        """The mesh of ``ws_geo`` (``planes`` are its tri-planes).

        The grid SDF and deformation come without gradients, from ``band`` (a NarrowBandGrid: only near the last
        surface) or from the whole grid when ``band`` is None. With
        ``grad=True`` they are re-evaluated with gradients only at the vertices of tets the surface crosses (the
        only ones marching tets reads), so the backward pass costs O(surface), not O(grid). Same mesh as
        ``generator.mesh`` (up to float rounding of the re-evaluation, and the band's stated limits)."""
        g = self.generator
        if g.sampler == "torch":
            from .ops.dmtet import marching_tets_torch as marching_tets
        else:
            from .ops.dmtet import marching_tets
        with torch.no_grad():
            if band is None:
                grid = g.grid_sdf_deformation(ws_geo.detach(), planes.geo.detach())
                sdf, deform, empty = grid.sdf[0, :, 0], grid.deformation[0], bool(grid.empty[0])
            else:
                sdf, deform, empty = band(ws_geo, planes.geo)
        if grad and not empty:
            idx = None if band is None else band.crossing_vertices(sdf)
            if idx is None:
                tets = g.tet_indices.long()
                pos = sdf[tets] > 0
                crossing = pos.any(1) & ~pos.all(1)
                idx = torch.unique(tets[crossing].reshape(-1))
            sub = g.sdf_deformation(ws_geo, g.tet_verts[idx], planes.geo)
            sdf = sdf.index_put((idx,), sub.sdf[0, :, 0])
            deform = deform.index_put((idx,), sub.deformation[0])
        tets = g.tet_indices
        if band is not None and not empty:
            tets = band.candidate_tets(sdf)  # the same mesh from the few tets the surface can cross
            tets = g.tet_indices if tets is None else tets
        with contextlib.nullcontext() if grad else torch.no_grad():
            mv, mf = marching_tets(g.tet_verts, tets, sdf, deform)
            rgb = g.rgb(self._ws_tex, mv, planes.tex)[0] if mv.shape[0] else mv.new_zeros(0, 3)
        return GeneratedMesh(mv, mf, rgb)

    def _anchor_patch(self, drag: _Drag, patch: torch.Tensor, config: EditConfig):
        """The motion patch around the drag's initial handles on its first shape: features (n P, C) and the SDF
        they decode to (n P, 1), with the first shape's latent; computed once per drag and patch."""
        key = ("anchor", config.patch_radius, config.patch_spacing)
        if drag.setup.get("anchor") != key:
            g = self.generator
            with torch.no_grad():
                q0 = (drag.handles0[:, None, :] + patch[None]).reshape(-1, 3)
                f0 = g.sample_features(drag.planes0, q0)[0]
                drag.setup["anchor_patch"] = (f0, g.sdf_from_features(drag.ws_geo0, f0[None])[0])
            drag.setup["anchor"] = key
        return drag.setup["anchor_patch"]

    def _hold_loss(self, drag: _Drag, planes_geo: torch.Tensor, ws_geo: torch.Tensor,
                   config: EditConfig) -> torch.Tensor:
        """The far-field hold (``EditConfig.hold_weight``): the ramp-weighted mean |S - S_0| over the hold lattice,
        S decoded from ``planes_geo`` with ``ws_geo`` (gradients reach both), S_0 from the drag's first shape."""
        g = self.generator
        lattice, s0, r = self._hold_setup(drag, config)
        if r.numel() == 0:
            return planes_geo.new_zeros(())
        s = g.sdf_from_features(ws_geo, g.sample_features(planes_geo, lattice))[0].reshape(s0.shape)
        return (r * (s - s0).abs().mean(1)).sum() / r.sum()

    def _hold_setup(self, drag: _Drag, config: EditConfig):
        """The far-field lattice of the hold and the metric: (lattice points, their SDF on the first shape as
        (points, lattice size), each point's ramp weight r > 0)."""
        g = self.generator
        key = ("hold", config.hold_points, config.hold_radius, config.seed, config.structure_patch_radius,
               config.structure_patch_spacing)
        if drag.setup.get("hold_key") != key:
            v0 = drag.mesh0.verts
            idx = farthest_point_sampling(v0, min(config.hold_points, v0.shape[0]),
                                          start=config.seed % max(1, v0.shape[0]))
            pts = v0[idx]
            r = _path_ramp(pts, drag.handles0, drag.targets, config.hold_radius)
            offs = lattice_offsets(config.structure_patch_radius, config.structure_patch_spacing, device=self.device)
            keep = r > 0  # points inside the radius weigh nothing: left out
            pts, r = pts[keep], r[keep]
            lattice = (pts[:, None, :] + offs[None]).reshape(-1, 3)
            with torch.no_grad():
                f0 = g.sample_features(drag.planes0, lattice)
                s0 = g.sdf_from_features(drag.ws_geo0, f0)[0].reshape(pts.shape[0], offs.shape[0])
            drag.setup["hold"] = (lattice, s0, r)
            drag.setup["hold_key"] = key
        return drag.setup["hold"]

    def _empty_setup(self, drag: _Drag, config: EditConfig):
        """The far field's empty-space points (``EditConfig.far_metric_empty``): (points (k, 3), their ramp (k,)),
        both empty when it is 0."""
        key = ("empty", config.far_metric_empty, config.far_metric_empty_points, config.hold_radius)
        if drag.setup.get("empty_key") != key:
            g = self.generator
            v0 = drag.mesh0.verts
            pts, r = v0[:0], v0.new_zeros((0,))
            if config.far_metric_empty > 0 and v0.shape[0] > 0:
                g.ensure_tet_grid()
                tv = g.tet_verts
                with torch.no_grad():
                    sdf = g.sdf(drag.ws_geo0, tv)[0, :, 0]
                ramp = _path_ramp(tv, drag.handles0, drag.targets, config.hold_radius)
                sel = (sdf < 0) & (sdf > -config.far_metric_empty) & (ramp > 0)
                idx = sel.nonzero()[:, 0]
                if idx.numel():
                    _, gap = nearest_vertices(tv[idx], v0)
                    idx = idx[gap > EMPTY_GAP]
                if idx.numel():
                    idx = idx[farthest_point_sampling(tv[idx], config.far_metric_empty_points, start=0)]
                pts, r = tv[idx], ramp[idx]
            drag.setup["empty"] = (pts, r)
            drag.setup["empty_key"] = key
        return drag.setup["empty"]

    def metric_takes_jacobian(self, config: EditConfig) -> bool:
        """Whether a run of the current drag with ``config`` takes the far-field metric's Jacobian (after its
        iteration 0): the metric on (``structure`` and ``far_metric`` > 0), a far field to take it of (a hold point
        beyond ``hold_radius`` of the drag), a run that goes past iteration 0 (``max_iters`` > 0, the handles not
        within ``stop_distance``) and no Jacobian of this drag and far field kept from an earlier run."""
        drag = self._drag
        if drag is None or config.max_iters == 0:
            return False
        config = self._metric_config(drag, config)  # the metric as the run uses it
        if not (config.structure and config.far_metric > 0):
            return False
        dist = _distances(drag)
        if dist.numel() and float(dist.max()) <= config.stop_distance:  # the run stops at iteration 0: reached
            return False
        return drag.setup.get("metric_key") != self._metric_key(config)

    def run_config(self, config: EditConfig) -> EditConfig:
        """``config`` as a run of the current drag uses it (``_metric_config``: the far-field metric off where no
        hold point lies beyond ``hold_radius`` of the drag), for what a caller says of the run: its retries
        (``retry_plan``, ``retry_message``) follow this one. ``config`` itself without a drag."""
        return config if self._drag is None else self._metric_config(self._drag, config)

    def _metric_config(self, drag: _Drag, config: EditConfig) -> EditConfig:
        """``config`` as a run of ``drag`` uses it: the far-field metric off where no hold point lies beyond
        ``hold_radius`` of the drag (no far field to filter: the metric would change nothing)."""
        if config.structure and config.far_metric > 0 and self._hold_setup(drag, config)[2].numel() == 0:
            return config.replace(far_metric=0.0)
        return config

    def far_jacobian(self, config: EditConfig | None = None, step: float = 1e-3,
                     batch: int | None = None) -> torch.Tensor:
        """J of the far-field metric (``EditConfig.far_metric``) for the current drag at the current latent:
        (lattice points x their lattice, then ``far_metric_empty``'s points, if any; optimised latent coordinates),
        the far-field SDF weighted by the square root of each point's ramp, by forward differences of ``step`` (one
        generator pass per coordinate). ``batch`` columns go in one batched pass, with an unperturbed row of their
        own as the base (so rounding that depends on the batch size cancels); a batch the device has no memory for
        is halved. None: 32 on CUDA, where a single pass is launch-bound (10 times quicker than batch 1 on an
        H200), and 1 elsewhere: on the CPU batch 4 saves a quarter, but the CPU's metric runs of the twenty-first
        session reproduce bit for bit with batch 1."""
        if self._drag is None:
            raise EditError("far_jacobian needs a drag: call set_drag first")
        if batch is not None and (isinstance(batch, bool) or not isinstance(batch, int) or batch < 1):
            raise EditError(f"far_jacobian's batch must be a positive int or None, got {batch!r}")
        return self._far_jacobian(self._drag, config or EditConfig(), step, batch=batch)

    def _far_jacobian(self, drag: _Drag, config: EditConfig, step: float = 1e-3,
                      stoppable: bool = False, batch: int | None = None) -> torch.Tensor | None:
        """J (``far_jacobian``); with ``stoppable``, None as soon as stop() has been asked for."""
        g = self.generator
        lattice, s0, r = self._hold_setup(drag, config)
        w = r.sqrt()[:, None].expand(s0.shape).reshape(-1)
        start, stop = self._rows(config)
        ws = self._ws_geo
        prefix, suffix = ws[:, :start], ws[:, stop:]
        param = ws[:, start:stop]
        if r.numel() == 0:  # no point beyond hold_radius of the drag: no far field
            return ws.new_zeros((0, param.numel()))
        empty, r_empty = self._empty_setup(drag, config)
        if empty.shape[0]:  # the empty-space rows (far_metric_empty) after the surface lattice's
            lattice = torch.cat([lattice, empty])
            w = torch.cat([w, r_empty.sqrt()])

        def far(p):  # p: (b, rows, w_dim) -> (b, far-field values)
            b = p.shape[0]
            full = torch.cat([prefix.expand(b, -1, -1), p, suffix.expand(b, -1, -1)], 1)
            return g.sdf(full, lattice).reshape(b, -1) * w

        if batch is None:
            batch = 32 if lattice.is_cuda else 1
        n = param.numel()
        cols = []
        with torch.no_grad(), _ieee_float32():
            base = far(param)[0] if batch == 1 else None
            j0 = 0
            while j0 < n:
                if stoppable and self._stop:
                    return None
                j = torch.arange(j0, min(n, j0 + batch), device=param.device)
                # a batch's own unperturbed row (row 0) is its base: rounding that depends on the batch size cancels
                q = param.reshape(1, -1).repeat(j.numel() + (base is None), 1)
                q[torch.arange(j.numel(), device=q.device) + (base is None), j] += step
                try:
                    out = far(q.reshape(-1, *param.shape[1:]))
                except torch.cuda.OutOfMemoryError:
                    if batch == 1:
                        raise
                    batch = max(1, batch // 2)  # a smaller GPU: halve the batch and take these columns again
                    torch.cuda.empty_cache()
                    continue
                d = out - base if base is not None else out[1:] - out[:1]
                cols.append((d / step).T)
                j0 += j.numel()
        return torch.cat(cols, 1) if cols else lattice.new_zeros((w.numel(), 0))

    def _metric_key(self, config: EditConfig) -> tuple:
        """What the far-field metric's Jacobian of a drag depends on besides the drag (its far field and rows)."""
        empty = (config.far_metric_empty, config.far_metric_empty_points) if config.far_metric_empty > 0 else None
        return ("metric", config.hold_points, config.hold_radius, config.seed, config.structure_patch_radius,
                config.structure_patch_spacing, self._rows(config), empty)

    def _far_metric(self, drag: _Drag, config: EditConfig) -> torch.Tensor | None:
        """The far-field metric's gradient filter ``e (J^T J / m + e I)^-1`` (``EditConfig.far_metric``). J is
        taken once per drag (and far field: hold points, radius, rows), at the start of the first run that uses the
        metric (for a new drag, its first shape), after its iteration 0; another ``far_metric`` only changes ``e``. None
        where no hold point lies beyond ``hold_radius`` (or J is 0); ``_STOPPED`` when stop() ended J part-way."""
        key = self._metric_key(config)
        if drag.setup.get("metric_key") != key:
            J = self._far_jacobian(drag, config, stoppable=True)
            if J is None:
                return _STOPPED
            J = J.double()
            eig = None
            if J.shape[0] > 0 and J.shape[1] > 0:
                lam, vec = torch.linalg.eigh(J.T @ J / J.shape[0])
                eig = (lam.clamp_min(0.0), vec)
            drag.setup["metric_eig"] = eig
            drag.setup["metric_key"] = key
            drag.setup.pop("metric_filter", None)
        eig = drag.setup["metric_eig"]
        cached = drag.setup.get("metric_filter")
        if cached is None or cached[0] != config.far_metric:
            filt = None
            if eig is not None:
                lam, vec = eig
                e = config.far_metric * float(lam.mean())
                if e > 0:
                    filt = ((vec * (e / (lam + e))) @ vec.T).to(self._ws_geo.dtype)
            drag.setup["metric_filter"] = cached = (config.far_metric, filt)
        return cached[1]

    def _keep_loss(self, drag: _Drag, planes_geo: torch.Tensor) -> torch.Tensor:
        f = self.generator.sample_features(planes_geo, drag.keep_points)[0]
        return (f - drag.keep_feat0).abs().mean()

    def _views(self, mesh: GeneratedMesh, config: EditConfig, mvp: torch.Tensor) -> torch.Tensor:
        """(n_views, 3, R, R) renders in [0, 1] on a white background, row 0 at the top."""
        from .ops import render

        if mesh.faces.shape[0] == 0:
            return torch.ones(mvp.shape[0], 3, config.view_resolution, config.view_resolution, device=self.device)
        colors = ((mesh.rgb + 1.0) * 0.5).clamp(0.0, 1.0)
        rgba = render(mesh.verts, mesh.faces.to(torch.int32), colors, mvp,
                      (config.view_resolution, config.view_resolution))
        img = rgba[..., :3] + (1.0 - rgba[..., 3:4])  # premultiplied over white
        return img.flip(1).permute(0, 3, 1, 2).contiguous()

    def _semantic_loss(self, drag: _Drag, mesh: GeneratedMesh, config: EditConfig, encoder) -> torch.Tensor:
        with self._phase("render"):
            views = self._views(mesh, config, drag.setup["mvp"])
        with self._phase("encoder"):
            emb = self._graphed_encoder(encoder, config)(views)
        cos = torch.nn.functional.cosine_similarity(emb, drag.emb0, dim=-1)
        return (1.0 - cos).sum()

    def _graphed_encoder(self, encoder, config: EditConfig):
        """The encoder with forward and backward replayed from CUDA graphs (``tow3d_warp.graphs.GraphedModule``)
        when it is a frozen torch module on CUDA and ``cuda_graphs`` is on; else the encoder itself."""
        if not (config.cuda_graphs and self._ws_geo.is_cuda and isinstance(encoder, torch.nn.Module)):
            return encoder
        from .graphs import graphed_module

        return graphed_module(encoder, "image encoder")

    def _track_structure(self, drag: _Drag, mesh: GeneratedMesh, config: EditConfig) -> torch.Tensor:
        """ARAP tracking of the structure graph on ``mesh`` with the tracked handles as constraints. The ARAP
        system is factored once per drag (``ops.ArapSolver``); on CUDA with ``cuda_graphs`` its solve is replayed
        from a CUDA graph (``tow3d_warp.graphs``)."""
        n_h = drag.handles.shape[0]
        nodes0 = drag.structure0
        m = nodes0.shape[0] - n_h
        cur = drag.structure.clone()
        cur[m:] = drag.handles
        if mesh.verts.shape[0] == 0:
            return cur
        for _ in range(max(1, config.arap_rounds)):
            near, _ = nearest_vertices(cur[:m], mesh.verts)
            anchors = cur.clone()
            anchors[:m] = mesh.verts[near]
            if config.arap_iterations == 0 or config.data_weight == 0 and n_h == 0:
                cur = anchors
                continue
            cur = self._structure_solver(drag, config)(drag.handles, anchors, cur)
        return cur

    def _structure_solver(self, drag: _Drag, config: EditConfig):
        """``solve(handles, anchors, init)`` of this drag's ARAP system, made on first use."""
        key = ("arap", drag.setup.get("structure"), config.data_weight, config.arap_iterations, config.cuda_graphs)
        if drag.setup.get("arap_key") != key:
            from .graphs import CapturedCall
            from .ops import ArapSolver

            n_h = drag.handles.shape[0]
            n = drag.structure0.shape[0]
            weights = torch.full((n,), float(config.data_weight), device=self.device)
            weights[n - n_h:] = 0.0
            solver = ArapSolver(drag.structure0, drag.graph, None, torch.arange(n - n_h, n, device=self.device),
                                anchor_weights=weights)
            iterations = config.arap_iterations

            def solve(handles, anchors, init):
                return solver.solve(handles, anchors, init=init, iterations=iterations, tol=0.0)

            drag.setup["arap"] = CapturedCall(solve, "structure ARAP solve", enabled=config.cuda_graphs)
            drag.setup["arap_key"] = key
        return drag.setup["arap"]

    def _structure_loss(self, drag: _Drag, planes_geo: torch.Tensor, config: EditConfig) -> torch.Tensor:
        offs = drag.setup["structure_offsets"]
        n_h = drag.handles.shape[0]
        s = drag.structure[:-n_h].detach()
        pts = (s[:, None, :] + offs[None]).reshape(-1, 3)
        pf = self.generator.sample_features(planes_geo, pts)[0].reshape(s.shape[0], offs.shape[0], -1)
        per_point = (pf - drag.pf0).abs().mean((1, 2))
        w = drag.setup.get("structure_weights")
        if w is None:
            return per_point.mean()
        return (w * per_point).sum() / w.sum().clamp_min(1e-12)

    def _track_handles(self, drag: _Drag, ws_geo: torch.Tensor, planes_geo: torch.Tensor,
                       config: EditConfig) -> torch.Tensor:
        """Point tracking, all handles at once and without a host synchronisation: three lattice levels (the
        coarse window of radius ``search_radius``, then 4x and 16x finer 9^3 lattices around the best point),
        each keeping the candidate nearest to the handle's initial feature (or, with ``track_patch_radius``, its
        feature patch) in L1 among those with |sdf| <=
        ``surface_band`` (all candidates when none is that near); then ``track_project`` Newton steps onto the
        surface. On CUDA with ``cuda_graphs`` it is replayed from a CUDA graph (``tow3d_warp.graphs``). Sets
        ``drag.off_surface``: with ``track_project`` > 0, the Newton estimate |sdf - level| / |grad| (at most 1) of
        the tracked point's remaining distance to the level set; 0 without the projection."""
        g = self.generator
        key = ("track", config.search_radius, config.search_step, config.surface_band, config.track_project,
               config.track_patch_radius, config.track_patch_spacing, config.cuda_graphs, g.sampler,
               g.tet_verts.data_ptr())  # the grid's bounds are read by the graph
        fn = self._steps.get(key)
        if fn is None:
            from .graphs import CapturedCall

            lo, hi = self.bounds()
            coarse = lattice_offsets(max(1, int(round(config.search_radius / config.search_step))),
                                     config.search_step, device=self.device)
            coarse = coarse[coarse.norm(dim=1) <= config.search_radius + 1e-9]
            levels = (coarse, lattice_offsets(4, config.search_step / 4, device=self.device),
                      lattice_offsets(4, config.search_step / 16, device=self.device))

            poffs = lattice_offsets(config.track_patch_radius, config.track_patch_spacing, device=self.device)

            def track(handles, ws, planes, feat0, sdf0):
                return self._track_fn(handles, ws, planes, feat0, sdf0, levels, poffs, lo, hi, config)

            fn = CapturedCall(track, "handle tracking", enabled=config.cuda_graphs)
            self._steps[key] = fn
        pkey = ("track_patch", config.track_patch_radius, config.track_patch_spacing)
        if drag.setup.get("track_patch") != pkey:  # the initial handles' descriptors: (n, P, C), P = 1 or (2r+1)^3
            poffs = lattice_offsets(config.track_patch_radius, config.track_patch_spacing, device=self.device)
            with torch.no_grad():
                lo, hi = self.bounds()
                pts = (drag.handles0[:, None, :] + poffs[None]).reshape(-1, 3).clamp(lo, hi)  # as the candidates'
                drag.setup["track_feat0"] = g.sample_features(drag.planes0, pts)[0].reshape(
                    drag.handles0.shape[0], poffs.shape[0], -1)
            drag.setup["track_patch"] = pkey
        out = fn(drag.handles, ws_geo, planes_geo, drag.setup["track_feat0"], drag.sdf0)  # (n, 4): point, gap
        drag.off_surface = out[:, 3]
        return out[:, :3]

    def _track_fn(self, handles, ws_geo, planes_geo, feat0, sdf0, levels, poffs, lo, hi, config) -> torch.Tensor:
        g = self.generator
        p = handles.clone()
        n = p.shape[0]
        rows = torch.arange(n, device=p.device)
        P = poffs.shape[0]
        for offs in levels:
            K = offs.shape[0]
            cand = (p[:, None, :] + offs[None]).clamp(lo, hi)  # (n, K, 3)
            flat = (cand[:, :, None, :] + poffs[None, None]).reshape(-1, 3).clamp(lo, hi)  # (n K P, 3), centre first
            feat = g.sample_features(planes_geo, flat)[0].reshape(n, K, P, -1)
            score = (feat - feat0[:, None, :, :]).abs().sum((-1, -2))
            sdf = g.sdf_from_features(ws_geo, feat[:, :, 0].reshape(1, n * K, -1))[0, :, 0].reshape(n, K)
            near = sdf.abs() <= config.surface_band
            near = near | ~near.any(1, keepdim=True)  # no candidate near the surface: all of them
            score = torch.where(near, score, torch.full_like(score, math.inf))
            best = score.argmin(1)
            p = cand[rows, best]
        for _ in range(config.track_project):
            p = self._project_to_level(ws_geo, planes_geo, p, sdf0, config.surface_band)[0].clamp(lo, hi)
        # what is left: the Newton estimate of the distance to the level set at the final point (large where the
        # gradient vanishes, e.g. on the ridge of a thin part that no longer reaches the level)
        gap = (self._project_to_level(ws_geo, planes_geo, p, sdf0, 0.0)[1] if config.track_project > 0
               else torch.zeros_like(p[:, 0]))
        return torch.cat([p, gap[:, None]], 1)

    def _project_to_level(self, ws_geo: torch.Tensor, planes_geo: torch.Tensor, p: torch.Tensor,
                          level: torch.Tensor, max_step: float) -> tuple[torch.Tensor, torch.Tensor]:
        """One Newton step of each point p_i toward the SDF level set sdf = level_i, ``p - (sdf(p) - level) grad /
        |grad|^2``, no longer than ``max_step`` (points where the gradient vanishes stay). Returns the points and
        (n,) the part of the Newton step's length that the cap cut off (0 for a full step; up to 1 where the
        gradient vanishes off the level set: no surface there, e.g. a thin part that disappeared; with
        ``max_step`` 0, the whole Newton estimate of the distance to the level set). The level is the handle's SDF
        value on the drag's first shape: the mesh differs from the SDF's zero set by the grid deformation (about
        1e-3 here), and holding that offset keeps an unchanged shape's handle exactly where it is."""
        with torch.enable_grad():
            x = p.detach().clone().requires_grad_(True)
            sdf = self.generator.sdf(ws_geo.detach(), x, planes_geo.detach())[0, :, 0]
            (grad,) = torch.autograd.grad(sdf.sum(), x)
        g2 = (grad * grad).sum(1, keepdim=True)
        step = -(sdf.detach() - level)[:, None] * grad / g2.clamp_min(1e-12)
        norm = step.norm(dim=1, keepdim=True)
        step = torch.where(g2 > 1e-12, step * (max_step / norm.clamp_min(1e-12)).clamp(max=1.0), torch.zeros_like(step))
        wanted = (sdf.detach() - level).abs() / g2[:, 0].sqrt().clamp_min(1e-6)
        return p + step, (wanted - step.norm(dim=1)).clamp(0.0, 1.0)


class ScalarAdam:
    """Adam with one second moment for the whole tensor (the mean of the squared gradient's entries) instead of one
    per coordinate, so a step is the bias-corrected first moment scaled by one number: it keeps the direction of the
    gradient it is given (per-coordinate Adam's first step is lr sign(g), whatever g's direction). The far-field
    metric's optimiser (``EditConfig.far_metric``); the interface of ``torch.optim.Adam`` that the loop uses
    (``param_groups[0]["lr"]``, ``zero_grad``, ``step``)."""

    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        params = list(params)
        if len(params) != 1:
            raise ValueError(f"ScalarAdam optimises one tensor, got {len(params)}")
        self.param = params[0]
        self.param_groups = [{"params": params, "lr": lr}]
        self.betas, self.eps, self.t = betas, eps, 0
        self.m = torch.zeros_like(self.param)
        self.v = self.param.new_zeros(())

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.param.grad = None

    @torch.no_grad()
    def step(self) -> None:
        g = self.param.grad
        if g is None:
            return
        b1, b2 = self.betas
        self.t += 1
        self.m.mul_(b1).add_(g, alpha=1.0 - b1)
        self.v.mul_(b2).add_(g.pow(2).mean(), alpha=1.0 - b2)
        m_hat = self.m / (1.0 - b1 ** self.t)
        v_hat = self.v / (1.0 - b2 ** self.t)
        self.param.sub_(self.param_groups[0]["lr"] * m_hat / (v_hat.sqrt() + self.eps))


def retry_configs(config: EditConfig) -> list[EditConfig]:
    """The attempts that follow a run that hits ``max_iters`` (``EditConfig.hold_retry``), in order: with the
    far-field metric on and ``retry_metric`` above ``far_metric``, first the same terms with the metric weakened to
    ``retry_metric``; then, with both the far-field hold and the metric on, the hold alone; then neither. Empty when
    the config does not retry (``EditConfig.hold_retries``)."""
    if not config.hold_retries:
        return []
    steps = []
    if config.far_metric > 0 and config.retry_metric > config.far_metric:
        steps.append(config.replace(far_metric=config.retry_metric))
    if config.hold_weight > 0 and config.far_metric > 0:
        steps.append(config.replace(far_metric=0.0))
    steps.append(config.replace(hold_weight=0.0, far_metric=0.0))
    return steps


def retry_plan(config: EditConfig) -> str:
    """The retries of ``config`` in words, for messages: "with the far-field metric weakened, then without it, then
    without either", "without the far-field metric, then without either", "without the far-field hold", ... (""
    when it does not retry)."""
    words, before = [], config
    for after in retry_configs(config):
        if after.far_metric > before.far_metric:
            words.append("with the far-field metric weakened")
        elif after.hold_weight > 0:
            words.append("without the far-field metric" if not words else "then without it")
        elif not words:
            words.append(f"without the {config.far_field_terms}")
        else:
            words.append("then without either" if config.hold_weight > 0 and config.far_metric > 0
                         else "then without it")
        before = after
    return ", ".join(words)


def retry_message(config: EditConfig, n: int, where: str = "the first shape") -> str:
    """The message for the n-th retry (1, 2, ...) of a run with ``config``: what kept the drag from its targets and
    what the next attempt starts with, e.g. "the far-field hold kept the drag from its targets in 200 iterations:
    starting again from the first shape without it"."""
    steps = retry_configs(config)
    if not 1 <= n <= len(steps):
        raise ValueError(f"a run with this config retries {len(steps)} time(s), not {n}")
    before, after = (config if n == 1 else steps[n - 2]), steps[n - 1]
    head = f"the {before.far_field_terms} kept the drag from its targets in {config.max_iters} iterations: starting " \
           f"again from {where}"
    if after.far_metric > before.far_metric:
        return f"{head}, with the far-field metric weakened ({before.far_metric:g} to {after.far_metric:g})"
    dropped = [w for w, a, b in (("hold", before.hold_weight, after.hold_weight),
                                 ("metric", before.far_metric, after.far_metric)) if a > 0 and b == 0]
    if after.hold_weight == after.far_metric == 0:  # everything that was on
        without = "it" if len(dropped) == 1 else "them"
    else:
        without = f"the far-field {' and '.join(dropped)}"
    if after.hold_weight > 0:
        without += " (the hold alone)"
    return f"{head} without {without}"


def continue_message(config: EditConfig) -> str:
    """The message for the continuation of ``EditConfig.retry_continue``, e.g. "the far-field hold and metric kept
    the drag from its targets in 200 iterations: going on from here without them for up to 60 iterations"."""
    terms = config.far_field_terms
    them = "them" if " and " in terms else "it"
    return (f"the {terms} kept the drag from its targets in {config.max_iters} iterations: going on from here "
            f"without {them} for up to {config.retry_continue} iterations")


def balanced_gradient(terms, param: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
    """The shove step's gradient with ``EditConfig.shove_balance`` = "norm": for weighted terms ``[(w_i, L_i)]``,
    ``sum_i w_i s g_i / |g_i|`` with ``g_i`` = dL_i/dparam and ``s`` the mean of the |g_i|, plus the gradient of
    ``extra`` (the keep term, not balanced). Each term thus pulls with the same strength whatever its scale (with
    the default models the semantic term's gradient is 100-500 times the structure term's, docs/METHOD.md); a term
    whose gradient is below 1e-6 of the largest one adds nothing (rather than its amplified rounding)."""
    grads = []
    for k, (_, loss) in enumerate(terms):
        if not (isinstance(loss, torch.Tensor) and loss.requires_grad):  # e.g. a constant on an empty mesh
            grads.append(torch.zeros_like(param))
            continue
        last = k == len(terms) - 1 and extra is None
        g, = torch.autograd.grad(loss, param, retain_graph=not last, allow_unused=True)
        # a clone: a CUDA-graph replay of the synthesis reuses its gradient buffer in the next backward
        grads.append(torch.zeros_like(param) if g is None else g.clone())
    norms = torch.stack([g.norm() for g in grads])
    live = norms > 1e-6 * norms.max()
    scale = (norms * live).sum() / live.sum().clamp_min(1)  # the mean over the terms that pull at all
    coef = torch.where(live, scale / norms.clamp_min(torch.finfo(norms.dtype).tiny), torch.zeros_like(norms))
    out = sum(w * c * g for (w, _), c, g in zip(terms, coef, grads))
    if extra is not None and extra.requires_grad:
        g, = torch.autograd.grad(extra, param, allow_unused=True)
        if g is not None:
            out = out + g
    return out


def boosted_lr(lr: float, history, it: int, config: EditConfig) -> float:
    """The drag step's learning rate after iteration ``it`` of a run (``EditConfig.lr_boost``).

    ``history[k]`` is the largest handle-target distance after iteration k of this run (k = 0: before the first
    step), so ``history[it]`` is the current one. On every ``boost_window``-th iteration, the pace over the
    window, (history[it - w] - history[it]) / w, is projected over the iterations left to the horizon
    (``max(boost_horizon - it, w)``); if that covers less than ``boost_margin`` times the distance still to go
    (to ``stop_distance``), the rate is multiplied by ``lr_boost`` and capped at ``lr_max``. Otherwise, and between
    checks, it is returned unchanged."""
    if config.lr_boost <= 1 or lr >= config.lr_max or not pace_short(history, it, config):
        return lr
    return min(lr * config.lr_boost, config.lr_max)


def pace_short(history, it: int, config: EditConfig) -> bool:
    """Whether the pace check after iteration ``it`` finds the drag too slow: on every ``boost_window``-th
    iteration, the pace over the window projected to the horizon covers less than ``boost_margin`` times the
    distance still to go (``boosted_lr``'s test, whatever the rate). False between checks."""
    w = config.boost_window
    if it < w or it % w != 0:
        return False
    pace = (history[it - w] - history[it]) / w
    to_go = history[it] - config.stop_distance
    return to_go > 0 and pace * max(config.boost_horizon - it, w) < config.boost_margin * to_go


def _distances(drag: _Drag) -> torch.Tensor:
    """(n,) the distances a state reports: |tracked handle - target| plus the handle's gap to the surface."""
    d = (drag.handles - drag.targets).norm(dim=1)
    return d if drag.off_surface is None else d + drag.off_surface


def path_distance(points: torch.Tensor, starts: torch.Tensor, ends: torch.Tensor) -> torch.Tensor:
    """(m,) distance of each of ``points`` (m, 3) to the nearest drag path (the segments start -> end, (n, 3))."""
    ab = ends - starts  # (n, 3)
    ap = points[:, None, :] - starts[None]  # (m, n, 3)
    t = ((ap * ab[None]).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)[None]).clamp(0.0, 1.0)
    return (ap - t[..., None] * ab[None]).norm(dim=-1).min(1).values


_IEEE_LOCK = threading.Lock()
_IEEE_DEPTH = 0
_IEEE_SAVED: tuple = ()


@contextlib.contextmanager
def _ieee_float32():
    """Full float32 in cuDNN's convolutions and in matmuls (no TF32) inside, as before outside. TF32 keeps 10 bits of
    mantissa: a forward difference of 1e-3 on the SDF is then rounding. On an H200 (twenty-second session) J with
    TF32 was 108 % of autograd's J^T u away from it, without 1.8-2.6 % (the CPU's: 1.8 %)."""
    global _IEEE_DEPTH, _IEEE_SAVED
    with _IEEE_LOCK:  # nested or concurrent uses: the first one in saves the settings, the last one out restores them
        if _IEEE_DEPTH == 0:
            _IEEE_SAVED = (torch.backends.cudnn.allow_tf32, torch.get_float32_matmul_precision())
            torch.backends.cudnn.allow_tf32 = False
            torch.set_float32_matmul_precision("highest")
        _IEEE_DEPTH += 1
    try:
        yield
    finally:
        with _IEEE_LOCK:
            _IEEE_DEPTH -= 1
            if _IEEE_DEPTH == 0:
                torch.backends.cudnn.allow_tf32 = _IEEE_SAVED[0]
                torch.set_float32_matmul_precision(_IEEE_SAVED[1])


def _path_ramp(points: torch.Tensor, starts: torch.Tensor, ends: torch.Tensor, radius: float) -> torch.Tensor:
    """(m,) ramp of ``points`` by their distance d to the nearest drag path (segments start -> end): 0 for
    d <= radius, rising linearly to 1 at 2 radius (``radius`` > 0)."""
    return ((path_distance(points, starts, ends) - radius) / radius).clamp(0.0, 1.0)


def _path_falloff(points: torch.Tensor, starts: torch.Tensor, ends: torch.Tensor, radius: float):
    """(m,) weights of ``points`` by their distance d to the nearest drag path (segments start -> end): 0 for
    d <= radius, rising linearly to 1 at 2 radius. None when ``radius`` is 0 (every point weighs 1)."""
    if radius <= 0:
        return None
    w = _path_ramp(points, starts, ends, radius)
    if not bool((w > 0).any()):
        raise EditError(f"EditConfig.structure_free_radius {radius:g} frees every structure point (the drag path "
                        f"is within {radius:g} of all of them): use a smaller radius")
    return w


def _fmt(v: torch.Tensor) -> str:
    return "(" + ", ".join(f"{float(x):.4f}" for x in v) + ")"
