"""The commands (vo-run, vo-batch, vo-eval, vo-synth) and their shared one-line error handling."""
