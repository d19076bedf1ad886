# Test fixture: 2 objects, 48x48, 2 frames, 4 spp (seconds to render). Used by the test suite.
dataset:
  name: polar6d-tiny
  seed: 7
  splits:
    train: {scenes: 1, frames_per_scene: 2}

objects:
  - {name: cup, obj_id: 1}
  - {name: can, obj_id: 3}

support:
  size: [0.6, 0.6]
  material: {preset: textureless_grey}

placement:
  area: [0.3, 0.3]

camera:
  K: [[52.0, 0.0, 23.5], [0.0, 52.0, 23.5], [0.0, 0.0, 1.0]]
  resolution: [48, 48]
  distance: [0.45, 0.55]
  elevation: [30, 60]
  roll: [0, 0]
  look_at_jitter: 0.0
  min_object_px: 4

lighting:
  envmap:
    resolution: [32, 64]
    softboxes: {count: [1, 1]}
    blobs: {count: [0, 0]}

render:
  spp: 4
  max_depth: 4
