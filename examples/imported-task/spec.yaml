# The example of docs/worlds.md ("Your own task"), written by make_example.py. Import it with
#   rdyn import-queries examples/imported-task/spec.yaml --out data/example.npz
title: Robot carrying a cup past a person
description: A robot crosses a room with a cup while a person walks about.
subqueries: 2                # each query: a context clip, then 2 choices (7 clips)
features:                    # the order of every node's feature values
  - {name: progress, description: metres gained towards the far wall}
  - {name: clearance, description: mean distance to the person (m)}
  - {name: speed, description: mean speed (m/s)}
  - {name: jerkiness, description: mean heading change per step (rad)}
# scaling: standardise       # the default: (value - mean) / std over every node
text:                        # the participant page's words (optional)
  agent: the blue robot
  task: The clips show two ways the robot could carry on across the room.
  instructions: >-
    Watch the robot (blue) carry a cup past a person (orange). After each pair of clips,
    choose the one you would rather the robot did.
topdown:                     # defaults for every trajectory file
  dt: 0.1                    # seconds per step (CSV files give their own times)
  bounds: [0, 0, 10, 6]      # x_min, y_min, x_max, y_max: always in view
  scene:
    polygons:
      - {kind: floor, points: [[0, 0], [10, 0], [10, 6], [0, 6]]}
      - {kind: obstacle, points: [[4.5, 5.2], [5.5, 5.2], [5.5, 6], [4.5, 6]]}
    lines:
      - {kind: wall, points: [[0, 0], [10, 0], [10, 6], [0, 6], [0, 0]]}
      - {kind: marking, dashed: true, points: [[9, 0.5], [9, 5.5]]}
  agents:                    # by the id used in the files
    robot: {role: ego, label: robot, shape: {kind: circle, radius: 0.3}}
    person: {role: other, shape: {kind: circle, radius: 0.25}, fill: "#c05020"}
# Per query, its 7 nodes in heap order: q0 (context), q1A, q1B, q2A|A, q2B|A, q2A|B, q2B|B.
# Each node: its feature values and one clip (trajectory, video or images).
queries:
- nodes:
  - features: [3.0949, 2.7181, 1.6958, 0.0228]
    trajectory: trajectories/q0-n0.json
  - features: [2.0169, 1.1991, 1.057, 0.0954]
    trajectory: trajectories/q0-n1.json
  - features: [1.2776, 0.6765, 0.7534, 0.0135]
    trajectory: trajectories/q0-n2.csv
  - features: [2.7375, 2.9011, 1.4282, 0.0173]
    trajectory: trajectories/q0-n3.json
  - features: [1.7937, 2.6069, 0.9502, 0.0175]
    trajectory: trajectories/q0-n4.json
  - features: [3.705, 2.3483, 1.8632, 0.0627]
    trajectory: trajectories/q0-n5.csv
  - features: [2.159, 1.4039, 1.1474, 0.0165]
    trajectory: trajectories/q0-n6.json
- nodes:
  - features: [2.4769, 3.9053, 1.3096, 0.0776]
    trajectory: trajectories/q1-n0.json
  - features: [1.4778, 2.7801, 0.8179, 0.0192]
    trajectory: trajectories/q1-n1.json
  - features: [2.6763, 2.3881, 1.4366, 0.0148]
    trajectory: trajectories/q1-n2.csv
  - features: [3.7477, 2.2126, 1.9515, 0.022]
    trajectory: trajectories/q1-n3.json
  - features: [1.9427, 1.6633, 1.2082, 0.037]
    trajectory: trajectories/q1-n4.json
  - features: [3.3256, 2.2852, 1.8633, 0.0467]
    trajectory: trajectories/q1-n5.csv
  - features: [3.3985, 2.3116, 1.9004, 0.047]
    trajectory: trajectories/q1-n6.json
- nodes:
  - features: [2.4316, 3.1117, 1.2677, 0.0716]
    trajectory: trajectories/q2-n0.json
  - features: [1.2875, 1.9806, 1.0582, 0.0461]
    trajectory: trajectories/q2-n1.json
  - features: [1.741, 2.36, 0.9674, 0.0166]
    trajectory: trajectories/q2-n2.csv
  - features: [1.564, 1.8666, 0.812, 0.0401]
    trajectory: trajectories/q2-n3.json
  - features: [3.8804, 2.4386, 1.9767, 0.0415]
    trajectory: trajectories/q2-n4.json
  - features: [3.2122, 2.8108, 1.7577, 0.0207]
    trajectory: trajectories/q2-n5.csv
  - features: [3.4238, 2.867, 1.8647, 0.0216]
    trajectory: trajectories/q2-n6.json
- nodes:
  - features: [3.5388, 3.3011, 1.9356, 0.0917]
    trajectory: trajectories/q3-n0.json
  - features: [3.6462, 2.2081, 1.9182, 0.0108]
    trajectory: trajectories/q3-n1.json
  - features: [3.2485, 2.1524, 1.7189, 0.0122]
    trajectory: trajectories/q3-n2.csv
  - features: [1.915, 3.6609, 1.1393, 0.0393]
    trajectory: trajectories/q3-n3.json
  - features: [1.915, 3.6811, 1.1472, 0.0398]
    trajectory: trajectories/q3-n4.json
  - features: [1.6081, 3.3821, 0.8433, 0.011]
    trajectory: trajectories/q3-n5.csv
  - features: [2.3127, 3.6564, 1.2012, 0.014]
    trajectory: trajectories/q3-n6.json
- nodes:
  - features: [2.578, 3.4134, 1.3802, 0.0351]
    trajectory: trajectories/q4-n0.json
  - features: [3.4029, 0.9963, 1.7114, 0.0087]
    trajectory: trajectories/q4-n1.json
  - features: [3.9764, 1.0966, 1.9984, 0.0091]
    trajectory: trajectories/q4-n2.csv
  - features: [2.3547, 2.5315, 1.2377, 0.0414]
    trajectory: trajectories/q4-n3.json
  - features: [2.362, 2.5352, 1.2414, 0.0414]
    trajectory: trajectories/q4-n4.json
  - features: [2.5456, 3.257, 1.2734, 0.001]
    trajectory: trajectories/q4-n5.csv
  - features: [2.2226, 2.9906, 1.1115, 0.0009]
    trajectory: trajectories/q4-n6.json
- nodes:
  - features: [3.5443, 3.0255, 1.8097, 0.0323]
    images: frames/q5-n0
    fps: 2.5
  - features: [2.8047, 1.7743, 1.414, 0.009]
    images: frames/q5-n1
    fps: 2.5
  - features: [3.0323, 1.8345, 1.528, 0.0093]
    images: frames/q5-n2
    fps: 2.5
  - features: [2.0264, 3.3458, 1.0138, 0.0018]
    images: frames/q5-n3
    fps: 2.5
  - features: [2.751, 3.569, 1.4612, 0.044]
    images: frames/q5-n4
    fps: 2.5
  - features: [1.6618, 3.2656, 0.9012, 0.0382]
    images: frames/q5-n5
    fps: 2.5
  - features: [2.2588, 3.6622, 1.1299, 0.0017]
    images: frames/q5-n6
    fps: 2.5
