"""Device adapters (palm cameras, glove, tracking camera, robot state) and their simulated twins.

Devices know nothing of files, GUI or upload: each one produces timestamped readings that a
:class:`devices.runner.DeviceRunner` thread hands to whoever records them.
"""
