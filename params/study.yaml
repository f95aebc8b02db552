# The participant-cross-validated study (`make study`): the default configuration (default.yaml) over
# 2 folds — fold 0 is the default split and shares its fine-tuning; fold 1 tests the other three — with
# 5 detector seeds per fold (the pixel baseline 1), 2 fine-tuning seeds on fold 0 (the second: seed + 1, its
# detectors with the same 5 seeds; ~11 min of fine-tuning + ~6 min of detectors more at 25 epochs). Fixed before its first
# test number, except the second fine-tuning seed: added on 2026-12-17 after the one-seed run (it adds runs, it
# tunes nothing; docs/protocols.md).
extends: default.yaml
study_folds: 2
study_backbone_seeds: 2
study_backbone_folds: [0]
study_detector_seeds: 5
study_pixel_seeds: 1          # budget: one pixel fit takes ~17 min here (default.yaml: the autoencoders' rule, ~177 epochs)
study_bootstrap: 2000
study_share: default
