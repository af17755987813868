"""The next view: where to put the camera so that the next frame best settles a doubtful fit.

A flagged fit (an ambiguous pose, or a suspect verdict) is a set of *hypotheses*: the
result, its ``alternatives`` (each with its own pose and latent), and the result turned
about the up axis by ``TURNS_DEG`` (the yaw an ambiguous view leaves open). Each gets a
probability ∝ ``exp(−energy_gap / GAP_SCALE) · exp(−free_space / FREE_SCALE)``: a pose
that explains the points worse, or puts its shape where a camera saw through, is less
likely. Each hypothesis's completed shape is rendered from every candidate view of the
reachable set (:class:`Reach`: distances, elevations above the horizontal and azimuths
about the object's centre, all in the base frame) into a coarse depth map (z-buffer
splatting of the completed points at ``RENDER_WIDTH`` pixels across), and each view is
scored by the expected depth disagreement of two hypotheses drawn by probability over the
object's pixels (each pixel's difference capped at ``CAP`` metres; a pixel one hypothesis
covers and the other does not counts ``CAP``). The best view is returned with its score as
``gain`` (metres; 0: the hypotheses would all look alike).

*Grasp doubt* (:func:`grasp_doubt`): the probability, over the same hypotheses weighed by the
observed points too (a turn is less likely by ``exp(−Δ / UNEXPLAINED_SCALE)``, Δ the
fraction of the points it leaves unexplained beyond the result's own), that a grasp lies
more than ``DOUBT_DISTANCE`` from where the result puts it (each hypothesis moves the
result's completed points near the grasp; the points correspond one to one). A fit that is
neither ambiguous nor suspect can still leave its grasp open — a mug from 45° above and
behind, its handle's top seen over the rim and the rest hidden, is fitted with a clear energy
gap yet its handle 11–15 mm off — and there the turns that hide the handle explain the points
about as well as the result. ``LOOK_DOUBT`` is the doubt at which the loop looks again anyway.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from shapespace.core.errors import InvalidInputError
from shapespace.core.metrics import rms_radius
from shapespace.core.perception.camera import Intrinsics

__all__ = ["CAP", "DOUBT_DISTANCE", "DOUBT_NEIGHBOURS", "EXPLAINED", "FREE_SCALE",
           "GAP_SCALE",
           "LOOK_DOUBT",
           "RENDER_WIDTH", "TURNS_DEG", "UNEXPLAINED_SCALE", "NextView", "Reach",
           "candidate_poses", "depth_disagreement", "fit_grasp_doubt", "grasp_doubt",
           "grasp_points", "hypotheses",
           "propose_next_view", "next_view_of_depth", "propose_view", "render_points",
           "RENDER_POINTS", "unexplained"]

# The result turned about the up axis: the yaw an ambiguous view leaves open. A body hides a
# handle anywhere in an arc of ~70°, and the result may sit at either end of it, so the turns
# reach ±90°: with ±40° the proposal chose views that separate turns of a wrong result (often
# only ~40° round the body, the handle still at the silhouette's edge) rather than ones that
# show where the handle can be.
TURNS_DEG = (-90.0, -60.0, -30.0, 30.0, 60.0, 90.0)
GAP_SCALE = 0.05  # energy per point: an alternative 0.15 worse (the ambiguity gap) is e^-3
FREE_SCALE = 0.02  # 2 % of the shape in a frame's free space: e^-1
EXPLAINED = 0.1  # an observed point within this × the shape's RMS radius is explained by it
UNEXPLAINED_SCALE = 0.01  # 1 % more of the observed points left unexplained: e^-1
DOUBT_DISTANCE = 0.01  # metres: a grasp moved farther than this is another grasp
DOUBT_NEIGHBOURS = 8  # completed points nearest a grasp that stand for it
# the grasp doubt at which a fit that is not flagged looks again all the same. Chosen on
# rendered first frames of the look-again benchmark's held-out mugs from all round (seed
# 1000, 10 azimuths x 2 elevations, both sensor models; bench_look_again.py --trigger): 90 %
# of the right unflagged fits have doubts below 0.07-0.08; any threshold in (0.112, 0.147]
# asks needlessly on 6 of 153 of them and catches the one wrong unflagged fit with a doubt
# above 0.03 (0.147); 0.13 is the middle. Checked on seed 2000: look_again_trigger.md
LOOK_DOUBT = 0.13
RENDER_WIDTH = 80  # pixels across the coarse depth maps (640 → 80: one pixel ≈ 1 cm at 1 m)
CAP = 0.05  # metres: a pixel's depth disagreement counts at most this
RENDER_POINTS = 500  # each completed shape is rendered from every k-th point, about this many


@dataclass(frozen=True)
class Reach:
    """The views a caller can reach, about the object's centre in the base frame:
    ``distance`` metres ``(low, high)`` (``None``: the current camera's distance),
    ``elevation_deg`` above the horizontal, ``azimuth_deg`` ``(from, to)`` anticlockwise
    from the base's +x (``(0, 360)``: all around), and the steps of each grid."""

    distance: tuple[float, float] | None = None
    elevation_deg: tuple[float, float] = (10.0, 70.0)
    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    distances: int = 1
    elevations: int = 4
    azimuths: int = 24

    def check(self) -> None:
        """:class:`InvalidInputError` naming the first bad field."""
        if self.distance is not None:
            lo, hi = (float(v) for v in self.distance)
            if not (0.05 <= lo <= hi <= 20.0):
                raise InvalidInputError("reach distance must be 0.05 <= low <= high <= 20 m")
        lo, hi = (float(v) for v in self.elevation_deg)
        if not -89.0 <= lo <= hi <= 89.0:
            raise InvalidInputError("reach elevation must be -89 <= low <= high <= 89 degrees")
        a0, a1 = (float(v) for v in self.azimuth_deg)
        if not (math.isfinite(a0) and math.isfinite(a1) and 0.0 <= a1 - a0 <= 360.0):
            raise InvalidInputError("reach azimuth must be (from, to) with 0 <= to - from <= 360")
        for n in (self.distances, self.elevations, self.azimuths):
            if not (isinstance(n, int) and 1 <= n <= 72):
                raise InvalidInputError("reach steps must be integers in 1..72")


@dataclass(frozen=True)
class NextView:
    """The proposed view: ``camera_pose (4, 4)`` camera → base (optical frame, looking at the
    object's centre); ``gain`` its expected depth disagreement (metres); ``azimuth_deg``,
    ``elevation_deg``, ``distance`` where it stands; ``gains (V,)`` every candidate's score,
    ``poses (V, 4, 4)`` the candidates; ``weights (H,)`` the hypotheses' probabilities;
    ``seconds`` the proposal's time; ``doubt`` the fit's :func:`grasp_doubt` (``None``: not
    computed, no grasps given)."""

    camera_pose: np.ndarray
    gain: float
    azimuth_deg: float
    elevation_deg: float
    distance: float
    gains: np.ndarray
    poses: np.ndarray
    weights: np.ndarray
    seconds: float
    doubt: float | None = None

    def to_dict(self) -> dict:
        """The JSON form: ``{"camera_pose": 4x4 list, "gain": float, ...}``."""
        return {"camera_pose": np.asarray(self.camera_pose).tolist(), "gain": float(self.gain),
                "azimuth_deg": float(self.azimuth_deg),
                "elevation_deg": float(self.elevation_deg), "distance": float(self.distance),
                "hypotheses": len(self.weights),
                "grasp_doubt": None if self.doubt is None else float(self.doubt)}


def candidate_poses(center: np.ndarray, reach: Reach, current_distance: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The reachable views ``(V, 4, 4)`` (camera → base, looking at ``center (3,)``, base up
    +z) and their ``(V, 3)`` azimuth (deg), elevation (deg), distance (m)."""
    reach.check()
    c = np.asarray(center, dtype=float).reshape(3)
    lo, hi = reach.distance if reach.distance is not None else (current_distance,) * 2
    dists = np.linspace(lo, hi, reach.distances) if hi > lo else np.array([lo])
    e0, e1 = reach.elevation_deg
    elevs = np.linspace(e0, e1, reach.elevations) if e1 > e0 else np.array([e0])
    a0, a1 = reach.azimuth_deg
    full = a1 - a0 >= 360.0 - 1e-9
    azims = np.linspace(a0, a1, reach.azimuths, endpoint=not full) if a1 > a0 \
        else np.array([a0])
    grid = np.array(np.meshgrid(azims, elevs, dists, indexing="ij")).reshape(3, -1).T
    a, e = np.radians(grid[:, 0]), np.radians(grid[:, 1])
    toward = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=1)
    eyes = c + grid[:, 2:3] * toward
    # look_at for all at once: z towards the centre, x = z × up (base +z), y = z × x
    z = -toward
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x, axis=1, keepdims=True)  # elevations within ±89°: never along up
    y = np.cross(z, x)
    poses = np.tile(np.eye(4), (len(grid), 1, 1))
    poses[:, :3, :3] = np.stack([x, y, z], axis=2)
    poses[:, :3, 3] = eyes
    return poses, grid


def render_points(shapes: np.ndarray, poses: np.ndarray, intrinsics: Intrinsics,
                  width: int = RENDER_WIDTH) -> np.ndarray:
    """Coarse depth maps ``(V, H, h, w)`` (metres, ``inf`` where nothing) of the point sets
    ``shapes (H, M, 3)`` (base frame) seen by the cameras ``poses (V, 4, 4)`` (camera →
    base) with ``intrinsics`` scaled to ``width`` pixels across: each point splatted on its
    pixel, the nearest kept (a z-buffer)."""
    if not (intrinsics.width and intrinsics.height):
        raise InvalidInputError("the next view needs the camera's image size")
    f = width / intrinsics.width
    w, h = int(width), max(1, int(round(intrinsics.height * f)))
    fx, fy, cx, cy = intrinsics.fx * f, intrinsics.fy * f, (intrinsics.cx + 0.5) * f - 0.5, \
        (intrinsics.cy + 0.5) * f - 0.5
    S = np.asarray(shapes, dtype=np.float32)
    P = np.asarray(poses, dtype=np.float32)
    V, H, M = len(P), S.shape[0], S.shape[1]
    R, t = P[:, :3, :3], P[:, :3, 3]
    # camera-frame points (V, H, M, 3): (p - t) R, i.e. R^T (p - t) per point
    cam = (S.reshape(1, H * M, 3) - t[:, None, :]) @ R
    cam = cam.reshape(V, H, M, 3)
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(fx * cam[..., 0] / z + cx)
        v = np.rint(fy * cam[..., 1] / z + cy)
    ok = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    plane = (np.arange(V)[:, None, None] * H + np.arange(H)[None, :, None]) * (w * h)
    flat = (plane + v.clip(0, h - 1).astype(np.int64) * w + u.clip(0, w - 1).astype(np.int64))
    buf = np.full(V * H * w * h, np.inf, dtype=np.float32)
    np.minimum.at(buf, flat[ok], z[ok])
    return buf.reshape(V, H, h, w)


def depth_disagreement(depths: np.ndarray, weights: np.ndarray, cap: float = CAP) -> np.ndarray:
    """Each view's expected depth disagreement ``(V,)`` (metres) of two hypotheses drawn
    independently with probabilities ``weights (H,)``, over the pixels any hypothesis covers
    in ``depths (V, H, h, w)`` (``inf``: uncovered): per pixel ``min(|z_i − z_j|, cap)``,
    ``cap`` where only one of the two covers it."""
    D = np.asarray(depths, dtype=float)
    p = np.asarray(weights, dtype=float)
    p = p / p.sum()
    V, H = D.shape[:2]
    Z = D.reshape(V, H, -1).transpose(0, 2, 1)  # (V, P, H)
    C = np.isfinite(Z)
    any_cov = C.any(axis=2)  # (V, P): the object's pixels in each view
    view = np.nonzero(any_cov)[0]
    z, c = Z[any_cov], C[any_cov]  # (K, H) over the covered pixels only
    zz = np.where(c, z, 0.0)
    # Σ_ij p_i p_j d_ij = 2 Σ_{i<j} p_i p_j d_ij (d symmetric, d_ii = 0): one (K,) pass per
    # pair instead of (K, H, H) arrays, the proposal's largest cost (~1/3 of the time, the
    # same values to rounding)
    per_pixel = np.zeros(len(z))
    for i in range(H):
        for j in range(i + 1, H):
            ci, cj = c[:, i], c[:, j]
            d = np.where(ci & cj, np.minimum(np.abs(zz[:, i] - zz[:, j]), cap),
                         np.where(ci ^ cj, cap, 0.0))
            per_pixel += (2.0 * p[i] * p[j]) * d
    total = np.bincount(view, weights=per_pixel, minlength=V)
    n_pix = np.maximum(any_cov.sum(1), 1)
    return total / n_pix


def hypotheses(result, *, up: object = (0.0, 0.0, 1.0),
               free_space: Callable[[np.ndarray], float] | None = None,
               turns_deg: tuple[float, ...] = TURNS_DEG,
               observed: np.ndarray | None = None,
               explained: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The completed shapes ``(H, M, 3)`` of a fit's hypotheses (the result, its
    ``alternatives``, the result turned about ``up`` through its centroid by ``turns_deg``)
    in the result's frame, and their probabilities ``(H,)`` (see the module docstring).
    ``observed (N, 3)`` (the fit's points, same frame) with ``explained`` (metres; ``None``:
    ``EXPLAINED`` × the result's RMS radius, as the fit quality's distance): a turn is less
    likely by ``exp(−Δ / UNEXPLAINED_SCALE)``, Δ the fraction of the points it leaves
    farther than ``explained`` from its shape beyond the result's own (an alternative's
    energy gap already says how it explains the points)."""
    S, logw, n_fit = _hypotheses(result, up, free_space, turns_deg, None)
    if observed is not None:
        logw = logw + _points_logw(S, n_fit, observed, explained)
    return S, _normalised(logw)


def _hypotheses(result, up, free_space, turns_deg, result_free: float | None
                ) -> tuple[np.ndarray, np.ndarray, int]:
    """The shapes ``(H, M, 3)``, their log-weights by energy gap and free space ``(H,)``
    (``result_free``: the result's own free space, if known), and how many of them come from
    the fit (the result and its alternatives)."""
    from shapespace.core.transforms import axis_angle_to_matrix

    base = np.asarray(result.completed, dtype=float)
    shapes, gaps = [base], [0.0]
    for alt in getattr(result, "alternatives", ()):
        shapes.append(np.asarray(alt.completed, dtype=float))
        gaps.append(max(float(alt.energy_gap), 0.0))
    n_fit = len(shapes)
    axis = np.asarray(up, dtype=float).reshape(3)
    axis = axis / np.linalg.norm(axis)
    c = base.mean(0)
    for deg in turns_deg:
        R = axis_angle_to_matrix(axis, math.radians(deg))
        shapes.append((base - c) @ R.T + c)
        gaps.append(0.0)
    S = np.stack(shapes)
    logw = -np.asarray(gaps) / GAP_SCALE
    if free_space is not None:
        logw -= np.array([float(result_free) if k == 0 and result_free is not None
                          else float(free_space(s)) for k, s in enumerate(S)]) / FREE_SCALE
    return S, logw, n_fit


def _points_logw(S: np.ndarray, n_fit: int, observed: np.ndarray,
                 explained: float | None) -> np.ndarray:
    """The log-weight ``(H,)`` the observed points give the turns (0 for the fit's own)."""
    out = np.zeros(len(S))
    if len(S) <= n_fit:
        return out
    if explained is None:  # as the fit quality's: a tenth of the shape's RMS radius
        explained = EXPLAINED * rms_radius(S[0])
    if not explained > 0:
        raise InvalidInputError("the distance that explains a point must be > 0")
    u = unexplained(S[[0, *range(n_fit, len(S))]], observed, explained)
    out[n_fit:] = -np.maximum(u[1:] - u[0], 0.0) / UNEXPLAINED_SCALE
    return out


def _normalised(logw: np.ndarray) -> np.ndarray:
    w = np.exp(logw - logw.max())
    return w / w.sum()


def unexplained(shapes: np.ndarray, observed: np.ndarray, distance: float) -> np.ndarray:
    """For each shape of ``shapes (H, M, 3)``, the fraction ``(H,)`` of ``observed (N, 3)``
    farther than ``distance`` (metres) from every one of its points."""
    from scipy.spatial import cKDTree

    Y = np.asarray(observed, dtype=float).reshape(-1, 3)
    if not len(Y):
        return np.zeros(len(shapes))
    return np.array([float((cKDTree(s).query(Y, distance_upper_bound=distance)[0]
                            > distance).mean()) for s in np.asarray(shapes, dtype=float)])


def grasp_points(grasps) -> np.ndarray:
    """Where each grasp closes: the position ``(G, 3)`` of its last pose."""
    return np.array([np.asarray(g.poses[-1].position, dtype=float) for g in grasps]
                    ).reshape(-1, 3)


def grasp_doubt(shapes: np.ndarray, weights: np.ndarray, points: np.ndarray,
                distance: float = DOUBT_DISTANCE, neighbours: int = DOUBT_NEIGHBOURS) -> float:
    """The probability that a grasp at one of ``points (G, 3)`` on the result (``shapes[0]``,
    of ``shapes (H, M, 3)``, corresponding point for point) lies more than ``distance``
    metres from where a hypothesis drawn with ``weights (H,)`` puts it: each grasp stands for
    its ``neighbours`` nearest completed points and moves by the mean length of their
    displacements; the largest over the grasps (0 without grasps)."""
    S = np.asarray(shapes, dtype=float)
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    p = np.asarray(weights, dtype=float)
    if not len(P):
        return 0.0
    if S.ndim != 3 or len(p) != len(S):
        raise InvalidInputError("shapes (H, M, 3) and weights (H,) must agree")
    k = min(int(neighbours), S.shape[1])
    d2 = ((S[0][None, :, :] - P[:, None, :]) ** 2).sum(-1)  # (G, M)
    near = np.argpartition(d2, k - 1, axis=1)[:, :k]  # (G, k)
    moved = np.linalg.norm(S[:, near] - S[0][near][None], axis=-1).mean(-1)  # (H, G)
    off = moved > distance
    return float(((p / p.sum())[:, None] * off).sum(0).max())


def propose_view(shapes: np.ndarray, weights: np.ndarray, camera_pose: np.ndarray,
                 intrinsics: Intrinsics, reach: Reach | None = None) -> NextView:
    """The view of ``reach`` (default :class:`Reach`: the current camera's distance from the
    shapes' centre, 10–70° elevation, all around) that best separates the hypotheses
    ``shapes (H, M, 3)`` (base frame) with probabilities ``weights (H,)``, for a camera of
    these ``intrinsics`` now at ``camera_pose (4, 4)`` (camera → base)."""
    t0 = time.perf_counter()
    S = np.asarray(shapes, dtype=float)
    if S.ndim != 3 or S.shape[2] != 3 or len(S) < 1 or S.shape[1] < 1:
        raise InvalidInputError("shapes must be (H, M, 3)")
    if not np.isfinite(S).all():
        raise InvalidInputError("shapes must be finite")
    reach = Reach() if reach is None else reach
    center = S[0].mean(0)
    S = S[:, :: max(1, S.shape[1] // RENDER_POINTS)]
    current = float(np.linalg.norm(np.asarray(camera_pose, dtype=float)[:3, 3] - center))
    poses, where = candidate_poses(center, reach, current)
    gains = depth_disagreement(render_points(S, poses, intrinsics), weights)
    best = int(np.argmax(gains))
    a, e, d = where[best]
    return NextView(poses[best], float(gains[best]), float(a), float(e), float(d), gains, poses,
                    np.asarray(weights, dtype=float), time.perf_counter() - t0)


def _doubt(S: np.ndarray, logw: np.ndarray, n_fit: int, grasps, observed: np.ndarray | None,
           explained: float | None) -> float:
    """The rule of a fit's grasp doubt, for :func:`fit_grasp_doubt` and
    :func:`propose_next_view` alike: :func:`grasp_doubt` of the ``grasps``' points under the
    hypotheses ``S (H, M, 3)`` with log-weights ``logw (H,)``, weighed by the ``observed``
    points too (does any turn that explains them keep the grasp open?)."""
    w = _normalised(logw) if observed is None else _normalised(
        logw + _points_logw(S, n_fit, observed, explained))
    return grasp_doubt(S, w, grasp_points(grasps))


def fit_grasp_doubt(result, grasps, *, up: object = (0.0, 0.0, 1.0),
                    free_space: Callable[[np.ndarray], float] | None = None,
                    observed: np.ndarray | None = None, explained: float | None = None,
                    result_free_space: float | None = None) -> float:
    """The grasp doubt of a fit ``result`` alone, without the view search: the ``doubt``
    :func:`propose_next_view` gives its view for the same arguments (the one compared with
    ``LOOK_DOUBT``), i.e. the :func:`grasp_doubt` of the :func:`grasp_points` of ``grasps``
    (the result's, its frame) under the result's hypotheses (``TURNS_DEG`` about ``up``,
    weighed by energy gap, ``free_space`` and the ``observed`` points, see
    :func:`hypotheses`). ``result_free_space``: ``free_space`` of the result's own completed
    shape when the caller has it already. No grasps (``[]``): 0; ``None`` is refused (the doubt
    is of grasps: pass the result's, e.g. ``DepthCompletion.grasps``)."""
    if grasps is None:
        raise InvalidInputError("fit_grasp_doubt needs the grasps whose doubt it measures (the "
                                "result's warped grasps, e.g. DepthCompletion.grasps)")
    S, logw, n_fit = _hypotheses(result, up, free_space, TURNS_DEG, result_free_space)
    return _doubt(S, logw, n_fit, grasps, observed, explained)


def propose_next_view(result, camera_pose: np.ndarray, intrinsics: Intrinsics, *,
                      to_base: np.ndarray | None = None,
                      free_space: Callable[[np.ndarray], float] | None = None,
                      up: object = (0.0, 0.0, 1.0), reach: Reach | None = None,
                      observed: np.ndarray | None = None, explained: float | None = None,
                      grasps=None, always: bool = True,
                      result_free_space: float | None = None) -> NextView | None:
    """The next view for a fit ``result``: its :func:`hypotheses` (in the result's frame,
    with ``free_space``, ``observed`` and ``explained`` there and ``up`` the base's up in
    that frame) moved to the base frame by ``to_base (4, 4)`` (``None``: the result is in
    the base frame), then :func:`propose_view` from the current ``camera_pose`` (camera →
    base). ``grasps`` (the result's, its frame): the :func:`grasp_doubt` of their
    :func:`grasp_points` under the hypotheses weighed by the ``observed`` points too is the
    view's ``doubt`` (:func:`fit_grasp_doubt` gives it alone). ``always=False`` (a fit that
    is not flagged): ``None`` (no view) unless that doubt reaches ``LOOK_DOUBT``.
    ``result_free_space``: ``free_space`` of the result's own completed shape when the caller
    has it already (the verdict's), not computed again. The
    view itself separates the hypotheses as weighed by energy gap and free space alone: a
    turn about the centroid shifts the body a little, and weighing that by the points turned
    the proposal back towards the side already seen (in the look-again benchmark it then
    chose views within ~30° of the first for some cases, which stayed 20-50 mm off)."""
    t0 = time.perf_counter()
    S, logw, n_fit = _hypotheses(result, up, free_space, TURNS_DEG, result_free_space)
    w = _normalised(logw)
    doubt = None if grasps is None else _doubt(S, logw, n_fit, grasps, observed, explained)
    if not always and (doubt is None or doubt < LOOK_DOUBT):
        return None
    if to_base is not None:
        T = np.asarray(to_base, dtype=float)
        S = S @ T[:3, :3].T + T[:3, 3]
    nv = propose_view(S, w, camera_pose, intrinsics, reach)
    from dataclasses import replace

    return replace(nv, seconds=time.perf_counter() - t0, doubt=doubt)


def next_view_of_depth(done, depth: np.ndarray, intrinsics: Intrinsics, *,
                       reach: Reach | None = None, always: bool = False) -> NextView | None:
    """The next view for a one-frame :class:`~shapespace.core.perception.depth.DepthCompletion`
    ``done`` of ``depth (H, W)``: ``None`` without a camera pose, or (unless ``always``) when
    the fit is neither ambiguous nor suspect and its grasps' :func:`grasp_doubt` is below
    ``LOOK_DOUBT``. The fit is in the camera frame; its hypotheses are judged by that frame's
    free space and points and moved to the base frame by the camera pose."""
    from shapespace.core.perception.camera import up_in_camera
    from shapespace.core.perception.free_space import free_space_violation

    pose = done.observation.camera_pose
    if pose is None:
        return None
    flagged = bool(done.result.ambiguous or (done.assessment is not None
                                             and done.assessment.suspect))
    h, w = np.asarray(depth).shape
    intr = intrinsics.with_size(w, h)
    return propose_next_view(done.result, pose, intr, to_base=pose,
                             free_space=lambda c: free_space_violation(c, depth, intr),
                             up=up_in_camera(pose), reach=reach,
                             observed=done.observation.points, grasps=done.grasps,
                             always=flagged or always)
