# The participant-cross-validated study (`make study`): the default configuration (default.yaml) over
# 2 folds — fold 0 is the default split and shares its fine-tuning; fold 1 tests the other three — with
# 5 detector seeds per fold (the pixel baseline 1). Fixed before its first test number. A second
# fine-tuning seed on fold 0 (study_backbone_seeds: 2, as the smoke study runs) costs another ~25-40 min of
# fine-tuning here and was not run for the README's numbers.
extends: default.yaml
study_folds: 2
study_backbone_seeds: 1
study_backbone_folds: [0]
study_detector_seeds: 5
study_pixel_seeds: 1          # budget: one pixel fit took 15 min here (60 epochs), ~200 autoencoder fits
pixel_epochs: 60              # early stopping on the normal validation loss with the autoencoders' patience (20);
                              # (the default caps it at 15 against the autoencoders' 200: not the same rule)
study_bootstrap: 2000
study_share: default
