# CPU-sized model supervised by the generator's ground truth (the shipped default model):
# 256x128, width 16; DepthNet with the scale-invariant log loss on GT depth (camera heights)
# and PoseNet regressing the GT water plane (pose_supervision: gt), so water is completed from
# the *predicted* plane at test time. Self-supervised training (configs/cpu.yaml) does not yet
# beat the constant baseline on our data (docs/self_supervision_findings.md).
#   reflectdepth synth data/synth --num 2300 --size 256x128
#   reflectdepth train-depth --data data/synth --out runs/default_depth --config configs/cpu_gt.yaml
size: [256, 128]
width: 16
batch_size: 4
num_workers: 1
hflip: 0.5
photometric_aug: 0.8  # colour/tone/blur/noise/JPEG variants as network input
lr: 2.0e-4
max_epochs: 8
lr_step_epochs: 6
lr_gamma: 0.1
supervision: gt
pose: mirror
pose_supervision: gt
pose_optimizer: adam
pose_lr: 2.0e-4
mask_source: gt
checkpoint_every_n_steps: 200
log_every_n_steps: 20
num_log_images: 4
