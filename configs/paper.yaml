# Paper reproduction (Lu & Chen): self-supervised depth on WRS at 1024x512, U-Net width 64,
# PASSIM(5, box) + SmoothL1, Adam for depth, SGD for pose. For a GPU.
#   reflectdepth train-depth --data WRS --out runs/paper --config configs/paper.yaml
# The paper gives neither batch size nor epochs; these follow Monodepth2 (20 epochs, step
# decay x0.1 after 15) with the batch that fits two width-64 U-Nets at 1024x512 (~10 GB).
size: [1024, 512]
width: 64
batch_size: 4
num_workers: 8
lr: 1.0e-4
lr_step_epochs: 15
lr_gamma: 0.1
max_epochs: 20
precision: auto          # bf16-mixed on GPUs that support it, else 16-mixed
loss: passim+l1
kernel: 5
gaussian: false
smoothness: 1.0e-3
pose: free               # the paper's 6-DoF pose; "mirror" is ours
pose_lr: 1.0e-3
pose_momentum: 0.9
depth_input: real
mask_source: gt
checkpoint_every_n_steps: 500
log_every_n_steps: 50
