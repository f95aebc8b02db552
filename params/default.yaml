# The embedded default: the simulated dataset on a 2-core CPU. Only what differs from the paper's
# configuration (base.yaml). How these values were chosen, and what else was tried: docs/protocols.md,
# "How the CPU default was chosen".
extends: base.yaml
# split: training P1, P3 as before; the test participants the ones that hold out all 7 failure kinds of the
# default dataset (chosen from the manifest, before any score)
train_participants: [P1, P3]
val_participants: [P2]
test_participants: [P4, P5, P6]
partial_clip: pad             # the final short clip of a recording is padded, not dropped: a late onset lands in it
# input: 16 of each clip's 32 frames at 112x112 (the paper's swin3d_t at 32x224x224 takes ~4 s a clip here)
resize: 128
crop: 112
frames_kept: 16
# backbone: a CPU-sized SwinTransformer3d (1.5 M parameters, 256-d features), trained from scratch
backbone: custom
embed_dim: 32
depths: [1, 1, 2, 1]
num_heads: [1, 2, 4, 8]
stem: conv                    # two strided 3x3x3 convs before the patch merge
pos_embed: true               # the camera is fixed: where and when a token is carries information
time_bins: 4                  # placing and picking up are the same scene in opposite orders: the head sees the order
patch_size: [4, 4, 4]         # 4-frame patches: ~3x the epochs of the paper's 2x4x4 for the same validation macro-F1 per epoch
# fine-tuning from random initialisation (the paper's 1e-5 plateau schedule suits pretrained weights)
ft_epochs: 25                 # keeps `make study` within 90 minutes of the dataset (docs/protocols.md, "How the CPU default was chosen")
ft_lr: 0.0003
ft_schedule: cosine
ft_warmup_epochs: 2           # without it the position embedding's loss stuck at 1.87
ft_patience: 20               # validation on one participant jumps +-0.05 between epochs; the best come late
ft_train_stride: 16           # overlapping training clips: more data (~440 clips, 17-25 s an epoch by machine)
ft_crop_jitter: 4             # clothes and lighting differ between participants, the actions do not
ft_color_jitter: 0.2
extract_batch: 8
extract_mode: fp32            # not auto: fp32 and SDPA run within 3 % of each other here, so auto's pick (and every
                              # vision model's numbers, by up to 0.017 AUROC) would depend on the day's timing
# autoencoders: ~160 normal training clips give 5 steps an epoch (the authors' data ~80)
ae_epochs: 200
ae_patience: 20
# pixel baseline: 16 grayscale frames at 64x64, narrower convs; its budget by the autoencoders' rule (at most
# ae_epochs, early stopping on the normal validation loss with ae_patience): it stops at ~177 epochs (best 157;
# measured on validation only, 17 min here); until 2026-12-17 it was capped at 15 (validation loss 0.040
# there against 0.031 at its best)
pixel_frames: 16
pixel_size: 64
pixel_channels: [8, 16, 32]
pixel_epochs: 200
pixel_batch_size: 8
