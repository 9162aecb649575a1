# A probe of why the clutter stage loses the generic model's success (benchmarks/RESULTS.md, "Five seeds in one
# program"): the value network's goal on the site is the global plan's local goal 3 m down the navigation field, so
# it hardly sees progress. Five seeds train their own generic model, then the clutter stage twice: as configured,
# and with the task's goal as the planner's goal (local_goal_lookahead 0; the DWA then also steers for the task's
# goal, which brings back the deadlocks behind clutter that the local goal removed). Compare the variants' training
# success curves (metrics.jsonl) and validation (seeds.md): `jaxnav sweep sweep_local_goal`.
name: sweep_local_goal
curriculum: curriculum_site
num_stages: 2
seeds: [0, 1, 2, 3, 4]
stage0: per_seed
method: variants
variants:
  local_goal: {}  # as configured
  task_goal: {env.params.local_goal_lookahead: 0.0}
select: success_rate
val_episodes: 500
test_episodes: 500
