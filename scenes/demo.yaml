# Demo dataset: the paper's six objects on a wooden table under a procedural studio/sky environment.
# 2 train scenes x 10 frames + 1 test scene x 4 frames = 24 frames at 320x256, 64 spp. Measured on
# the shared 2-core machine: ~19 CPU-s per frame (Stokes render), so ~4-5 minutes on 2 cores.
# 64 spp keeps the AoLP-vs-normal check (DoLP > 0.05, within 10 deg) at 0.88-0.93 per frame; at
# 32 spp the worst frame dropped to 0.867, and 128 spp did not raise it (interreflections, not noise).
# Every key is documented in scenes/README.md.
dataset:
  name: polar6d-demo
  seed: 0
  splits:
    train: {scenes: 2, frames_per_scene: 10}
    test: {scenes: 1, frames_per_scene: 4}

objects:                          # built-ins: default material and prior_eta come from the object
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
  # a matte, light wood: a glossy table's strongly polarised reflection, mirrored by the can and the
  # cutlery, pulls their AoLP away from the surface-normal prediction (measured: agreement 0.79 -> 0.88)
  material: {preset: wood, roughness: [0.45, 0.6], color: {hsv: [[25, 0.3, 0.55], [40, 0.5, 0.8]]}}

placement:
  area: [0.5, 0.5]
  min_gap: 0.003

camera:
  preset: IMX250_612x512          # 12 mm lens on the binned polarisation sensor
  resize: [320, 256]              # uniform scale + centre crop; K follows
  distance: [0.55, 0.8]
  elevation: [30, 65]
  roll: [-8, 8]
  look_at_jitter: 0.03
  visible_fraction: 0.5

lighting:
  envmap:
    resolution: [128, 256]
    softboxes: {count: [1, 3], intensity: [2.0, 5.0]}
    blobs: {count: [0, 2], intensity: [30, 120]}

render:
  spp: 64
  max_depth: 8
