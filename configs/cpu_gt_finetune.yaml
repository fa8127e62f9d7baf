# The shipped depth model's second stage: configs/cpu_gt.yaml's model fine-tuned on the mix of
# generator versions 1 and 2 (scripts/mix_datasets.py; canals, taller towns, bridges, boats,
# more trees, mountains), for scenes our first generator did not draw. 2 epochs, the second
# at a tenth of the learning rate; the final state is the model (no validation, no selection).
#   reflectdepth train-depth --data data/mix --out runs/default_depth_v2 \
#       --config configs/cpu_gt_finetune.yaml init_weights=runs/default_depth/model.safetensors
size: [256, 128]
width: 16
batch_size: 4
num_workers: 1
hflip: 0.5
photometric_aug: 0.8
lr: 1.0e-4
max_epochs: 2
lr_step_epochs: 1
lr_gamma: 0.1
supervision: gt
pose: mirror
pose_supervision: gt
pose_optimizer: adam
pose_lr: 1.0e-4
mask_source: gt
limit_val_batches: 0
num_sanity_val_steps: 0
checkpoint_every_n_steps: 200
log_every_n_steps: 20
num_log_images: 4
