# The vanilla SARL trained as long as the contextual one (`jaxnav sweep sweep_vanilla_budget`): curriculum_site's
# generic stage alone, for the whole curriculum's RL budget (8 M generic + 4 x 4 M fine-tuning env steps = 24 M),
# five seeds in one program. Its runs/run_<index> models are the "vanilla, same budget" rows beside sweep_seeds'
# or sweep_evidence's contextual models (`jaxnav eval lab --vanilla ...`).
name: sweep_vanilla_budget
curriculum: curriculum_site
curriculum_overrides: ["stages.0.overrides.rl.env_steps=24000000"]
num_stages: 1
seeds: [0, 1, 2, 3, 4]
stage0: per_seed
select: success_rate
val_episodes: 500
test_episodes: 500
