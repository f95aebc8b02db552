# The participant-cross-validated study (`make study`): the default configuration (default.yaml) over
# 2 folds — fold 0 is the default split and shares its fine-tuning; fold 1 tests P1, P3 and P6 — with
# 5 detector seeds per fold and 2 fine-tuning seeds on fold 0. Fixed before its first test number.
extends: default.yaml
study_folds: 2
study_backbone_seeds: 2
study_backbone_folds: [0]
study_detector_seeds: 5
study_bootstrap: 2000
study_share: default
