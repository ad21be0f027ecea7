"""Foxglove messages derived from bus messages (pure: the viewer and the recorder both call these).

Every derived message is one of the Foxglove well-known schemas as ``foxglove-sdk`` defines it
(``foxglove.messages``, protobuf-encoded; https://docs.foxglove.dev/docs/visualization/message-schemas):

- ``foxglove.LocationFix`` from ``gps/fix`` (the Map panel), WGS 84;
- ``foxglove.Log`` from every ``<service>/events`` (the Log panel);
- ``foxglove.FrameTransforms`` from ``motion/state``: the robot's pose in the ENU frame about the
  mission origin (frame ``enu`` → ``base_link``; motion's x/y are ENU metres, θ counter-clockwise from East);
- ``foxglove.SceneUpdate`` from ``motion/mission``: the path as a line strip in ``enu``, and the robot's
  body as a box in ``base_link`` (the 3D panel).

Each function takes the validated message and returns the encoded bytes (None when there is nothing
to show: an invalid fix). Timestamps are the bus message's ``stamp`` (mission time). :data:`DERIVATIONS`
says which bus topic derives which channel; the live view (bridge.py) and the recorder (mcapfile.py)
both read it, so a recording carries the channels the live view shows.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import foxglove.messages as fm

from common import keys
from common import messages as m
from models import robot as robot_model

DERIVED_PREFIX = "foxglove/"
ENU_FRAME = "enu"
BODY_FRAME = "base_link"
LOG_LEVEL = {"debug": fm.LogLevel.Debug, "info": fm.LogLevel.Info, "warning": fm.LogLevel.Warning,
             "error": fm.LogLevel.Error}
LOCATION_FIX = fm.LocationFix.get_schema()
LOG = fm.Log.get_schema()
FRAME_TRANSFORMS = fm.FrameTransforms.get_schema()
SCENE_UPDATE = fm.SceneUpdate.get_schema()
PATH_ENTITY = "mission_path"
BODY_ENTITY = "robot_body"
# Body box drawn in the 3D panel: the chassis of thesis Table 1 (models/robot.py CHASSIS_SIZE_M).
BODY_LENGTH_M, BODY_WIDTH_M, BODY_HEIGHT_M = robot_model.CHASSIS_SIZE_M
# A path drawn as a scene has at most the waypoints motion accepts in a mission (services/motion/mission.py
# MAX_WAYPOINTS): a longer one is no robot's mission, and its scene (≈ 27 bytes a point) only costs.
MAX_SCENE_POINTS = 20_000


def derived_topic(key: str) -> str:
    """``foxglove/<key>``: the topic of a message derived from bus key ``key``."""
    return DERIVED_PREFIX + key


def tf_topic(robot: str) -> str:
    return f"{DERIVED_PREFIX}hpr/{robot}/tf"


def scene_topic(robot: str) -> str:
    return f"{DERIVED_PREFIX}hpr/{robot}/scene"


def timestamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def yaw_quaternion(theta_rad: float) -> fm.Quaternion:
    """Rotation by ``theta_rad`` about +z (ENU up)."""
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta_rad / 2.0), w=math.cos(theta_rad / 2.0))


def location_fix(fix: m.GpsFix) -> bytes | None:
    """foxglove.LocationFix from a valid fix (None without one). Covariance: the MIDG II's reported
    accuracy as a per-axis standard deviation (diagonal, "approximated"), unknown when it reports none."""
    if not fix.valid:
        return None
    var = fix.accuracy_m ** 2
    cov_type = (fm.LocationFixPositionCovarianceType.Approximated if var > 0
                else fm.LocationFixPositionCovarianceType.Unknown)
    return fm.LocationFix(timestamp=timestamp(fix.stamp), frame_id="wgs84", latitude=fix.lat_deg,
                          longitude=fix.lon_deg, altitude=fix.alt_m,
                          position_covariance=[var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var],
                          position_covariance_type=cov_type).encode()


def log_text(ev: m.Event) -> str:
    text = f"{ev.kind}: {ev.text}" if ev.kind else ev.text
    if ev.data:
        text += " " + ", ".join(f"{k}={v}" for k, v in ev.data.items())
    return text


def log(ev: m.Event, key: str) -> bytes:
    """foxglove.Log from an Event (name = the service, file = the bus key)."""
    return fm.Log(timestamp=timestamp(ev.stamp), level=LOG_LEVEL.get(ev.level, fm.LogLevel.Unknown),
                  message=log_text(ev), name=ev.service, file=key, line=0).encode()


def pose_transform(st: m.MotionState) -> bytes:
    """foxglove.FrameTransforms ``enu`` → ``base_link`` at the estimated pose."""
    tf = fm.FrameTransform(timestamp=timestamp(st.stamp), parent_frame_id=ENU_FRAME, child_frame_id=BODY_FRAME,
                           translation=fm.Vector3(x=st.x_m, y=st.y_m, z=0.0), rotation=yaw_quaternion(st.theta_rad))
    return fm.FrameTransforms(transforms=[tf]).encode()


def mission_scene(path: m.MissionPath) -> bytes:
    """foxglove.SceneUpdate: the mission path (line strip in ``enu``) and the robot body (box in ``base_link``)."""
    ts = timestamp(path.stamp)
    points = [fm.Point3(x=w.e_m, y=w.n_m, z=0.0) for w in path.waypoints]
    origin = fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=yaw_quaternion(0.0))
    line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=origin, thickness=0.05,
                            scale_invariant=False, points=points, color=fm.Color(r=0.2, g=0.6, b=1.0, a=1.0))
    body = fm.CubePrimitive(pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=BODY_HEIGHT_M / 2),
                                         orientation=yaw_quaternion(0.0)),
                            size=fm.Vector3(x=BODY_LENGTH_M, y=BODY_WIDTH_M, z=BODY_HEIGHT_M),
                            color=fm.Color(r=1.0, g=0.5, b=0.1, a=0.9))
    forever = fm.Duration(sec=0, nsec=0)
    entities = [
        fm.SceneEntity(timestamp=ts, frame_id=ENU_FRAME, id=PATH_ENTITY, lifetime=forever, frame_locked=False,
                       metadata=[fm.KeyValuePair(key="name", value=path.name)], lines=[line]),
        fm.SceneEntity(timestamp=ts, frame_id=BODY_FRAME, id=BODY_ENTITY, lifetime=forever, frame_locked=True,
                       cubes=[body]),
    ]
    return fm.SceneUpdate(entities=entities).encode()


def from_json(obj: Any, model: type[m.Message]) -> m.Message:
    """A parsed payload validated as ``model`` (raises pydantic's ValidationError)."""
    return model.model_validate(obj)


@dataclass(frozen=True)
class Derivation:
    """One derived channel: its Foxglove schema, the message from a validated bus message and its key,
    and the derived topic of a bus key."""

    schema: Any  # foxglove.Schema
    make: Callable[[Any, str], bytes | None]
    topic: Callable[[str], str]
    admit: Callable[[Any], bool] = lambda _obj: True  # a cheap look at the decoded JSON before validating it
    changes_only: bool = False  # a file needs it once per change (a re-announced mission: the same scene)


def _robot(key: str) -> str:
    return key.split("/")[1]


def _drawable_path(obj: Any) -> bool:
    """A decoded motion/mission payload with at most :data:`MAX_SCENE_POINTS` waypoints."""
    points = obj.get("waypoints") if isinstance(obj, dict) else None
    return isinstance(points, list) and len(points) <= MAX_SCENE_POINTS


_LOG = Derivation(LOG, log, derived_topic)
DERIVATIONS: dict[keys.Topic, Derivation] = {
    keys.GPS_FIX: Derivation(LOCATION_FIX, lambda msg, _k: location_fix(msg), derived_topic),
    keys.EVENTS: _LOG,
    keys.POWER_EVENTS: _LOG,
    keys.MOTION_STATE: Derivation(FRAME_TRANSFORMS, lambda msg, _k: pose_transform(msg),
                                  lambda k: tf_topic(_robot(k))),
    keys.MISSION: Derivation(SCENE_UPDATE, lambda msg, _k: mission_scene(msg), lambda k: scene_topic(_robot(k)),
                             admit=_drawable_path, changes_only=True),
}


def for_key(key: str) -> tuple[type[m.Message], Derivation] | None:
    """The model and derivation of a bus key (None: nothing derived). Keys outside the layout that end in
    ``/gps/fix`` or ``/events`` derive as those topics do (a recording of a foreign robot's keys)."""
    topic = keys.topic_for_key(key)
    if topic is None:
        topic = keys.GPS_FIX if key.endswith("/gps/fix") else keys.EVENTS if key.endswith("/events") else None
    if topic is None or topic not in DERIVATIONS:
        return None
    return topic.model, DERIVATIONS[topic]
