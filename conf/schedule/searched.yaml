# Table 1's three phases inside a fixed epoch budget, their lengths set by two shares so that a search
# (sweeps/experiment/search_schedule.yaml) can move them and they stay contiguous; the defaults are quick's 5/10/20.
defaults:
  - /schema_schedule_searched   # types and ranges: depthbench/config/schema.py
  - _self_
name: searched
epochs: 35                 # the budget all phases share
first: 0.143               # phase 1's share of the epochs (quick: 5 of 35)
second: 0.333              # phase 2's share of the epochs left after phase 1 (quick: 10 of 30)
phases:                    # ends from the shares (depthbench.schedule.phase_end): each phase keeps at least one epoch
  - {start: 0, end: "${depthbench.phase_end:${schedule.epochs},0,${schedule.first},2}", lr: 1.0e-3, batch_size: 4}
  - {start: "${schedule.phases.0.end}", end: "${depthbench.phase_end:${schedule.epochs},${schedule.phases.0.end},${schedule.second},1}",
     lr: 1.0e-3, batch_size: 16}
  - {start: "${schedule.phases.1.end}", end: "${schedule.epochs}", lr: 1.0e-4, batch_size: 32}
snapshot_epochs: [5, 15, 20]
eval_every: 5
