# The study on the smoke dataset, shrunk for the tests: 3 folds of one participant each, 2 fine-tuning
# seeds on fold 0, 2 detector seeds, a few models. Its numbers mean nothing.
extends: smoke.yaml
models: [vision, vision+sensor, all, clip_time, gripper_rule, torque_rule, pixel_baseline]
study_folds: 3
study_backbone_seeds: 2
study_backbone_folds: [0]
study_detector_seeds: 2
study_pixel_seeds: 1
pixel_epochs: 2
study_bootstrap: 200
study_share: smoke
