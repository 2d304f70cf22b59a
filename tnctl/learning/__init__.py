"""Learning the plant: the identification data, multi-step rollout training, the prediction tests."""
