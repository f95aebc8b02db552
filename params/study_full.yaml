# The study with the power its claims need, for a cluster or a GPU box (`study --executor local:N | tcp://... |
# slurm`, docs/cluster.md): the `study` profile's 10 participants (`simulate --profile study --out
# data/sim_study_seed0`) in 5 participant folds of 2 test participants, 2 fine-tuning seeds on every fold,
# 5 detector seeds of every model, the pixel baseline included. `madri study --params study_full.yaml --plan`
# prints its tasks by kind (and, with --costs-from, what each kind took on this machine) before anything runs.
extends: study.yaml
data_dir: data/sim_study_seed0
train_participants: [P1, P2, P3, P5, P6, P7]
val_participants: [P4, P8]
test_participants: [P9, P10]
study_folds: 5
study_backbone_seeds: 2
study_backbone_folds: [0, 1, 2, 3, 4]
study_detector_seeds: 5
study_pixel_seeds: 5
study_share: ""               # no single-split run shares its configuration
