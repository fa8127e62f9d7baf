# CPU-sized self-supervised depth (the shipped default model's recipe): 256x128, width 16.
#   reflectdepth synth data/synth --num 2300 --size 256x128
#   reflectdepth train-depth --data data/synth --out runs/cpu --config configs/cpu.yaml
# Measured (2-core Zen 4, 2 threads, glibc malloc): 0.55 s per training step (median of 10
# after 2 warm-up; min 0.52 s): batch 4, forward + backward + Adam and SGD steps, with
#   s = DepthSystem(load_config("depth", "configs/cpu.yaml")); out = s.shared_step(batch)
#   out["loss"].backward(); [o.step() for o in s.configure_optimizers()[0]]
# on a random 4x3x128x256 batch with default_intrinsics(256, 128, 4) and the bottom 3/8 water.
# Sizing: 12 epochs of 2000 training images = 6000 steps = ~55 min, plus ~12 s validation
# per epoch on 300 test images: about an hour on two cores. Forward FLOPs per image: U-Net
# 3.0 G + PoseNet 2.6 G (torch FlopCounterMode); 320x160 measured 0.8 s/step (1.5x).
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
