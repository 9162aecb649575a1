# The paper's contextual curriculum on the construction site: a generic crowd model for the Husky
# (CrowdNav circle crossing, unicycle (v, omega) lattice behind the DWA mask) aligned step by step to the site,
# each stage with the policy-shift penalty r - kl.weight * KL(P_previous || P); from the carpentry stage on, the
# site reward charges fast or unseen approaches near workers (danger_penalty). Sized for one GPU (`jaxnav
# curriculum curriculum_site`); `curriculum_quick` is the laptop version.
name: curriculum_site
seed: 0
shift_episodes: 100
base:
  env:
    kinematics: unicycle
  planner:
    network: sarl
    candidates: lattice
    lookahead: privileged
    lattice_speeds: 8
    lattice_omegas: 10
    params: {clutter_margin: 0.05, worker_horizon: 1.0, worker_margin: 0.1}
  imitation:
    demonstrator: dwa
  rl:
    parallel_envs: 50
    updates_per_iteration: 100
    epsilon_start: 0.3
    epsilon_end: 0.05
    epsilon_decay: 1000
    capacity: 100000
  kl: {weight: 1.0, mode: shift, floor: 0.05}
  eval: {val_episodes: 100, val_interval: 1000, test_episodes: 500}
  checkpoint_interval: 10
stages:
  - name: generic  # CrowdNav crossing: 5 ORCA humans, the Husky's disc and limits
    overrides:
      env: {scenario: circle_crossing, max_workers: 5, params: {num_humans: 5, robot_radius: 0.6}}
      imitation: {episodes: 1000, epochs: 30, parallel_envs: 500}
      rl: {episodes: 2000}
  - name: clutter  # a small site: clutter, walls, bench; two workers walking between zones; perfect sensing
    overrides:
      env:
        scenario: site
        max_workers: 2
        site: {sensing: false, tasks: [send, summon], layout_pool: 32}
        params:
          time_limit: 40.0
          layout: {area_size: [25.0, 20.0], bench_distance_min: 8.0, bench_distance_max: 10.0, num_tall: 12, num_low: 12}
          workers: {num_workers: 2, behavior_weights: [0.0, 0.0, 0.0, 0.0, 1.0]}
      rl: {episodes: 1000}
  - name: carpentry  # the carpentry behaviours: stop-and-go, pacing, tool retrieval, lifting, zone walks; accompany
    overrides:
      env:
        scenario: site
        max_workers: 3
        site: {sensing: false, layout_pool: 32}
        params:
          time_limit: 50.0
          layout: {area_size: [35.0, 25.0], bench_distance_min: 10.0, bench_distance_max: 14.0}
          workers: {num_workers: 3}
          danger_penalty: 3.0  # the construction reward: fast / unseen approaches near workers cost
      rl: {episodes: 1000}
  - name: sensing  # two side cameras: limited field of view, noise, dropouts, latency, pose drift
    overrides:
      env:
        scenario: site
        max_workers: 3
        site: {sensing: true, layout_pool: 32}
        params:
          time_limit: 50.0
          layout: {area_size: [35.0, 25.0], bench_distance_min: 10.0, bench_distance_max: 14.0}
          workers: {num_workers: 3}
          danger_penalty: 3.0  # the construction reward: fast / unseen approaches near workers cost
      rl: {episodes: 1000}
  - name: safety  # the full site, higher collision penalties, more noise
    overrides:
      env:
        scenario: site
        max_workers: 3
        site: {sensing: true, layout_pool: 32}
        params:
          collision_penalty: -0.5
          clutter_collision_penalty: -0.5
          sensor: {position_noise_std: 0.1, velocity_noise_std: 0.2}
          workers: {num_workers: 3}
          danger_penalty: 3.0  # the construction reward: fast / unseen approaches near workers cost
      rl: {episodes: 1000}
