name: sarl_crowdnav
seed: 0
env:
  scenario: circle_crossing
  max_humans: 5
  kinematics: holonomic
  params:
    num_humans: 5
    time_step: 0.25
    time_limit: 25.0
    circle_radius: 4.0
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
  candidates: crowdnav
  lookahead: privileged
  lattice_speeds: 8
  lattice_omegas: 10
  value_kernel: xla
  params:
    gamma: 0.9
imitation:
  episodes: 3000
  demonstrator: orca
  safety_space: 0.15
  epochs: 50
  batch_size: 100
  learning_rate: 0.01
  optimizer: sgd
  momentum: 0.9
  parallel_envs: 500
rl:
  episodes: 10000
  parallel_envs: 50
  updates_per_iteration: 500
  batch_size: 100
  learning_rate: 0.001
  optimizer: sgd
  momentum: 0.9
  epsilon_start: 0.5
  epsilon_end: 0.1
  epsilon_decay: 4000
  target_update_interval: 50
  capacity: 100000
eval:
  val_episodes: 100
  val_interval: 1000
  test_episodes: 500
kl:
  weight: 0.0
  mode: shift
  floor: 0.05
  temperature: 0.1
checkpoint_interval: 20
devices: 1
