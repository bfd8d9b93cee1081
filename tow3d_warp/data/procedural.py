"""Seeded, unlimited parametric families of chairs, tables and cars with analytic signed distances and colours.

    from tow3d_warp.data.procedural import make_shape, sample_params, ProceduralShape, edit_shape
    shape = make_shape("chair", 3)                      # == ProceduralShape("chair", sample_params("chair", 3))
    s = shape.sdf(points)                               # (N,), > 0 INSIDE, follows points' device and dtype
    rgb = shape.color(points)                           # (N, 3) in [0, 1], colour of the nearest part
    data = shape.sample(200_000, 50_000, generator=g)   # SDFSamples: near-surface then uniform points
    mesh = shape.mesh(64)                               # trimesh.Trimesh with vertex colours (project's DMTet)
    edit = edit_shape(shape, "back_height", 0.38)       # handle -> target drag task with ground truth

World space (README): the unit cube ``[-0.5, 0.5]^3``, y up, the front faces +z; every shape of every parameter
set that :func:`sample_params` can return lies inside the cube of half-extent 0.45 (``HALF_EXTENT``). Shapes are
NOT re-centred per instance: each family stands on a fixed floor (``FLOOR``: chair -0.44, table -0.35, car -0.17),
centred in x and z, so that changing one parameter moves only the parts it should (a taller chair back does not
shift the seat), which is what makes a parameter change a drag task with a known answer.

Signed distance. Every part is an exact Euclidean SDF primitive (rounded box, rounded capped cylinder, torus,
capsule, rounded extruded polygon; rotations and translations are isometries). Parts are combined by union
``sdf = max_i sdf_i`` (inside-positive; i.e. ``-min_i d_i`` of the standard outside-positive distances): exact
outside and on the surface, and inside a lower bound of the distance to the boundary (never larger than the
truth). A few parts use a subtraction (car wheel arches) or an intersection (car greenhouse tumblehome),
``max(d, -d_cut)`` / ``max(d1, d2)``, which are 1-Lipschitz bounds rather than exact distances near the cut. So
``|sdf(a) - sdf(b)| <= |a - b|`` everywhere, and the zero set is exact. All shapes are mirror-symmetric in x; the
parts are stored for ``x >= 0`` only and evaluated at ``(|x|, y, z)``, which is exact for a union of mirrored pairs.

Colour. ``color(p)`` is the colour of the part attaining the union (the argmin of the standard distances): for
points outside or on the surface that is the part whose surface is nearest; inside it is the part containing
the point most deeply (so hidden internal faces, e.g. a leg top buried in the seat, never colour a point). A
part may have horizontal colour bands (car roof above the glass) and a family may add colour-only "decals"
(head/tail lights, grille, B-pillar): boxes that recolour the surface inside them and do not change the SDF.

Parameters are a frozen dataclass per family (``ChairParams``, ``TableParams``, ``CarParams``) with
``to_dict`` / ``from_dict`` (JSON round-trip) and ``with_changes(**kw)``; :data:`PARAM_RANGES` documents the
ranges :func:`sample_params` draws from (a few are further limited by the others so that the parts fit together;
see each ``_sample_*``). :data:`EDITABLE` lists the parameters an evaluation may change; :func:`handle_point`
gives a surface point on the part such a parameter moves, as a function of the parameters, so the target of an
edit is the same point evaluated with the new parameters (:func:`edit_shape`).

Speed. Evaluation is points-last (``(K, ..., N)`` temporaries) in chunks of 8192 points, one matrix product for
all local frames; 100k points take about 5-15 ms (chairs, tables) and 40 ms (cars) on one CPU thread, SDF and
colour together about 1.5x that. It is many small ops: on a loaded, shared CPU ``torch.set_num_threads(1)`` is
much faster than intra-op threads waiting for each other.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from . import SDFSamples

CATEGORIES = ("chair", "table", "car")
HALF_EXTENT = 0.45
FLOOR = {"chair": -0.44, "table": -0.35, "car": -0.17}

Color = tuple  # (r, g, b) floats in [0, 1]


def _check_category(category) -> str:
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; choose from {', '.join(CATEGORIES)}")
    return category


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return int(seed)


# ================================================================================================================
# parameters


class _Params:
    """Shared behaviour of the frozen parameter dataclasses: type normalisation, validation, JSON, edits."""

    category: ClassVar[str]

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kind = str(f.type)
            if kind == "bool":
                if not isinstance(v, (bool, np.bool_)):
                    raise TypeError(f"{type(self).__name__}.{f.name} must be a bool, got {type(v).__name__}")
                v = bool(v)
            elif kind == "int":
                if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                    raise TypeError(f"{type(self).__name__}.{f.name} must be an int, got {type(v).__name__}")
                v = int(v)
            elif kind == "str":
                choices = PARAM_RANGES[self.category][f.name]
                if v not in choices:
                    raise ValueError(f"{type(self).__name__}.{f.name} must be one of {choices}, got {v!r}")
            elif kind == "Color":
                c = tuple(float(x) for x in v)
                if len(c) != 3 or not all(0.0 <= x <= 1.0 for x in c):
                    raise ValueError(f"{type(self).__name__}.{f.name} must be 3 floats in [0, 1], got {v!r}")
                v = c
            else:  # float
                if isinstance(v, bool) or not isinstance(v, numbers.Real):
                    raise TypeError(f"{type(self).__name__}.{f.name} must be a float, got {type(v).__name__}")
                v = float(v)
                if not math.isfinite(v):
                    raise ValueError(f"{type(self).__name__}.{f.name} must be finite, got {v}")
                if f.name not in _SIGNED and v <= 0.0 and not (f.name in _NONNEG and v == 0.0):
                    raise ValueError(f"{type(self).__name__}.{f.name} must be > 0, got {v}")
            object.__setattr__(self, f.name, v)

    def to_dict(self) -> dict:
        """Plain JSON types (colours as lists)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict):
        names = {f.name for f in dataclasses.fields(cls)}
        unknown, missing = sorted(set(d) - names), sorted(names - set(d))
        if unknown or missing:
            raise ValueError(f"{cls.__name__}.from_dict: unknown keys {unknown}, missing keys {missing}")
        return cls(**d)

    def with_changes(self, **changes):
        """A copy with some fields replaced (``dataclasses.replace``), validated again."""
        names = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(changes) - names)
        if bad:
            raise TypeError(f"{type(self).__name__} has no parameter(s) {bad}")
        return dataclasses.replace(self, **changes)


_SIGNED = {"cabin_offset"}  # may be negative
_NONNEG = {"back_tilt", "leg_splay", "leg_inset"}  # may be zero


@dataclass(frozen=True)
class ChairParams(_Params):
    """A chair standing on y = -0.44, seat centred at x = z = 0, back at -z. Lengths in world units, angles in
    radians. ``back_height`` is the length of the back above the seat top along its tilted axis; ``leg_length``
    is floor to seat bottom; ``leg_splay`` the outward horizontal offset of each foot (in x and in z)."""

    category: ClassVar[str] = "chair"
    seat_width: float
    seat_depth: float
    seat_thickness: float
    leg_length: float
    leg_thickness: float
    leg_inset: float
    leg_splay: float
    round_legs: bool
    has_stretchers: bool
    back_height: float
    back_thickness: float
    back_tilt: float
    back_width_ratio: float
    back_style: str
    n_slats: int
    has_arms: bool
    arm_height: float
    seat_color: Color
    back_color: Color
    leg_color: Color
    arm_color: Color


@dataclass(frozen=True)
class TableParams(_Params):
    """A table standing on y = -0.35. ``height`` is floor to top surface. A round top is a disc of diameter
    ``top_width`` (``top_depth`` is then kept equal to it and ignored). Without ``pedestal`` it has 4 legs
    (optional apron under a rectangular top); with it a central column on a disc or cross base, or, for long
    rectangular tops (width / depth >= 1.45), two trestle columns."""

    category: ClassVar[str] = "table"
    top_width: float
    top_depth: float
    top_thickness: float
    height: float
    round_top: bool
    pedestal: bool
    leg_thickness: float
    leg_inset: float
    leg_splay: float
    round_legs: bool
    has_apron: bool
    apron_height: float
    column_radius: float
    base_radius: float
    base_thickness: float
    base_style: str
    top_color: Color
    leg_color: Color


@dataclass(frozen=True)
class CarParams(_Params):
    """A car on the ground y = -0.17, length along z (front +z), width along x. ``body_height`` is the lower body
    (bottom at ``ground_clearance`` to the belt line), ``roof_height`` the greenhouse above the belt line;
    ``cabin_length`` is the greenhouse's base length and ``cabin_offset`` the z of its centre; ``roof_ratio`` the
    roof's share of the cabin length and ``windshield_ratio`` the front's share of the slopes."""

    category: ClassVar[str] = "car"
    length: float
    width: float
    body_height: float
    ground_clearance: float
    body_rounding: float
    hood_drop: float
    roof_height: float
    cabin_length: float
    cabin_offset: float
    roof_ratio: float
    windshield_ratio: float
    cabin_width_ratio: float
    tumblehome: float
    cabin_rounding: float
    wheel_radius: float
    wheel_width: float
    front_overhang: float
    rear_overhang: float
    has_spoiler: bool
    has_bumpers: bool
    paint_color: Color
    glass_color: Color
    tyre_color: Color
    rim_color: Color
    trim_color: Color


_PARAM_CLASSES = {"chair": ChairParams, "table": TableParams, "car": CarParams}

#: Ranges :func:`sample_params` draws from: ``(lo, hi)`` for floats and ints (inclusive), a tuple of choices for
#: strings; bools and colours are drawn from the family's styles. Dependent limits are applied on top (the
#: ``_sample_*`` docstrings say which), so every sample is a subset of these boxes.
PARAM_RANGES: dict[str, dict[str, tuple]] = {
    "chair": {
        "seat_width": (0.36, 0.52),
        "seat_depth": (0.34, 0.48),
        "seat_thickness": (0.025, 0.06),
        "leg_length": (0.26, 0.40),
        "leg_thickness": (0.024, 0.045),
        "leg_inset": (0.005, 0.03),
        "leg_splay": (0.0, 0.05),
        "back_height": (0.22, 0.40),
        "back_thickness": (0.022, 0.04),
        "back_tilt": (0.0, 0.25),
        "back_width_ratio": (0.85, 1.0),
        "back_style": ("solid", "slats", "ladder"),
        "n_slats": (2, 5),
        "arm_height": (0.14, 0.22),
    },
    "table": {
        "top_width": (0.56, 0.88),
        "top_depth": (0.40, 0.88),
        "top_thickness": (0.02, 0.05),
        "height": (0.38, 0.68),
        "leg_thickness": (0.025, 0.05),
        "leg_inset": (0.01, 0.06),
        "leg_splay": (0.0, 0.04),
        "apron_height": (0.03, 0.07),
        "column_radius": (0.025, 0.05),
        "base_radius": (0.12, 0.26),
        "base_thickness": (0.02, 0.035),
        "base_style": ("disc", "cross"),
    },
    "car": {
        "length": (0.72, 0.88),
        "width": (0.32, 0.40),
        "body_height": (0.12, 0.18),
        "ground_clearance": (0.022, 0.04),
        "body_rounding": (0.015, 0.035),
        "hood_drop": (0.01, 0.035),
        "roof_height": (0.07, 0.12),
        "cabin_length": (0.30, 0.51),
        "cabin_offset": (-0.16, 0.04),
        "roof_ratio": (0.45, 0.72),
        "windshield_ratio": (0.5, 0.85),
        "cabin_width_ratio": (0.80, 0.92),
        "tumblehome": (0.008, 0.025),
        "cabin_rounding": (0.01, 0.018),
        "wheel_radius": (0.052, 0.075),
        "wheel_width": (0.035, 0.055),
        "front_overhang": (0.11, 0.16),
        "rear_overhang": (0.11, 0.17),
    },
}

#: Parameters an evaluation may change to make an "intended edit" (one parameter at a time).
EDITABLE: dict[str, tuple[str, ...]] = {
    "chair": ("back_height", "leg_length", "seat_width", "back_tilt"),
    "table": ("top_width", "height"),
    "car": ("roof_height", "length", "body_height"),
}

# ---------------------------------------------------------------------------------------------------------------
# palettes

_WOODS = [(0.76, 0.60, 0.42), (0.58, 0.38, 0.22), (0.36, 0.22, 0.12), (0.60, 0.30, 0.18), (0.86, 0.75, 0.58),
          (0.26, 0.17, 0.11)]
_FABRICS = [(0.55, 0.55, 0.57), (0.20, 0.30, 0.50), (0.62, 0.15, 0.15), (0.78, 0.70, 0.56), (0.25, 0.45, 0.30),
            (0.12, 0.12, 0.13), (0.45, 0.28, 0.18), (0.85, 0.58, 0.20)]
_PLASTICS = [(0.92, 0.92, 0.90), (0.10, 0.10, 0.10), (0.85, 0.25, 0.20), (0.20, 0.50, 0.75), (0.95, 0.75, 0.20),
             (0.50, 0.72, 0.58)]
_METALS = [(0.75, 0.76, 0.78), (0.15, 0.15, 0.16), (0.45, 0.46, 0.48)]
_STONES = [(0.93, 0.93, 0.91), (0.12, 0.12, 0.12), (0.80, 0.78, 0.74)]
_PAINTS = [(0.75, 0.08, 0.08), (0.08, 0.20, 0.55), (0.92, 0.92, 0.92), (0.70, 0.72, 0.74), (0.06, 0.06, 0.07),
           (0.95, 0.78, 0.10), (0.10, 0.40, 0.20), (0.95, 0.45, 0.10), (0.35, 0.37, 0.40), (0.45, 0.10, 0.15)]
_HEADLIGHT = (0.95, 0.95, 0.85)
_TAILLIGHT = (0.80, 0.05, 0.05)


def _pick(rng, palette, jitter: float = 0.05) -> tuple:
    """A palette colour with seeded variation: a common brightness factor and a small per-channel tint."""
    base = np.asarray(palette[int(rng.integers(len(palette)))])
    c = base * (1.0 + rng.normal(0.0, jitter)) + rng.normal(0.0, jitter * 0.4, 3)
    return tuple(float(x) for x in np.clip(c, 0.0, 1.0))


def _u(rng, lo, hi) -> float:
    return float(rng.uniform(lo, hi))


# ---------------------------------------------------------------------------------------------------------------
# sampling


def _sample_chair(rng) -> ChairParams:
    """Independent draws from PARAM_RANGES, then: ``arm_height <= 0.75 * back_height * cos(back_tilt)``; the
    colours follow one of three styles (all wood; fabric seat/back on wood or metal legs; plastic on metal)."""
    r = PARAM_RANGES["chair"]
    style = int(rng.integers(3))
    back_style = r["back_style"][int(rng.choice(3, p=[0.5, 0.25, 0.25]))]
    seat_width = _u(rng, *r["seat_width"])
    back_height = _u(rng, *r["back_height"])
    back_tilt = _u(rng, *r["back_tilt"])
    arm_height = min(_u(rng, *r["arm_height"]), 0.75 * back_height * math.cos(back_tilt))
    wood = _pick(rng, _WOODS)
    if style == 0:  # wooden chair
        seat = back = arm = wood
        legs = wood
        seat_thickness = _u(rng, 0.025, 0.04)
    elif style == 1:  # upholstered
        seat = _pick(rng, _FABRICS)
        legs = wood if rng.random() < 0.6 else _pick(rng, _METALS)
        back = seat if back_style == "solid" else legs
        arm = legs
        seat_thickness = _u(rng, 0.04, r["seat_thickness"][1])
    else:  # moulded plastic on metal
        seat = back = _pick(rng, _PLASTICS)
        legs = arm = _pick(rng, _METALS)
        back_style = "solid"
        seat_thickness = _u(rng, r["seat_thickness"][0], 0.035)
    return ChairParams(
        seat_width=seat_width,
        seat_depth=_u(rng, *r["seat_depth"]),
        seat_thickness=seat_thickness,
        leg_length=_u(rng, *r["leg_length"]),
        leg_thickness=_u(rng, *r["leg_thickness"]),
        leg_inset=_u(rng, *r["leg_inset"]),
        leg_splay=_u(rng, *r["leg_splay"]) if rng.random() < 0.5 else 0.0,
        round_legs=bool(rng.random() < (0.7 if style == 2 else 0.35)),
        has_stretchers=bool(style == 0 and rng.random() < 0.6),
        back_height=back_height,
        back_thickness=_u(rng, *r["back_thickness"]),
        back_tilt=back_tilt,
        back_width_ratio=_u(rng, *r["back_width_ratio"]),
        back_style=back_style,
        n_slats=int(rng.integers(r["n_slats"][0], r["n_slats"][1] + 1)),
        has_arms=bool(rng.random() < 0.3),
        arm_height=arm_height,
        seat_color=seat,
        back_color=back,
        leg_color=legs,
        arm_color=arm,
    )


def _sample_table(rng) -> TableParams:
    """Independent draws from PARAM_RANGES, then: ``top_depth = top_width * U(0.5, 1)`` clipped to its range (a
    round top has ``top_depth = top_width``); ``leg_splay <= leg_inset + leg_thickness / 2 - 0.003`` (feet stay
    under the top); ``base_radius <= 0.42 * min(top_width, top_depth)``."""
    r = PARAM_RANGES["table"]
    round_top = bool(rng.random() < 0.3)
    top_width = _u(rng, *r["top_width"])
    if round_top:
        top_depth = top_width
    else:
        top_depth = float(np.clip(top_width * rng.uniform(0.5, 1.0), *r["top_depth"]))
    pedestal = bool(rng.random() < (0.55 if round_top else 0.2))
    leg_thickness = _u(rng, *r["leg_thickness"])
    leg_inset = _u(rng, *r["leg_inset"])
    splay_max = min(r["leg_splay"][1], leg_inset + 0.5 * leg_thickness - 0.003)
    leg_splay = _u(rng, 0.0, splay_max) if rng.random() < 0.4 else 0.0
    base_radius = min(_u(rng, *r["base_radius"]), 0.42 * min(top_width, top_depth))
    top = _pick(rng, _WOODS) if rng.random() < 0.7 else _pick(rng, _STONES)
    legs = top if rng.random() < 0.6 else _pick(rng, _METALS)
    return TableParams(
        top_width=top_width,
        top_depth=top_depth,
        top_thickness=_u(rng, *r["top_thickness"]),
        height=_u(rng, *r["height"]),
        round_top=round_top,
        pedestal=pedestal,
        leg_thickness=leg_thickness,
        leg_inset=leg_inset,
        leg_splay=leg_splay,
        round_legs=bool(rng.random() < 0.4),
        has_apron=bool(rng.random() < 0.5),
        apron_height=_u(rng, *r["apron_height"]),
        column_radius=_u(rng, *r["column_radius"]),
        base_radius=base_radius,
        base_thickness=_u(rng, *r["base_thickness"]),
        base_style=r["base_style"][int(rng.integers(2))],
        top_color=top,
        leg_color=legs,
    )


def _sample_car(rng) -> CarParams:
    """Independent draws from PARAM_RANGES, then: ``width = length * U(0.40, 0.48)`` clipped to its range;
    ``cabin_length = length * U(0.42, 0.58)``; the wheel radius is limited so the wheel arch stays 0.02 below the
    belt line; ``cabin_offset`` is clipped so the trunk is >= 0.06 and the hood >= 0.10 long (30 % are hatchbacks:
    greenhouse at the rear limit, ``windshield_ratio >= 0.74``, i.e. a steep tailgate; sedans draw
    ``cabin_offset`` from (-0.10, 0.04)); a spoiler only on a trunk >= 0.12."""
    r = PARAM_RANGES["car"]
    length = _u(rng, *r["length"])
    width = float(np.clip(length * rng.uniform(0.40, 0.48), *r["width"]))
    clearance = _u(rng, *r["ground_clearance"])
    body_height = _u(rng, *r["body_height"])
    hood_drop = _u(rng, *r["hood_drop"])
    wr_lo, wr_hi = r["wheel_radius"]
    wr_hi = min(wr_hi, (clearance + body_height - hood_drop - _ARCH_GAP - 0.02) / 2)
    wheel_radius = _u(rng, wr_lo, max(wr_lo, wr_hi))
    cabin_length = length * rng.uniform(0.42, 0.58)
    has_bumpers = bool(rng.random() < 0.6)
    lb = length - 2 * (_BUMPER if has_bumpers else 0.0)
    off_lo, off_hi = -lb / 2 + 0.06 + cabin_length / 2, lb / 2 - 0.10 - cabin_length / 2
    hatch = bool(rng.random() < 0.3)  # greenhouse at the back with a steep tailgate
    if hatch:
        cabin_offset = float(np.clip(off_lo + rng.uniform(0.0, 0.015), *r["cabin_offset"]))
        windshield_ratio = _u(rng, 0.74, r["windshield_ratio"][1])
    else:
        cabin_offset = float(np.clip(rng.uniform(-0.10, r["cabin_offset"][1]), off_lo, off_hi))
        windshield_ratio = _u(rng, r["windshield_ratio"][0], 0.72)
    trunk = cabin_offset - cabin_length / 2 + length / 2
    paint = _pick(rng, _PAINTS, 0.04)
    return CarParams(
        length=length,
        width=width,
        body_height=body_height,
        ground_clearance=clearance,
        body_rounding=_u(rng, *r["body_rounding"]),
        hood_drop=hood_drop,
        roof_height=_u(rng, *r["roof_height"]),
        cabin_length=float(cabin_length),
        cabin_offset=cabin_offset,
        roof_ratio=_u(rng, *r["roof_ratio"]),
        windshield_ratio=windshield_ratio,
        cabin_width_ratio=_u(rng, *r["cabin_width_ratio"]),
        tumblehome=_u(rng, *r["tumblehome"]),
        cabin_rounding=_u(rng, *r["cabin_rounding"]),
        wheel_radius=wheel_radius,
        wheel_width=_u(rng, *r["wheel_width"]),
        front_overhang=_u(rng, *r["front_overhang"]),
        rear_overhang=_u(rng, *r["rear_overhang"]),
        has_spoiler=bool(rng.random() < 0.3 and trunk >= 0.12),
        has_bumpers=has_bumpers,
        paint_color=paint,
        glass_color=_pick(rng, [(0.07, 0.09, 0.12), (0.10, 0.12, 0.16)], 0.03),
        tyre_color=_pick(rng, [(0.05, 0.05, 0.05)], 0.02),
        rim_color=_pick(rng, _METALS[:1] + _METALS[2:] + [(0.12, 0.12, 0.13)], 0.03),
        trim_color=_pick(rng, [(0.12, 0.12, 0.13), (0.20, 0.20, 0.21)], 0.03),
    )


_SAMPLERS = {"chair": _sample_chair, "table": _sample_table, "car": _sample_car}


def sample_params(category: str, seed: int):
    """The parameters of shape ``seed`` of a family, deterministic (``numpy.random.default_rng(seed)``); draws
    that :meth:`ProceduralShape.is_consistent` rejects are redrawn from the same stream."""
    _check_category(category)
    rng = np.random.default_rng(_check_seed(seed))
    for _ in range(1000):  # rare rejections (parts that would not fit together); deterministic
        params = _SAMPLERS[category](rng)
        if ProceduralShape(category, params).is_consistent():
            return params
    raise RuntimeError(f"no consistent {category} parameters for seed {seed}")  # pragma: no cover


def params_from_dict(category: str, d: dict):
    """``ChairParams`` / ``TableParams`` / ``CarParams`` from ``to_dict()`` output."""
    return _PARAM_CLASSES[_check_category(category)].from_dict(d)


# ================================================================================================================
# primitives (standard sign: negative inside) and their torch evaluation


class _Prim:
    """One exact SDF primitive in a local frame: ``local = rot @ (p - center)`` (rows of ``rot`` are the local
    axes in world coordinates; any isometry).

    kinds: ``box`` (dims = half extents, rounding inside them), ``cyl`` (dims = radius, half height along local
    y; rounding inside), ``torus`` (dims = major, minor radius, around local y), ``capsule`` (dims = a (3), b (3),
    radius; world space), ``poly`` (``poly`` = (V, 2) polygon in local (x, y), dims = half length along local z;
    the polygon is the core, dilated by ``rounding``).
    """

    __slots__ = ("kind", "center", "rot", "dims", "rounding", "poly")

    def __init__(self, kind, center=(0.0, 0.0, 0.0), rot=None, dims=(), rounding=0.0, poly=None):
        self.kind = kind
        self.center = np.asarray(center, dtype=np.float64)
        self.rot = np.eye(3) if rot is None else np.asarray(rot, dtype=np.float64)
        self.dims = tuple(float(x) for x in dims)
        self.rounding = float(rounding)
        self.poly = None if poly is None else np.asarray(poly, dtype=np.float64)

    def aabb(self) -> np.ndarray:
        """(2, 3) world-space bounding box (tight for boxes, cylinders and polygons up to rounding)."""
        if self.kind == "capsule":
            a, b, r = np.asarray(self.dims[:3]), np.asarray(self.dims[3:6]), self.dims[6]
            return np.stack([np.minimum(a, b) - r, np.maximum(a, b) + r])
        if self.kind == "box":
            mid, half = np.zeros(3), np.asarray(self.dims)
        elif self.kind == "cyl":
            ra, h = self.dims
            mid, half = np.zeros(3), np.array([ra, h, ra])
        elif self.kind == "torus":
            big, small = self.dims
            mid, half = np.zeros(3), np.array([big + small, small, big + small])
        else:  # poly
            lo, hi = self.poly.min(0) - self.rounding, self.poly.max(0) + self.rounding
            mid = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
            half = np.array([(hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, self.dims[0] + self.rounding])
        c = self.center + self.rot.T @ mid
        ext = np.abs(self.rot).T @ half
        return np.stack([c - ext, c + ext])


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _frame_y(axis) -> np.ndarray:
    """Rows: an orthonormal frame whose local y is ``axis``."""
    y = _unit(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = _unit(ref - ref.dot(y) * y)
    return np.stack([x, y, np.cross(x, y)])


def _rot_x(t: float) -> np.ndarray:
    """Rows: local x = world x, local y tilted back (towards -z) by ``t``, local z its normal (towards +z)."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _box(center, half, rounding=0.0, rot=None) -> _Prim:
    half = np.asarray(half, dtype=np.float64)
    return _Prim("box", center, rot, half, min(rounding, 0.999 * float(half.min())))


def _cyl(center, radius, half_height, rounding=0.0, rot=None) -> _Prim:
    return _Prim("cyl", center, rot, (radius, half_height), min(rounding, 0.999 * min(radius, half_height)))


def _along(kind, a, b, width, rounding=0.0) -> _Prim:
    """A square box (``width`` = half side) or a cylinder (``width`` = radius) from point ``a`` to ``b``."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    half = np.linalg.norm(b - a) / 2
    rot = _frame_y(b - a)
    if kind == "box":
        return _box((a + b) / 2, (width, half, width), rounding, rot)
    return _cyl((a + b) / 2, width, half, rounding, rot)


def _capsule(a, b, radius) -> _Prim:
    return _Prim("capsule", dims=(*a, *b, radius))


def _poly(points, half_length, rounding, center=(0.0, 0.0, 0.0), rot=None) -> _Prim:
    return _Prim("poly", center, rot, (half_length,), rounding, points)


_X_AXIS_ROT = _frame_y((1.0, 0.0, 0.0))  # local y along world x (wheels, arches)
_ZY_ROT = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # local (x, y, z) = world (z, y, x)


# Evaluation layout: points LAST, ``(3, N)`` and per-primitive ``(K, ..., N)``, so every broadcast runs over a
# contiguous run of points (an order of magnitude faster on CPU than ``(N, K, 3)`` with tiny inner dimensions).


def _length2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # the clamp keeps the gradient finite (zero) at the origin; it changes values by < 1e-10
    return torch.sqrt((a * a + b * b).clamp_min(1e-20))


def _length3(v: torch.Tensor) -> torch.Tensor:
    """|v| over dim 1 of ``(K, 3, N)``."""
    return torch.sqrt((v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2]).clamp_min(1e-20))


def _sd_box(q, half, r):
    """Rounded box: q (K, 3, N) local points, half (K, 3) outer half extents, r (K,) rounding."""
    d = q.abs() - (half - r[:, None])[:, :, None]
    inner = torch.maximum(torch.maximum(d[:, 0], d[:, 1]), d[:, 2]).clamp_max(0.0)
    return _length3(d.clamp_min(0.0)) + inner - r[:, None]


def _sd_cyl(q, dims, r):
    """Rounded capped cylinder around local y: dims (K, 2) = radius, half height (outer), r (K,) rounding."""
    dx = _length2(q[:, 0], q[:, 2]) - (dims[:, 0] - r)[:, None]
    dy = q[:, 1].abs() - (dims[:, 1] - r)[:, None]
    return _length2(dx.clamp_min(0.0), dy.clamp_min(0.0)) + torch.maximum(dx, dy).clamp_max(0.0) - r[:, None]


def _sd_torus(q, dims):
    """Torus around local y: dims (K, 2) = major, minor radius."""
    return _length2(_length2(q[:, 0], q[:, 2]) - dims[:, 0:1], q[:, 1]) - dims[:, 1:2]


def _sd_capsule(p, a, b, r):
    """Capsule from a to b: p (3, N) world points; a, b (K, 3); r (K,)."""
    pa = p[None] - a[:, :, None]  # (K, 3, N)
    ba = (b - a)[:, :, None]
    h = ((pa * ba).sum(1) / (ba * ba).sum(1).clamp_min(1e-20)).clamp(0.0, 1.0)  # (K, N)
    return _length3(pa - ba * h[:, None]) - r[:, None]


def _convex_edges(poly: np.ndarray) -> np.ndarray:
    """(V, 7) per edge of a convex polygon: start (x, y), edge (ex, ey), |e|^2, outward unit normal (nx, ny)."""
    poly = np.asarray(poly, dtype=np.float64)
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    if area < 0:
        poly = poly[::-1]
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    if area == 0 or np.any(cross < -1e-12) or np.any((e * e).sum(1) == 0):
        raise ValueError("polygon must be convex with distinct vertices")
    ee = (e * e).sum(1)
    n = np.stack([e[:, 1], -e[:, 0]], 1) / np.sqrt(ee)[:, None]
    return np.concatenate([poly, e, ee[:, None], n], 1)


def _sd_poly(q, lin, edges, half, r):
    """Rounded extrusion along local z of convex polygons in local (x, y). q (K, 3, N) local points; lin
    (K, 2, V, N) the linear forms ``e . w`` and ``n . w`` per edge (from the shared matrix product); edges
    (K, V, 7) from :func:`_convex_edges`. Exact: outside the polygon the nearest edge segment, inside the nearest
    edge line (-max of the outward plane distances, exact for a convex polygon)."""
    e = edges[..., None]  # (K, V, 7, 1)
    t = (lin[:, 0] / e[:, :, 4]).clamp(0.0, 1.0)  # (K, V, N)
    bx = q[:, 0:1] - e[:, :, 0] - e[:, :, 2] * t
    by = q[:, 1:2] - e[:, :, 1] - e[:, :, 3] * t
    seg2 = (bx * bx + by * by).amin(1).clamp_min(1e-20)  # (K, N)
    plane = lin[:, 1].amax(1)  # > 0 outside
    d2d = torch.where(plane > 0, torch.sqrt(seg2), plane)
    dz = q[:, 2].abs() - half[:, None]
    return _length2(d2d.clamp_min(0.0), dz.clamp_min(0.0)) + torch.maximum(d2d, dz).clamp_max(0.0) - r[:, None]


class _Part:
    __slots__ = ("name", "prim", "color", "bands", "clips", "cuts")

    def __init__(self, name, prim, color, bands=(), clips=(), cuts=()):
        self.name, self.prim, self.color = name, prim, tuple(color)
        self.bands = tuple(bands)  # ((y, color), ...): from world height y up the part has that colour
        self.clips = tuple(clips)  # intersected primitives
        self.cuts = tuple(cuts)  # subtracted primitives


def _first_true(mask: torch.Tensor) -> torch.Tensor:
    """Index of the first True row of ``mask`` (K, N) per column (0 where none); a short loop over K rows is far
    faster on CPU than ``argmax`` over dim 0."""
    idx = torch.zeros(mask.shape[1], dtype=torch.long, device=mask.device)
    for k in range(mask.shape[0] - 1, 0, -1):
        idx = torch.where(mask[k], k, idx)
    return torch.where(mask[0], 0, idx)


def _first_argmin(d: torch.Tensor) -> torch.Tensor:
    """``d.argmin(0)`` for (P, N), ties to the first row."""
    return _first_true(d == d.amin(0))


class _Compiled:
    """The parts of one shape as tensors on one device/dtype, points last. One matrix product gives the local
    coordinates of every framed primitive and decal and the per-edge linear forms of the polygons; then each
    kind of primitive is evaluated in one batch."""

    def __init__(self, parts, decals, device, dtype):
        prims, self.main, self.clips, self.cuts = [], [], [], []
        for k, part in enumerate(parts):
            self.main.append(len(prims))
            prims.append(part.prim)
            for c in part.clips:
                self.clips.append((k, len(prims)))
                prims.append(c)
            for c in part.cuts:
                self.cuts.append((k, len(prims)))
                prims.append(c)
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype, device=device)  # noqa: E731
        order, framed, self.groups, polys = [], [], [], []
        for kind in ("box", "cyl", "torus"):
            idx = [i for i, p in enumerate(prims) if p.kind == kind]
            if idx:
                sel = [prims[i] for i in idx]
                self.groups.append([kind, len(framed), len(sel), t([p.dims for p in sel]),
                                    t([p.rounding for p in sel])])
                framed += sel
                order += idx
        for nv in sorted({len(p.poly) for p in prims if p.kind == "poly"}):
            idx = [i for i, p in enumerate(prims) if p.kind == "poly" and len(p.poly) == nv]
            sel = [prims[i] for i in idx]
            edges = np.stack([_convex_edges(p.poly) for p in sel])  # (K, V, 7)
            polys.append((sel, edges))
            self.groups.append(["poly", len(framed), len(sel), t(edges), t([p.dims[0] for p in sel]),
                                t([p.rounding for p in sel]), None])
            framed += sel
            order += idx
        idx = [i for i, p in enumerate(prims) if p.kind == "capsule"]
        if idx:
            dims = t([prims[i].dims for i in idx])
            self.capsules = (dims[:, :3], dims[:, 3:6], dims[:, 6])
            order += idx
        else:
            self.capsules = None
        self.n_framed = len(framed)
        frames = framed + [g for g, _ in decals]
        rows = [f.rot for f in frames]
        offs = [f.rot @ f.center for f in frames]
        row = 3 * len(frames)
        self.n_local = len(frames)
        poly_groups = [g for g in self.groups if g[0] == "poly"]
        for g, (sel, edges) in zip(poly_groups, polys):
            g[6] = row
            for prim, e in zip(sel, edges):  # rows: (2, V) per primitive: e . w, then n . w
                r0, r1 = prim.rot[0], prim.rot[1]
                c0, c1 = r0 @ prim.center, r1 @ prim.center
                for a, b in ((2, 3), (5, 6)):
                    rows.append(e[:, a, None] * r0 + e[:, b, None] * r1)
                    offs.append(e[:, a] * (c0 + e[:, 0]) + e[:, b] * (c1 + e[:, 1]))
                    row += e.shape[0]
        self.mat = t(np.concatenate(rows) if rows else np.zeros((0, 3)))  # (rows, 3): lin = mat @ p - off
        self.off = t(np.concatenate(offs) if offs else np.zeros(0))[:, None]
        self.perm = torch.as_tensor(np.argsort(order), dtype=torch.long, device=device)
        self.palette = t([p.color for p in parts]).T.contiguous()  # (3, P)
        self.bands = [(k, float(y), t(c)[:, None]) for k, p in enumerate(parts) for y, c in p.bands]
        self.n_decals = len(decals)
        if decals:
            self.decal_h = t([g.dims for g, _ in decals])[:, :, None]
            self.decal_col = t([c for _, c in decals]).T.contiguous()

    def linear(self, p: torch.Tensor) -> torch.Tensor:
        """All linear forms of the folded points ``p`` (3, N): local coordinates, then polygon edge forms."""
        return torch.addmm(-self.off, self.mat, p)

    def part_distances(self, p: torch.Tensor, lin: torch.Tensor | None = None) -> torch.Tensor:
        """(P, N) standard (outside-positive) distances of the parts at folded points ``p`` (3, N)."""
        if lin is None:
            lin = self.linear(p)
        n = p.shape[1]
        local = lin[: 3 * self.n_local].view(self.n_local, 3, n)
        cols = []
        for g in self.groups:
            kind, q = g[0], local[g[1] : g[1] + g[2]]
            if kind == "box":
                cols.append(_sd_box(q, g[3], g[4]))
            elif kind == "cyl":
                cols.append(_sd_cyl(q, g[3], g[4]))
            elif kind == "torus":
                cols.append(_sd_torus(q, g[3]))
            else:
                k, v = g[3].shape[:2]
                cols.append(_sd_poly(q, lin[g[6] : g[6] + 2 * k * v].view(k, 2, v, n), g[3], g[4], g[5]))
        if self.capsules is not None:
            cols.append(_sd_capsule(p, *self.capsules))
        d = torch.cat(cols, 0) if len(cols) > 1 else cols[0]
        if len(cols) > 1:
            d = d[self.perm]
        if not self.clips and not self.cuts:
            return d[self.main] if len(self.main) < d.shape[0] else d
        parts = [d[m] for m in self.main]
        for k, c in self.clips:
            parts[k] = torch.maximum(parts[k], d[c])
        for k, c in self.cuts:
            parts[k] = torch.maximum(parts[k], -d[c])
        return torch.stack(parts, 0)

    def colors(self, p: torch.Tensor, d: torch.Tensor, lin: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 3) colours at folded points ``p`` (3, N) with part distances ``d`` (P, N)."""
        idx = _first_argmin(d)
        rgb = torch.index_select(self.palette, 1, idx)  # (3, N)
        for k, y, c in self.bands:
            rgb = torch.where((idx == k) & (p[1] >= y), c, rgb)
        if self.n_decals:
            if lin is None:
                lin = self.linear(p)
            n = p.shape[1]
            q = lin[3 * self.n_framed : 3 * self.n_local].view(self.n_decals, 3, n)
            inside = (q.abs() <= self.decal_h).all(1)  # (K, N)
            hit = inside.any(0)
            if bool(hit.any()):
                first = _first_true(inside)  # the first decal wins
                rgb = torch.where(hit, torch.index_select(self.decal_col, 1, first), rgb)
        return rgb.T.contiguous()


# ================================================================================================================
# the three families: parts, consistency and handle points, all from the parameters

_CHUNK = 8192  # points per evaluation pass: keeps the (K, ..., chunk) temporaries in cache
_ARCH_GAP = 0.01  # wheel arch radius minus wheel radius
_BUMPER = 0.012  # how far a bumper stands out of the body


def _chair_frame(p: ChairParams):
    floor = FLOOR["chair"]
    y_sb = floor + p.leg_length
    y_st = y_sb + p.seat_thickness
    rot = _rot_x(p.back_tilt)
    pivot = np.array([0.0, y_st, -p.seat_depth / 2 + p.back_thickness / 2])
    return floor, y_sb, y_st, rot, pivot


def _chair_parts(p: ChairParams):
    floor, y_sb, y_st, rot, pivot = _chair_frame(p)
    sw, sd, st, lt = p.seat_width, p.seat_depth, p.seat_thickness, p.leg_thickness
    parts = [_Part("seat", _box((0, y_sb + st / 2, 0), (sw / 2, st / 2, sd / 2), min(0.45 * st, 0.02)), p.seat_color)]
    # legs: tops buried in the seat, feet on the floor, splayed outwards; x > 0 half only
    x0, z0, embed = sw / 2 - p.leg_inset - lt / 2, sd / 2 - p.leg_inset - lt / 2, 0.5 * st
    kind = "cyl" if p.round_legs else "box"
    legs = []
    for zs in (1.0, -1.0):
        top = np.array([x0, y_sb + embed, zs * z0])
        foot = np.array([x0 + p.leg_splay, floor, zs * (z0 + p.leg_splay)])
        legs.append((top, foot))
        parts.append(_Part("leg", _along(kind, top, foot, lt / 2, 0.25 * lt if kind == "box" else 0.003), p.leg_color))
    if p.has_stretchers:
        rad = max(0.009, 0.32 * lt)
        at = lambda leg, f: leg[1] + (leg[0] - leg[1]) * f  # noqa: E731  point on a leg axis, f from the foot
        (ft, rt) = legs
        parts.append(_Part("stretcher", _capsule(at(ft, 0.25), at(rt, 0.25), rad), p.leg_color))
        a, b = at(ft, 0.25), at(rt, 0.25)
        mid = (a + b) / 2
        parts.append(_Part("stretcher", _capsule(mid * [-1, 1, 1], mid, rad), p.leg_color))
    # back, in its tilted frame (u = x, v along the back, w its thickness), bottom buried in the seat
    H, T, bw = p.back_height, p.back_thickness, p.back_width_ratio * sw
    bot = -min(0.8 * st, 0.03)

    def back_box(u0, uh, v0, v1, wh, r):
        c = pivot + rot[0] * u0 + rot[1] * (v0 + v1) / 2
        return _box(c, (uh, (v1 - v0) / 2, wh), r, rot)

    if p.back_style == "solid":
        parts.append(_Part("back", back_box(0.0, bw / 2, bot, H, T / 2, min(0.4 * T, 0.012)), p.back_color))
    else:
        sw_ = float(np.clip(lt, 0.024, 0.04))  # stile width
        rail = float(np.clip(0.22 * H, 0.045, 0.08))
        inner = bw / 2 - sw_  # half width between the stiles
        slat_t = min(T, max(0.7 * T, 0.018)) / 2
        parts.append(_Part("back", back_box(bw / 2 - sw_ / 2, sw_ / 2, bot, H, T / 2, 0.006), p.back_color))
        parts.append(_Part("back", back_box(0.0, bw / 2, H - rail, H, T / 2, 0.008), p.back_color))
        n = p.n_slats
        if p.back_style == "slats":
            pitch = 2 * inner / n
            half_w = min(0.015, 0.3 * pitch)
            for i in range(n):
                u = -inner + (i + 0.5) * pitch
                if u >= -1e-12:
                    parts.append(_Part("back", back_box(max(u, 0.0), half_w, bot, H - rail + 0.005, slat_t, 0.004),
                                       p.back_color))
        else:  # ladder: horizontal rails between the stiles
            top = H - rail
            for i in range(n):
                v = 0.2 * H + (top - 0.2 * H) * i / n
                parts.append(_Part("back", back_box(0.0, inner + 0.005, v, v + 0.035, slat_t, 0.005), p.back_color))
    if p.has_arms:
        aw, at_ = 0.045, 0.026
        xa = bw / 2 - aw / 2
        ya = y_st + p.arm_height
        v_mid = (p.arm_height - at_ / 2) / math.cos(p.back_tilt)
        z_back = pivot[2] - v_mid * math.sin(p.back_tilt)
        z_front = sd / 2 - 0.01
        parts.append(_Part("arm", _box((xa, ya - at_ / 2, (z_back + z_front) / 2),
                                       (aw / 2, at_ / 2, (z_front - z_back) / 2), 0.01), p.arm_color))
        y0 = y_st - 0.01
        parts.append(_Part("arm", _box((xa, (y0 + ya - at_ / 2) / 2, z_front - 0.03),
                                       (0.014, (ya - at_ / 2 - y0) / 2, 0.014), 0.005), p.arm_color))
    return parts, []


def _chair_handles(p: ChairParams) -> dict:
    floor, y_sb, y_st, rot, pivot = _chair_frame(p)
    back_top = pivot + rot[1] * p.back_height
    return {
        "back_height": back_top,
        "back_tilt": back_top,
        "leg_length": np.array([0.0, y_sb + p.seat_thickness / 2, p.seat_depth / 2]),
        "seat_width": np.array([p.seat_width / 2, y_sb + p.seat_thickness / 2, 0.0]),
    }


_MIRROR_X = np.array([-1.0, 1.0, 1.0])  # the shapes are symmetric in x


def _chair_handle_sets(p: ChairParams) -> dict:
    h = _chair_handles(p)
    return {
        "back_height": [h["back_height"]],
        "back_tilt": [h["back_tilt"]],
        "leg_length": [h["leg_length"], h["back_height"]],
        "seat_width": [h["seat_width"], h["seat_width"] * _MIRROR_X],
    }


def _chair_consistent(p: ChairParams) -> bool:
    x0 = p.seat_width / 2 - p.leg_inset - p.leg_thickness / 2
    z0 = p.seat_depth / 2 - p.leg_inset - p.leg_thickness / 2
    ok = x0 - p.leg_thickness / 2 > 0.05 and z0 - p.leg_thickness / 2 > 0.05
    if p.has_arms:
        ok = ok and p.arm_height + 0.02 <= p.back_height * math.cos(p.back_tilt)
    return ok and p.back_tilt < 0.6


def _table_parts(p: TableParams):
    floor = FLOOR["table"]
    y_tt = floor + p.height
    tt, w, d, lt = p.top_thickness, p.top_width, p.top_depth, p.leg_thickness
    y_tb = y_tt - tt
    r_top = min(0.4 * tt, 0.012)
    if p.round_top:
        top = _cyl((0, y_tb + tt / 2, 0), w / 2, tt / 2, r_top)
    else:
        top = _box((0, y_tb + tt / 2, 0), (w / 2, tt / 2, d / 2), r_top)
    parts = [_Part("top", top, p.top_color)]
    if not p.pedestal:
        kind = "cyl" if p.round_legs else "box"
        if p.round_top:
            a = (w / 2 - p.leg_inset - lt / 2 * math.sqrt(2)) / math.sqrt(2)
            x0 = z0 = a
            s = p.leg_splay / math.sqrt(2)
        else:
            x0, z0 = w / 2 - p.leg_inset - lt / 2, d / 2 - p.leg_inset - lt / 2
            s = p.leg_splay
        for zs in (1.0, -1.0):
            top_pt = (x0, y_tb + 0.5 * tt, zs * z0)
            foot = (x0 + s, floor, zs * (z0 + s))
            parts.append(_Part("leg", _along(kind, top_pt, foot, lt / 2, 0.2 * lt if kind == "box" else 0.003),
                               p.leg_color))
        if p.has_apron and not p.round_top:
            ah, at_ = p.apron_height, 0.02
            yc, yh = y_tb - ah / 2 + 0.0025, ah / 2 + 0.0025
            zc = z0 + lt / 2 - at_ / 2 - 0.004
            xc = x0 + lt / 2 - at_ / 2 - 0.004
            for zs in (1.0, -1.0):
                parts.append(_Part("apron", _box((0, yc, zs * zc), (x0, yh, at_ / 2), 0.004), p.leg_color))
            parts.append(_Part("apron", _box((xc, yc, 0), (at_ / 2, yh, z0), 0.004), p.leg_color))
        return parts, []
    cr, br, bt = p.column_radius, p.base_radius, p.base_thickness
    y0, y1 = floor + bt - 0.005, y_tb + 0.005
    if not p.round_top and w / d >= 1.45:  # trestle: two columns with feet along z and a stretcher
        xc = 0.3 * w
        parts.append(_Part("column", _cyl((xc, (y0 + y1) / 2, 0), cr, (y1 - y0) / 2, 0.003), p.leg_color))
        parts.append(_Part("base", _box((xc, floor + bt / 2, 0), (0.025, bt / 2, 0.42 * d), 0.008), p.leg_color))
        parts.append(_Part("base", _box((xc, y_tb - 0.012, 0), (0.022, 0.0125, 0.38 * d), 0.005), p.leg_color))
        parts.append(_Part("stretcher", _box((0, floor + 0.3 * p.height, 0), (xc, 0.018, 0.014), 0.005),
                           p.leg_color))
        return parts, []
    parts.append(_Part("column", _cyl((0, (y0 + y1) / 2, 0), cr, (y1 - y0) / 2, 0.003), p.leg_color))
    parts.append(_Part("column", _cyl((0, y_tb - 0.008, 0), min(0.6 * br, 0.3 * min(w, d)), 0.01, 0.003),
                       p.leg_color))
    if p.base_style == "disc":
        parts.append(_Part("base", _cyl((0, floor + bt / 2, 0), br, bt / 2, min(0.45 * bt, 0.01)), p.leg_color))
    else:
        parts.append(_Part("base", _box((0, floor + bt / 2, 0), (br, bt / 2, 0.025), 0.008), p.leg_color))
        parts.append(_Part("base", _box((0, floor + bt / 2, 0), (0.025, bt / 2, br), 0.008), p.leg_color))
    return parts, []


def _table_handles(p: TableParams) -> dict:
    y_tt = FLOOR["table"] + p.height
    return {
        "top_width": np.array([p.top_width / 2, y_tt - p.top_thickness / 2, 0.0]),
        "height": np.array([0.0, y_tt, 0.0]),
    }


def _table_handle_sets(p: TableParams) -> dict:
    h = _table_handles(p)
    side = h["top_width"]  # the middle of the top's +x edge
    return {"top_width": [side, side * _MIRROR_X], "height": [h["height"], side, side * _MIRROR_X]}


def _table_consistent(p: TableParams) -> bool:
    lt = p.leg_thickness
    if p.round_top:
        x0 = (p.top_width / 2 - p.leg_inset - lt / 2 * math.sqrt(2)) / math.sqrt(2)
        z0, spread = x0, p.leg_splay / math.sqrt(2)
        outer = math.hypot(x0 + spread, z0 + spread) + lt
        feet_ok = outer <= p.top_width / 2 + 1e-9
    else:
        x0 = p.top_width / 2 - p.leg_inset - lt / 2
        z0 = p.top_depth / 2 - p.leg_inset - lt / 2
        feet_ok = p.leg_splay <= p.leg_inset + lt / 2
    ok = x0 - lt / 2 > 0.05 and z0 - lt / 2 > 0.05 and feet_ok
    if p.pedestal:
        ok = ok and p.base_radius <= 0.45 * min(p.top_width, p.top_depth) and p.column_radius < p.base_radius
        ok = ok and p.height > p.top_thickness + p.base_thickness + 0.05
    else:
        ok = ok and p.height > p.top_thickness + 0.05
    return ok and (not p.round_top or p.top_depth == p.top_width)


def _car_frame(p: CarParams):
    g = FLOOR["car"]
    yb = g + p.ground_clearance
    yt = yb + p.body_height
    lb = p.length - 2 * (_BUMPER if p.has_bumpers else 0.0)
    z_cr = p.cabin_offset - p.cabin_length / 2
    z_cf = p.cabin_offset + p.cabin_length / 2
    rc = p.cabin_rounding
    zr0, zf0 = z_cr + rc, z_cf - rc
    slope = (1.0 - p.roof_ratio) * (zf0 - zr0)
    s_f = p.windshield_ratio * slope
    s_r = slope - s_f
    return g, yb, yt, lb, z_cr, z_cf, zr0, zf0, s_f, s_r


def _car_parts(p: CarParams):
    g, yb, yt, lb, z_cr, z_cf, zr0, zf0, s_f, s_r = _car_frame(p)
    L, W, rb, rc = p.length, p.width, p.body_rounding, p.cabin_rounding
    wr, ww = p.wheel_radius, p.wheel_width
    axles = (L / 2 - p.front_overhang, -L / 2 + p.rear_overhang)
    # lower body: side profile (z, y) extruded along x, core dilated by rb; wheel arches cut out at the sides
    body_poly = [(-lb / 2 + rb, yb + rb), (lb / 2 - rb, yb + rb), (lb / 2 - rb, yt - p.hood_drop - rb),
                 (z_cf, yt - rb), (-lb / 2 + rb, yt - rb)]
    arches = [_cyl((W / 2, g + wr, z), wr + _ARCH_GAP, ww + 0.012, 0.0, _X_AXIS_ROT) for z in axles]
    body = _Part("body", _poly(body_poly, W / 2 - rb, rb, rot=_ZY_ROT), p.trim_color,
                 bands=[(yb + 0.018, p.paint_color)], cuts=arches)
    # greenhouse: side trapezoid extruded along x, intersected with a front trapezoid (tumblehome)
    # trapezoids through (zf0, yt) and (zr0, yt), their base just below the belt line (hidden in the body)
    y_roof = yt + p.roof_height - rc
    y_base = yt - 0.004
    k = (yt - y_base) / (y_roof - yt)
    side = [(zr0 - k * s_r, y_base), (zf0 + k * s_f, y_base), (zf0 - s_f, y_roof), (zr0 + s_r, y_roof)]
    hw = p.cabin_width_ratio * W / 2 - rc
    tw = hw + k * p.tumblehome
    front = [(-tw, y_base), (tw, y_base), (hw - p.tumblehome, y_roof), (-hw + p.tumblehome, y_roof)]
    clip = _poly(front, p.cabin_length, rc, center=(0.0, 0.0, p.cabin_offset))
    cabin = _Part("cabin", _poly(side, hw, rc, rot=_ZY_ROT), p.glass_color,
                  bands=[(yt + p.roof_height - 0.02, p.paint_color)], clips=[clip])
    parts = [body, cabin]
    xw = W / 2 - ww / 2 - 0.008
    for z in axles:
        parts.append(_Part("tyre", _cyl((xw, g + wr, z), wr, ww / 2, 0.3 * ww, _X_AXIS_ROT), p.tyre_color))
        parts.append(_Part("rim", _cyl((xw + ww / 2 - 0.004, g + wr, z), 0.6 * wr, 0.006, 0.002, _X_AXIS_ROT),
                           p.rim_color))
    if p.has_bumpers:
        for zs in (1.0, -1.0):
            parts.append(_Part("bumper", _box((0, yb + 0.028, zs * (L / 2 - 0.02)), (W / 2 - 0.012, 0.02, 0.02),
                                              0.012), p.trim_color))
    if p.has_spoiler:
        h = 0.3 * p.roof_height + 0.01
        zc = -L / 2 + 0.045
        parts.append(_Part("spoiler", _box((0, yt + h, zc), (0.42 * W, 0.008, 0.028), 0.006), p.paint_color))
        parts.append(_Part("spoiler", _box((0.3 * W, yt + (h - 0.01) / 2, zc + 0.004), (0.008, (h + 0.01) / 2, 0.012),
                                           0.004), p.trim_color))
    # colour-only decals: head and tail lights, grille, B-pillar
    yh = yt - p.hood_drop
    roof_mid = (zf0 - s_f + zr0 + s_r) / 2
    roof_len = (zf0 - s_f) - (zr0 + s_r)
    decals = [
        (_box((0.34 * W, yh - 0.026, lb / 2 - 0.012), (0.1 * W, 0.013, 0.018)), _HEADLIGHT),
        (_box((0.355 * W, yt - 0.03, -lb / 2 + 0.012), (0.095 * W, 0.014, 0.018)), _TAILLIGHT),
        (_box((0.0, yh - 0.032, lb / 2 - 0.012), (0.18 * W, 0.014, 0.018)),
         tuple(float(c) * 0.6 for c in p.trim_color)),
        (_box((p.cabin_width_ratio * W / 2, yt + p.roof_height / 2, roof_mid + 0.1 * roof_len),
              (0.035, p.roof_height / 2 + 0.01, 0.011)), p.paint_color),
    ]
    return parts, decals


def _car_handles(p: CarParams) -> dict:
    g, yb, yt, lb, z_cr, z_cf, zr0, zf0, s_f, s_r = _car_frame(p)
    if p.has_bumpers:
        front = np.array([0.0, yb + 0.028, p.length / 2])
    else:
        front = np.array([0.0, (yb + yt - p.hood_drop) / 2, p.length / 2])
    return {
        "roof_height": np.array([0.0, yt + p.roof_height, (zf0 - s_f + zr0 + s_r) / 2]),
        "length": front,
        "body_height": np.array([0.0, yt, (-lb / 2 + p.body_rounding + z_cr) / 2]),
    }


def _car_handle_sets(p: CarParams) -> dict:
    h = _car_handles(p)
    g, yb, yt, lb, *_ = _car_frame(p)
    rear = np.array([0.0, yb + 0.028 if p.has_bumpers else (yb + yt) / 2, -p.length / 2])
    return {
        "roof_height": [h["roof_height"]],
        "length": [h["length"], rear],
        "body_height": [h["body_height"], h["roof_height"]],
    }


def _car_consistent(p: CarParams) -> bool:
    g, yb, yt, lb, z_cr, z_cf, zr0, zf0, s_f, s_r = _car_frame(p)
    wr = p.wheel_radius
    arch_top = g + 2 * wr + _ARCH_GAP
    ok = arch_top + 0.02 <= yt - p.hood_drop
    ok = ok and min(p.front_overhang, p.rear_overhang) >= wr + _ARCH_GAP + 0.02
    ok = ok and z_cr >= -lb / 2 + 0.05 and z_cf <= lb / 2 - 0.08
    ok = ok and p.body_height - p.hood_drop >= 2 * p.body_rounding + 0.01
    ok = ok and (zf0 - s_f) - (zr0 + s_r) > 0.02 and p.roof_height > p.cabin_rounding + 0.02
    ok = ok and p.cabin_width_ratio * p.width / 2 - p.cabin_rounding - p.tumblehome > 0.03
    ok = ok and (not p.has_spoiler or z_cr >= -p.length / 2 + 0.11)
    ok = ok and p.wheel_width < 0.3 * p.width
    return bool(ok)


_BUILDERS = {"chair": _chair_parts, "table": _table_parts, "car": _car_parts}
_HANDLES = {"chair": _chair_handles, "table": _table_handles, "car": _car_handles}
_HANDLE_SETS = {"chair": _chair_handle_sets, "table": _table_handle_sets, "car": _car_handle_sets}
_CONSISTENT = {"chair": _chair_consistent, "table": _table_consistent, "car": _car_consistent}


# ================================================================================================================
# the shape


def _check_points(points) -> torch.Tensor:
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"points must be a torch.Tensor, got {type(points).__name__}")
    if not points.dtype.is_floating_point:
        raise TypeError(f"points must be a floating tensor, got {str(points.dtype).replace('torch.', '')}")
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {tuple(points.shape)}")
    return points


class ProceduralShape:
    """One chair, table or car from its parameters: analytic SDF (> 0 inside), colours, samples, mesh, edits.

    ``ProceduralShape(category, params, name=None)``; ``name`` defaults to ``"{category}-{hash}"`` of the
    parameters (``make_shape`` names it ``"{category}-seed{seed}"``).
    """

    def __init__(self, category: str, params, name: str | None = None):
        _check_category(category)
        cls = _PARAM_CLASSES[category]
        if not isinstance(params, cls):
            raise TypeError(f"params for a {category} must be {cls.__name__}, got {type(params).__name__}")
        self.category = category
        self.params = params
        if name is None:
            digest = hashlib.sha1(json.dumps(params.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
            name = f"{category}-{digest}"
        self.name = name
        self._parts, self._decals = _BUILDERS[category](params)
        self._compiled: dict = {}

    def __repr__(self) -> str:
        return f"ProceduralShape({self.name!r}, {len(self._parts)} parts)"

    # -- evaluation ------------------------------------------------------------------------------------------

    def _program(self, points: torch.Tensor) -> _Compiled:
        key = (points.device, points.dtype)
        prog = self._compiled.get(key)
        if prog is None:
            prog = self._compiled[key] = _Compiled(self._parts, self._decals, points.device, points.dtype)
        return prog

    @staticmethod
    def _fold(points: torch.Tensor) -> torch.Tensor:
        """(3, N): the points transposed with x mirrored to x >= 0 (every family is symmetric in x)."""
        return torch.stack([points[:, 0].abs(), points[:, 1], points[:, 2]])

    def part_names(self) -> list[str]:
        """Names of the stored parts (x >= 0 half; mirrored parts appear once)."""
        return [p.name for p in self._parts]

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance ``(N,)``, POSITIVE INSIDE, in the points' dtype and device; differentiable."""
        points = _check_points(points)
        prog = self._program(points)
        out = [-prog.part_distances(self._fold(c)).amin(0) for c in points.split(_CHUNK)]
        return out[0] if len(out) == 1 else torch.cat(out)

    def color(self, points: torch.Tensor) -> torch.Tensor:
        """RGB ``(N, 3)`` in [0, 1] of the part attaining the union (nearest surface outside; see module doc)."""
        return self.sdf_and_color(points)[1]

    def sdf_and_color(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both at once (one evaluation of the parts); the SDF is differentiable, the colour is not."""
        points = _check_points(points)
        prog = self._program(points)
        sdfs, rgbs = [], []
        for c in points.split(_CHUNK):
            folded = self._fold(c)
            lin = prog.linear(folded)
            d = prog.part_distances(folded, lin)
            with torch.no_grad():
                rgbs.append(prog.colors(folded.detach(), d.detach(), lin.detach()))
            sdfs.append(-d.amin(0))
        if len(sdfs) == 1:
            return sdfs[0], rgbs[0]
        return torch.cat(sdfs), torch.cat(rgbs)

    def bounds(self) -> torch.Tensor:
        """``(2, 3)`` float64 (min row, max row): an axis-aligned box containing the shape (tight up to the
        rounding of rotated parts)."""
        boxes = np.stack([part.prim.aabb() for part in self._parts])
        lo, hi = boxes[:, 0].min(0), boxes[:, 1].max(0)
        x = max(abs(lo[0]), abs(hi[0]))  # mirror-symmetric in x
        lo[0], hi[0] = -x, x
        return torch.tensor(np.stack([lo, hi]), dtype=torch.float64)

    def is_consistent(self) -> bool:
        """Whether the parts fit together as the family intends (and the shape fits the 0.45 cube)."""
        b = self.bounds()
        return bool(_CONSISTENT[self.category](self.params)) and bool(b.abs().max() <= HALF_EXTENT)

    # -- samples ---------------------------------------------------------------------------------------------

    def project(self, points: torch.Tensor, iterations: int = 8) -> torch.Tensor:
        """Move points onto the zero set; returns detached points (check ``sdf`` for the few that did not
        arrive within ``iterations``).

        Outside, ``p <- p - sdf(p) * n`` with ``n`` the unit SDF gradient at the current point: one step is exact
        where the SDF is (a union of exact parts), and a step never crosses the surface because ``|sdf|`` never
        exceeds the distance. Inside, the union's value is only a lower bound (a point in the overlap of two
        parts would bounce between their hidden faces), so the point marches with steps ``sdf(p)`` along the
        outward direction of its first gradient, fixed: again never crossing, and stopping on the surface.
        """
        p = _check_points(points).detach().clone()
        stop = 4 * torch.finfo(p.dtype).eps  # points this close stop early (the rest iterate on alone)
        active = torch.arange(p.shape[0], device=p.device)
        first = torch.zeros_like(p)
        for it in range(iterations):
            if it:
                with torch.no_grad():
                    active = active[self.sdf(p[active]).abs() > stop]
            if active.numel() == 0:
                break
            with torch.enable_grad():
                q = p[active].requires_grad_(True)
                s = self.sdf(q)
                (grad,) = torch.autograd.grad(s.sum(), q)
            s = s.detach()
            n = grad / grad.norm(dim=1, keepdim=True).clamp_min(1e-12)
            if it == 0:
                first = n
            step = torch.where((s > 0)[:, None], first[active] if it else n, n)
            p[active] = q.detach() - s[:, None] * step
        return p

    def surface_points(self, n: int, generator: torch.Generator | None = None, *, device=None,
                       band: float = 0.02, tolerance: float = 1e-4) -> torch.Tensor:
        """``(n, 3)`` float32 points on the surface, roughly uniform by area: uniform points in the shape's box,
        those within ``band`` outside the surface projected onto it (:meth:`project`), kept when
        ``|sdf| < tolerance`` after."""
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        device = _device(generator, device)
        if n == 0:
            return torch.zeros((0, 3), device=device)
        b = self.bounds().to(device=device, dtype=torch.float32)
        lo, hi = (b[0] - band).clamp(-0.5, 0.5), (b[1] + band).clamp(-0.5, 0.5)
        out, have, rate = [], 0, 0.05
        for _ in range(200):
            if have >= n:
                break
            m = int(min(2_000_000, max(4096, 1.3 * (n - have) / max(rate, 1e-3))))
            p = lo + (hi - lo) * torch.rand((m, 3), generator=generator, device=device)
            with torch.no_grad():
                s = self.sdf(p)
                p = p[(s <= 0) & (s > -band)]  # outside, where the union is exact: (mostly) one step
            p = self.project(p, iterations=8)
            with torch.no_grad():
                p = p[self.sdf(p).abs() < tolerance]
            rate = max(p.shape[0] / m, 1e-4)
            out.append(p)
            have += p.shape[0]
        if have < n:
            raise RuntimeError(f"{self.name}: found only {have} of {n} surface points")
        return torch.cat(out)[:n]

    def sample(self, n_surface: int, n_uniform: int, generator: torch.Generator | None = None,
               surface_std: float = 0.01, *, device=None) -> SDFSamples:
        """Training samples: ``n_surface`` surface points jittered by ``N(0, surface_std)`` then ``n_uniform``
        uniform points in ``[-0.5, 0.5]^3``, with their SDF (> 0 inside) and colour, float32. ``device`` defaults
        to the generator's (else cpu)."""
        if isinstance(n_uniform, bool) or not isinstance(n_uniform, numbers.Integral) or n_uniform < 0:
            raise ValueError(f"n_uniform must be a non-negative int, got {n_uniform!r}")
        device = _device(generator, device)
        surf = self.surface_points(n_surface, generator, device=device)
        near = surf + surface_std * torch.randn(surf.shape, generator=generator, device=device)
        uni = torch.rand((int(n_uniform), 3), generator=generator, device=device) - 0.5
        points = torch.cat([near, uni]).float()
        with torch.no_grad():
            sdf, rgb = self.sdf_and_color(points)
        return SDFSamples(points, sdf.float(), rgb.float())

    # -- mesh ------------------------------------------------------------------------------------------------

    def mesh(self, resolution: int = 64, device=None, snap: bool = True):
        """``trimesh.Trimesh`` (``process=False``) of the zero set by the project's marching tetrahedra on
        ``tet_grid(resolution)``: closed, outward faces, uint8 RGBA vertex colours.

        With ``snap`` the vertices are then moved onto the exact zero set (:meth:`project`; a vertex moves at
        most one grid cell, else it stays): the topology is marching tets', but thin parts (plates about one cell
        thick, which linear interpolation of their tent-shaped SDF makes thinner) keep their thickness.
        """
        import trimesh

        from ..ops import marching_tets, tet_grid

        verts, tets = tet_grid(resolution, device=device)
        with torch.no_grad():
            s = self.sdf(verts)
            mv, mf = marching_tets(verts, tets, s)
        if snap and mv.shape[0]:
            q = self.project(mv, iterations=6)
            with torch.no_grad():
                ok = ((q - mv).norm(dim=1) <= 1.0 / resolution) & (self.sdf(q).abs() <= self.sdf(mv).abs())
            mv = torch.where(ok[:, None], q, mv)
        with torch.no_grad():
            rgb = self.color(mv) if mv.shape[0] else mv.new_zeros((0, 3))
        colors = np.concatenate([np.round(rgb.cpu().numpy() * 255), np.full((rgb.shape[0], 1), 255)], 1)
        return trimesh.Trimesh(vertices=mv.cpu().numpy().astype(np.float64), faces=mf.cpu().numpy(),
                               vertex_colors=colors.astype(np.uint8), process=False)

    # -- edits and serialisation -----------------------------------------------------------------------------

    def with_changes(self, **changes) -> "ProceduralShape":
        new = self.params.with_changes(**changes)
        tag = ",".join(f"{k}={_fmt(v)}" for k, v in sorted(changes.items()))
        return ProceduralShape(self.category, new, f"{self.name}+{tag}")

    def edit(self, name: str, value) -> "ParamEdit":
        return edit_shape(self, name, value)

    def to_dict(self) -> dict:
        return {"category": self.category, "name": self.name, "params": self.params.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "ProceduralShape":
        return cls(d["category"], params_from_dict(d["category"], d["params"]), d.get("name"))


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _device(generator, device) -> torch.device:
    if device is not None:
        return torch.device(device)
    return generator.device if generator is not None else torch.device("cpu")


def make_shape(category: str, seed: int) -> ProceduralShape:
    """``ProceduralShape(category, sample_params(category, seed), name=f"{category}-seed{seed}")``."""
    params = sample_params(category, seed)
    return ProceduralShape(category, params, f"{category}-seed{int(seed)}")


# ================================================================================================================
# edits: one parameter changed, a handle point on the part it moves and where that point goes


@dataclass(frozen=True)
class ParamEdit:
    """The intended edit of a shape: parameter ``name`` from ``old_value`` to ``new_value``. ``handle`` is a point
    on the surface of ``source`` on the part the parameter moves; ``target`` is the same material point on
    ``edited`` (on its surface). Points are world-space ``(x, y, z)`` tuples."""

    name: str
    old_value: float
    new_value: float
    handle: tuple
    target: tuple
    source: ProceduralShape
    edited: ProceduralShape

    def to_dict(self) -> dict:
        return {"name": self.name, "old_value": self.old_value, "new_value": self.new_value,
                "handle": list(self.handle), "target": list(self.target), "source": self.source.to_dict(),
                "edited": self.edited.to_dict()}


def _check_editable(category: str, name: str) -> None:
    if name not in EDITABLE[_check_category(category)]:
        raise ValueError(f"{name!r} is not an editable {category} parameter; choose from "
                         f"{', '.join(EDITABLE[category])}")


def handle_point(category: str, params, name: str) -> tuple:
    """World-space surface point on the part that editable parameter ``name`` moves (e.g. the top centre of a
    chair back), as a function of ``params``: evaluated with changed parameters it gives the edit's target."""
    _check_editable(category, name)
    return tuple(float(x) for x in _HANDLES[category](params)[name])


def handle_points(category: str, params, name: str) -> list[tuple]:
    """Surface points on every part that editable parameter ``name`` moves, :func:`handle_point` first, e.g. both
    side edges of a table top for ``top_width`` (the top widens both ways) or the seat front and the back top for
    a chair's ``leg_length`` (everything above the legs rises). Evaluated with the changed parameters they give the
    targets: the handles a point-drag needs to say the whole edit, where one handle would leave it ambiguous."""
    _check_editable(category, name)
    return [tuple(float(x) for x in q) for q in _HANDLE_SETS[category](params)[name]]


def edit_range(shape: ProceduralShape, name: str, steps: int = 64) -> tuple[float, float]:
    """The interval of values of ``name`` (within PARAM_RANGES, around the current value) for which the edited
    shape stays consistent and inside the 0.45 cube."""
    _check_editable(shape.category, name)
    lo, hi = PARAM_RANGES[shape.category][name]
    cur = float(getattr(shape.params, name))
    ok = lambda v: ProceduralShape(shape.category, shape.params.with_changes(**{name: v})).is_consistent()  # noqa
    grid = np.linspace(lo, hi, steps)
    left = right = min(max(cur, lo), hi)
    for v in grid[::-1]:
        if v < left and ok(float(v)):
            left = float(v)
        elif v < left:
            break
    for v in grid:
        if v > right and ok(float(v)):
            right = float(v)
        elif v > right:
            break
    return left, right


def edit_shape(shape: ProceduralShape, name: str, value) -> ParamEdit:
    """Change one editable parameter; the handle is :func:`handle_point` before, the target after."""
    _check_editable(shape.category, name)
    edited = shape.with_changes(**{name: float(value)})
    return ParamEdit(name, float(getattr(shape.params, name)), float(value),
                     handle_point(shape.category, shape.params, name),
                     handle_point(shape.category, edited.params, name), shape, edited)


def sample_edit(shape: ProceduralShape, seed: int, name: str | None = None, min_change: float = 0.25) -> ParamEdit:
    """A seeded random edit: an editable parameter (or ``name``) moved to a value of :func:`edit_range` at least
    ``min_change`` of that range away from its value (or as far as the range allows)."""
    rng = np.random.default_rng(_check_seed(seed))
    if name is None:
        names = EDITABLE[shape.category]
        name = names[int(rng.integers(len(names)))]
    lo, hi = edit_range(shape, name)
    cur = float(getattr(shape.params, name))
    gap = min_change * (hi - lo)
    below, above = (lo, cur - gap), (cur + gap, hi)
    sides = [s for s in (below, above) if s[1] > s[0]]
    if not sides:
        value = hi if hi - cur >= cur - lo else lo
    else:
        a, b = sides[int(rng.integers(len(sides)))]
        value = float(rng.uniform(a, b))
    return edit_shape(shape, name, value)
