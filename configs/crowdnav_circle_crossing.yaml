# CrowdNav's circle-crossing benchmark (env.config at vita-epfl/CrowdNav 20d6780): 5 ORCA humans,
# invisible holonomic robot, 25 s limit, 0.25 s step, 500 test episodes.
env:
  scenario: circle_crossing
  max_workers: 5
  kinematics: holonomic
  params:
    num_humans: 5
    time_step: 0.25
    time_limit: 25.0
    circle_radius: 4.0
    square_width: 10.0
    success_reward: 1.0
    collision_penalty: -0.25
    discomfort_dist: 0.2
    discomfort_penalty_factor: 0.5
    randomize_attributes: false
eval:
  episodes: 500
  seed: 0
