name: curriculum_gpu/generic
seed: 0
env:
  scenario: circle_crossing
  max_humans: 5
  kinematics: unicycle
  params:
    num_humans: 5
    robot_radius: 0.6
  site:
    num_clutter_entities: 8
    sensing: true
    occlusion: true
    tasks:
    - send
    - summon
    - accompany
    layout_pool: 16
planner:
  network: sarl
  network_options: {}
  candidates: lattice
  lookahead: privileged
  lattice_speeds: 8
  lattice_omegas: 10
  params:
    clutter_margin: 0.05
    worker_horizon: 1.0
    worker_margin: 0.1
imitation:
  episodes: 1000
  demonstrator: dwa
  safety_space: 0.15
  epochs: 30
  batch_size: 100
  learning_rate: 0.01
  optimizer: sgd
  momentum: 0.9
  parallel_envs: 500
rl:
  episodes: 2000
  parallel_envs: 50
  updates_per_iteration: 100
  batch_size: 100
  learning_rate: 0.001
  optimizer: sgd
  momentum: 0.9
  epsilon_start: 0.3
  epsilon_end: 0.05
  epsilon_decay: 1000
  target_update_interval: 50
  capacity: 1
eval:
  val_episodes: 50
  val_interval: 1000
  test_episodes: 200
kl:
  weight: 1.0
  mode: shift
  floor: 0.05
  temperature: 0.1
checkpoint_interval: 10
devices: 1
