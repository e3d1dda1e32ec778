# Real single-hand (right) DexWild rig. Copy to rig.yaml, replace every REPLACE-ME, then check it
# loads (`dexwild` refuses to start with a config error, naming file, line and field).

rig:
  id: rig-01              # unique per recording machine; goes into every episode id ([A-Za-z0-9_-])
  embodiment: human       # human (glove + palm cams + tracking camera) or robot (teleoperated robot)

# Where episodes are written, one folder per session. `~` is expanded; a relative path is
# relative to this file's folder. Use a local disk, not a network share.
data_root: ~/dexwild-data
# create_data_root: false   # false: data_root's parent folder must exist, so an unmounted data disk is
                            # an error instead of silently recording onto the system disk; true: create it

session:                  # what the collector picks at session start; the first entry is the default
  collectors: [collector1]            # people who record
  locations: [Cafeteria]              # environments (aim for many different ones)
  tasks: [spray_bottle]               # task names; the training configs select episodes by them

episodes_target_per_location: 100     # the GUI shows progress towards this per location

disk:
  min_free_gb_to_start: 2.0           # refuse to start an episode with less free space (GB)
  min_free_gb_while_recording: 1.0    # stop the running episode below this (GB); <= the above

triggers:
  debounce_ms: 300                    # ignore presses closer than this (clicker bounce, double press)
  keyboard: false                     # true: also listen to the keyboard through pynput (needs a desktop)
  # input_device: /dev/input/by-id/usb-REPLACE-ME-event-kbd   # a pedal/clicker read directly (no X, no
  #                                   # window focus; `dexwild devices list` names it); docs/devices/pedal.md
  keys:                               # pynput key names or single characters -> action
    page_down: toggle                 # presenter clicker: start / stop an episode
    page_up: delete_last              # presenter clicker: discard the last episode
    space: toggle
    enter: toggle
    d: delete_last
    q: quit                           # actions: toggle, start, stop, delete_last, quit

recorder:
  queue_seconds: 2.0                  # per-device buffer before samples are dropped (and counted)
  chunk_seconds: 0.25                 # MCAP chunk length; chunk + fsync must be <= 1 s
  fsync_seconds: 0.5                  # flush to disk this often (bounds loss on power failure)
  compression: none                   # none, lz4 or zstd (JPEG frames do not compress further)
  # control_socket: /run/dexwild/control.sock   # default: <data_root>/control.sock (at most 107 bytes)
  # file_mode: "0640"                 # permissions of episode files and manifests, octal; quote it
                                      # (YAML reads 0640 as 416); the owner needs read and write (6..)

# upload:                             # ship finished episodes to the ingest server (docs/UPLOAD.md)
#   server_url: https://data.example.org   # uploads go to <server_url>/files/ (tus), checks to /episodes/
#   token_file: device-token.txt      # this device's bearer token, mode 0600 (relative: to this file)
#   retention_days: 7                 # a verified episode stays here at least this long...
#   min_free_gib: 50                  # ...and is removed only while free space is under this
#   pause_while_recording: true       # no upload while an episode records
#   # bandwidth_limit_mbps: 20        # megabits per second (default: as fast as the link goes)

devices:
  # Palm cameras: MJPG over USB. Find stable ports with `dexwild devices list` (never /dev/videoN,
  # which changes between boots). Mount rotation is recorded; frames are stored as delivered.
  - kind: palm_camera
    name: right_palm_thumb            # unique device name
    simulated: false                  # true: use the simulated twin instead of the hardware
    side: right                       # left or right
    role: thumb                       # thumb or pinky
    port: /dev/v4l/by-id/usb-REPLACE-ME-thumb-video-index0
    resolution: [320, 240]            # width, height the camera delivers
    fps: 60
    rotation: 180                     # 0, 90, 180 or 270: how the camera is mounted
    latency_ms: 30                    # capture-to-receipt delay (the camera gives no timestamps)
  - kind: palm_camera
    name: right_palm_pinky
    simulated: false
    side: right
    role: pinky
    port: /dev/v4l/by-id/usb-REPLACE-ME-pinky-video-index0
    resolution: [320, 240]
    fps: 60
    rotation: 0
    latency_ms: 30

  # Glove: through the Manus SDK bridge, which pushes skeletons over ZMQ (docs/devices/manus.md);
  # `serial` is the glove's serial id as the bridge sends it (shown by the vendor's tool). For a
  # glove or bridge on a serial port with our framing: driver: serial, port: /dev/serial/by-id/...,
  # baudrate (docs/devices/serial.md).
  - kind: glove
    name: right_glove
    simulated: false
    side: right
    driver: manus
    address: tcp://localhost:8000
    serial: REPLACE-ME
    fps: 120                          # skeleton rate (60-120 Hz)
    latency_ms: 5

  # Tracking camera: watches the wrist cube. Intrinsics are REQUIRED for a real camera: calibrate it
  # at this resolution (`dexwild calibrate --config <rig.yaml> --camera tracking --input <ChArUco video>`,
  # docs/devices/calibration.md) and paste the result; they are stored in every episode.
  - kind: tracking_camera
    name: tracking
    simulated: false
    port: /dev/v4l/by-id/usb-REPLACE-ME-tracking-video-index0
    serial: REPLACE-ME                # camera serial, recorded for traceability
    resolution: [1280, 720]
    fps: 60
    rotation: 0
    latency_ms: 40
    intrinsics:                       # pixels, at the resolution above
      fx: 900.0                       # REPLACE-ME: focal length x
      fy: 900.0                       # REPLACE-ME: focal length y
      cx: 640.0                       # REPLACE-ME: principal point x
      cy: 360.0                       # REPLACE-ME: principal point y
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
  #   latency_ms: 40
  #   stereo:
  #     calibration_file: SN12345678.conf   # the factory file (https://calib.stereolabs.com/?SN=<serial>),
  #                                         # relative to this file's folder; gives both eyes and the baseline
  #     # Or, with our own stereo calibration instead of the file (`dexwild calibrate` writes these
  #     # with `intrinsics:` above for the left eye):
  #     # right_intrinsics: {fx: 700.0, fy: 700.0, cx: 640.0, cy: 360.0, distortion: [0, 0, 0, 0, 0]}
  #     # rotation: [0.0, 0.0, 0.0]       # right eye from left, Rodrigues vector (radians)
  #     # translation: [-0.063, 0.0, 0.0] # right eye from left (metres): x_right = R x_left + t
