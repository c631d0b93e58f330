# Search space for AntMaze schedules (one schedule for the four AntMaze tasks, as in the paper).
domain: antmaze
horizon: 40            # DV's H for AntMaze; fixed
segments:              # contiguous runs of one jump each
  min: 1
  max: 3
jump:                  # range of every segment's K
  low: 5
  high: 40
span:                  # bounds on K_1 + ... + K_39 (environment steps); optional
  min: 300
  max: 1000            # an AntMaze episode lasts 1000 steps
profile: cpu           # training profile of every trial (mdd/config.py)
fidelity:
  rungs: 3             # training is split in 3; the first 2 cut points are evaluated for pruning
sampler: tpe           # tpe or random (seeded by --seed)
pruner: wilcoxon       # wilcoxon (episode by episode against the best trial), median, hyperband or none
overrides: {}          # config overrides for every trial, e.g. {train.steps: 20000}
