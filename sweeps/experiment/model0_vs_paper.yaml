# @package _global_
# beyond the paper: Model 0 (Eigen et al. 2014, `model=eigen2014`) vs Model 1 vs Model 2 × RMSE / RMSLE / SILog, quick
# schedule, 32 images, seeds 0–2
#   python -m depthbench -m experiment=model0_vs_paper
# Beyond the paper (issue 14): Model 0 (Eigen et al. 2014's coarse + fine network) beside the paper's
# Model 1 and Model 2, each trained with RMSE, RMSLE and SILog (lambda 0.5, Eigen et al.'s) loss, 3 seeds:
# 27 jobs on Table 1's schedule at 1/50 of its epochs (schedule=table1 for the full one).
# Model 0 trains jointly here (model.net.stage=joint); its published two-step training is two jobs (docs/models.md).
defaults:
  - override /schedule: quick

tracking:
  log_models: final        # Model 0 is 70.9M parameters (284 MB a model): no snapshot models (the grids stay)

hydra:
  sweeper:
    params:
      model: pure,transfer,eigen2014   # pure first: the study's smoke test (its first job) stays cheap
      loss: rmse,rmsle,silog
      trainer.seed: 0,1,2
