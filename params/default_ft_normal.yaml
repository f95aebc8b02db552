# The default configuration with fine-tuning on normal episodes only (issue 14: "fine-tuning on normal
# episodes only versus on every training episode is a parameter; report both once"): the backbone never
# sees a failure of its training or validation participants. Everything else as default.yaml.
extends: default.yaml
ft_episodes: normal
