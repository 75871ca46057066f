# @package _global_
# §7.1, Figs 3–7: Model 1 vs Model 2, RMSE loss, 32 images, 250 epochs, seed 0
#   python -m depthbench -m experiment=paper_models
defaults:
  - override /loss: rmse
  - override /schedule: constant   # 250 epochs, LR 1e-3, batch 4 (Table 1's first phase)

hydra:
  sweeper:
    params:
      model: pure,transfer
