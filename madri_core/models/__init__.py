"""Pure networks: no I/O, no logging, no training loops."""
