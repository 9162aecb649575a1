name: curriculum_site/generic
seed: 0
env:
  scenario: circle_crossing
  max_workers: 5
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
  lookahead: constant_velocity
  lattice_speeds: 8
  lattice_omegas: 10
  reverse_speeds: 0
  value_backend: xla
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
  algorithm: parallel
  episodes: 10000
  env_steps: 8000000
  rollout_steps: 32
  td_lambda: 0.9
  parallel_envs: 1
  updates_per_iteration: 128
  batch_size: 1024
  learning_rate: 0.001
  optimizer: adam
  momentum: 0.9
  epsilon_start: 0.5
  epsilon_end: 0.05
  epsilon_decay: 60000
  target_update_interval: 50
  capacity: 1
eval:
  val_episodes: 200
  val_interval: 2000000
  test_episodes: 500
kl:
  weight: 1.0
  mode: shift
  floor: 0.05
  temperature: 0.1
checkpoint_interval: 20
devices: 1
