"""Payload <-> message bytes. Foxglove well-known protobuf schemas, JSON for small records.

Every payload type of devices.samples has exactly one schema here, so an episode opens in
Foxglove with images, poses and calibration showing.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from mcap_protobuf.schema import build_file_descriptor_set

from devices.samples import (
    CameraIntrinsics,
    JointPositions,
    JpegImage,
    JsonRecord,
    Payload,
    Pose,
    Skeleton,
)

JSON_RECORD_SCHEMA = "dexwild.Record"


@dataclass(frozen=True)
class Schema:
    name: str
    encoding: str  # schema encoding: "protobuf" | "jsonschema"
    message_encoding: str  # "protobuf" | "json"
    data: bytes


def _proto_schema(cls: Any) -> Schema:
    fds = build_file_descriptor_set(cls)
    return Schema(cls.DESCRIPTOR.full_name, "protobuf", "protobuf", fds.SerializeToString())


_JSON_SCHEMA = Schema(
    JSON_RECORD_SCHEMA,
    "jsonschema",
    "json",
    json.dumps({"type": "object", "title": JSON_RECORD_SCHEMA}).encode(),
)

_PROTO_CLASSES = {
    JpegImage: CompressedImage,
    Pose: PoseInFrame,
    Skeleton: PosesInFrame,
    JointPositions: JointStates,
    CameraIntrinsics: CameraCalibration,
}
_SCHEMAS: dict[type, Schema] = {t: _proto_schema(c) for t, c in _PROTO_CLASSES.items()}
_SCHEMAS[JsonRecord] = _JSON_SCHEMA


def schema_for(payload_type: type) -> Schema:
    return _SCHEMAS[payload_type]


def _set_time(msg: Any, unix_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(unix_ns, 1_000_000_000)


def _set_pose(dst: Any, position: np.ndarray, orientation: np.ndarray) -> None:
    dst.position.x, dst.position.y, dst.position.z = (float(v) for v in position)
    q = dst.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in orientation)


def encode(payload: Payload, timestamp_unix_ns: int) -> bytes:
    """Serialize a payload; timestamp (capture estimate) goes into the message's own header."""
    if isinstance(payload, JsonRecord):
        return json.dumps(payload.data, separators=(",", ":")).encode()
    if isinstance(payload, JpegImage):
        msg = CompressedImage(frame_id=payload.frame_id, data=payload.data, format="jpeg")
    elif isinstance(payload, Pose):
        msg = PoseInFrame(frame_id=payload.frame_id)
        _set_pose(msg.pose, payload.position, payload.orientation)
    elif isinstance(payload, Skeleton):
        msg = PosesInFrame(frame_id=payload.frame_id)
        for p, q in zip(payload.positions, payload.orientations):
            _set_pose(msg.poses.add(), p, q)
    elif isinstance(payload, JointPositions):
        msg = JointStates()
        for name, pos in zip(payload.names, payload.positions):
            msg.joints.add(name=name, position=float(pos))
    elif isinstance(payload, CameraIntrinsics):
        K = np.asarray(payload.K, dtype=float).reshape(3, 3)
        P = np.hstack([K, np.zeros((3, 1))])
        msg = CameraCalibration(
            frame_id=payload.frame_id,
            width=payload.width,
            height=payload.height,
            distortion_model=payload.distortion_model,
            D=list(payload.D),
            K=K.ravel().tolist(),
            R=np.eye(3).ravel().tolist(),
            P=P.ravel().tolist(),
        )
    else:
        raise TypeError(f"no schema for payload type {type(payload).__name__}")
    _set_time(msg, timestamp_unix_ns)
    return msg.SerializeToString()


def _pose_arrays(pose: Any) -> tuple[np.ndarray, np.ndarray]:
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])


def _decode_image(data: bytes) -> JpegImage:
    msg = CompressedImage.FromString(data)
    return JpegImage(data=msg.data, frame_id=msg.frame_id)


def _decode_pose(data: bytes) -> Pose:
    msg = PoseInFrame.FromString(data)
    pos, quat = _pose_arrays(msg.pose)
    return Pose(position=pos, orientation=quat, frame_id=msg.frame_id)


def _decode_skeleton(data: bytes) -> Skeleton:
    msg = PosesInFrame.FromString(data)
    arrays = [_pose_arrays(p) for p in msg.poses]
    pos = np.array([a[0] for a in arrays]).reshape(-1, 3)
    quat = np.array([a[1] for a in arrays]).reshape(-1, 4)
    return Skeleton(positions=pos, orientations=quat, frame_id=msg.frame_id)


def _decode_joints(data: bytes) -> JointPositions:
    msg = JointStates.FromString(data)
    return JointPositions(
        names=tuple(j.name for j in msg.joints),
        positions=np.array([j.position for j in msg.joints]),
    )


def _decode_calibration(data: bytes) -> CameraIntrinsics:
    msg = CameraCalibration.FromString(data)
    return CameraIntrinsics(
        width=msg.width,
        height=msg.height,
        K=np.array(msg.K).reshape(3, 3),
        D=tuple(msg.D),
        frame_id=msg.frame_id,
        distortion_model=msg.distortion_model,
    )


def _decode_json(data: bytes) -> JsonRecord:
    return JsonRecord(json.loads(data))


_DECODERS: dict[str, Callable[[bytes], Payload]] = {
    CompressedImage.DESCRIPTOR.full_name: _decode_image,
    PoseInFrame.DESCRIPTOR.full_name: _decode_pose,
    PosesInFrame.DESCRIPTOR.full_name: _decode_skeleton,
    JointStates.DESCRIPTOR.full_name: _decode_joints,
    CameraCalibration.DESCRIPTOR.full_name: _decode_calibration,
}


def decode(schema_name: str, message_encoding: str, data: bytes) -> Payload:
    """Bytes of a message back to its payload; JSON messages of any schema become JsonRecord."""
    if message_encoding == "json":
        return _decode_json(data)
    try:
        return _DECODERS[schema_name](data)
    except KeyError:
        raise ValueError(f"unsupported schema {schema_name!r} ({message_encoding})") from None
