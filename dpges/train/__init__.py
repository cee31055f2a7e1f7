"""dpges.train — stages A/B/C, losses, densification, schedules, checkpoints (layer 4)."""
