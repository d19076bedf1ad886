# The paper's six objects (cup, teapot, can, fork, knife, bottle) at PPP-Net's training resolution:
# 612x512 (the 2448x2048 IMX250 polarisation sensor binned 4x, 12 mm lens), colour polarisation
# sensor model on (raw/ mosaics written). 1000 train + 100 test frames.
dataset:
  name: polar6d-paper-six
  seed: 2024
  splits:
    train: {scenes: 50, frames_per_scene: 20}
    test: {scenes: 5, frames_per_scene: 20}

objects:
  - {name: cup, obj_id: 1, count: [0, 2]}
  - {name: teapot, obj_id: 2, count: [0, 1]}
  - {name: can, obj_id: 3, count: [0, 2]}
  - {name: fork, obj_id: 4, count: [0, 2]}
  - {name: knife, obj_id: 5, count: [0, 2]}
  - {name: bottle, obj_id: 6, count: [0, 1]}

distractors:
  count: [0, 4]
  size: [0.03, 0.08]

support:
  size: [1.5, 1.5]
  material: {preset: wood}

background:
  walls: [0, 2]
  distance: [1.0, 1.5]

placement:
  area: [0.6, 0.6]
  min_gap: 0.003

camera:
  preset: IMX250_612x512
  distance: [0.5, 0.9]
  elevation: [20, 70]
  roll: [-15, 15]
  look_at_jitter: 0.05
  visible_fraction: 0.5

lighting:
  envmap:
    resolution: [128, 256]
    rotate_per_frame: true
    softboxes: {count: [1, 4], intensity: [1.5, 6.0]}
    blobs: {count: [0, 3], intensity: [20, 150]}

sensor:
  preset: IMX250MYR
  raw: true

render:
  spp: 128
  max_depth: 8
