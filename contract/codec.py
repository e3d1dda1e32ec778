"""Payload <-> message bytes. Foxglove well-known protobuf schemas, JSON for small records.

Every payload type of contract.samples has exactly one schema here, so an episode opens in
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

from contract.samples import (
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


def _json_default(obj: Any) -> Any:
    """numpy scalars and arrays inside records (devices compute with numpy)."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def _wire_layout() -> tuple[np.dtype, dict[str, int]]:
    """Wire layout of one `repeated foxglove.Pose poses` entry with every field present.

    Built from the schema's own field numbers; proto3 allows zero-valued fields on the wire, so a
    fixed 69-byte record per pose is valid and lets numpy encode a 25-node skeleton in one copy
    (field-by-field protobuf assignment cost ~90 µs per skeleton, most of the writer's time).
    """
    pose = PosesInFrame.DESCRIPTOR.fields_by_name["poses"]
    pos, ori = pose.message_type.fields_by_name["position"], pose.message_type.fields_by_name["orientation"]
    vec_fields = [pos.message_type.fields_by_name[k].number for k in "xyz"]
    quat_fields = [ori.message_type.fields_by_name[k].number for k in "xyzw"]
    fixed64, length_delimited = 1, 2
    fields: list[tuple[str, str]] = []
    consts: dict[str, int] = {}

    def const(name: str, value: int) -> None:
        fields.append((name, "u1"))
        consts[name] = value

    def doubles(prefix: str, numbers: list[int]) -> None:
        for axis, n in zip("xyzw", numbers):
            const(f"{prefix}{axis}_tag", n << 3 | fixed64)
            fields.append((f"{prefix}{axis}", "<f8"))

    vec_len, quat_len = 9 * len(vec_fields), 9 * len(quat_fields)
    const("pose_tag", pose.number << 3 | length_delimited)
    const("pose_len", 2 + vec_len + 2 + quat_len)
    const("pos_tag", pos.number << 3 | length_delimited)
    const("pos_len", vec_len)
    doubles("p", vec_fields)
    const("ori_tag", ori.number << 3 | length_delimited)
    const("ori_len", quat_len)
    doubles("q", quat_fields)
    assert consts["pose_len"] < 128  # one-byte varint lengths
    return np.dtype(fields), consts


_POSE_DTYPE, _POSE_CONSTS = _wire_layout()
_POSE_TEMPLATE = np.zeros(64, dtype=_POSE_DTYPE)
for _name, _value in _POSE_CONSTS.items():
    _POSE_TEMPLATE[_name] = _value


def _poses_wire(positions: np.ndarray, orientations: np.ndarray) -> bytes:
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    q = np.asarray(orientations, dtype=float).reshape(-1, 4)
    n = len(p)
    rec = _POSE_TEMPLATE[:n].copy() if n <= len(_POSE_TEMPLATE) else np.resize(_POSE_TEMPLATE, n)
    for i, axis in enumerate("xyz"):
        rec["p" + axis] = p[:, i]
    for i, axis in enumerate("xyzw"):
        rec["q" + axis] = q[:, i]
    return rec.tobytes()


def _set_time(msg: Any, unix_ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(unix_ns, 1_000_000_000)


def _set_pose(dst: Any, position: np.ndarray, orientation: np.ndarray) -> None:
    dst.position.x, dst.position.y, dst.position.z = (float(v) for v in position)
    q = dst.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in orientation)


def encode(payload: Payload, timestamp_unix_ns: int) -> bytes:
    """Serialize a payload; timestamp (capture estimate) goes into the message's own header."""
    if isinstance(payload, JsonRecord):
        return json.dumps(payload.data, separators=(",", ":"), default=_json_default).encode()
    if isinstance(payload, JpegImage):
        msg = CompressedImage(frame_id=payload.frame_id, data=payload.data, format="jpeg")
    elif isinstance(payload, Pose):
        msg = PoseInFrame(frame_id=payload.frame_id)
        _set_pose(msg.pose, payload.position, payload.orientation)
    elif isinstance(payload, Skeleton):
        head = PosesInFrame(frame_id=payload.frame_id)
        _set_time(head, timestamp_unix_ns)
        # Concatenated protobuf messages merge, so the repeated poses can be appended as bytes.
        return head.SerializeToString() + _poses_wire(payload.positions, payload.orientations)
    elif isinstance(payload, JointPositions):
        msg = JointStates()
        for name, pos in zip(payload.names, payload.positions):
            msg.joints.add(name=name, position=float(pos))
    elif isinstance(payload, CameraIntrinsics):
        K = np.asarray(payload.K, dtype=float).reshape(3, 3)
        R = np.eye(3) if payload.R is None else np.asarray(payload.R, dtype=float).reshape(3, 3)
        P = np.hstack([K, np.zeros((3, 1))]) if payload.P is None else np.asarray(payload.P, dtype=float).reshape(3, 4)
        msg = CameraCalibration(
            frame_id=payload.frame_id,
            width=payload.width,
            height=payload.height,
            distortion_model=payload.distortion_model,
            D=list(payload.D),
            K=K.ravel().tolist(),
            R=R.ravel().tolist(),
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
    # A file from another program may leave R and P empty; an all-zero P is "not given" too.
    R = np.array(msg.R).reshape(3, 3) if len(msg.R) == 9 else None
    P = np.array(msg.P).reshape(3, 4) if len(msg.P) == 12 and any(msg.P) else None
    return CameraIntrinsics(
        width=msg.width,
        height=msg.height,
        K=np.array(msg.K).reshape(3, 3),
        D=tuple(msg.D),
        frame_id=msg.frame_id,
        distortion_model=msg.distortion_model,
        R=R,
        P=P,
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
