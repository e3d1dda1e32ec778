# Real bimanual DexWild rig: two gloves, four palm cameras, one tracking camera watching both wrist
# cubes. Copy to rig.yaml and replace every REPLACE-ME. Fields not listed here take the defaults
# documented in rig-single.template.yaml (disk, triggers, recorder).

rig:
  id: rig-02              # unique per recording machine; goes into every episode id ([A-Za-z0-9_-])
  embodiment: human

# `~` is expanded; a relative path is relative to this file's folder. Use a local disk.
data_root: ~/dexwild-data
# create_data_root: false   # false: data_root's parent must exist (an unmounted data disk is an error)

session:                  # the first entry of each list is the default choice
  collectors: [collector1]
  locations: [Cafeteria]
  tasks: [pour]

episodes_target_per_location: 100

triggers:
  debounce_ms: 300        # presenter clicker: page_down starts/stops, page_up deletes the last episode
  keyboard: false         # true: also listen to the keyboard through pynput
  # input_device: /dev/input/by-id/usb-REPLACE-ME-event-kbd   # pedal/clicker without X (docs/devices/pedal.md)

# recorder:
#   file_mode: "0640"     # permissions of episode files and manifests (octal, quoted; owner rw)

# upload:                             # ship finished episodes to the ingest server (docs/UPLOAD.md)
#   server_url: https://data.example.org   # uploads go to <server_url>/files/ (tus), checks to /episodes/
#   token_file: device-token.txt      # this device's bearer token, mode 0600 (relative: to this file)
#   retention_days: 7                 # a verified episode stays here at least this long...
#   min_free_gib: 50                  # ...and is removed only while free space is under this
#   pause_while_recording: true       # no upload while an episode records
#   # bandwidth_limit_mbps: 20        # megabits per second (default: as fast as the link goes)

devices:
  # Palm cameras (MJPG): stable ports from `dexwild devices list`. rotation: how each is mounted.
  - kind: palm_camera
    name: left_palm_thumb
    simulated: false
    side: left
    role: thumb
    port: /dev/v4l/by-id/usb-REPLACE-ME-left-thumb-video-index0
    resolution: [320, 240]
    fps: 60
    rotation: 180
  - kind: palm_camera
    name: left_palm_pinky
    simulated: false
    side: left
    role: pinky
    port: /dev/v4l/by-id/usb-REPLACE-ME-left-pinky-video-index0
    resolution: [320, 240]
    fps: 60
    rotation: 0
  - kind: palm_camera
    name: right_palm_thumb
    simulated: false
    side: right
    role: thumb
    port: /dev/v4l/by-id/usb-REPLACE-ME-right-thumb-video-index0
    resolution: [320, 240]
    fps: 60
    rotation: 180
  - kind: palm_camera
    name: right_palm_pinky
    simulated: false
    side: right
    role: pinky
    port: /dev/v4l/by-id/usb-REPLACE-ME-right-pinky-video-index0
    resolution: [320, 240]
    fps: 60
    rotation: 0

  # Gloves: both through one Manus SDK bridge (ZMQ, docs/devices/manus.md), told apart by their
  # serial ids as the bridge sends them. (driver: serial with a port for serial gloves.)
  - kind: glove
    name: left_glove
    simulated: false
    side: left
    driver: manus
    address: tcp://localhost:8000
    serial: REPLACE-ME-LEFT
    fps: 120
  - kind: glove
    name: right_glove
    simulated: false
    side: right
    driver: manus
    address: tcp://localhost:8000
    serial: REPLACE-ME-RIGHT
    fps: 120

  # Tracking camera: calibrated intrinsics at this resolution are REQUIRED (stored in every episode;
  # `dexwild calibrate --camera tracking`, docs/devices/calibration.md).
  - kind: tracking_camera
    name: tracking
    simulated: false
    port: /dev/v4l/by-id/usb-REPLACE-ME-tracking-video-index0
    serial: REPLACE-ME
    resolution: [1280, 720]
    fps: 60
    intrinsics:
      fx: 900.0           # REPLACE-ME: focal length x (pixels)
      fy: 900.0           # REPLACE-ME: focal length y
      cx: 640.0           # REPLACE-ME: principal point x
      cy: 360.0           # REPLACE-ME: principal point y
      distortion: [0.0, 0.0, 0.0, 0.0, 0.0]   # REPLACE-ME: OpenCV k1, k2, p1, p2, k3

  # A stereo tracking camera instead (a ZED Mini as a UVC camera, docs/devices/stereo.md): one
  # device delivering both eyes side by side. Replace the tracking camera above with:
  # - kind: tracking_camera
  #   name: tracking
  #   simulated: false
  #   port: /dev/v4l/by-id/usb-REPLACE-ME-ZED-M-video-index0   # `dexwild devices list` names it
  #   serial: REPLACE-ME                # the ZED's serial (its calibration file is SN<serial>.conf)
  #   resolution: [2560, 720]           # the whole frame: two 1280x720 eyes, left|right
  #   fps: 60
  #   rotation: 0                       # a stereo camera must be mounted upright
  #   stereo:
  #     calibration_file: SN12345678.conf   # the factory file, relative to this file's folder
  #     # or right_intrinsics / rotation / translation from `dexwild calibrate` (see rig-single.template.yaml)
