# Model 2: VGG19 (to block3_conv3) and ResNet-50 (to conv2_block1_2_bn) stems in parallel,
# concatenated (256 + 64 ch at 57x76), six conv+BN+ReLU layers, 1x1 output.
name: transfer
net:                       # the keyword arguments of _target_: types and ranges in its signature
  _target_: depthbench.models.TransferCNN
  head_channels: [256, 256, 144, 144, 48, 48]   # 3,717,425 parameters in all (paper: 3,725,717)
  valid_layer: 3           # the 3x3 conv without padding that maps 57x76 onto the 55x74 output
  # The paper does not say. Frozen: 32 images are too few to fine-tune 1.8M ImageNet weights, and
  # frozen stems are computed once per image (trainer.cache_features), ~6x cheaper per step on CPU.
  # With random stems (tag backbone_weights=random) this is a random-feature baseline.
  freeze_backbone: true
  pretrained: auto         # auto: ImageNet if found/fetchable, else random + warning | imagenet: required | none
  checkpoint_dir: null     # folder with vgg19-dcbb9e9d.pth, resnet50-0676ba61.pth; null = $TORCH_HOME/hub/checkpoints
channels_last: null        # null: measured on this machine by the precision probe (trainer.precision) | true | false
bf16_checked: true         # bf16 and fp32 final metrics agree within seed spread, 3 paired seeds (reports/bench/precision.md): auto may pick bf16
