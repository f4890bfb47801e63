"""MCAP in and out: recording, replay and offline re-analysis of ModeWatch runs."""
