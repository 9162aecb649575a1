# A few-minute CPU version of curriculum_site: two stages (generic crowd, then a small cluttered site with
# carpentry workers), tiny budgets. Shows the mechanics; the aligned model needs curriculum_site on a GPU.
name: curriculum_quick
seed: 0
shift_episodes: 20
base:
  env:
    kinematics: unicycle
  planner:
    network: sarl
    candidates: lattice
    lookahead: privileged
    lattice_speeds: 4
    lattice_omegas: 5
    params: {clutter_margin: 0.05, worker_horizon: 1.0, worker_margin: 0.1}
  imitation:
    demonstrator: dwa
  rl:
    parallel_envs: 10
    updates_per_iteration: 50
    epsilon_start: 0.2
    epsilon_end: 0.05
    epsilon_decay: 100
    capacity: 20000
  kl: {weight: 1.0}
  eval: {val_episodes: 20, val_interval: 100, test_episodes: 50}
  checkpoint_interval: 5
stages:
  - name: generic
    overrides:
      env: {scenario: circle_crossing, max_workers: 5, params: {num_humans: 5, robot_radius: 0.6}}
      imitation: {episodes: 100, epochs: 10, parallel_envs: 100}
      rl: {episodes: 100}
  - name: site
    overrides:
      env:
        scenario: site
        max_workers: 2
        site: {sensing: true, num_clutter_entities: 4, layout_pool: 4}
        params:
          time_limit: 30.0
          layout: {area_size: [20.0, 15.0], bench_distance_min: 6.0, bench_distance_max: 8.0, num_tall: 8, num_low: 8}
          workers: {num_workers: 2}
          danger_penalty: 3.0
      rl: {episodes: 40}
