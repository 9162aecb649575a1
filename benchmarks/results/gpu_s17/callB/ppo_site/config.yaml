env:
  scenario: site
  max_workers: 4
  num_workers: 3
  num_clutter_entities: 8
  sensing: true
  pool_size: 64
  time_limit: 60.0
  progress_reward: 0.1
  tasks:
  - send
  - summon
  - accompany
  local_goal_lookahead: 3.0
ppo:
  num_timesteps: 10000000
  num_envs: 2048
  episode_length: 237
  unroll_length: 20
  batch_size: 1024
  num_minibatches: 16
  num_updates_per_batch: 4
  learning_rate: 0.0003
  entropy_cost: 0.001
  discounting: 0.99
  gae_lambda: 0.95
  clipping_epsilon: 0.2
  max_grad_norm: 1.0
  normalize_observations: true
  reward_scaling: 1.0
  num_evals: 6
  num_eval_envs: 256
  policy_hidden:
  - 256
  - 256
  value_hidden:
  - 256
  - 256
seed: 0
