"""ModeWatch core library: physics, messages, keys, features and model, with no I/O loops."""
