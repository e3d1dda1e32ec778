"""Topic and frame names of the episode file (defined beside the devices that publish them)."""
from devices.topics import *  # noqa: F401,F403  (re-export: the contract is read from here)
from devices.topics import EVENTS, TRACKING_CALIBRATION, TRACKING_IMAGE  # noqa: F401

SIM_PREFIX = "/sim/"


def is_ground_truth(topic: str) -> bool:
    """Simulated ground truth; the processing pipeline must never read these."""
    return topic.startswith(SIM_PREFIX)
