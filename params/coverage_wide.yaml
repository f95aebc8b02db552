# Live monitoring's coverage experiment, arm 2 of 2: as coverage_narrow.yaml (the same dataset, backbone,
# test participants and models), but the study profile's four more people join: P7, P8, P9 the detectors'
# training, P10 (the last by number, not by any score) the calibration. The question: do more people in
# training and calibration lower the false alarms on new ones (P4, P5, P6)?
extends: coverage_narrow.yaml
train_participants: [P1, P3, P7, P8, P9]
val_participants: [P2, P10]
