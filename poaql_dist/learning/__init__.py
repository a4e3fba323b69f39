"""Learning: T-step samples, targets, replay, losses, learner, rollout, the training loop."""
