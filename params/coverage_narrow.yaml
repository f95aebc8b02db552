# Live monitoring's coverage experiment (docs/live-monitoring.md; `make coverage`), arm 1 of 2: the
# default split on the `study` profile's dataset (10 participants) — detectors trained on P1, P3,
# calibrated on P2 — with the default run's fine-tuned backbone (ft_from: trained on P1, P3 of the default
# dataset, no test participant). Fixed, with coverage_wide.yaml, before either arm's first number.
extends: default.yaml
data_dir: data/sim_study_seed0
ft_from: default
train_participants: [P1, P3]
val_participants: [P2]
test_participants: [P4, P5, P6]
# the `all` detector and the sub-models its bundle carries (missing modalities), nothing else
models: [all, vision+sensor, vision+scene_graph, vision, sensor, scene_graph]
