# Processing settings for `dexwild process --store <store> --config configs/process.yaml`.
# Every field is optional; these are the defaults (the DexWild release's constants).
policy_hz: 30                 # steps per second of the training data
image_size: 224               # palm images, square, JPEG
image_tolerance_ms: 20        # a step without a palm frame this close is invalid (never duplicated)
hand: leap_v2                 # robot hand to retarget to: leap_v2 (17 joints) or leap_v1 (16)
history_single: 1             # proprio horizon, one hand
history_bimanual: 3           # proprio horizon, two hands
clip_percentiles: [2, 97]     # per-step wrist motions outside these dataset percentiles are clipped
smooth_sigma_steps: 2         # Gaussian smoothing of the wrist trajectory (policy steps)
filters:
  min_tracked_share: 0.75     # reject episodes whose wrist is tracked less than this
  min_duration_s: 2.0
  max_glove_gap_s: 0.25
  min_motion_m: 0.03
