# The embedded default: the simulated dataset on a 2-core CPU. Differences from the paper (base.yaml):
# - backbone: a CPU-sized SwinTransformer3d of the same class (embed 32, depths 1-1-2-1, 1.5 M params,
#   256-d features instead of 768) with a conv stem, trained from scratch (no Kinetics weights here),
#   a learned absolute position embedding on the patch grid (pos_embed: the camera is fixed, so where
#   and when a token is carries information) and a head that sees the last stage in 4 stretches of time
#   (time_bins: placing and picking up are the same scene in opposite orders); the features for
#   detection stay the 256-d global average. Validation (P6) macro-F1 after 20-epoch screens: conv stem
#   0.61, + time_bins 4 0.66, + pos_embed (with a 2-epoch warm-up; without one the loss stuck at 1.87)
#   0.72; the motion stem 0.58, native-scale frames (resize 144) 0.58, time_bins 2 0.62. Over 55 epochs,
#   three runs: best validation macro-F1 0.78-0.82 (0.77 without them), within the spread. Input:
#   16 of each clip's 32 frames at 112x112 (short side 128), patches of 4 frames x 4 x 4 pixels (the
#   paper's 2 x 4 x 4 costs 2.7x more per clip here for the same validation macro-F1 per epoch, so 4
#   frames buy ~3x the epochs): the paper's swin3d_t at 32x224x224 costs ~4 s per clip on this CPU,
#   which would not fit the sweep's 25 minutes;
# - fine-tuning: lr 3e-4 with a cosine schedule (the paper's 1e-5 suits pretrained weights, not a
#   network starting from random), 55 epochs (patience 20: validation on one participant jumps by
#   +-0.05 between epochs, and the best epochs come late, when the cosine has annealed), overlapping training clips (stride 16) for
#   more data (an epoch of ~440 clips takes ~17 s here), crop (4 px) and colour (0.2) jitter: people's
#   clothes and the lighting differ between participants, the actions do not. Measured on validation
#   (P6) only, 8-45 epochs: 6e-4 with warm-up and no stochastic depth, batch 4, soft (fraction) labels,
#   embed 64, and time reversal all gave the same or worse validation macro-F1;
# - decoding (not in the paper; every parameter set does it): the clip classifier's scores are also decoded
#   with the task's script (madri_core/grammar.py, base.yaml's grammar_smoothing 0.1): held-out test macro-F1
#   0.68 single clip, 0.87 online, 0.89 offline; the features for detection are the network's either way;
# - split: the default dataset puts its joint faults in P1-P2 and its person-disappears runs in P5-P6,
#   so train P1, P3 / validate P6 / test P2, P4, P5 is the split that holds out every failure kind
#   (chosen from the manifest's labels, before any score was seen);
# - partial_clip pad: a joint-fault recording ends 1.2 s after the safety stop, shorter than a clip,
#   so without padding no clip would hold the fault;
# - autoencoders: 200 epochs with early stopping (patience 20): ~160 normal training clips give 5 steps
#   an epoch, against the authors' ~80;
# - pixel baseline: 16 grayscale frames at 64x64 and narrower convs (8-16-32).
extends: base.yaml
train_participants: [P1, P3]
val_participants: [P6]
test_participants: [P2, P4, P5]
partial_clip: pad
resize: 128
crop: 112
frames_kept: 16
backbone: custom
embed_dim: 32
depths: [1, 1, 2, 1]
num_heads: [1, 2, 4, 8]
stem: conv
pos_embed: true
time_bins: 4
patch_size: [4, 4, 4]
ft_epochs: 55
ft_lr: 0.0003
ft_schedule: cosine
ft_warmup_epochs: 2
ft_patience: 20
ft_train_stride: 16
ft_crop_jitter: 4
ft_color_jitter: 0.2
extract_batch: 8
ae_epochs: 200
ae_patience: 20
pixel_frames: 16
pixel_size: 64
pixel_channels: [8, 16, 32]
pixel_epochs: 15
pixel_batch_size: 8
