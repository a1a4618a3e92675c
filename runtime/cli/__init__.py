"""The runtime's commands (vo-run, vo-eval, vo-synth) and their shared one-line error handling."""
