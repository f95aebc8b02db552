# The default configuration with fine-tuning on normal episodes only: the backbone never sees a failure of its
# training or validation participants. Everything else as default.yaml.
extends: default.yaml
ft_episodes: normal
