# Search space for Maze2D schedules (one schedule for all three mazes, as in the paper).
domain: maze2d
horizon: 32            # DV's H for Maze2D; fixed
segments:              # contiguous runs of one jump each
  min: 1
  max: 3
jump:                  # range of every segment's K
  low: 2
  high: 30
span:                  # bounds on K_1 + ... + K_31 (environment steps); optional
  min: 150
  max: 800
profile: cpu           # training profile of every trial (mdd/config.py)
# episodes: 20         # final evaluation episodes per task and seed (default: the profile's eval.episodes)
fidelity:
  rungs: 3             # training is split in 3; the first 2 cut points are evaluated for pruning
  # episodes: 5        # episodes per task at those evaluations (default: the profile's eval.rung_episodes)
sampler: tpe           # tpe or random (seeded by --seed)
pruner: wilcoxon       # wilcoxon (episode by episode against the best trial), median, hyperband or none
overrides: {}          # config overrides for every trial, e.g. {train.steps: 20000}
