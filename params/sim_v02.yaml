# The simulator check (README, "Live monitoring"): the default configuration on the default dataset as simulator
# v0.2 made it (`simulate --joint-limit-margin 0 --joint-speed-limit 0 --out data/sim_default_seed0_v0.2`: the same
# seeds and trials, the arm free to pass its joint limits), with the default run's backbone (ft_from), the `all` detector and its
# sub-models. Replayed on P4, P5, P6 and compared with the default run's replay of the same episodes
# (`monitor-compare`). Session 19 ran it the other way round (v0.2 the default, v0.3 the check), fixed before its
# first number.
extends: default.yaml
data_dir: data/sim_default_seed0_v0.2
ft_from: default
models: [all, vision+sensor, vision+scene_graph, vision, sensor, scene_graph]
