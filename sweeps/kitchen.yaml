# Search space for Franka Kitchen schedules (one schedule for kitchen-partial and kitchen-mixed).
domain: kitchen
horizon: 32            # DV's H for Kitchen; fixed
segments:              # contiguous runs of one jump each
  min: 1
  max: 3
jump:                  # range of every segment's K
  low: 1
  high: 9
span:                  # bounds on K_1 + ... + K_31 (environment steps); optional
  min: 60
  max: 280             # a Kitchen episode lasts 280 steps
profile: cpu           # training profile of every trial (mdd/config.py; Kitchen trains 50,000 steps there, where DV learns)
# episodes: 20         # final evaluation episodes per task and seed (default: the profile's eval.episodes)
fidelity:
  rungs: 3             # training is split in 3; the first 2 cut points are evaluated for pruning
sampler: tpe           # tpe or random (seeded by --seed)
pruner: wilcoxon       # wilcoxon (episode by episode against the best trial), median, hyperband or none
overrides: {}          # config overrides for every trial, e.g. {train.steps: 20000}
