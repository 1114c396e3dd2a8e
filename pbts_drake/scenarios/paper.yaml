# The paper's servo experiments with the oracle estimator (poses: mm, deg, in the robot base B).
sphere:
  station:
    objects:
    - file: package://pbts_drake/objects/sphere.sdf
      pose: [375, 0, 60, 0, 0, 0]       # 150 mm-radius sphere, apex 210 mm above the base
    start_pose: [375, 0, 207, 0, 0, 0]  # on the apex, 3 mm deep
  experiment:
    feature: {name: surface, reference: [1, 0, -3, 0, 0, 0]}
    steps: 80

sphere_dynamic:
  station:
    objects:
    - file: package://pbts_drake/objects/sphere.sdf
      pose: [375, 0, 60, 0, 0, 0]
    start_pose: [375, 0, 207, 0, 0, 0]
    driver: {mode: dynamic}
  experiment:
    feature: {name: surface, reference: [1, 0, -3, 0, 0, 0]}
    steps: 80

disk:
  station:
    objects:
    - file: package://pbts_drake/objects/disk.sdf
      pose: [350, 0, 200, 0, 0, 0]      # 110 mm disk, top face 200 mm above the base
    start_pose: [405, 0, 197, 0, 0, 0]  # on the rim, 3 mm below the top
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 360

# Beyond the paper: explore the disk's top from its centre until the edge detector sees the rim,
# then trace the rim (a feature switch, the paper's Discussion).
disk_explore:
  station:
    objects:
    - file: package://pbts_drake/objects/disk.sdf
      pose: [350, 0, 200, 0, 0, 0]
    start_pose: [350, 0, 197, 0, 0, 0]  # the top face's centre, 3 mm deep
  experiment:
    feature: {name: surface, reference: [1, 0, -3, 0, 0, 0]}
    switch: {to: {name: edge, reference: [0, 1, -3, 0, 0, 0]}}
    steps: 420
