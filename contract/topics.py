"""Topic and frame names. Part of the episode-file contract (re-exported by contract)."""
from __future__ import annotations

TRACKING_IMAGE = "/tracking/image"
TRACKING_CALIBRATION = "/tracking/calibration"  # a stereo camera: its left eye
TRACKING_FRAME = "tracking_camera"  # a stereo camera: its left eye, the frame poses are given in
# A stereo tracking camera (docs/FORMAT.md): /tracking/image frames are left|right side by side, each
# eye the size of its calibration; the right eye's calibration is on its own topic.
TRACKING_CALIBRATION_RIGHT = "/tracking/calibration_right"
TRACKING_RIGHT_FRAME = "tracking_camera_right"
ROBOT_BASE_FRAME = "robot_base"
EVENTS = "/events"


def palm_image(side: str, role: str) -> str:
    return f"/{side}/palm/{role}/image"


def palm_frame(side: str, role: str) -> str:
    return f"{side}_palm_{role}"


def glove_skeleton(side: str) -> str:
    return f"/{side}/glove/skeleton"


def wrist_frame(side: str) -> str:
    return f"{side}_wrist"


def robot_ee_pose(side: str) -> str:
    return f"/{side}/robot/ee_pose"


def robot_hand_joints(side: str) -> str:
    return f"/{side}/robot/hand_joints"


# Simulated ground truth: read by tests and error reports only, never by the processing pipeline.
SIM_PREFIX = "/sim/"  # simulated ground truth: read only by EpisodeReader(..., ground_truth=True)


def is_ground_truth(topic: str) -> bool:
    return topic.startswith(SIM_PREFIX)


def sim_wrist_pose(side: str) -> str:
    """True wrist pose in the tracking-camera frame, one per tracking frame."""
    return f"/sim/{side}/wrist_pose"


def sim_cube_visibility(side: str) -> str:
    """Per tracking frame: {"visible": bool, "occluded": bool, "in_view": bool, "faces": [ids]}."""
    return f"/sim/{side}/cube_visibility"


def sim_glove_keypoints(side: str) -> str:
    """The true (noise-free) glove skeleton."""
    return f"/sim/{side}/glove/keypoints"
