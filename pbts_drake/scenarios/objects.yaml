# The paper's irregular objects (sdf/objects/README.md), with the oracle estimator.
# Poses: mm, deg, in the robot base B. Each start point is about 200 mm above the base at x = 370 mm.
# Surfaces start 3 mm into the surface along its normal at the top centre and slide along the
# reference direction (r_x, r_y) at 1 mm a step; edges start on the rim at the object's +x, 3 mm
# below the top, the sensor's x-axis along the outward edge normal, and go round counter-clockwise.
#   .venv/bin/pbts servo --scenario-file pbts_drake/scenarios/objects.yaml --scenario-name head --out runs/head

saddle:
  station:
    objects:
    - file: package://pbts_drake/objects/saddle.sdf
      pose: [370, 0, 158, 0, 0, 0]         # saddle point (top centre, model (0, 0, 42)) at z = 200
    start_pose: [370, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: surface, reference: [0.866, 0.5, -3, 0, 0, 0]}   # 30 deg off the rising x axis
    steps: 80

wave:
  station:
    objects:
    - file: package://pbts_drake/objects/wave.sdf
      pose: [370, 0, 167, 0, 0, 0]         # crest (top centre, model (0, 0, 33)) at z = 200
    start_pose: [370, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: surface, reference: [0.707, 0.707, -3, 0, 0, 0]}  # along the diagonal: crest, saddle, crest
    steps: 90

head:
  station:
    objects:
    - file: package://pbts_drake/objects/head.sdf
      pose: [370, 0, 150, 0, 0, 0]         # bridge of the nose (model (0, 0, 50.01)) at z = 200.01
    start_pose: [370, -0.23, 197.02, -4.39, 0, 0]  # 3 mm in along the normal (0, 0.0765, 0.9971)
  experiment:
    feature: {name: surface, reference: [0.976, 0.216, -3, 0, 0, 0]}  # through the right eye socket to the temple
    steps: 65                           # at ~68 the temple's steep flank puts joint 5 at its 120 deg limit

brain:
  station:
    objects:
    - file: package://pbts_drake/objects/brain.sdf
      pose: [370, 0, 157.5, 0, 0, 0]       # top centre (model (0, 0, 42.5)) at z = 200
    start_pose: [370, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: surface, reference: [0.906, 0.423, -3, 0, 0, 0]}  # out of the fissure, across the gyri
    steps: 70

volute:
  station:
    objects:
    - file: package://pbts_drake/objects/volute.sdf
      pose: [317.5, 0, 200, 0, 0, 0]       # top face at z = 200; rim at model (52.5, 0, 0)
    start_pose: [370, 0, 197, 0, 0, -6.5]  # edge normal 6.5 deg below +x
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 368                           # perimeter 353 mm

teardrop:
  station:
    objects:
    - file: package://pbts_drake/objects/teardrop.sdf
      pose: [325, 0, 200, 0, 0, 0]         # rim at model (45, 0, 0); the point at B x = 225
    start_pose: [370, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 380                           # perimeter 362 mm

clover:
  station:
    objects:
    - file: package://pbts_drake/objects/clover.sdf
      pose: [309, 0, 200, 0, 0, 0]         # lobe tip at model (61, 0, 0)
    start_pose: [370, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 376                           # perimeter 363 mm

spiral:
  station:
    objects:
    - file: package://pbts_drake/objects/spiral.sdf
      pose: [296.97, 0, 200, 0, 0, 0]      # rim at model (73.03, 0, 0)
    start_pose: [370, 0, 197, 0, 0, -5.5]  # edge normal 5.5 deg below +x
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 965                           # perimeter 952 mm

lid:
  station:
    objects:
    - file: package://pbts_drake/objects/lid.sdf
      pose: [320, 0, 200, 0, 0, 0]         # flat top at z = 200, rounded rim of radius 50
    start_pose: [370, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 328                           # rim 314 mm

saddle_edge:
  station:
    objects:
    - file: package://pbts_drake/objects/saddle_edge.sdf
      pose: [300, 0, 185, 0, 0, 0]         # rim at model (70, 0, 15) at z = 200
    start_pose: [370, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 480

wave_edge:
  station:
    objects:
    - file: package://pbts_drake/objects/wave_edge.sdf
      pose: [300, 0, 206.61, 0, 0, 0]      # rim at model (70, 0, -6.61) at z = 200
    start_pose: [370, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 470
