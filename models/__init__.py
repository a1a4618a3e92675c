"""Data shipped with deepvo: the training presets (presets/*.json) and pretrained model folders (pretrained/NAME/)."""
