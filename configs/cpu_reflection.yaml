# The best self-supervised recipe measured here (beyond the paper; BENCHMARKS.md "Beyond the
# paper: the photometric level", docs/self_supervision_findings.md §11): configs/cpu.yaml's
# network and optimiser, the occlusion-aware truncated loss, the water plane from the
# reflection's epipole (no PoseNet step) and each photo's depth level from a plane sweep of
# its reflection, so the network learns the shape of the dry depth only. 2000 steps
# (about 4.3 epochs of 1840 scenes): ~20 min on two cores, the first epoch slower (each
# photo's plane and level are computed once and cached).
#   reflectdepth train-depth --data data/synth --out runs/reflection --config configs/cpu_reflection.yaml
# Measured (session 7, 460 test scenes, final state): entire AbsRel 0.204 / 0.210 (seeds 0 / 1),
# from configs/cpu.yaml + overrides whose resolved training keys equal this file's.
size: [256, 128]
width: 16
batch_size: 4
num_workers: 1
lr: 1.0e-4
max_steps: 2000
max_epochs: 12
loss: passim+l1
kernel: 5
gaussian: false
smoothness: 1.0e-3
pose: mirror
pose_lr: 1.0e-3
pose_momentum: 0.9
depth_input: real
mask_source: gt
occlusion: true
pe_cap: auto
pose_source: reflection
depth_level: photometric
val_check_interval: 500
check_val_every_n_epoch: null
checkpoint_every_n_steps: 200
log_every_n_steps: 20
num_log_images: 4
