# The whole curriculum_site for five independently trained seeds in one program: every seed trains its own
# generic model (stage 0, saved under 00_generic/seed_N: the vanilla SARL of that seed), then its own fine-tuning
# stages, all seeds vmapped in one batch per stage (`jaxnav sweep sweep_seeds`).
name: sweep_seeds
curriculum: curriculum_site
seeds: [0, 1, 2, 3, 4]
stage0: per_seed
method: grid
axes: {}
select: success_rate  # picks best/ on the final stage's validation episodes (val_episodes)
test_episodes: 500  # reported for every run, never selected on; val_episodes defaults to it
