# Simulated single-hand (right) human rig whose tracking camera is a simulated ZED Mini: one stereo
# camera delivering both eyes side by side (docs/devices/stereo.md). Runs anywhere, no hardware.
# Every field is explained in rig-single.template.yaml.
rig:
  id: sim-stereo
  embodiment: human
data_root: ../data/sim-stereo   # relative to this file's folder
create_data_root: true   # a simulated rig may make its folder; a real one must not (see the templates)

session:                        # first entry of each list is the default choice
  collectors: [alice, bob]
  locations: [Cafeteria, Lab]
  tasks: [spray_bottle, toy_cleanup]

episodes_target_per_location: 100

simulation:
  seed: 0
  occlusion_share: 0.08
  out_of_view_share: 0.03
  pacing: realtime

devices:
  - kind: palm_camera
    name: right_palm_thumb
    simulated: true
    side: right
    role: thumb
    resolution: [320, 240]
    fps: 60
    rotation: 180               # the thumb camera is mounted upside down
  - kind: palm_camera
    name: right_palm_pinky
    simulated: true
    side: right
    role: pinky
    resolution: [320, 240]
    fps: 60
    rotation: 0
  - kind: glove
    name: right_glove
    simulated: true
    side: right
    fps: 120
  - kind: tracking_camera
    name: tracking
    simulated: true
    resolution: [2560, 720]     # the whole frame: two 1280x720 eyes side by side (left|right)
    fps: 60
    rotation: 0                 # a stereo camera is mounted upright
    # No intrinsics: each eye gets the simulated default for 1280x720. The defaults of `stereo`
    # are a ZED Mini's: the right eye 63 mm to the right, no rotation between the eyes
    # (rotation [0, 0, 0], translation [-0.063, 0, 0]: x_right = R x_left + t, metres).
    stereo: {}
    optical_blur_px: 0.7        # lens blur, Gaussian sigma in pixels (each eye)
    noise_sigma: 2.0            # sensor noise, grey levels (each eye its own)
    exposure_ms: 4.0            # shutter time: a moving cube smears
    jpeg_quality: 90
