# CPU-sized self-supervised depth (the shipped default model's recipe): 256x128, width 16.
#   reflectdepth synth data/synth --num 2300 --size 256x128
#   reflectdepth train-depth --data data/synth --out runs/cpu --config configs/cpu.yaml
# Measured: 0.53 s per training step (batch 4, forward + backward + both optimiser steps,
# 2 threads, 2-core Zen 4, other jobs running) with
#   python benchmark: DepthSystem(load_config("depth", overrides={"width": 16})) on a 4x3x128x256
#   batch, median of 6 steps after 2 warm-up steps.
# 12 epochs of 2000 training images = 6000 steps = ~53 min, plus ~10 s of validation per
# epoch on 300 test images: about an hour on two cores.
size: [256, 128]
width: 16
batch_size: 4
num_workers: 1
lr: 1.0e-4
max_epochs: 12
lr_step_epochs: 9
lr_gamma: 0.1
loss: passim+l1
kernel: 5
gaussian: false
smoothness: 1.0e-3
pose: mirror
pose_lr: 1.0e-3
pose_momentum: 0.9
depth_input: real
mask_source: gt
checkpoint_every_n_steps: 200
log_every_n_steps: 20
num_log_images: 4
