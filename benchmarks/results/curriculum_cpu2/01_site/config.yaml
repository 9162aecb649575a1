name: curriculum_cpu/site
seed: 0
env:
  scenario: site
  max_humans: 2
  kinematics: unicycle
  params:
    time_limit: 30.0
    layout:
      area_size:
      - 20.0
      - 15.0
      bench_distance_min: 6.0
      bench_distance_max: 8.0
      num_tall: 8
      num_low: 8
    workers:
      num_workers: 2
  site:
    num_clutter_entities: 4
    sensing: true
    occlusion: true
    tasks:
    - send
    - summon
    - accompany
    layout_pool: 4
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
  episodes: 0
  demonstrator: dwa
  safety_space: 0.15
  epochs: 50
  batch_size: 100
  learning_rate: 0.01
  optimizer: sgd
  momentum: 0.9
  parallel_envs: 1000
rl:
  episodes: 400
  parallel_envs: 10
  updates_per_iteration: 50
  batch_size: 100
  learning_rate: 0.001
  optimizer: sgd
  momentum: 0.9
  epsilon_start: 0.2
  epsilon_end: 0.05
  epsilon_decay: 100
  target_update_interval: 50
  capacity: 1
eval:
  val_episodes: 20
  val_interval: 100
  test_episodes: 50
kl:
  weight: 1.0
  mode: shift
  floor: 0.05
  temperature: 0.1
checkpoint_interval: 5
devices: 1
