"""The request and response bodies of the REST API (pydantic models; their JSON schemas are the
OpenAPI components). Request bodies are strict: no booleans or strings as numbers, unknown
fields are errors. Quaternions are ``[w, x, y, z]``; lengths are metres.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class ErrorBody(BaseModel):
    """The body of every error response."""

    detail: str = Field(examples=["unknown model 'kettle'"])


class _Strict(BaseModel):
    # strict: no booleans as numbers, no strings as numbers; unknown fields are errors
    model_config = ConfigDict(strict=True, extra="forbid")


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Quat = Annotated[list[float], Field(min_length=4, max_length=4)]
Source = Literal["shipped", "user"]  # which copy of a model (app.service.user_data.SOURCES)


class Health(BaseModel):
    status: Literal["ok"]
    version: str
    models: int
    running_fits: int
    max_concurrent_fits: int
    viewer_port: int | None = Field(description="port of the viser viewer, null when not running")


class ModelSummary(BaseModel):
    name: str = Field(examples=["mug"])
    category: str = Field(examples=["mug"])
    instances: int = Field(description="number of training instances", examples=[22])
    q: int = Field(description="latent dimension", examples=[5])
    points: int = Field(description="canonical points M", examples=[1000])
    source: Source = Field(
        description="shipped: the read-only model shipped with shapespace; user: the copy in "
        "the user's models folder (edited or trained there)", examples=["shipped"])


class ModelInfo(BaseModel):
    name: str
    source: Source = Field(
        description="which copy this is: shipped (read-only; saving grasps copies it to the "
        "user's models folder first) or user")
    folder: str = Field(description="the model folder shown (on the server's machine)")
    category: str
    q: int
    points: int
    instances: list[str]
    latent_std: list[float] = Field(description="spread of each latent component (q,)")
    explained_variance: list[float] = Field(description="variance ratio per component (q,)")
    training_latents: dict[str, list[float]] = Field(description="instance name -> latent (q,)")
    grasps_version: int
    card: dict[str, Any] = Field(description="the model card (model.json)")


class PoseModel(_Strict):
    name: str = Field("pose", examples=["grasp"])
    position: Vec3 = Field(description="metres", examples=[[0.06, 0.0, 0.05]])
    quaternion: Quat = Field(
        [1.0, 0.0, 0.0, 0.0], description="unit quaternion [w, x, y, z]", examples=[[1, 0, 0, 0]]
    )
    params: dict[str, float] = Field(default_factory=dict, examples=[{"opening": 0.08}])


MAX_GRASPS = 64  # per model (app.service.validation.MAX_GRASPS)
MAX_GRASP_POSES = 16  # per grasp
MAX_WARP_POSES = 256  # per warp request


class GraspModel(_Strict):
    name: str = Field(examples=["handle"])
    poses: list[PoseModel] = Field(min_length=1, max_length=MAX_GRASP_POSES)


class ShapeOut(BaseModel):
    latent: list[float] | None = Field(None, description="(q,); absent for the canonical")
    points: list[list[float]] = Field(description="(M, 3) metres, canonical frame")
    grasps: list[GraspModel] = Field(description="the model's grasps warped onto this shape")
    alpha: float | None = None


class ShapeIn(_Strict):
    latent: list[float] = Field(description="latent vector (q,)", examples=[[0.0, 0.0]])


class InterpolateIn(_Strict):
    a: str | list[float] = Field(description="instance name or latent (q,)", examples=["mug_001"])
    b: str | list[float] = Field(description="instance name or latent (q,)", examples=["mug_002"])
    alpha: float = Field(description="0 gives a, 1 gives b; may leave [0, 1]", examples=[0.5])


class GraspsOut(BaseModel):
    version: int = Field(description="increases by one on every save; 0 = none saved yet")
    grasps: list[GraspModel]


class GraspsIn(_Strict):
    version: int = Field(description="the version the edit is based on (from GET)")
    grasps: list[GraspModel] = Field(max_length=MAX_GRASPS)


class VersionOut(BaseModel):
    version: int
    source: Source | None = Field(None, description="the copy the save went to: user (a save "
                                  "of a shipped model first copies it to the user's models "
                                  "folder, which is used from then on)")
    folder: str | None = Field(None, description="the model folder saved to")


class WarpIn(_Strict):
    latent: list[float] = Field(description="latent vector (q,)")
    pose: PoseModel | None = Field(None, description="one canonical-frame pose")
    poses: list[PoseModel] | None = Field(
        None, max_length=MAX_WARP_POSES, description="several canonical-frame poses"
    )
    rotation: Quat = Field([1.0, 0.0, 0.0, 0.0], description="rigid rotation [w, x, y, z]")
    translation: Vec3 = Field([0.0, 0.0, 0.0], description="rigid translation, metres")
    scale: float = Field(1.0, description="uniform scale of the rigid transform")
    carry: Literal["anchor", "field"] = Field(
        "anchor",
        description="anchor (default): the poses are one grasp motion; the pose nearest to "
        "the canonical surface goes through the field and the others keep their offset and "
        "relative orientation to it (as in the grasps of /complete and /shape); field: every "
        "pose goes through the field on its own",
    )

    model_config = ConfigDict(
        strict=True,
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "latent": [0.5, -0.2],
                    "pose": {
                        "name": "grasp",
                        "position": [0.06, 0.0, 0.05],
                        "quaternion": [1, 0, 0, 0],
                    },
                }
            ]
        },
    )


class WarpOut(BaseModel):
    poses: list[PoseModel] = Field(description="warped poses: x' = s R (p + v(p)) + t")


class CompleteJSON(_Strict):
    points: list[Vec3] = Field(description="observed cloud (N, 3), metres, N >= 10")
    estimate_scale: bool | None = None
    starts: int | None = Field(None, ge=1, le=64)
    max_iterations: int | None = Field(None, ge=1, le=1000)
    energy: Literal["cpd", "paper"] | None = None
    rotations: Literal["yaw", "full"] | None = None
    retry: bool | None = None
    occlusion: bool | None = None
    free_space: bool | None = Field(
        None, description="on an ambiguous view with a viewpoint, choose the pose by what the "
        "sensor saw around the cloud (default true)")
    viewpoint: Vec3 | None = Field(
        None, description="sensor position in the cloud's frame, metres ([0, 0, 0] for camera "
        "coordinates); default: estimated from the fit")
    rescale: bool | None = Field(
        None, description="rescale a cloud in the wrong unit (e.g. millimetres) instead of "
        "refusing it with 422")
    up: Vec3 | None = Field(
        None, description="the direction the object stands along, in the cloud's frame (e.g. "
        "the base frame's +z seen from the camera); the yaw starts turn about it. Default: the "
        "cloud's +z", examples=[[0.0, -0.7071, -0.7071]])
    rotation_prior: float | None = Field(
        None, ge=0, le=1000, description="the object stands roughly in the model's canonical "
        "orientation in the cloud's frame (a weight; 0: none, the default; 20: the grasp "
        "trials'): what the view leaves open (a hidden handle's yaw) is decided towards it")
    refine: bool | None = Field(
        None, description="refine the grasps on the completed mesh (a model with a surface; "
        "default false): see `refinement` in the answer")


class Alternative(BaseModel):
    """A distinct pose hypothesis of an ambiguous view (> 30° from the result's), refined like
    the result, with the model's grasps warped through it."""

    rank: int = Field(description="1 = the best alternative")
    latent: list[float] = Field(description="(q,)")
    rotation: list[float] = Field(description="[w, x, y, z]")
    translation: list[float]
    scale: float
    energy_gap: float = Field(description="energy per point above the result's (coarse level)")
    fit_quality: float
    start: str
    grasps: list[GraspModel] = Field(description="grasps warped through this hypothesis")


class MaskOut(BaseModel):
    """The object's pixels used by the fit (from the mask, box, seed or the segmentation)."""

    width: int
    height: int
    pixels: int = Field(description="number of object pixels")
    bbox: list[int] | None = Field(description="[u_min, v_min, u_max, v_max], inclusive")
    rle: dict[str, list[int]] = Field(
        description="COCO uncompressed run-length: {size: [H, W], counts}: column-major runs "
        "starting with background (pycocotools.mask.frPyObjects reads it)")
    png: str = Field(description="base64 of an 8-bit PNG of the mask (255 = object)")


class PlaneOut(BaseModel):
    normal: list[float] = Field(description="unit, camera frame, towards the camera")
    offset: float = Field(description="normal . p + offset = 0 (metres)")
    inlier_rms: float


class AlternativeInBase(BaseModel):
    rank: int
    rotation: list[float]
    translation: list[float]
    grasps: list[GraspModel]


class BaseFrameOut(BaseModel):
    frame: Literal["base"]
    rotation: list[float] = Field(description="[w, x, y, z]; base ≈ s R (shape) + t")
    translation: list[float]
    points: list[list[float]] = Field(description="completed shape (M, 3), base frame")
    grasps: list[GraspModel] = Field(description="grasps in the base frame")
    alternatives: list[AlternativeInBase]


class NextViewOut(BaseModel):
    """The view that would best settle a flagged fit, or one that leaves its grasps in
    doubt."""

    camera_pose: list[list[float]] = Field(description="camera -> base (4x4), optical frame, "
                                           "looking at the object")
    gain: float = Field(description="expected depth disagreement (m) of the fit's hypotheses "
                        "over the object's pixels from there: 0 = they would look alike")
    azimuth_deg: float = Field(description="about the object, from the base's +x")
    elevation_deg: float = Field(description="above the base's horizontal")
    distance: float = Field(description="metres from the object's centre")
    hypotheses: int = Field(description="hypotheses compared")
    grasp_doubt: float | None = Field(
        None, description="the probability, over the hypotheses, that a grasp lies more than "
        "10 mm from where the fit puts it; a fit that is not flagged proposes a view when this "
        "reaches the look-again threshold (core.perception.next_view.LOOK_DOUBT)")


class MeshOut(BaseModel):
    """The completed mesh: the model's canonical surface through the fitted field."""

    vertices: int
    faces: int
    folded: bool = Field(description="the field folds the surface over itself (then suspect)")
    notes: list[str]


class GraspRefinementOut(BaseModel):
    """What refining one grasp on the completed mesh changed (``core.grasping.refine``)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="the grasp")
    feasible: bool = Field(description="contacts found, the part fits the jaw, and the gripper "
                           "is free within the back-off limit; an infeasible grasp is left "
                           "as warped")
    backoff: float = Field(description="metres moved back along the approach until the "
                           "gripper (palm, fingers at the travel opening) is free")
    shift: float = Field(description="metres moved along the closing axis to the middle of "
                         "the contacts")
    opening_before: float = Field(description="the grasp pose's opening as warped, metres")
    opening_after: float = Field(description="the local width between the contacts + the "
                                 "margin, metres")
    width: float | None = Field(description="the part between the fingers, metres (null: "
                                "none found)")
    contacts: list[list[float]] = Field(description="(2, 3) the contact points on the "
                                        "completed surface, `frame` (empty: none)")
    reason: str = Field(description="why not feasible (empty when feasible)")


class CompletionOut(BaseModel):
    """The answer of every completion, from every front end: ``POST /models/{name}/complete``
    (a cloud) and ``/complete-depth`` (a depth frame), ``shapespace complete --json`` (either),
    and in Python ``InferenceResult.to_dict()`` / ``DepthCompletion.to_dict()``
    (``core.fit.params``, ``core.perception.depth``), which produce these field names.

    Defined once, here. The fields up to ``alternatives`` are in every answer; those after it
    only where they apply (a depth frame's; absent from a cloud's answer, never null for
    "not applicable"). A new optional field is one line at the end, ``name: Type | None =
    Field(None, description=...)``, plus the producer that fills it; the README's field lists
    are checked against this class (``tests/app/api/test_one_answer.py``).
    """

    model_config = ConfigDict(extra="forbid")

    model: str | None = Field(description="the model's name (null: a model given in memory)")
    source: Source | None = Field(description="which copy of the model answered: shipped "
                                  "(read-only) or user (the user's models folder, or a folder "
                                  "given by path); null when not known")
    folder: str | None = Field(description="the model folder that answered (on the machine "
                               "that fitted)")
    frame: Literal["cloud", "camera", "base"] = Field(
        description="the frame of the pose, points and grasps: cloud = the observed cloud's; "
        "camera = the depth camera's optical frame (x right, y down, z forward); base = the "
        "robot's base frame (several depth frames fitted together)")
    latent: list[float] = Field(description="fitted latent (q,)")
    rotation: list[float] = Field(description="[w, x, y, z]; obs ≈ s R (shape) + t")
    translation: list[float] = Field(description="metres")
    scale: float = Field(description="uniform scale s of the shape (1 = the model's size)")
    energy: float = Field(description="the fit's energy per point (lower = better; compare "
                          "fits of one cloud only)")
    sigma2: float = Field(description="residual variance σ², m²")
    fit_quality: float = Field(description="0..1, share of observed points near the shape")
    iterations: int = Field(description="EM iterations of the result's refinement")
    seconds: float = Field(description="time of the fit itself")
    wait_seconds: float = Field(description="time queued for a free fit worker (0 outside "
                                "the service)")
    start: str = Field(description="which starting rotation won")
    notes: list[str] = Field(description="what the fit did, in plain words, each once")
    ambiguous: bool = Field(
        description="the view leaves the pose open: another pose > 30° away explains it "
        "almost as well (energy gap < 0.15 per point; e.g. a mug seen from the side away "
        "from its handle); the other poses are in `alternatives`. Suspect when the gap is "
        "< 0.10 (see `suspect`)")
    energy_gap: float | None = Field(
        description="energy per point by which the best alternative pose is worse (small = "
        "ambiguous); null when no distinct alternative was refined")
    grasps: list[GraspModel] = Field(description="grasps warped into `frame`")
    points: list[list[float]] = Field(description="completed shape (M, 3), `frame`")
    observed_points: int = Field(description="points of the observation (the cloud, or the "
                                 "depth frame's segmented object)")
    suspect: bool = Field(
        description="the fit is probably wrong (the calibrated flag of core.fit.confidence; "
        "see `reasons`): do not execute its grasps without a second look. An ambiguous fit "
        "is suspect when its energy gap is < 0.10 or another reason holds")
    reasons: list[str] = Field(description="why the fit is suspect, in plain words (empty: not)")
    coverage: float | None = Field(
        description="share of the completed shape within 10 % of the model's RMS radius of an "
        "observed point (the one coverage figure; null: a result not judged)")
    alternatives: list[Alternative] = Field(
        description="on an ambiguous view, the other hypotheses (pose, latent, energy gap, "
        "grasps), best first; empty otherwise")
    # ---- where they apply (absent otherwise)
    mask: MaskOut | None = Field(None, description="depth frame: the object's pixels used")
    free_space: float | None = Field(
        None, description="depth frame: share of the completed shape in front of what the "
        "camera measured (seen through: a sign of a wrong pose); on an ambiguous view the "
        "hypothesis the frame contradicts least is the result")
    contact: float | None = Field(
        None, description="depth frame: height (m) of the completed shape's lowest point above "
        "the support plane the frame was segmented on (< 0: into it; null without a plane); "
        "far from 0 = a size along the view that is probably wrong")
    viewpoint: list[float] | None = Field(None, description="depth frame: the camera origin")
    up: list[float] | None = Field(None, description="depth frame: up direction used (camera "
                                   "frame)")
    up_source: str | None = Field(None, description="depth frame: given, camera pose or "
                                  "support plane")
    plane: PlaneOut | None = Field(None, description="depth frame: the support plane, when "
                                   "one was fitted")
    camera_pose: list[list[float]] | None = Field(None, description="depth frame: camera -> "
                                                  "base (4x4)")
    base: BaseFrameOut | None = Field(None, description="depth frame with a camera pose: the "
                                      "fit in the base frame")
    frames: int | None = Field(None, description="depth frame: depth frames fitted (same-pose "
                               "ones fused)")
    fused: list[list[int]] | None = Field(None, description="several depth frames: the frames "
                                          "fused into each view, by index")
    next_view: NextViewOut | None = Field(
        None, description="depth frame: on a flagged fit with a camera pose, or one whose "
        "grasps the view leaves in doubt, where to look next")
    mesh: MeshOut | None = Field(None, description="the completed mesh written (`shapespace "
                                 "complete --out x.obj`; a model with a surface)")
    refinement: list[GraspRefinementOut] | None = Field(
        None, description="with refine: per grasp, what refining it on the completed mesh "
        "changed (`grasps` are then the refined ones; the alternatives' are as warped)")


# the names the routes were written with: one schema for both
CompleteOut = CompletionOut
DepthCompleteOut = CompletionOut


class TrialPhase(BaseModel):
    name: str = Field(examples=["close"])
    time: float = Field(description="simulated seconds at the phase's start")


class Trajectory(BaseModel):
    """The recorded motion (mesh frame), sampled at ``times``."""

    times: list[float] = Field(description="(T,) simulated seconds")
    hand_pos: list[list[float]] = Field(description="(T, 3) hand (= grasp pose) position")
    hand_quat: list[list[float]] = Field(description="(T, 4) hand orientation [w, x, y, z]")
    fingers: list[list[float]] = Field(description="(T, 2) left/right pad offsets (m)")
    object_pos: list[list[float]] = Field(description="(T, 3) the mesh frame's origin")
    object_quat: list[list[float]] = Field(description="(T, 4) the mesh frame's rotation")


class TrialOut(BaseModel):
    model: str
    grasp: str
    method: Literal["cls", "rigid", "cpd", "fit"] = Field(
        description="how the grasp was placed: fitted to the view by cls / rigid / cpd, or "
        "warped through the given fit")
    frame: Literal["mesh"] = Field(description="everything below is in the mesh's frame")
    outcome: Literal["success", "failure"]
    success: bool
    cause: Literal["success", "collision", "empty_closure", "slip"]
    detail: str
    lifted: float = Field(description="metres the object rose by the end")
    contacts: list[bool] = Field(description="left, right finger touch the object at the end")
    grip_opening: float = Field(description="jaw opening after closing (m)")
    phases: list[TrialPhase]
    sim_time: float
    seconds: float = Field(description="wall-clock seconds of the simulation")
    hulls: int = Field(description="convex pieces of the object's collision geometry")
    trajectory: Trajectory
    wait_seconds: float
    mesh_notes: list[str] = Field(default_factory=list, description="what was done to make "
                                  "the uploaded mesh one closed solid (open, in parts, mm)")


class JobOut(BaseModel):
    id: str
    name: str
    category: str
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: float = Field(ge=0, le=1)
    stage: str
    result: dict[str, Any] | None
    error: str | None
