# Paper: water-segmentation U-Net (width 64) with binary Dice loss at 1024x512. For a GPU.
#   reflectdepth train-seg --data WRS --out runs/seg_paper --config configs/seg_paper.yaml
size: [1024, 512]
width: 64
batch_size: 4
num_workers: 8
lr: 1.0e-4
max_epochs: 20
precision: auto
checkpoint_every_n_steps: 500
log_every_n_steps: 50
