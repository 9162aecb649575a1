name: curriculum_cpu/generic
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
  lattice_speeds: 4
  lattice_omegas: 5
  params:
    clutter_margin: 0.05
    worker_horizon: 1.0
    worker_margin: 0.1
imitation:
  episodes: 500
  demonstrator: dwa
  safety_space: 0.15
  epochs: 20
  batch_size: 100
  learning_rate: 0.01
  optimizer: sgd
  momentum: 0.9
  parallel_envs: 250
rl:
  episodes: 1000
  parallel_envs: 20
  updates_per_iteration: 50
  batch_size: 100
  learning_rate: 0.001
  optimizer: sgd
  momentum: 0.9
  epsilon_start: 0.2
  epsilon_end: 0.05
  epsilon_decay: 300
  target_update_interval: 50
  capacity: 50000
eval:
  val_episodes: 30
  val_interval: 300
  test_episodes: 100
kl:
  weight: 1.0
  mode: shift
  floor: 0.05
  temperature: 0.1
checkpoint_interval: 5
devices: 1
