# The tiny sweep the tests run on the smoke dataset (3 participants x 4 trials, 96x72): every notebook
# and every model, in minutes. Its numbers mean nothing.
extends: default.yaml
data_dir: data/sim_smoke_seed0
train_participants: [P1]
val_participants: [P2]
test_participants: [P3]
resize: 64
crop: 56
frames_kept: 8
time_bins: 2                  # 8 frames in 4-frame patches: 2 temporal tokens
embed_dim: 16
depths: [1, 1]
num_heads: [1, 2]
ft_epochs: 2
ft_warmup_epochs: 1
ft_train_stride: 32
extract_mode: fp32
ae_epochs: 5
pixel_frames: 8
pixel_size: 32
pixel_epochs: 2
bootstrap: 50
fused_calibration_folds: 0    # P1 has one normal recording, too few for cross-fitting folds: the held-out share
sweep_workers: 2              # the tests' sweep runs two detector notebooks at a time (base: 1)
# every feature model the live bundle of `all` holds, the fused models' two scorer kinds (autoencoder, k-NN;
# phase_gauss shares their class and file format), one scikit-learn reference (ocsvm and pca share its class
# and file format), one rule scorer (the smoke study runs the others in-process), the pixel baseline
models: [vision, vision+sensor, vision+scene_graph, all, fused, phase_knn, phase_mass, sensor, scene_graph, iforest, torque_rule, pixel_baseline]
