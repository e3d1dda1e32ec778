"""Hardware facts the episode streams refer to: the wrist cube the tracking camera watches and the
glove skeleton's node layout. Re-exported here so the server side reads the contract from one place."""
from devices.skeleton import FINGERS, MID_AND_TIP, NODE_NAMES, NUM_NODES, PARENTS, TIPS, mirror  # noqa: F401
from devices.wrist_cube import WRIST_OFFSET_M, WristCube, wrist_cube  # noqa: F401
from devices.frames import upright  # noqa: F401
from devices.hands import hand_joints, joint_names  # noqa: F401
