"""Wire payloads: one set of pydantic models for Zenoh, REST and recordings.

Shapes follow CONTRACT.md ("Zenoh key expressions", "REST"). Fields beyond the
contract are optional additions. :func:`tagdock.messages.decode` is the one way
to read a payload: garbage raises :class:`MessageError` with a one-line reason.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal, get_args

import numpy as np
from pydantic import ConfigDict, Field, ValidationInfo, field_validator

from tagdock.geometry import pose_to_transform, transform_to_pose
from tagdock.messages.base import (
    Heading,
    Message,
    Position,
    QuaternionXYZW,
    Tilt,
    VehicleName,
)

if TYPE_CHECKING:
    from tagdock.detect import TagDetection

Vector3 = list[float]
Quaternion = list[float]


class TransformMsg(Message):
    """A pose ``a_T_b``: b's position in a and its orientation ``[x, y, z, w]``."""

    position: Position
    quaternion_xyzw: QuaternionXYZW

    @classmethod
    def from_matrix(cls, a_T_b: np.ndarray) -> TransformMsg:
        p, q = transform_to_pose(a_T_b)
        return cls(position=[float(v) for v in p], quaternion_xyzw=[float(v) for v in q])

    def matrix(self) -> np.ndarray:
        return pose_to_transform(np.array(self.position), np.array(self.quaternion_xyzw))


class TagObservation(Message):
    """One tag in one frame (an element of ``detections.tags``)."""

    id: int = Field(ge=0)
    corners: list[list[float]] = Field(min_length=4, max_length=4)
    size: float = Field(gt=0)
    range: float = Field(ge=0)
    camera_T_tag: TransformMsg
    reprojection_error: float = Field(ge=0)
    off_axis_deg: float
    camera_T_tag_alt: TransformMsg | None = None
    reprojection_error_alt: float | None = None
    side_px: float | None = None
    # image quality (tagdock.detect.quality): white minus black level (grey levels),
    # bits that differed from the code, edge width (Gaussian sigma, px), and the
    # corners' noise (one sigma per image axis, px): the largest of the four, and
    # each corner's in corner order
    contrast: float | None = None
    bits_corrected: int | None = Field(default=None, ge=0)
    edge_blur_px: float | None = Field(default=None, ge=0)
    corner_sigma_px: float | None = Field(default=None, gt=0)
    corner_sigmas_px: list[float] | None = Field(default=None, min_length=4, max_length=4)

    @field_validator("corners")
    @classmethod
    def _pairs(cls, corners: list[list[float]]) -> list[list[float]]:
        if any(len(c) != 2 for c in corners):
            raise ValueError("corners must be 4 [u, v] pairs")
        return corners

    @field_validator("corner_sigmas_px")
    @classmethod
    def _positive(cls, sigma: list[float] | None) -> list[float] | None:
        if sigma is not None and any(not v > 0 for v in sigma):
            raise ValueError("corner_sigmas_px must be 4 positive numbers")
        return sigma

    @classmethod
    def from_detection(cls, d: TagDetection) -> TagObservation:
        from tagdock.detect.quality import quality_fields

        return cls(
            **quality_fields(d),
            id=d.id,
            corners=[[float(u), float(v)] for u, v in d.corners],
            size=d.size,
            range=d.range,
            camera_T_tag=TransformMsg.from_matrix(d.camera_T_tag),
            reprojection_error=d.reprojection_error,
            off_axis_deg=d.off_axis_deg,
            camera_T_tag_alt=TransformMsg.from_matrix(d.camera_T_tag_alt),
            reprojection_error_alt=d.reprojection_error_alt,
            side_px=d.side_px,
        )

    def to_detection(self) -> TagDetection:
        """The core value back; a missing twin falls back to the chosen pose."""
        from tagdock.detect import (  # detect needs tagmap, which needs this package
            TagDetection,
            mean_side_px,
        )

        chosen = self.camera_T_tag.matrix()
        alt = self.camera_T_tag_alt.matrix() if self.camera_T_tag_alt else chosen
        corners = np.array(self.corners, dtype=float)
        side = mean_side_px(corners) if self.side_px is None else self.side_px
        return TagDetection(
            id=self.id,
            corners=corners,
            size=self.size,
            camera_T_tag=chosen,
            camera_T_tag_alt=alt,
            reprojection_error=self.reprojection_error,
            reprojection_error_alt=(
                self.reprojection_error
                if self.reprojection_error_alt is None
                else self.reprojection_error_alt
            ),
            side_px=side,
            contrast=self.contrast,
            bits_corrected=self.bits_corrected,
            edge_blur_px=self.edge_blur_px,
            corner_sigma_px=self.corner_sigma_px,
            corner_sigmas_px=None
            if self.corner_sigmas_px is None
            else tuple(self.corner_sigmas_px),
        )


class DetectionsMsg(Message):
    """``tagdock/VEHICLE/detections``: one frame's detections (also a `detect` line)."""

    stamp: float
    frame: int = Field(ge=0)
    tags: list[TagObservation]

    @classmethod
    def from_detections(cls, stamp: float, frame: int, tags: list[TagDetection]) -> DetectionsMsg:
        return cls(stamp=stamp, frame=frame, tags=[TagObservation.from_detection(t) for t in tags])

    def to_detections(self) -> list[TagDetection]:
        return [t.to_detection() for t in self.tags]


class ProtectionLevelMsg(Message):
    """Bounds (m) on a fix's horizontal (map x-y) and vertical (map z) position
    error that hold with at least ``probability``."""

    horizontal: float = Field(ge=0)
    vertical: float = Field(ge=0)
    probability: float = Field(gt=0, lt=1)


class PriorsMsg(Message):
    """What the autopilot's attitude and depth did for a frame: in the fit or not
    (``reason`` says why not), and the frame's consistency check (``passed``,
    ``failed``, absent when the tags alone could not check it)."""

    attitude: bool = False
    depth: bool = False
    reason: str | None = None
    check: Literal["passed", "failed"] | None = None


class PoseMsg(Message):
    """``tagdock/VEHICLE/pose``: one per frame, a fix or a dropout with its reason.

    ``propagated`` (an addition): a dropout whose pose the agent carried through
    the gap with autopilot attitude and depth; position/orientation are then set.
    ``covariance`` is 6x6 in (rx, ry, rz, tx, ty, tz) order.
    ``protection_level`` (an addition): the fix's error bounds; a dropout with
    reason ``integrity`` is a pose whose protection level exceeds the alert limit:
    position, orientation, covariance and protection level are set, and it is not
    sent to the autopilot. ``priors`` (an addition): the autopilot's part in it.
    """

    stamp: float
    frame: int = Field(ge=0)
    status: Literal["fix", "dropout"]
    method: Literal["pnp", "trilateration"] = "pnp"
    position: Vector3 | None = Field(default=None, min_length=3, max_length=3)
    quaternion_xyzw: Quaternion | None = Field(default=None, min_length=4, max_length=4)
    covariance: list[list[float]] | None = None
    tags_used: list[int] = Field(default_factory=list)
    reason: str | None = None  # a tagdock.localize.Reason for dropouts
    tags_rejected: dict[str, str] = Field(default_factory=dict)
    propagated: bool = False
    reprojection_rms: float | None = None
    vehicle: str | None = None
    protection_level: ProtectionLevelMsg | None = None
    priors: PriorsMsg | None = None

    @field_validator("covariance")
    @classmethod
    def _six_by_six(cls, cov: list[list[float]] | None) -> list[list[float]] | None:
        if cov is not None and (len(cov) != 6 or any(len(r) != 6 for r in cov)):
            raise ValueError("covariance must be 6 rows of 6 numbers")
        return cov

    def map_T_camera(self) -> np.ndarray | None:
        if self.position is None or self.quaternion_xyzw is None:
            return None
        return pose_to_transform(np.array(self.position), np.array(self.quaternion_xyzw))


class LinkState(Message):
    """State of one of the agent's links (camera, MAVLink, Zenoh)."""

    state: str  # "ok", "connecting", "reopening", "down", "off"
    detail: str | None = None


class LiveMapState(Message):
    """The agent's ``--live-map`` in its status: ``state`` is ``starting`` (the
    mapping process is starting), ``waiting`` (no tag seen with another yet),
    ``mapping``, ``behind`` (keyframes skipped since the last status) or ``failed``
    (the mapping process ended; ``error`` says why and the last map stays in use)."""

    state: Literal["starting", "waiting", "mapping", "behind", "failed"]
    tags: int = Field(0, ge=0)
    keyframes: int = Field(0, ge=0)  # handed to the mapper
    keyframes_mapped: int = Field(0, ge=0)
    keyframes_skipped: int = Field(0, ge=0)  # skipped because the mapper was behind
    keyframes_capped: int = Field(0, ge=0)  # left out past --live-map-max-keyframes
    backlog: int = Field(0, ge=0)
    gravity_aligned: bool = False
    vehicle_priors: str | None = None  # "on", or why they are off
    rejected: int = Field(0, ge=0)  # detections left out of the map as outliers
    anchor: int | None = None  # the tag that holds the live map's frame
    revoted: int = Field(0, ge=0)  # tags turned off a wrong IPPE twin by a second vote
    update_p95_ms: float | None = None  # wall clock (the mapping process runs at nice 10)
    update_cpu_p95_ms: float | None = None
    corrections: int = Field(0, ge=0)  # updates that moved the pose past --live-map-reset-m
    published: int = Field(0, ge=0)
    mapper_cpu_s: float | None = None
    mapper_rss_mb: float | None = None
    error: str | None = None


class VisibilityMsg(Message):
    """``status.visibility``: how well the camera saw its tags over the last
    ``window_s`` seconds (onboard.status), for the operator to see the water
    approach the detection limit."""

    window_s: float = Field(gt=0)
    frames: int = Field(ge=0)
    tags: int = Field(ge=0)  # detections in the window
    median_contrast: float | None = None  # grey levels, over those detections
    low_contrast: float | None = None  # the 10th percentile
    near_limit: int = Field(default=0, ge=0)  # detections whose contrast is under limit_contrast
    limit_contrast: float = Field(default=0.0, ge=0)  # grey levels
    median_blur_px: float | None = None
    median_corner_sigma_px: float | None = None


class StatusMsg(Message):
    """``tagdock/VEHICLE/status``, about 1 Hz."""

    stamp: float
    vehicle: str = "rov"
    fps: float = Field(ge=0)
    latency_ms: float = Field(ge=0)
    map_version: int | None = None
    camera: LinkState
    mavlink: LinkState
    counters: dict[str, int] = Field(default_factory=dict)
    latency_stages_ms: dict[str, float] = Field(default_factory=dict)
    cpu_percent: float | None = None
    rss_mb: float | None = None
    map_tags: int | None = None
    map_error: str | None = None
    method: str | None = None
    uptime_s: float | None = None
    camera_model: dict[str, Any] | None = None  # the camera.json object, for remapping
    rss_peak_mb: float | None = None
    source: str | None = None  # the agent's --source
    last_error: str | None = None  # the latest problem (camera, map, frame), for the operator
    visibility: VisibilityMsg | None = None  # how well the tags were seen lately
    priors: str | None = None  # the autopilot's attitude/depth priors: "on", or why they are off
    map_trusted: bool | None = None  # maps and commands verified against --trust-key
    trust_key_id: str | None = None  # fingerprint of the trusted key (tagdock.signing)
    mavlink_signed: bool | None = None  # MAVLink 2 signing on (--mavlink-signing-key)
    live_map: LiveMapState | None = None  # with --live-map


CommandName = Literal["dock", "abort", "hold", "survey", "release"]
COMMANDS: tuple[str, ...] = get_args(CommandName)


class CommandMsg(Message):
    """``tagdock/VEHICLE/command``: one operator command, the payload of a signed
    envelope (``tagdock.signing``, kind ``command``). ``dock`` names the map's dock
    a ``dock`` command goes to; ``vehicle``, when given, must be the envelope's;
    ``tags``, for ``survey`` (optional), the tags to look at (e.g. a remap's tags that
    need more views); without it every tag of the map."""

    id: str = Field(pattern=r"^[A-Za-z0-9_.:-]{1,64}$")
    command: CommandName
    dock: str | None = Field(None, min_length=1, max_length=64, validate_default=True)
    vehicle: VehicleName | None = None
    tags: list[Annotated[int, Field(ge=0)]] | None = Field(None, min_length=1, max_length=1000)

    @field_validator("dock")
    @classmethod
    def _dock_for_dock(cls, dock: str | None, info: ValidationInfo) -> str | None:
        if dock is None and info.data.get("command") == "dock":
            raise ValueError("a dock command names its dock")
        return dock


# --- REST-only shapes -------------------------------------------------------


class MapVersionInfo(Message):
    version: int = Field(ge=1)
    created: str
    source: str
    tags: int = Field(ge=0)


class RemapRequest(Message):
    """``POST /api/remap``'s body: a request, so an unknown field is refused."""

    model_config = ConfigDict(extra="forbid")

    publish: bool = True


class CommandRequest(Message):
    """``POST /api/command``'s body (the topside adds the id and signs it)."""

    model_config = ConfigDict(extra="forbid")

    command: CommandName
    dock: str | None = Field(None, min_length=1, max_length=64)
    vehicle: VehicleName | None = None


class CommandResponse(Message):
    id: str


class RemapJobInfo(Message):
    job: str
    state: Literal["queued", "running", "done", "failed"]
    progress: float = Field(ge=0, le=1)
    map_version: int | None = None
    report: dict[str, Any] | None = None
    error: str | None = None


class DropoutInterval(Message):
    start: float
    end: float
    frames: int = Field(ge=1)
    reason: str
    vehicle: str | None = None


class StampedMsg(Message):
    """The ``stamp`` and ``frame`` every per-frame recorded payload carries (how a
    recording orders detections and images without parsing them whole)."""

    stamp: float
    frame: int = Field(ge=0)


class AttitudeMsg(Message):
    """A recording's ``/mavlink/attitude``: MAVLink ATTITUDE on the frames' clock
    (rad, Z-Y-X Euler angles of the body frame relative to north-east-down)."""

    stamp: float
    roll: Tilt
    pitch: Tilt
    yaw: Heading | None = None


class CameraMountMsg(Message):
    """The camera mount a recording's metadata holds (the agent's settings): the
    camera's position in the body frame (x forward, y right, z down; metres) and its
    mount roll, pitch, yaw (degrees; 0, 0, 0 looks forward)."""

    camera_position: Position = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    camera_rpy_deg: Position = Field(default_factory=lambda: [0.0, 0.0, 0.0])


class DepthMsg(Message):
    """A recording's ``/mavlink/depth``: metres below the surface, down positive."""

    stamp: float
    depth: float
    source: str | None = None


class DockErrorMsg(Message):
    """Where the camera is relative to the dock: ``position`` in the dock camera frame
    (x right, y down, z forward; m; ``-z`` is the distance still to go), the angle
    between the orientations and (optional) its yaw part about the dock camera's y."""

    position: Position
    angle_deg: float = Field(ge=0)
    yaw_deg: float | None = None


class MissionMsg(Message):
    """``tagdock/VEHICLE/mission``: on every change and about 5 Hz while active.

    CONTRACT fields: ``state``, ``dock``, ``command_id``, ``dock_error``, ``reason``
    (why the last abort or hold). Optional additions: ``stamp`` (the agent's frame
    clock), ``vehicle``, ``refused`` (the last refused command, one line),
    ``retries`` (approach retries of this dock command), ``remap_requested`` (a
    survey ended: the topside remaps), ``coverage`` (views per tag id during a
    survey), ``go`` (during a dock command: the newest fix is good enough for the
    approach corridor) and ``bound`` (that fix's error bound, m), ``autopilot`` (the
    autopilot's mode as the mission sees it, or why it refused GUIDED)."""

    state: Literal["idle", "search", "staging", "approach", "docked", "aborting", "survey", "hold"]
    dock: str | None = None
    command_id: str | None = None
    dock_error: DockErrorMsg | None = None
    reason: str | None = None
    stamp: float | None = None
    vehicle: str | None = None
    refused: str | None = None
    retries: int = Field(0, ge=0)
    remap_requested: bool = False
    coverage: dict[str, int] | None = None
    go: bool | None = None
    bound: float | None = Field(None, ge=0)
    autopilot: str | None = None


# --- REST: map versions side by side and tag quality -------------------------------


class TagChangeInfo(Message):
    """One tag in both versions: how far it moved in the map frame."""

    id: int
    moved_m: float = Field(ge=0)
    rotated_deg: float = Field(ge=0)


class FlaggedTagInfo(TagChangeInfo):
    """A tag moved by more than its uncertainty allows: by how many sigmas, and
    whether its views agree on the new place (``moved``) or fit badly (``fouled``)."""

    sigmas: float = Field(ge=0)
    kind: Literal["moved", "fouled"]


class FrameShiftInfo(Message):
    """How far version b's frame sits from a's where the common tags are: the
    vehicle resets its position estimate (MAVLink reset_counter) when ``resets``."""

    tags: int = Field(ge=0)
    translation_m: float = Field(ge=0)
    rotation_deg: float = Field(ge=0)
    resets: bool


class MapDiffResponse(Message):
    """``GET /api/maps/{a}/diff/{b}``: per common tag moved by how much, the tags
    added (only in b) and removed (only in a), the frame shift, and the tags b moved
    beyond their uncertainty."""

    a: int
    b: int
    tags: list[TagChangeInfo]
    added: list[int]
    removed: list[int]
    frame_shift: FrameShiftInfo
    flagged: list[FlaggedTagInfo]


class TagQualityInfo(Message):
    """One tag's quality (:mod:`tagdock.quality`) with its grade and whether it needs
    more views."""

    id: int
    views: int | None = None
    detections: int | None = None
    position_sigma_m: float | None = None
    rotation_sigma_deg: float | None = None
    residual_px: float | None = None
    last_seen: float | None = None
    grade: Literal["good", "fair", "poor", "unknown"]
    needs_views: bool


class MapQualityResponse(Message):
    """``GET /api/maps/{version}/quality``: every tag's quality, and the tags that
    need more views, most in need first."""

    version: int
    tags: list[TagQualityInfo]
    needs_views: list[int]
