# CPU-sized water segmentation: 256x128, width 16, Dice loss, Adam.
#   reflectdepth train-seg --data data/synth --out runs/seg_cpu --config configs/seg_cpu.yaml
size: [256, 128]
width: 16
batch_size: 8
photometric_aug: 0.8  # colour/tone/blur/noise/JPEG variants as network input
num_workers: 1
lr: 1.0e-3
max_epochs: 8
checkpoint_every_n_steps: 200
log_every_n_steps: 20
