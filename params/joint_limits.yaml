# Simulator check (README, "Live monitoring"; session 19): the default configuration on the default dataset
# made again with the arm kept inside its joint limits (`simulate --joint-limit-margin 0.05`), the default run's
# backbone (ft_from), the `all` detector and its sub-models. Replayed on P4, P5, P6 and compared with the default
# run's replay of the same episodes (`monitor-compare`). Fixed before its first number.
extends: default.yaml
data_dir: data/sim_default_seed0_margin0.05
ft_from: default
models: [all, vision+sensor, vision+scene_graph, vision, sensor, scene_graph]
