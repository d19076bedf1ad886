# Training set for the cpu-small teacher (issue: supervised pretraining on 2 cores): all six objects in
# every frame, 12 train scenes x 16 frames + 3 held-out test scenes x 8 frames = 216 frames at
# 320x256, 32 spp. Scenes differ in layout, materials and lighting; within a scene only the camera
# (and the environment's yaw) changes. Held-out test scenes share no layout with the training ones.
dataset:
  name: polar6d-teacher-cpu
  seed: 7
  splits:
    train: {scenes: 12, frames_per_scene: 16}
    test: {scenes: 3, frames_per_scene: 8}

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
  spp: 32
  max_depth: 6
