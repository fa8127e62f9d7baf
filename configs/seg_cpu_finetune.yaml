# The shipped segmentation's second stage: configs/seg_cpu.yaml's model fine-tuned on the mix
# of generator versions 1 and 2 (scripts/mix_datasets.py). 2 epochs, the second at a tenth of
# the learning rate; the final state is the model.
#   reflectdepth train-seg --data data/mix --out runs/default_seg_v2 \
#       --config configs/seg_cpu_finetune.yaml init_weights=runs/default_seg/model.safetensors
size: [256, 128]
width: 16
batch_size: 8
photometric_aug: 0.8
num_workers: 1
lr: 3.0e-4
max_epochs: 2
lr_step_epochs: 1
lr_gamma: 0.1
limit_val_batches: 0
num_sanity_val_steps: 0
checkpoint_every_n_steps: 200
log_every_n_steps: 20
