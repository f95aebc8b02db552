# The paper's configuration (the MADRI paper and its authors' public release: CITATION.cff). Every key of every
# other parameter file must appear here; a difference file changes only what differs.
name: ""                      # run name: outputs go to results/<name>/ (default: the file's stem)
data_dir: data/sim_default_seed0   # dataset folder in the manifest layout (relative to the repo root)
seed: 0                       # every random choice derives from this

# --- split, by participant (no episode on two sides) ---
train_participants: [P1, P2, P3, P4]
val_participants: [P5]
test_participants: [P6]

# --- clips ---
fps: 15                       # videos are resampled to this rate by presentation timestamps
clip_frames: 32               # frames per clip (2.133 s at 15 FPS)
clip_stride: 32               # frames between clip starts (32: non-overlapping, as in the paper)
partial_clip: drop            # a final clip shorter than clip_frames: drop, or pad with its last frame
anomaly_fraction: 0.0         # a clip is anomalous when more than this fraction of its frames is

# --- preprocessing (the paper's, in this order): [0,1] -> short side `resize` -> centre crop -> ImageNet norm ---
resize: 256                   # shorter side after resizing, bilinear
crop: 224                     # centre crop, square
frames_kept: 32               # frames of each clip the backbone sees (evenly spaced)

# --- robot sensors ---
sensor_channels: ["/franka_state_controller/franka_states:tau_J|/franka_state_controller/joint_states:effort", "/franka_gripper/joint_states:position"]  # topic:field; `|` = alternatives, first present wins
sensor_bins: 8                # temporal bins per clip, max-pooled per bin and channel
sensor_max_gap_s: 0.5         # an empty bin carries the last value if it is at most this old, else is missing
motion_inputs: ["/franka_state_controller/joint_states:position", "/franka_state_controller/joint_states:velocity", "/franka_gripper/joint_states:position"]  # what the joint torques (the first group of sensor_channels) are predicted from by `phase_ext`'s dynamics model, with their rates; [] = none
motion_points: 64             # instants of each clip the torques and motion_inputs are sampled at (64: every sample of a 30 Hz stream)

# --- scene graph ---
scene_graph_format: auto      # auto (by the file's "format"), madri-scene-graph/1 or oed/1

# --- backbone (torchvision SwinTransformer3d) ---
backbone: swin3d_t            # swin3d_t | swin3d_s | swin3d_b | custom (the sizes below)
weights: ""                   # Kinetics-400 state-dict file; empty: $TORCH_HOME cache, else random init
embed_dim: 96                 # custom only
depths: [2, 2, 6, 2]          # custom only
num_heads: [3, 6, 12, 24]     # custom only
window_size: [8, 7, 7]        # custom only
patch_size: [2, 4, 4]         # custom only
time_bins: 1                  # the classifier head sees the last stage pooled over space and this many consecutive stretches of time, in order (1: torchvision's global average); the features stay the global average
pos_embed: false              # a learned absolute position embedding (time, height, width) on the patch grid; conv/motion stems only
stem: patch                   # patch (torchvision's) | conv (two strided 3x3x3 convs before the patch merge) | motion (conv, also fed each frame's difference from the previous one); conv and motion: custom only

# --- fine-tuning (the authors': AdamW 1e-5, wd 0.1, ReduceLROnPlateau, batch 8, 50 epochs) ---
ft_epochs: 50
ft_batch_size: 8
ft_lr: 0.00001
ft_weight_decay: 0.1
ft_schedule: plateau          # plateau (ReduceLROnPlateau on val macro-F1) | cosine
ft_patience: 8                # early stopping: epochs without a better val macro-F1
ft_class_weights: true        # weight cross-entropy by inverse class frequency
ft_train_stride: 32           # stride of training clips (< clip_frames: overlapping clips, more data)
ft_crop_jitter: 0             # pixels of random crop offset during training (0: centre crop)
ft_color_jitter: 0.0          # random per-channel gain/offset during training (0: none)
ft_time_reversal: []          # action pairs that become each other when a clip plays backwards, e.g. [[Place, Robot Picking Object]]: each training clip is reversed with probability 1/2 and relabelled (other actions keep their label); [] = off
ft_label: majority            # training target: majority (the clip's majority action) | fraction (the share of its frames per action, a soft target)
ft_episodes: all              # fine-tuning (training and epoch selection) on every episode of its participants | normal: normal episodes only (the backbone never sees a failure)
ft_warmup_epochs: 0           # linear learning-rate warm-up over this many epochs (cosine schedule only; counted in steps)
ft_from: ""                   # a run name: take that run's fine-tuned backbone (results/<run>/finetune, the same clip and preprocessing) instead of fine-tuning one; its action recognition is still scored on this run's participants. "": fine-tune
ft_drop_path: 0.1             # stochastic depth of the Swin blocks; custom only (torchvision's swin3d_t/s/b fix 0.1)
grammar_smoothing: 0.1        # task-script decoding of the clip classifier (madri_core/grammar.py): pseudo-count on every clip-to-clip transition, so a failure that breaks the script stays possible; > 0

# --- feature extraction ---
extract_batch: 4              # clips per forward pass
extract_mode: auto            # auto (time fp32 / bf16 / sdpa / bf16+sdpa / openvino, keep the fastest that matches fp32) | fp32 | bf16 | sdpa | bf16+sdpa | compile | bf16+compile | openvino

# --- feature autoencoders (the authors' settings) ---
ae_single_layers: 1           # one-modality models: encoder layers (= decoder layers)
ae_single_bottleneck: 32
ae_single_lr: 0.001
ae_multi_enc_layers: 3        # multimodal models
ae_multi_dec_layers: 2
ae_multi_bottleneck: 16
ae_multi_lr: 0.0001
ae_dropout: 0.1
ae_weight_decay: 0.1
ae_epochs: 30
ae_batch_size: 32
ae_patience: 10               # early stopping on the normal validation loss
# --- the fused model (`fused`: one autoencoder per block, as the one-modality models, fused by p-values) ---
fused_combine: cauchy         # cauchy (any dependence between blocks) | fisher (independent blocks) | bonferroni (min p)
fused_calibration_share: 0.3  # share of the normal training recordings held out of each block's training: its p-values' calibration
fused_calibration_folds: 2    # phase scorers (phase_*): the block calibration cross-fitted (the units below in this many folds, each scored by the block's scorer fitted on the others; the scorer kept fitted on all); 0: the held-out share of recordings, as `fused`'s autoencoders always
fused_calibration_unit: participant  # what the folds deal out: participant (each person's clips calibrated by blocks fitted without that person; recordings where the training clips hold fewer people than folds) | recording
fused_window_s: 2.0           # seconds: each block's evidence over the clips of a stream ending this recently combined (Fisher) before the blocks combine (detectors.windowed_pvalues); 0: each clip on its own
fused_neighbours: 3           # phase_knn: neighbours in the phase's memory bank of normal clips
fused_spread_floor: 0.3       # phase_knn / phase_gauss: a phase's spread is at least this share of the pooled one
fused_components: 16          # phase_gauss: principal axes a block is projected on (its Gaussian per phase lives there)

# --- full-video baseline ---
pixel_frames: 32              # grayscale frames per clip
pixel_size: 224               # square crop side
pixel_channels: [16, 32, 64]  # conv widths per encoder stage
pixel_epochs: 30
pixel_batch_size: 4
pixel_lr: 0.001

# --- scoring ---
n_thresholds: 100             # the paper's sweep over [0, 1]
threshold_percentile: 95.0    # deployable: percentile of normal validation errors
threshold_k: 3.0              # deployable: mean + k std of normal validation errors
bootstrap: 1000               # resamples of test videos for the confidence intervals

# --- the sweep ---
models: [vision, vision+sensor, vision+scene_graph, vision+scene_graph_clean, all, fused, phase_knn, phase_gauss, phase_seq, phase_ext, phase_mass, sensor, scene_graph, iforest, ocsvm, pca, clip_time, gripper_rule, torque_rule, pixel_baseline]
# (clip_time, gripper_rule, torque_rule: the trivial reference scorers a learned model must beat)
sweep_workers: 1              # notebooks 03/04 side by side once features exist, each kernel on cores / workers threads
# --- `study --executor slurm`: each Slurm job one Dask worker (dask_jobqueue.SLURMCluster) ---
cluster_jobs: 4               # Slurm jobs (workers) to start
cluster_cores: 4              # cores per job; each task's torch threads default to them
cluster_memory: "16GB"        # memory per job
cluster_walltime: "04:00:00"  # each job's time limit
cluster_queue: ""             # the partition ("": the cluster's default)

# --- the study (`make study`, madri_core/study.py): participant cross-validation, seeds, paired tests ---
study_folds: 2                # folds; every participant is a test participant in exactly one (fold 0 = the split above)
study_backbone_seeds: 1       # fine-tuning seeds (seed, seed+1, ...) on the folds in study_backbone_folds
study_backbone_folds: [0]
study_detector_seeds: 1       # detector seeds per fold and backbone (the rule scorers are deterministic: one)
study_pixel_seeds: 1          # the pixel baseline's seeds per fold (at most study_detector_seeds; backbone seed 0 only)
study_bootstrap: 2000         # video resamples of the paired bootstrap
study_share: ""               # a single-split run whose fine-tuning fold 0 takes when its configuration is the same
