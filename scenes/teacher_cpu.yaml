# Training set of the `make teacher-cpu` protocol (cpu-small teacher on 2 CPU cores): all six objects
# in every frame, many layouts with few views each so that the teacher sees object arrangements,
# materials and lighting it has not memorised:
#   train 200 scenes x 2 frames, val 20 x 2 (picks checkpoints/best.pt), test 45 x 3 = 575 frames
#   at 320x256, 8 spp; the test split holds >= 100 instances with visib_fract >= 0.1 per object.
# Scenes differ in layout, materials and lighting; within a scene only the camera (and the
# environment's yaw) changes. Splits share no layout. Measured cost: see README ("Teacher protocol").
dataset:
  name: polar6d-teacher-cpu
  seed: 7
  splits:
    train: {scenes: 200, frames_per_scene: 2}
    val: {scenes: 20, frames_per_scene: 2}
    test: {scenes: 45, frames_per_scene: 3}

objects:
  - {name: cup, obj_id: 1}
  - {name: teapot, obj_id: 2}
  - {name: can, obj_id: 3}
  - {name: fork, obj_id: 4}
  - {name: knife, obj_id: 5}
  - {name: bottle, obj_id: 6}

distractors:
  count: [0, 2]
  size: [0.03, 0.06]

support:
  size: [1.2, 1.2]
  material: {preset: wood, roughness: [0.45, 0.6], color: {hsv: [[25, 0.3, 0.55], [40, 0.5, 0.8]]}}

placement:
  area: [0.5, 0.5]
  min_gap: 0.003

camera:
  preset: IMX250_612x512
  resize: [320, 256]
  distance: [0.55, 0.85]
  elevation: [25, 70]
  roll: [-10, 10]
  look_at_jitter: 0.03
  visible_fraction: 0.5

lighting:
  envmap:
    resolution: [128, 256]
    rotate_per_frame: true
    softboxes: {count: [1, 3], intensity: [2.0, 5.0]}
    blobs: {count: [0, 2], intensity: [30, 120]}

render:
  # 8 spp: 1.5 s per frame on 2 cores against 7.7 s at 32, at the same teacher accuracy (README)
  spp: 8
  max_depth: 6
